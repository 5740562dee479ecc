"""handpipe.pipeline: CLI, stage runner and table I/O."""
