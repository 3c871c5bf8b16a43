"""Camera pose head: an MLP (D -> 4D -> 7, exact GELU) on the refined pose token, and the pose-token prologue and
pose conditioning shared by the DPT and linear heads."""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from .layers import ConditionModulationBlock, Mlp
from .postprocess import pose_exp


class PoseDecoder(nn.Module):
    dim: int
    dtype: object = None

    @nn.compact
    def __call__(self, pose_token):
        """``(D,)`` -> official ``[tx, ty, tz, qw, qx, qy, qz]``.

        Also sows ``intermediates/quat_norm``, the norm of the quaternion before its normalisation (the training
        keeps it near 1, ``trainer.TrainConfig.pose_gauge``); a no-op unless ``apply`` is given that collection
        as mutable."""
        raw = Mlp(4 * self.dim, 7, self.dtype, name="mlp")(pose_token).astype(jnp.float32)
        self.sow("intermediates", "quat_norm", jnp.linalg.norm(raw[..., 3:7], axis=-1))
        return pose_exp(raw)


def pose_prologue(cfg, last_block):
    """Split the pose token off the last decoder block ``(1 + N, D)`` and decode the camera pose.

    Call from a head's compact ``__call__``: the pose MLP becomes its submodule ``pose_head``. Returns
    ``(pose_token (D,), tokens (N, D), camera_pose (7,))``.
    """
    pose_token, tokens = last_block[0], last_block[1:]
    return pose_token, tokens, PoseDecoder(cfg.dec_embed_dim, cfg.dtype, name="pose_head")(pose_token)


def pose_conditioned(cfg, tokens, pose_token, pos):
    """The cross-view branch's two pose-modulated blocks (submodules ``final_transform_0`` and ``_1`` of the head)."""
    for i in range(2):
        tokens = ConditionModulationBlock(
            cfg.dec_num_heads, 4.0, cfg.rope_freq, cfg.dtype, **cfg.attention_kwargs, name=f"final_transform_{i}"
        )(tokens, pose_token, pos)
    return tokens
