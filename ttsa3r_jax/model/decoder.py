"""The lock-step state and image decoders, and the initial state built from ``register_tokens``.

At layer l the state block (self-attention over the state, cross-attention to the image tokens of layer l-1) and
the image block (self-attention over [pose, image], cross-attention to the state of layer l-1) both read layer l-1.
Shared-scope module: parameters live at the top level (``dec_blocks_i``, ``dec_blocks_state_i``, ...).
"""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from .config import ModelConfig
from .layers import DecoderBlock, layer_norm


def state_positions(state_size: int, width: int) -> jnp.ndarray:
    """Official 2D state positions: token i at (i // width, i % width); ``(S, 2)`` int32."""
    i = jnp.arange(state_size, dtype=jnp.int32)
    return jnp.stack([i // width, i % width], axis=-1)


POSE_POSITION = (-1, -1)  # RoPE position of the pose token prepended to the image tokens


class Decoder(nn.Module):
    cfg: ModelConfig

    def setup(self):
        cfg = self.cfg
        base = cfg.rope_freq
        self.register_tokens = nn.Embed(cfg.state_size, cfg.enc_embed_dim)
        self.decoder_embed_state = nn.Dense(cfg.dec_embed_dim)  # once per sequence: float32
        self.decoder_embed = nn.Dense(cfg.dec_embed_dim, dtype=cfg.dtype)
        self.dec_blocks_state = [
            DecoderBlock(cfg.state_dec_num_heads, cfg.mlp_ratio, base, cfg.dtype, **cfg.attention_kwargs)
            for _ in range(cfg.dec_depth)
        ]
        self.dec_blocks = [
            DecoderBlock(cfg.dec_num_heads, cfg.mlp_ratio, base, cfg.dtype, **cfg.attention_kwargs)
            for _ in range(cfg.dec_depth)
        ]
        self.dec_norm_state = layer_norm()
        self.dec_norm = layer_norm()

    def init_state(self):
        """Initial state ``decoder_embed_state(register_tokens)`` ``(S, D)`` and its positions ``(S, 2)``."""
        cfg = self.cfg
        tokens = self.register_tokens(jnp.arange(cfg.state_size))
        return self.decoder_embed_state(tokens), state_positions(cfg.state_size, cfg.state_width)

    def __call__(self, state, feat, pos, pose_token, need_abs=True):
        """Decode one frame.

        state (S, D), feat F_t (N, C), pos (N, 2), pose_token (D,) ->
          cand: candidate state S~_t after dec_norm_state (S, D);
          dec: [F_t, image tokens of layers 1..L] with the pose token at index 0 (layer L after dec_norm);
          dec_state: state tokens of layers 1..L (layer L after dec_norm_state, i.e. ``cand``);
          logit_mean / abs_logit_mean: (S, 1+N) state->image cross-attention pre-softmax logits averaged over
            layers and heads (plain and absolute), accumulated layer by layer; the absolute one only where
            ``need_abs`` (bool, may be traced), zeros otherwise.
        """
        cfg = self.cfg
        state_pos = state_positions(cfg.state_size, cfg.state_width)
        img = jnp.concatenate([pose_token[None, :], self.decoder_embed(feat).astype(jnp.float32)], axis=0)
        img_pos = jnp.concatenate([jnp.array([POSE_POSITION], jnp.int32), pos.astype(jnp.int32)], axis=0)
        f_state, f_img = state, img
        dec = [feat]
        dec_state = []
        logit_sum = jnp.zeros((cfg.state_size, img.shape[0]), jnp.float32)
        abs_sum = jnp.zeros_like(logit_sum)
        for blk_state, blk_img in zip(self.dec_blocks_state, self.dec_blocks):
            new_state, lm, am = blk_state(f_state, f_img, state_pos, img_pos, need_abs)
            new_img, _, _ = blk_img(f_img, f_state, img_pos, state_pos, False)
            f_state, f_img = new_state, new_img
            logit_sum = logit_sum + lm
            abs_sum = abs_sum + am
            dec.append(f_img)
            dec_state.append(f_state)
        cand = self.dec_norm_state(f_state)
        dec[-1] = self.dec_norm(f_img)
        dec_state[-1] = cand
        n_layers = len(self.dec_blocks)
        return cand, dec, dec_state, logit_sum / n_layers, abs_sum / n_layers
