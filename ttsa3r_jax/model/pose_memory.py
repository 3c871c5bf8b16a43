"""The pose retriever: a small memory read to produce the pose token and written with the refined pose token.

Works in dimension 2D (D = decoder dim): a query is ``[proj_q(mean F_t), second half]``; read blocks cross-attend
the memory, write blocks let the memory attend that single token. No RoPE.
"""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from .config import ModelConfig
from .layers import DecoderBlock


class PoseMemory(nn.Module):
    cfg: ModelConfig

    def setup(self):
        cfg = self.cfg
        d = cfg.dec_embed_dim
        self.proj_q = nn.Dense(d, dtype=cfg.dtype)
        self.masked_token = self.param("masked_token", nn.initializers.normal(0.2), (1, 1, d))
        self.mem = self.param("mem", nn.initializers.normal(0.2), (1, cfg.local_mem_size, 2 * d))
        self.write_blocks = [
            DecoderBlock(cfg.dec_num_heads, 4.0, None, cfg.dtype, **cfg.attention_kwargs) for _ in range(2)
        ]
        self.read_blocks = [
            DecoderBlock(cfg.dec_num_heads, 4.0, None, cfg.dtype, **cfg.attention_kwargs) for _ in range(2)
        ]

    def initial(self):
        """Initial memory ``(M, 2D)``."""
        return self.mem[0]

    def inquire(self, global_feat, mem):
        """Pose token ``(D,)`` for a frame with mean encoder token ``global_feat (C,)``."""
        d = self.cfg.dec_embed_dim
        x = jnp.concatenate([self.proj_q(global_feat[None]).astype(jnp.float32), self.masked_token[0]], axis=-1)
        for blk in self.read_blocks:
            x, _, _ = blk(x, mem, None, None, False)
        return x[0, -d:]

    def update(self, mem, global_feat, pose_out):
        """New memory ``(M, 2D)`` after writing ``[proj_q(global_feat), pose_out]``."""
        feat = jnp.concatenate([self.proj_q(global_feat[None]).astype(jnp.float32), pose_out[None]], axis=-1)
        for blk in self.write_blocks:
            mem, _, _ = blk(mem, feat, None, None, False)
        return mem
