"""The whole CUT3R network as one Flax Linen module whose parameter tree mirrors the official state dict.

Call its methods through ``apply(params, ..., method=...)``; the pure per-frame functions live in
:mod:`ttsa3r_jax.core.recurrent`.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from .config import ModelConfig
from .decoder import Decoder
from .dpt_head import DPTHead
from .encoder import ImageEncoder, RayMapEncoder
from .linear_head import LinearHead
from .pose_memory import PoseMemory
from .postprocess import HEADS


class CUT3RNet(nn.Module):
    cfg: ModelConfig

    def setup(self):
        cfg = self.cfg
        self.encoder = ImageEncoder(cfg)
        nn.share_scope(self, self.encoder)
        self.ray_map_encoder = RayMapEncoder(cfg)
        nn.share_scope(self, self.ray_map_encoder)
        self.decoder = Decoder(cfg)
        nn.share_scope(self, self.decoder)
        self.pose_retriever = PoseMemory(cfg)
        head_cls = DPTHead if cfg.head_type == "dpt" else LinearHead
        self.downstream_head = head_cls(cfg)
        d, c = cfg.dec_embed_dim, cfg.enc_embed_dim
        init = nn.initializers.normal(0.02)
        self.pose_token = self.param("pose_token", init, (1, 1, d))
        # Used only for masked views in training; kept so a converted checkpoint is complete.
        self.masked_img_token = self.param("masked_img_token", init, (1, c))
        self.masked_ray_map_token = self.param("masked_ray_map_token", init, (1, c))

    def encode(self, image):
        """``(H, W, 3)`` -> ``F_t (N, C)``, positions ``(N, 2)``."""
        return self.encoder(image)

    def encode_ray_map(self, ray_map):
        """``(H, W, 6)`` ray map (origin xyz, direction xyz) -> tokens ``(N, C)``, positions ``(N, 2)``."""
        return self.ray_map_encoder(ray_map)

    def initial_state(self):
        """``(state (S, D), memory (M, 2D))`` at the start of a sequence or after a reset."""
        state, _ = self.decoder.init_state()
        return state, self.pose_retriever.initial()

    def decode(self, state, mem, feat, pos, use_pose_param, hw, heads=HEADS, need_abs=True):
        """One recurrent step of the network without the update rule.

        ``use_pose_param`` (bool scalar) selects the ``pose_token`` parameter instead of reading the memory.
        ``heads`` (static): the head branches to run (``postprocess.HEADS``); ``need_abs`` (bool, may be traced):
        compute the mean of |logits| (only the paper's TTSA3R variant reads it).
        Returns a dict of the candidate state, new memory, pose tokens, gate statistics and head outputs.
        """
        global_feat = jnp.mean(feat, axis=0)
        read = self.pose_retriever.inquire(global_feat, mem)
        pose_in = jnp.where(use_pose_param, self.pose_token[0, 0], read)
        cand, dec, dec_state, logit_mean, abs_logit_mean = self.decoder(state, feat, pos, pose_in, need_abs)
        pose_out = dec[-1][0]
        new_mem = self.pose_retriever.update(mem, global_feat, pose_out)
        hooks = self.cfg.head_hooks
        head_in = [dec[0], dec[hooks[1]][1:], dec[hooks[2]][1:], dec[hooks[3]]]
        heads = self.head(head_in, pos, hw, heads)
        return dict(
            cand=cand,
            mem=new_mem,
            pose_in=pose_in,
            pose_out=pose_out,
            logit_mean=logit_mean,
            abs_logit_mean=abs_logit_mean,
            dec=dec,
            dec_state=dec_state,
            heads=heads,
        )

    def head(self, head_in, pos, hw, heads=HEADS):
        """Head outputs from ``[F_t, dec[L/2][1:], dec[3L/4][1:], dec[L]]`` (pose token at index 0 of the last)."""
        return self.downstream_head(head_in, pos, hw, heads)

    def decode_tokens(self, state, feat, pos, pose_token, need_abs=True):
        """The two decoders alone (see :class:`~ttsa3r_jax.model.decoder.Decoder`)."""
        return self.decoder(state, feat, pos, pose_token, need_abs)

    def inquire(self, global_feat, mem):
        return self.pose_retriever.inquire(global_feat, mem)

    def update_memory(self, mem, global_feat, pose_out):
        return self.pose_retriever.update(mem, global_feat, pose_out)

    def __call__(self, image):
        """Touch every parameter (used only by ``init`` / ``eval_shape`` to build the tree)."""
        feat, pos = self.encode(image)
        ray = self.ray_map_encoder(jnp.zeros(image.shape[:-1] + (6,), image.dtype))
        state, mem = self.initial_state()
        out = self.decode(state, mem, feat, pos, jnp.array(True), image.shape[:2])
        extra = (self.masked_img_token.sum() + self.masked_ray_map_token.sum()) * 0.0
        return out, ray, extra


def abstract_params(cfg: ModelConfig, hw: tuple[int, int] | None = None):
    """The parameter tree's shapes and dtypes (``jax.eval_shape``, no memory allocated)."""
    hw = hw or (cfg.patch_size * 2, cfg.patch_size * 2)
    image = jax.ShapeDtypeStruct(hw + (3,), jnp.float32)
    return jax.eval_shape(lambda x: CUT3RNet(cfg).init(jax.random.PRNGKey(0), x), image)["params"]


def random_params(cfg: ModelConfig, seed: int = 0, hw: tuple[int, int] | None = None):
    """Randomly initialised parameters (tests and benchmarks)."""
    hw = hw or (cfg.patch_size * 2, cfg.patch_size * 2)
    return CUT3RNet(cfg).init(jax.random.PRNGKey(seed), jnp.zeros(hw + (3,), jnp.float32))["params"]
