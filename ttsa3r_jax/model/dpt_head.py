"""DPT heads of the 512 checkpoint (``DPTPts3dPose``): self-view points, cross-view points, colour, pose.

Feature sizes are the official hard-coded ones (feature_dim 256, layer_dims 96/192/384/768, last_dim 128),
independent of the model dims. Layout is channels-last; tokens are row-major over the patch grid.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from .config import ModelConfig
from .layers import PatchConv, PatchConvTranspose
from .pose_head import pose_conditioned, pose_prologue
from .postprocess import HEADS, pts_conf, rgb_sigmoid

FEATURE_DIM = 256
LAYER_DIMS = (96, 192, 384, 768)
LAST_DIM = 128


def _align_corners_weights(n_in: int, n_out: int):
    """Source indices and weights of torch's bilinear ``align_corners=True`` along one axis."""
    scale = jnp.float32((n_in - 1) / (n_out - 1)) if n_out > 1 else jnp.float32(0.0)
    src = jnp.arange(n_out, dtype=jnp.float32) * scale
    i0 = jnp.minimum(jnp.floor(src).astype(jnp.int32), n_in - 1)
    i1 = jnp.minimum(i0 + 1, n_in - 1)
    w1 = src - i0.astype(jnp.float32)
    return i0, i1, 1.0 - w1, w1


def upsample2x_align_corners(x):
    """Bilinear x2 upsampling of ``(H, W, C)`` with ``align_corners=True`` (not what ``jax.image.resize`` does).

    Evaluated as torch's CPU kernel does: ``h0 * (w0 * x00 + w1 * x01) + h1 * (w0 * x10 + w1 * x11)``.
    """
    h, w, _ = x.shape
    hi0, hi1, hw0, hw1 = _align_corners_weights(h, 2 * h)
    wi0, wi1, ww0, ww1 = _align_corners_weights(w, 2 * w)
    r0, r1 = x[hi0], x[hi1]  # (2H, W, C)
    ww0, ww1 = ww0[None, :, None], ww1[None, :, None]
    top = ww0 * r0[:, wi0] + ww1 * r0[:, wi1]
    bot = ww0 * r1[:, wi0] + ww1 * r1[:, wi1]
    return hw0[:, None, None] * top + hw1[:, None, None] * bot


def conv3x3(features: int, bias: bool = True, strides: int = 1, name=None, dtype=None):
    return nn.Conv(
        features, (3, 3), strides=(strides, strides), padding=((1, 1), (1, 1)), use_bias=bias, dtype=dtype, name=name
    )


def conv1x1(features: int, name=None, dtype=None):
    return PatchConv(features, 1, dtype=dtype, name=name)


class ResidualConvUnit(nn.Module):
    dtype: object = None

    @nn.compact
    def __call__(self, x):
        out = conv3x3(FEATURE_DIM, name="conv1", dtype=self.dtype)(jax.nn.relu(x))
        out = conv3x3(FEATURE_DIM, name="conv2", dtype=self.dtype)(jax.nn.relu(out))
        return out + x


class FeatureFusionBlock(nn.Module):
    """``out_conv(up2(rcu2(x + rcu1(skip))))``."""

    dtype: object = None

    def setup(self):
        self.resConfUnit1 = ResidualConvUnit(self.dtype)
        self.resConfUnit2 = ResidualConvUnit(self.dtype)
        self.out_conv = conv1x1(FEATURE_DIM, dtype=self.dtype)

    def __call__(self, x, skip=None):
        if skip is not None:
            x = x + self.resConfUnit1(skip)
        elif self.is_initializing():
            # refinenet4 gets no skip input, so officially its resConfUnit1 never runs; its weights are still in
            # the checkpoint and are kept here so conversion is lossless.
            self.resConfUnit1(x)
        x = self.resConfUnit2(x)
        return self.out_conv(upsample2x_align_corners(x))


class Scratch(nn.Module):
    dtype: object = None

    def setup(self):
        self.layer1_rn = conv3x3(FEATURE_DIM, bias=False, dtype=self.dtype)
        self.layer2_rn = conv3x3(FEATURE_DIM, bias=False, dtype=self.dtype)
        self.layer3_rn = conv3x3(FEATURE_DIM, bias=False, dtype=self.dtype)
        self.layer4_rn = conv3x3(FEATURE_DIM, bias=False, dtype=self.dtype)
        self.refinenet1 = FeatureFusionBlock(self.dtype)
        self.refinenet2 = FeatureFusionBlock(self.dtype)
        self.refinenet3 = FeatureFusionBlock(self.dtype)
        self.refinenet4 = FeatureFusionBlock(self.dtype)

    def __call__(self, l1, l2, l3, l4):
        l1, l2, l3, l4 = self.layer1_rn(l1), self.layer2_rn(l2), self.layer3_rn(l3), self.layer4_rn(l4)
        # The 1/32 map is upsampled x2 and cropped back to the 1/16 grid (odd grids give one extra row/column).
        p4 = self.refinenet4(l4)[: l3.shape[0], : l3.shape[1]]
        p3 = self.refinenet3(p4, l3)
        p2 = self.refinenet2(p3, l2)
        return self.refinenet1(p2, l1)


class DPTAdapter(nn.Module):
    """Reassemble four token maps at 1/4, 1/8, 1/16, 1/32 of the image, fuse, regress ``num_channels``."""

    num_channels: int
    patch: int
    dtype: object = None

    @nn.compact
    def __call__(self, tokens: Sequence[jax.Array], hw: tuple[int, int]):
        hp, wp = hw[0] // self.patch, hw[1] // self.patch
        maps = [t.reshape(hp, wp, t.shape[-1]) for t in tokens]
        d, dt = LAYER_DIMS, self.dtype
        l1 = conv1x1(d[0], name="act_postprocess_0_0", dtype=dt)(maps[0])
        l1 = PatchConvTranspose(d[0], 4, dtype=dt, name="act_postprocess_0_1")(l1)
        l2 = conv1x1(d[1], name="act_postprocess_1_0", dtype=dt)(maps[1])
        l2 = PatchConvTranspose(d[1], 2, dtype=dt, name="act_postprocess_1_1")(l2)
        l3 = conv1x1(d[2], name="act_postprocess_2_0", dtype=dt)(maps[2])
        l4 = conv1x1(d[3], name="act_postprocess_3_0", dtype=dt)(maps[3])
        l4 = conv3x3(d[3], strides=2, name="act_postprocess_3_1", dtype=dt)(l4)
        x = Scratch(dt, name="scratch")(l1, l2, l3, l4)
        x = conv3x3(FEATURE_DIM // 2, name="head_0", dtype=dt)(x)
        x = upsample2x_align_corners(x)
        x = jax.nn.relu(conv3x3(LAST_DIM, name="head_2", dtype=dt)(x))
        return conv1x1(self.num_channels, name="head_4", dtype=dt)(x).astype(jnp.float32)


class DPTHead(nn.Module):
    """``DPTPts3dPose``: head inputs ``[F_t, dec[L/2] image, dec[3L/4] image, dec[L] with pose token]``.

    ``heads`` (static) names the branches to run: ``self`` (points and confidence in the view's own frame),
    ``cross`` (pose-conditioned blocks, then world-frame points and confidence), ``rgb``. The camera pose is
    always computed (one small MLP).
    """

    cfg: ModelConfig

    @nn.compact
    def __call__(self, head_in, pos, hw, heads=HEADS):
        cfg = self.cfg
        p = cfg.patch_size
        pose_token, tokens, camera_pose = pose_prologue(cfg, head_in[3])
        out = dict(camera_pose=camera_pose)
        plain = [head_in[0], head_in[1], head_in[2], tokens]
        if "self" in heads:
            raw = DPTAdapter(4, p, cfg.dtype, name="dpt_self")(plain, hw)
            out["pts3d_in_self_view"], out["conf_self"] = pts_conf(raw, cfg.conf_mode)
        if cfg.rgb_head and "rgb" in heads:
            out["rgb"] = rgb_sigmoid(DPTAdapter(3, p, cfg.dtype, name="dpt_rgb")(plain, hw))
        if "cross" in heads:
            cross = pose_conditioned(cfg, tokens, pose_token, pos)
            raw = DPTAdapter(4, p, cfg.dtype, name="dpt_cross")([head_in[0], head_in[1], head_in[2], cross], hw)
            out["pts3d_in_other_view"], out["conf"] = pts_conf(raw, cfg.conf_mode)
        return out
