"""Model configuration: every field of the official ``ARCroco3DStereoConfig`` and the CroCo fields it forwards.

The checkpoint stores its configuration as a Python-call string,
``"ARCroco3DStereo(ARCroco3DStereoConfig(field=value, ...))"``. :func:`parse_config_string` reads it with
``ast`` (literals, tuples, ``inf``, negative numbers) and never evaluates it.
"""

from __future__ import annotations

import ast
import dataclasses
import math
from typing import Any

from ..errors import UserError


class ConfigError(UserError):
    """A model configuration the architecture cannot mean (names the field and its allowed range)."""


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Hyperparameters of the CUT3R network (official names and defaults)."""

    # ARCroco3DStereoConfig fields.
    output_mode: str = "pts3d"
    head_type: str = "linear"
    depth_mode: tuple = ("exp", -math.inf, math.inf)
    conf_mode: tuple = ("exp", 1, math.inf)
    pose_mode: tuple = ("exp", -math.inf, math.inf)
    freeze: str = "none"
    landscape_only: bool = True
    patch_embed_cls: str = "PatchEmbedDust3R"
    ray_enc_depth: int = 2
    state_size: int = 324
    local_mem_size: int = 256
    state_pe: str = "2d"
    state_dec_num_heads: int = 16
    depth_head: bool = False
    rgb_head: bool = False
    pose_conf_head: bool = False
    pose_head: bool = False
    model_update_type: str = "cut3r"
    # CroCo fields passed through **croco_kwargs.
    img_size: tuple = (224, 224)
    patch_size: int = 16
    mask_ratio: float = 0.9
    enc_embed_dim: int = 768
    enc_depth: int = 12
    enc_num_heads: int = 12
    dec_embed_dim: int = 512
    dec_depth: int = 8
    dec_num_heads: int = 16
    mlp_ratio: float = 4.0
    norm_im2_in_dec: bool = True
    pos_embed: str = "cosine"
    # Numerics switch (not an official field): the official image encoder rounds q and k to float16 around
    # RoPE. True reproduces the official numbers; False keeps them in float32.
    encoder_fp16_rope: bool = True
    # Compute dtype of matmuls and convolutions (not an official field): "float32" (default, the parity path) or
    # "bfloat16" (opt-in, for accelerators; LayerNorm, softmax, the gates and the output activations stay float32).
    compute_dtype: str = "float32"
    # How attentions are computed (not official fields; static, part of every compiled program):
    # ``attention`` one of layers.ATTENTION_IMPLS ("auto", "xla", "cpu_kernel", "fused"), ``attention_query_tile``
    # the CPU query tile of XLA's attention (0: off). See ttsa3r_jax/model/layers.py.
    attention: str = "auto"
    attention_query_tile: int = 256
    # How a chunk's views are encoded (not an official field; static): "per_view" (inside the recurrence's scan, one
    # view per step), "batched" (the chunk's views in one batched encoder call before the scan, as CUT3R's training
    # forward does; a chunk with padding views falls back to per-view encoding so that padding stays free) or
    # "auto" (batched on accelerators, per-view on CPU, where the GEMM rate is flat in the batch).
    encode_views: str = "auto"

    def __post_init__(self):
        object.__setattr__(self, "img_size", _pair(self.img_size))
        for name in ("depth_mode", "conf_mode", "pose_mode"):
            if isinstance(getattr(self, name), list):  # anything else that is not a tuple is refused by validate()
                object.__setattr__(self, name, tuple(getattr(self, name)))

    @property
    def dtype(self):
        """The layers' compute dtype: None for float32 (Flax's default promotion), else the jnp dtype."""
        if self.compute_dtype == "float32":
            return None
        import jax.numpy as jnp

        return jnp.dtype(self.compute_dtype)

    # Derived sizes -------------------------------------------------------------------------------
    @property
    def attention_kwargs(self) -> dict:
        """The attention settings as the layers' keyword arguments."""
        return {"attention": self.attention, "query_tile": self.attention_query_tile}

    @property
    def rope_freq(self) -> float:
        return float(self.pos_embed[len("RoPE") :])

    @property
    def ray_map_num_heads(self) -> int:
        return 16  # hard-coded in the official constructor

    @property
    def head_hooks(self) -> tuple[int, int, int, int]:
        L = self.dec_depth
        return (0, L * 2 // 4, L * 3 // 4, L)

    @property
    def state_width(self) -> int:
        width = int(self.state_size**0.5)
        return width + 1 if width % 2 == 1 else width

    def validate(self) -> None:
        """Raise ValueError listing every unsupported or out-of-range field, before anything is traced."""
        problems = []
        for name, (lo, hi) in FIELD_BOUNDS.items():
            value = getattr(self, name)
            values = value if isinstance(value, tuple) else (value,)
            if not values or not all(isinstance(v, int) and not isinstance(v, bool) and lo <= v <= hi for v in values):
                problems.append(f"{name}={value!r} (expected integers in [{lo}, {hi}])")
        if not (isinstance(self.mlp_ratio, (int, float)) and 0 < self.mlp_ratio <= 16):
            problems.append(f"mlp_ratio={self.mlp_ratio!r} (expected a number in (0, 16])")
        if problems:  # the checks below assume sane sizes
            raise ConfigError("unsupported model configuration: " + "; ".join(problems))
        if self.compute_dtype not in COMPUTE_DTYPES:
            problems.append(f"compute_dtype={self.compute_dtype!r} (expected one of {', '.join(COMPUTE_DTYPES)})")
        if self.attention not in ATTENTION_IMPLS:
            problems.append(f"attention={self.attention!r} (expected one of {', '.join(ATTENTION_IMPLS)})")
        if (
            isinstance(self.attention_query_tile, bool)
            or not isinstance(self.attention_query_tile, int)
            or self.attention_query_tile < 0
        ):
            problems.append(f"attention_query_tile={self.attention_query_tile!r} (expected an integer >= 0)")
        if self.encode_views not in ENCODE_VIEWS:
            problems.append(f"encode_views={self.encode_views!r} (expected one of {', '.join(ENCODE_VIEWS)})")
        if not str(self.pos_embed).startswith("RoPE"):
            problems.append(f"pos_embed={self.pos_embed!r} (only RoPE<freq> is supported)")
        if self.output_mode != "pts3d+pose" or not self.pose_head:
            problems.append(
                f"output_mode={self.output_mode!r}, pose_head={self.pose_head} "
                "(CUT3R checkpoints use 'pts3d+pose' with a pose head)"
            )
        if self.head_type not in ("dpt", "linear"):
            problems.append(f"head_type={self.head_type!r} (expected 'dpt' or 'linear')")
        if self.state_pe != "2d":
            problems.append(f"state_pe={self.state_pe!r} (only '2d' is supported)")
        for name, dim, heads in (
            ("enc", self.enc_embed_dim, self.enc_num_heads),
            ("dec", self.dec_embed_dim, self.dec_num_heads),
            ("state_dec", self.dec_embed_dim, self.state_dec_num_heads),
            ("ray_map", self.enc_embed_dim, 16),
        ):
            if dim % heads or (dim // heads) % 4:
                problems.append(f"{name}: dim {dim} / {heads} heads must give a head dim divisible by 4 (2D RoPE)")
        for name in ("depth_mode", "conf_mode", "pose_mode"):
            mode = getattr(self, name)
            if not isinstance(mode, tuple) or len(mode) != 3 or mode[0] != "exp":
                problems.append(f"{name}={mode!r} (only ('exp', vmin, vmax) is supported)")
        for name in ("depth_mode", "pose_mode"):
            mode = getattr(self, name)
            if isinstance(mode, tuple) and len(mode) == 3 and (mode[1] != -math.inf or mode[2] != math.inf):
                problems.append(f"{name}={mode!r} (official code asserts unbounded modes)")
        if problems:
            raise ConfigError("unsupported model configuration: " + "; ".join(problems))

    def replace(self, **changes) -> ModelConfig:
        return dataclasses.replace(self, **changes)


# Ranges an architecture of this family can mean (released models: depths 24/12, widths 1024/768, 768 state
# tokens, 256 memory slots, patch 16, images up to 512): checked before any tracing, so a hostile config string
# (enc_depth=1000000, dec_embed_dim=-64) is one clear error instead of minutes of tracing or a JAX traceback.
FIELD_BOUNDS = {
    "enc_depth": (1, 64),
    "dec_depth": (1, 64),
    "ray_enc_depth": (0, 64),
    "enc_embed_dim": (4, 8192),
    "dec_embed_dim": (4, 8192),
    "enc_num_heads": (1, 256),
    "dec_num_heads": (1, 256),
    "state_dec_num_heads": (1, 256),
    "state_size": (1, 16384),
    "local_mem_size": (1, 16384),
    "patch_size": (1, 64),
    "img_size": (1, 8192),
}


def _pair(x) -> tuple[int, int]:
    if isinstance(x, (tuple, list)):
        return tuple(int(v) for v in x)
    return (int(x), int(x))


# not official fields
NUMERICS_FIELDS = ("encoder_fp16_rope", "compute_dtype", "attention", "attention_query_tile", "encode_views")
FIELD_NAMES = frozenset(f.name for f in dataclasses.fields(ModelConfig)) - set(NUMERICS_FIELDS)
COMPUTE_DTYPES = ("float32", "bfloat16")
ENCODE_VIEWS = ("auto", "batched", "per_view")
ATTENTION_IMPLS = ("auto", "xla", "cpu_kernel", "fused")  # = layers.ATTENTION_IMPLS (layers imports no config)


def cut3r_512_dpt() -> ModelConfig:
    """Preset of the released ``cut3r_512_dpt_4_64.pth`` (config/dpt_512_vary_4_64.yaml)."""
    return ModelConfig(
        freeze="encoder",
        state_size=768,
        state_pe="2d",
        pos_embed="RoPE100",
        rgb_head=True,
        pose_head=True,
        patch_embed_cls="ManyAR_PatchEmbed",
        img_size=(512, 512),
        head_type="dpt",
        output_mode="pts3d+pose",
        enc_embed_dim=1024,
        enc_depth=24,
        enc_num_heads=16,
        dec_embed_dim=768,
        dec_depth=12,
        dec_num_heads=12,
        landscape_only=False,
    )


def cut3r_224_linear() -> ModelConfig:
    """Preset of the released ``cut3r_224_linear_4.pth`` (config/linear_224_fixed_16.yaml)."""
    return ModelConfig(
        freeze="encoder",
        state_size=768,
        state_pe="2d",
        pos_embed="RoPE100",
        rgb_head=True,
        pose_head=True,
        img_size=(224, 224),
        head_type="linear",
        output_mode="pts3d+pose",
        enc_embed_dim=1024,
        enc_depth=24,
        enc_num_heads=16,
        dec_embed_dim=768,
        dec_depth=12,
        dec_num_heads=12,
        landscape_only=False,
    )


PRESETS = {"cut3r_512_dpt": cut3r_512_dpt, "cut3r_224_linear": cut3r_224_linear}


# Parsing ---------------------------------------------------------------------------------------

_NAMES = {"inf": math.inf, "True": True, "False": False, "None": None}


def _literal(node: ast.AST) -> Any:
    if isinstance(node, ast.Constant):
        return node.value
    if isinstance(node, ast.Name) and node.id in _NAMES:
        return _NAMES[node.id]
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
        value = _literal(node.operand)
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return -value if isinstance(node.op, ast.USub) else value
    if isinstance(node, (ast.Tuple, ast.List)):
        return tuple(_literal(e) for e in node.elts)
    if (
        isinstance(node, ast.Call)
        and isinstance(node.func, ast.Name)
        and node.func.id == "float"
        and len(node.args) == 1
        and not node.keywords
    ):
        value = _literal(node.args[0])
        if isinstance(value, str):
            return float(value)
    raise ConfigError(f"unsupported expression in model config: {ast.unparse(node)!r}")


def parse_config_string(text: str) -> ModelConfig:
    """Parse ``ARCroco3DStereo(ARCroco3DStereoConfig(k=v, ...))`` into a :class:`ModelConfig` (no eval)."""
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as err:
        raise ConfigError(f"model config string is not valid syntax: {err.msg}") from None
    call = tree.body
    if (
        isinstance(call, ast.Call)
        and isinstance(call.func, ast.Name)
        and call.func.id == "ARCroco3DStereo"
        and len(call.args) == 1
        and not call.keywords
    ):
        call = call.args[0]
    if not (
        isinstance(call, ast.Call)
        and isinstance(call.func, ast.Name)
        and call.func.id == "ARCroco3DStereoConfig"
        and not call.args
    ):
        raise ConfigError(
            "model config string must look like 'ARCroco3DStereo(ARCroco3DStereoConfig(name=value, ...))'"
        )
    kwargs = {kw.arg: _literal(kw.value) for kw in call.keywords}
    unknown = sorted(k for k in kwargs if k not in FIELD_NAMES)
    if unknown:
        raise ConfigError(f"unknown model config field(s): {', '.join(unknown)}")
    if kwargs.get("norm_im2_in_dec", True) is not True:
        raise ConfigError("norm_im2_in_dec=False is not supported")
    cfg = ModelConfig(**kwargs)
    cfg.validate()
    return cfg


# Fields that only some official repositories know: written only when they differ from their default, so the
# string loads in all three (CUT3R's and TTSA3R's ARCroco3DStereoConfig refuse TTT3R's model_update_type).
OPTIONAL_FIELDS = {"model_update_type": "cut3r"}


def config_to_string(cfg: ModelConfig) -> str:
    """Inverse of :func:`parse_config_string` (every official field written out, but the fields of
    ``OPTIONAL_FIELDS`` at their default)."""
    parts = []
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if f.name not in FIELD_NAMES or OPTIONAL_FIELDS.get(f.name, object()) == value:
            continue
        parts.append(f"{f.name}={_format(value)}")
    return "ARCroco3DStereo(ARCroco3DStereoConfig(" + ", ".join(parts) + "))"


def _format(value) -> str:
    if isinstance(value, float) and math.isinf(value):
        return "inf" if value > 0 else "-inf"
    if isinstance(value, tuple):
        inner = ", ".join(_format(v) for v in value)
        return f"({inner},)" if len(value) == 1 else f"({inner})"
    return repr(value)
