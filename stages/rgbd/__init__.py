"""handpipe.stages.rgbd"""
