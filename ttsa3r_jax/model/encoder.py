"""Image encoder (patch embedding + ViT-L with 2D RoPE) and the ray-map encoder.

Both are shared-scope modules: their parameters sit at the top level of the model tree (``patch_embed``,
``enc_blocks_i``, ``enc_norm``, ``patch_embed_ray_map``...), exactly where the official state dict has them.
"""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from .config import ModelConfig
from .layers import EncoderBlock, PatchConv, layer_norm


def patch_positions(hp: int, wp: int) -> jnp.ndarray:
    """(y, x) of every patch, row-major: ``(hp * wp, 2)`` int32."""
    y, x = jnp.meshgrid(jnp.arange(hp, dtype=jnp.int32), jnp.arange(wp, dtype=jnp.int32), indexing="ij")
    return jnp.stack([y.reshape(-1), x.reshape(-1)], axis=-1)


class PatchEmbed(nn.Module):
    """Conv(k=p, stride=p) (as a product over patches) then flatten row-major; no additive position embedding
    (RoPE carries positions)."""

    dim: int
    patch: int
    dtype: object = None

    @nn.compact
    def __call__(self, image):
        h, w, _ = image.shape
        x = PatchConv(self.dim, self.patch, dtype=self.dtype, name="proj")(image)
        return x.reshape(-1, self.dim).astype(jnp.float32), patch_positions(h // self.patch, w // self.patch)


class ImageEncoder(nn.Module):
    """``image (H, W, 3)`` in [-1, 1] -> encoder tokens ``F_t (N, C)`` after enc_norm, positions ``(N, 2)``."""

    cfg: ModelConfig

    def setup(self):
        cfg = self.cfg
        self.patch_embed = PatchEmbed(cfg.enc_embed_dim, cfg.patch_size, cfg.dtype)
        # croco Block: q and k rounded to float16 around RoPE (cfg.encoder_fp16_rope, official default).
        self.enc_blocks = [
            EncoderBlock(
                cfg.enc_num_heads,
                cfg.mlp_ratio,
                cfg.rope_freq,
                cfg.encoder_fp16_rope,
                cfg.dtype,
                **cfg.attention_kwargs,
            )
            for _ in range(cfg.enc_depth)
        ]
        self.enc_norm = layer_norm()

    def __call__(self, image):
        x, pos = self.patch_embed(image)
        for blk in self.enc_blocks:
            x = blk(x, pos)
        return self.enc_norm(x), pos


class RayMapEncoder(nn.Module):
    """Encoder of 6-channel ray maps (dust3r Block, 16 heads hard-coded, float32 RoPE).

    Image-only reconstruction never needs it: the official forward adds its output multiplied by 0.0. It exists so
    that converted checkpoints keep every parameter.
    """

    cfg: ModelConfig

    def setup(self):
        cfg = self.cfg
        self.patch_embed_ray_map = PatchEmbed(cfg.enc_embed_dim, cfg.patch_size)
        self.enc_blocks_ray_map = [
            EncoderBlock(cfg.ray_map_num_heads, cfg.mlp_ratio, cfg.rope_freq, False, **cfg.attention_kwargs)
            for _ in range(cfg.ray_enc_depth)
        ]
        self.enc_norm_ray_map = layer_norm()

    def __call__(self, ray_map):
        x, pos = self.patch_embed_ray_map(ray_map)
        for blk in self.enc_blocks_ray_map:
            x = blk(x, pos)
        return self.enc_norm_ray_map(x), pos
