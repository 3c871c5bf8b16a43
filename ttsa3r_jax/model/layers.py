"""Transformer building blocks shared by the encoder, the decoders, the pose memory and the heads.

Module and parameter names mirror the official state-dict paths (``attn/qkv``, ``cross_attn/projq``, ``norm_y``...),
so the converter is a table of renames. Shapes are written per sample: ``(N, C)`` tokens, ``(N, 2)`` positions.
"""

from __future__ import annotations

import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

Array = jax.Array


def layer_norm(name: str | None = None, eps: float = 1e-6) -> nn.LayerNorm:
    """torch.nn.LayerNorm equivalent: two-pass variance (flax's fast variance loses float32 digits); always
    computed in float32, whatever the compute dtype of the layers around it."""
    return nn.LayerNorm(epsilon=eps, use_fast_variance=False, dtype=jnp.float32, name=name)


def gelu(x: Array) -> Array:
    """torch ``nn.GELU()`` is the exact erf form, not the tanh approximation."""
    return jax.nn.gelu(x, approximate=False)


def rope_2d(x: Array, pos: Array, base: float) -> Array:
    """2D rotary embedding on ``x (N, H, Dh)`` with integer positions ``pos (N, 2)`` as ``(y, x)``.

    Same layout as the official curope kernel: the first half of each head is rotated by y and the second by x;
    inside a half, channel ``d`` pairs with ``d + Dh/4``. Angles are computed from the position value itself, so a
    negative position (the pose token sits at (-1, -1)) is a rotation by a negative angle, never a wrapped index.
    """
    dh = x.shape[-1]
    q = dh // 4
    freq = jnp.power(jnp.float32(base), jnp.arange(q, dtype=jnp.float32) / jnp.float32(q))
    out = []
    for axis in range(2):
        angle = pos[:, axis].astype(jnp.float32)[:, None] / freq[None, :]  # (N, q)
        cos = jnp.cos(angle)[:, None, :]
        sin = jnp.sin(angle)[:, None, :]
        u = x[..., axis * 2 * q : axis * 2 * q + q]
        v = x[..., axis * 2 * q + q : axis * 2 * q + 2 * q]
        out += [u * cos - v * sin, v * cos + u * sin]
    return jnp.concatenate(out, axis=-1)


def _round_fp16(x: Array) -> Array:
    return x.astype(jnp.float16).astype(jnp.float32)


def apply_rope(x: Array, pos: Array | None, base: float | None, fp16: bool) -> Array:
    """RoPE with the official image-encoder quirk: q/k rounded to float16 before and after rotation."""
    if base is None or pos is None:
        return x
    if not fp16:
        return rope_2d(x, pos, base)
    return _round_fp16(rope_2d(_round_fp16(x), pos, base))


Dtype = Any | None  # compute dtype of the matmuls and convolutions: None = float32 (the parity path)


def _conv_parameters(module: nn.Module, x: Array, size: int, features: int, use_bias: bool):
    """The parameters ``nn.Conv`` / ``nn.ConvTranspose`` declare (same names, shapes, initialisers, so the same
    values from the same key), promoted with ``x`` to the module's compute dtype: ``(x, kernel, bias or None)``."""
    kernel = module.param("kernel", nn.initializers.lecun_normal(), (size, size, x.shape[-1], features), jnp.float32)
    bias = module.param("bias", nn.initializers.zeros_init(), (features,), jnp.float32) if use_bias else None
    return nn.dtypes.promote_dtype(x, kernel, bias, dtype=module.dtype)


class PatchConv(nn.Module):
    """``nn.Conv(features, (k, k), strides=k, padding="VALID")`` written as one matrix product over patches.

    Same parameters (``kernel (k, k, C_in, C_out)``, ``bias``, same initialisers) and the same values up to float32
    summation order: the two are different XLA operations, whose accumulation order depends on the XLA build and the
    backend (bit for bit with jaxlib 0.10 on CPU, a few ulps apart with 0.12); XLA's CPU convolution is slower for these
    shapes (a 1x1 convolution to 4 channels at 512x144: 33 ms as a convolution, 2.8 ms as a product). ``k = 1`` is
    the pointwise convolution of the heads, ``k = patch`` the patch embedding. Input ``(H, W, C_in)``, output
    ``(H // k, W // k, C_out)``.
    """

    features: int
    size: int = 1
    use_bias: bool = True
    dtype: Dtype = None

    @nn.compact
    def __call__(self, x):
        k = self.size
        h, w, c = x.shape
        x, kernel, bias = _conv_parameters(self, x, k, self.features, self.use_bias)
        if k > 1:  # (H, W, C) -> (H/k, W/k, k*k*C) in the kernel's (ky, kx, c) order
            x = x.reshape(h // k, k, w // k, k, c).transpose(0, 2, 1, 3, 4).reshape(h // k, w // k, k * k * c)
        y = jnp.dot(x, kernel.reshape(k * k * c, self.features))
        return y if bias is None else y + bias


class PatchConvTranspose(nn.Module):
    """``nn.ConvTranspose(features, (k, k), strides=k, padding="VALID")`` (stride equal to the kernel, so output
    blocks do not overlap) as one product: every input pixel writes a ``k x k`` block. flax correlates a dilated
    input, so block offset ``(a, b)`` takes the kernel's ``(k-1-a, k-1-b)`` tap. Same parameters as the flax module,
    and the same values up to float32 summation order (which XLA's build and backend choose)."""

    features: int
    size: int
    dtype: Dtype = None

    @nn.compact
    def __call__(self, x):
        k = self.size
        h, w, c = x.shape
        x, kernel, bias = _conv_parameters(self, x, k, self.features, True)
        y = jnp.einsum("hwc,abco->hawbo", x, kernel[::-1, ::-1]) + bias
        return y.reshape(h * k, w * k, self.features)


def _cast(x: Array, dtype: Dtype) -> Array:
    return x if dtype is None else x.astype(dtype)


# How attentions are computed: a static setting of each attention module (``ModelConfig.attention`` and
# ``ModelConfig.attention_query_tile``), so a program's numerics are fixed by the config it was traced with.
#  "auto": on accelerators, jax.nn.dot_product_attention (fused kernels) where the logits are not needed; on CPU,
#          the float32 kernel of ``ttsa3r_jax.kernels.attention`` where it is built, else XLA's attention.
#  "xla": the explicit products and softmax everywhere (the parity path), query-tiled on CPU.
#  "cpu_kernel": the CPU kernel wherever it applies (as "auto" on CPU).
#  "fused": jax.nn.dot_product_attention wherever the logits are not needed, on every backend.
ATTENTION_IMPLS = ("auto", "xla", "cpu_kernel", "fused")
# CPU: attentions of >= 2 * tile queries and keys run over equal query tiles of <= tile (lax.map), so one tile's
# (H, tile, Nk) logits stay in cache. The same arithmetic per query (bit-identical outputs, measured on the whole
# released-size step at 512x144 and 512x384), 1.08-1.09x faster per frame there (benchmarks/RESULTS.md). 0: off.
DEFAULT_QUERY_TILE = 256


def _use_fused_attention(impl: str = "auto") -> bool:
    """``jax.nn.dot_product_attention`` (cuDNN / fused kernels) where the logits are not needed: ``impl`` "fused",
    or "auto" on accelerators (on CPU the explicit softmax stays: XLA's own lowering there, and the parity path)."""
    return impl == "fused" or (impl == "auto" and jax.default_backend() != "cpu")


def cpu_kernel_enabled(impl: str = "auto") -> bool:
    """Whether float32 attentions go through the CPU kernel under ``impl``: "auto" or "cpu_kernel", the backend is
    the CPU and the kernel is built on this machine (built on the first call)."""
    if impl not in ("auto", "cpu_kernel") or jax.default_backend() != "cpu":
        return False
    from ..kernels import attention as kernel

    return kernel.available()


def _use_cpu_kernel(q: Array, k: Array, dtype: Dtype, impl: str = "auto") -> bool:
    from ..kernels import attention as kernel

    return dtype is None and kernel.supports(q.shape, k.shape, q.dtype) and cpu_kernel_enabled(impl)


def _explicit_attention(q: Array, k: Array, v: Array, scale: float) -> Array:
    """The float32 attention as XLA's products and softmax, ``(Nq, H, Dh)``."""
    return jnp.einsum("hqk,khd->qhd", jax.nn.softmax(jnp.einsum("qhd,khd->hqk", q, k) * scale, axis=-1), v)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def _kernel_attention(q: Array, k: Array, v: Array, scale: float) -> Array:
    from ..kernels import attention as kernel

    return kernel.attention(q, k, v, scale)


def _kernel_attention_fwd(q, k, v, scale):
    return _kernel_attention(q, k, v, scale), (q, k, v)


def _kernel_attention_bwd(scale, residuals, cotangent):  # the gradient of the same function, through XLA
    return jax.vjp(lambda q, k, v: _explicit_attention(q, k, v, scale), *residuals)[1](cotangent)


_kernel_attention.defvjp(_kernel_attention_fwd, _kernel_attention_bwd)


def _query_tiles(n: int, n_keys: int, tile: int) -> int:
    """Into how many equal parts of ``tile / 2`` to ``tile`` queries to split an attention of ``n`` queries over
    ``n_keys`` keys: the fewest, when both are at least ``2 * tile`` and such parts exist; else 1 (no tiling)."""
    if not tile or n < 2 * tile or n_keys < 2 * tile:
        return 1
    return next((d for d in range(2, n + 1) if n % d == 0 and tile // 2 <= n // d <= tile), 1)


def attention(
    q: Array,
    k: Array,
    v: Array,
    scale: float,
    need_logits: bool = True,
    dtype: Dtype = None,
    impl: str = "auto",
    query_tile: int = DEFAULT_QUERY_TILE,
) -> tuple[Array, Array | None]:
    """Softmax attention. ``q (Nq,H,Dh)``, ``k/v (Nk,H,Dh)`` -> output (Nq, H*Dh), logits (H, Nq, Nk) or None.

    float32 (``dtype`` None): explicit products and softmax, as the official code; on CPU, without ``need_logits``,
    the fused kernel where it is built and ``impl`` allows it, else long attentions one query tile after the
    other (``query_tile``). ``impl``: one of :data:`ATTENTION_IMPLS`. With a compute ``dtype``
    (bfloat16) the products take that dtype with float32 accumulation and the softmax runs in float32.
    Without ``need_logits`` on an accelerator (``impl`` "auto") or with ``impl`` "fused",
    :func:`jax.nn.dot_product_attention` (fused kernels).
    """
    if not need_logits and _use_fused_attention(impl):
        out = jax.nn.dot_product_attention(_cast(q, dtype), _cast(k, dtype), _cast(v, dtype), scale=scale)
        return out.reshape(out.shape[0], -1), None
    if not need_logits and _use_cpu_kernel(q, k, dtype, impl):
        return _kernel_attention(q, k, v, scale).reshape(q.shape[0], -1), None
    n_tiles = _query_tiles(q.shape[0], k.shape[0], query_tile) if jax.default_backend() == "cpu" else 1
    if dtype is None and not need_logits and n_tiles > 1:
        out = jax.lax.map(lambda qt: _explicit_attention(qt, k, v, scale), q.reshape((n_tiles, -1) + q.shape[1:]))
        return out.reshape(q.shape[0], -1), None
    if dtype is None:
        logits = jnp.einsum("qhd,khd->hqk", q, k) * scale
        probs = jax.nn.softmax(logits, axis=-1)
        out = jnp.einsum("hqk,khd->qhd", probs, v)
    else:
        logits = (
            jnp.einsum("qhd,khd->hqk", _cast(q, dtype), _cast(k, dtype), preferred_element_type=jnp.float32) * scale
        )
        probs = jax.nn.softmax(logits, axis=-1).astype(dtype)
        out = jnp.einsum("hqk,khd->qhd", probs, _cast(v, dtype), preferred_element_type=jnp.float32)
    return out.reshape(out.shape[0], -1), logits


class Mlp(nn.Module):
    """fc1 -> exact GELU -> fc2."""

    hidden: int
    out: int
    dtype: Dtype = None

    @nn.compact
    def __call__(self, x):
        h = gelu(nn.Dense(self.hidden, dtype=self.dtype, name="fc1")(x))
        return nn.Dense(self.out, dtype=self.dtype, name="fc2")(h)


class SelfAttention(nn.Module):
    """Multi-head self-attention with a fused qkv projection and optional 2D RoPE."""

    num_heads: int
    rope_base: float | None = None
    fp16_rope: bool = False
    dtype: Dtype = None
    attention: str = "auto"  # ATTENTION_IMPLS
    query_tile: int = DEFAULT_QUERY_TILE

    @nn.compact
    def __call__(self, x, pos):
        n, c = x.shape
        dh = c // self.num_heads
        qkv = nn.Dense(3 * c, dtype=self.dtype, name="qkv")(x).reshape(n, 3, self.num_heads, dh)
        q, k, v = qkv[:, 0], qkv[:, 1], qkv[:, 2]
        q = apply_rope(q, pos, self.rope_base, self.fp16_rope)
        k = apply_rope(k, pos, self.rope_base, self.fp16_rope)
        out, _ = attention(
            q, k, v, dh**-0.5, need_logits=False, dtype=self.dtype, impl=self.attention, query_tile=self.query_tile
        )
        return nn.Dense(c, dtype=self.dtype, name="proj")(out)


def logit_head_means(q: Array, k: Array, scale: float, need_abs=True, dtype: Dtype = None) -> tuple[Array, Array]:
    """Mean over heads of the pre-softmax logits ``scale * q_h . k_h`` and of their absolute values, ``(Nq, Nk)``
    each, without the ``(H, Nq, Nk)`` stack: the plain mean is one product over all channels
    (``sum_h q_h . k_h = q . k``), the absolute one a sum of per-head products, computed only where ``need_abs``
    (a bool, traced or not; zeros otherwise: only the paper's mean-of-|logits| variant of TTSA3R reads it).
    Same values as ``mean(logits, 0)`` up to summation order. Measured at 512x384: the stacked logits of every
    layer, kept for a later reduction, cost XLA ~400 MB of temporaries, and its major-axis reduction is slow on CPU.
    Always float32 (accumulated in float32 from ``dtype`` operands).
    """
    h = q.shape[1]
    q, k = _cast(q, dtype), _cast(k, dtype)
    acc_type = None if dtype is None else jnp.float32
    mean = jnp.einsum("qhd,khd->qk", q, k, preferred_element_type=acc_type) * (scale / h)

    def abs_mean():
        prod = lambda i: jnp.abs(jnp.einsum("qd,kd->qk", q[:, i], k[:, i], preferred_element_type=acc_type))
        acc = prod(0)
        for i in range(1, h):
            acc = acc + prod(i)
        return acc * (scale / h)

    if isinstance(need_abs, bool):
        return mean, abs_mean() if need_abs else jnp.zeros_like(mean)
    return mean, jax.lax.cond(need_abs, abs_mean, lambda: jnp.zeros_like(mean))


class CrossAttention(nn.Module):
    """Multi-head cross-attention; also returns the pre-softmax logits ``(H, Nq, Nk)``, or with ``head_means``
    their mean over heads, plain and absolute (:func:`logit_head_means`)."""

    num_heads: int
    rope_base: float | None = None
    head_means: bool = False
    dtype: Dtype = None
    attention: str = "auto"
    query_tile: int = DEFAULT_QUERY_TILE

    @nn.compact
    def __call__(self, x, y, xpos, ypos, need_abs=True):
        c = x.shape[-1]
        dh = c // self.num_heads
        split = lambda t: t.reshape(t.shape[0], self.num_heads, dh)
        q = split(nn.Dense(c, dtype=self.dtype, name="projq")(x))
        k = split(nn.Dense(c, dtype=self.dtype, name="projk")(y))
        v = split(nn.Dense(c, dtype=self.dtype, name="projv")(y))
        q = apply_rope(q, xpos, self.rope_base, False)
        k = apply_rope(k, ypos, self.rope_base, False)
        out, logits = attention(
            q,
            k,
            v,
            dh**-0.5,
            need_logits=not self.head_means,
            dtype=self.dtype,
            impl=self.attention,
            query_tile=self.query_tile,
        )
        proj = nn.Dense(c, dtype=self.dtype, name="proj")(out)
        if self.head_means:
            return proj, logit_head_means(q, k, dh**-0.5, need_abs, self.dtype)
        return proj, logits


class EncoderBlock(nn.Module):
    """Pre-norm ViT block (croco ``Block``)."""

    num_heads: int
    mlp_ratio: float = 4.0
    rope_base: float | None = None
    fp16_rope: bool = False
    dtype: Dtype = None
    attention: str = "auto"
    query_tile: int = DEFAULT_QUERY_TILE

    @nn.compact
    def __call__(self, x, pos):
        c = x.shape[-1]
        x = x + SelfAttention(
            self.num_heads, self.rope_base, self.fp16_rope, self.dtype, self.attention, self.query_tile, name="attn"
        )(layer_norm("norm1")(x), pos)
        return x + Mlp(int(c * self.mlp_ratio), c, self.dtype, name="mlp")(layer_norm("norm2")(x))


class DecoderBlock(nn.Module):
    """Self-attention, cross-attention to ``y`` (normalised by ``norm_y``), MLP.

    Returns the new tokens and the cross-attention logits averaged over heads, both plain and in absolute value
    (``(Nq, Nk)`` each; the absolute one only where ``need_abs``, else zeros): the gates need only these running
    averages, never the per-head maps.
    """

    num_heads: int
    mlp_ratio: float = 4.0
    rope_base: float | None = None
    dtype: Dtype = None
    attention: str = "auto"
    query_tile: int = DEFAULT_QUERY_TILE

    @nn.compact
    def __call__(self, x, y, xpos, ypos, need_abs=True):
        c = x.shape[-1]
        x = x + SelfAttention(
            self.num_heads,
            self.rope_base,
            dtype=self.dtype,
            attention=self.attention,
            query_tile=self.query_tile,
            name="attn",
        )(layer_norm("norm1")(x), xpos)
        y_ = layer_norm("norm_y")(y)
        ca, (logit_mean, abs_logit_mean) = CrossAttention(
            self.num_heads,
            self.rope_base,
            head_means=True,
            dtype=self.dtype,
            attention=self.attention,
            query_tile=self.query_tile,
            name="cross_attn",
        )(layer_norm("norm2")(x), y_, xpos, ypos, need_abs)
        x = x + ca
        x = x + Mlp(int(c * self.mlp_ratio), c, self.dtype, name="mlp")(layer_norm("norm3")(x))
        return x, logit_mean, abs_logit_mean


class ModLN(nn.Module):
    """adaLN: LayerNorm then ``x * (1 + scale) + shift`` with (shift, scale) = Linear(SiLU(mod))."""

    dtype: Dtype = None

    @nn.compact
    def __call__(self, x, mod):
        c = x.shape[-1]
        shift, scale = jnp.split(nn.Dense(2 * c, dtype=self.dtype, name="mlp_1")(jax.nn.silu(mod)), 2, axis=-1)
        return layer_norm("norm")(x) * (1 + scale) + shift


class ConditionModulationBlock(nn.Module):
    """Pose-conditioned ViT block of the cross-view head (adaLN on both sub-layers, RoPE in float32)."""

    num_heads: int
    mlp_ratio: float = 4.0
    rope_base: float | None = None
    dtype: Dtype = None
    attention: str = "auto"
    query_tile: int = DEFAULT_QUERY_TILE

    @nn.compact
    def __call__(self, x, mod, pos):
        c = x.shape[-1]
        x = x + SelfAttention(
            self.num_heads,
            self.rope_base,
            dtype=self.dtype,
            attention=self.attention,
            query_tile=self.query_tile,
            name="attn",
        )(ModLN(self.dtype, name="norm1")(x, mod), pos)
        return x + Mlp(int(c * self.mlp_ratio), c, self.dtype, name="mlp")(ModLN(self.dtype, name="norm2")(x, mod))
