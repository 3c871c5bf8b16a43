"""Error types raised by the checkpoint conversion tools (user errors: the CLI prints them as one line)."""

from ttsa3r_jax.errors import UserError


class CheckpointError(UserError):
    """A checkpoint file is missing, malformed, or asks for something the reader refuses to do."""
