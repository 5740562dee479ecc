"""handpipe.stages: the computations (no file writing)."""
