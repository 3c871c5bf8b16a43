"""Camera pose head: an MLP (D -> 4D -> 7, exact GELU) on the refined pose token."""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from .layers import Mlp
from .postprocess import pose_exp


class PoseDecoder(nn.Module):
    dim: int
    dtype: object = None

    @nn.compact
    def __call__(self, pose_token):
        """``(D,)`` -> official ``[tx, ty, tz, qw, qx, qy, qz]``."""
        return pose_exp(Mlp(4 * self.dim, 7, self.dtype, name="mlp")(pose_token).astype(jnp.float32))
