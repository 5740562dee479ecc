"""handpipe.stages.glove"""
