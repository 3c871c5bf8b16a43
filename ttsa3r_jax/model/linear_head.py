"""Linear head of the 224 checkpoint (``LinearPts3dPose``): per-token MLPs unfolded into 16x16 pixel patches."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from .config import ModelConfig
from .layers import Mlp
from .pose_head import pose_conditioned, pose_prologue
from .postprocess import HEADS, pts_conf, rgb_sigmoid


def unpatchify(feat: jax.Array, hp: int, wp: int, p: int) -> jax.Array:
    """``(N, C*p*p)`` per-token outputs -> ``(hp*p, wp*p, C)`` as ``pixel_shuffle``: feature c*p*p + i*p + j of the
    token at (py, px) is channel c of pixel (py*p + i, px*p + j)."""
    c = feat.shape[-1] // (p * p)
    x = feat.reshape(hp, wp, c, p, p).transpose(0, 3, 1, 4, 2)
    return x.reshape(hp * p, wp * p, c)


class LinearHead(nn.Module):
    cfg: ModelConfig

    @nn.compact
    def __call__(self, head_in, pos, hw, heads=HEADS):
        """``heads`` (static): the branches to run (see :class:`~ttsa3r_jax.model.dpt_head.DPTHead`)."""
        cfg = self.cfg
        d, p = cfg.dec_embed_dim, cfg.patch_size
        hp, wp = hw[0] // p, hw[1] // p
        pose_token, tokens, camera_pose = pose_prologue(cfg, head_in[-1])
        out = dict(camera_pose=camera_pose)
        hidden = int(4.0 * d)

        def pixels(name, channels, x):  # per-token MLP in the compute dtype -> float32 pixel map
            return unpatchify(Mlp(hidden, channels * p * p, cfg.dtype, name=name)(x).astype(jnp.float32), hp, wp, p)

        if "self" in heads:
            raw = pixels("proj", 4, tokens)
            # Only the self-view branch forces z >= 0 (pos_z), as officially.
            out["pts3d_in_self_view"], out["conf_self"] = pts_conf(raw, cfg.conf_mode, pos_z=True)
        if cfg.rgb_head and "rgb" in heads:
            out["rgb"] = rgb_sigmoid(pixels("rgb_proj", 3, tokens))
        if "cross" in heads:
            cross = pose_conditioned(cfg, tokens, pose_token, pos)
            out["pts3d_in_other_view"], out["conf"] = pts_conf(pixels("cross_proj", 4, cross), cfg.conf_mode)
        return out
