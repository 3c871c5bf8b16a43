"""Error types raised by the checkpoint conversion tools."""


class CheckpointError(ValueError):
    """A checkpoint file is missing, malformed, or asks for something the reader refuses to do."""
