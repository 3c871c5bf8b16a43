"""Official output activations of the heads (points, confidence, colour, camera pose)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

HEADS = ("self", "cross", "rgb")  # head branches: own-view points, world-frame points (pose-conditioned), colour


def points_exp(xyz, pos_z: bool = False):
    """``v / max(|v|, 1e-8) * expm1(|v|)``; with ``pos_z`` the vector is first multiplied by sign(v_z)."""
    if pos_z:
        xyz = xyz * jnp.sign(xyz[..., -1:])
    d = jnp.linalg.norm(xyz, axis=-1, keepdims=True)
    return xyz / jnp.maximum(d, 1e-8) * jnp.expm1(d)


def conf_exp(x, vmin: float = 1.0, vmax: float = float("inf")):
    """``vmin + min(exp(x), vmax - vmin)`` (official ``conf_mode=('exp', 1, inf)``)."""
    return vmin + jnp.minimum(jnp.exp(x), vmax - vmin)


def rgb_sigmoid(x, eps: float = 1e-6):
    """Colour in (-1, 1): ``(sigmoid(x) * (1 - 2 eps) + eps - 0.5) * 2``."""
    return (jax.nn.sigmoid(x) * (1 - 2 * eps) + eps - 0.5) * 2


def pose_exp(raw7):
    """``[t, q]``: t scaled by expm1(|t|)/max(|t|, 1e-8); q L2-normalised and flipped to a non-negative real part."""
    t, q = raw7[..., :3], raw7[..., 3:7]
    d = jnp.linalg.norm(t, axis=-1, keepdims=True)
    t = t * (jnp.expm1(d) / jnp.maximum(d, 1e-8))
    q = q / jnp.maximum(jnp.linalg.norm(q, axis=-1, keepdims=True), 1e-12)
    q = jnp.where(q[..., :1] < 0, -q, q)
    return jnp.concatenate([t, q], axis=-1)


def pts_conf(raw, cfg_conf_mode, pos_z: bool = False):
    """Split a 4-channel map ``(H, W, 4)`` into points ``(H, W, 3)`` and confidence ``(H, W)``."""
    _, vmin, vmax = cfg_conf_mode
    return points_exp(raw[..., :3], pos_z), conf_exp(raw[..., 3], float(vmin), float(vmax))
