"""Declarative map between official state-dict keys and Flax parameter paths.

A key's module path is renamed mechanically (``enc_blocks.3.attn.qkv`` -> ``enc_blocks_3/attn/qkv``: every numeric
index joins the name before it); what a ``weight`` becomes and how its layout changes is decided by the first
matching rule of :data:`RULES`, matched on the module path. Nothing here inspects array ranks.
"""

from __future__ import annotations

import re

import numpy as np

# (module-path pattern, kind). First match wins. Patterns see the key without its final ``.weight``/``.bias``,
# except for the bare parameters, which are matched on the whole key.
RULES: tuple[tuple[str, str], ...] = (
    (r"^(pose_token|masked_img_token|masked_ray_map_token|pose_retriever\.mem|pose_retriever\.masked_token)$", "param"),
    (r"^register_tokens$", "embedding"),
    (r"(^|\.)(enc_|dec_)?norm(\d|_y|_state|_ray_map)?$", "layernorm"),
    (r"\.act_postprocess\.[01]\.1$", "conv_transpose"),
    (r"(^patch_embed(_ray_map)?\.proj|\.act_postprocess\.\d\.\d|\.layer\d_rn|\.out_conv|\.conv\d|\.head\.\d)$", "conv"),
    (r".", "linear"),
)

# Keys that are the same tensor as another key (DPT ``scratch.layer_rn.K`` is ``scratch.layer{K+1}_rn``).
ALIAS_PATTERN = re.compile(r"^(.*\.scratch)\.layer_rn\.(\d)\.weight$")

# Leaf name of a ``weight`` per kind, and the layout change torch -> flax / flax -> torch.
WEIGHT_LEAF = {
    "linear": "kernel",
    "conv": "kernel",
    "conv_transpose": "kernel",
    "layernorm": "scale",
    "embedding": "embedding",
}
TO_FLAX = {
    "linear": lambda w: w.T,
    "conv": lambda w: w.transpose(2, 3, 1, 0),  # (O, I, kh, kw) -> (kh, kw, I, O)
    # torch ConvTranspose2d (I, O, kh, kw) scatters; flax ConvTranspose correlates a dilated input: flip the kernel.
    "conv_transpose": lambda w: w.transpose(2, 3, 0, 1)[::-1, ::-1],
    "layernorm": lambda w: w,
    "embedding": lambda w: w,
    "param": lambda w: w,
}
TO_TORCH = {
    "linear": lambda k: k.T,
    "conv": lambda k: k.transpose(3, 2, 0, 1),
    "conv_transpose": lambda k: k[::-1, ::-1].transpose(2, 3, 0, 1),
    "layernorm": lambda k: k,
    "embedding": lambda k: k,
    "param": lambda k: k,
}

_COMPILED = tuple((re.compile(p), kind) for p, kind in RULES)


def alias_target(key: str) -> str | None:
    """The key that ``key`` aliases, or None."""
    m = ALIAS_PATTERN.match(key)
    return f"{m.group(1)}.layer{int(m.group(2)) + 1}_rn.weight" if m else None


def rename_module(path: str) -> tuple[str, ...]:
    """``a.0.b.1.c`` -> ``("a_0", "b_1", "c")``; ``head.0`` -> ``("head_0",)``."""
    out: list[str] = []
    for part in path.split("."):
        if part.isdigit() and out:
            out[-1] = f"{out[-1]}_{part}"
        else:
            out.append(part)
    return tuple(out)


def classify(key: str) -> tuple[tuple[str, ...], str]:
    """Flax path and kind of one state-dict key."""
    module, _, leaf = key.rpartition(".")
    for pattern, kind in _COMPILED:
        if kind == "param":
            if pattern.search(key):
                return rename_module(key), kind
            continue
        if leaf not in ("weight", "bias"):
            continue
        if pattern.search(module):
            name = "bias" if leaf == "bias" else WEIGHT_LEAF[kind]
            return rename_module(module) + (name,), ("param" if leaf == "bias" else kind)
    raise KeyError(f"no conversion rule for checkpoint key {key!r}")


def to_flax(kind: str, array: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(TO_FLAX[kind](array))


def flax_shape(kind: str, shape) -> tuple[int, ...]:
    """Shape a tensor of torch ``shape`` takes in the Flax tree (no data touched)."""
    return tuple(TO_FLAX[kind](np.broadcast_to(np.float32(0), tuple(shape))).shape)


def to_torch(kind: str, array: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(TO_TORCH[kind](np.asarray(array)))
