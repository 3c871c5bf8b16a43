"""Loading a model: an official ``.pth`` checkpoint (converted in memory) or a converted directory."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import jax
import numpy as np

from .errors import UserError
from .memory import return_freed_memory
from .model.config import COMPUTE_DTYPES, ModelConfig


@dataclasses.dataclass(frozen=True)
class Model:
    """A CUT3R network: its configuration and its plain params dict (what the converter writes)."""

    cfg: ModelConfig
    params: Any


def load_model(path: str | os.PathLike, encoder_fp16_rope: bool | None = None, dtype: str = "float32") -> Model:
    """Load an official ``.pth`` checkpoint (converted in memory) or a directory written by the converter.

    ``dtype``: compute dtype of the matmuls and convolutions. "float32" (default) is the parity path;
    "bfloat16" is an opt-in for accelerators (weight matrices stored in bfloat16, half the memory; LayerNorm,
    softmax, gates and output activations in float32; errors against float32 in benchmarks/RESULTS.md).
    """
    from ttsa3r_convert.converter import load_converted, read_official, state_dict_to_params

    if dtype not in COMPUTE_DTYPES:
        raise UserError(f"dtype must be one of {', '.join(COMPUTE_DTYPES)}, got {dtype!r}")
    p = Path(path)
    if p.is_dir():
        cfg, params = load_converted(p)
    elif p.is_file():
        cfg, sd, _ = read_official(p)  # memory-mapped views, nothing copied yet
        # one tensor at a time: copied onto the device, then its checkpoint pages released (one copy held)
        params, _ = state_dict_to_params(sd, cfg, finalize=lambda a: jax.device_put(np.array(a)))
        del sd
    else:
        raise FileNotFoundError(f"no checkpoint at {p} (expected an official .pth file or a converted directory)")
    if encoder_fp16_rope is not None:
        cfg = cfg.replace(encoder_fp16_rope=encoder_fp16_rope)
    model = with_dtype(Model(cfg, params), dtype)
    return_freed_memory()  # the heap conversion freed: 0.2 GiB less RSS after loading the released model
    return model


def with_dtype(model: Model, dtype: str) -> Model:
    """The model with another compute dtype; for bfloat16 the Dense / Conv kernels are cast once here (biases,
    norms, tokens, the memory and the state embeddings stay float32)."""
    cfg = model.cfg.replace(compute_dtype=dtype)
    cfg.validate()
    params = model.params
    if dtype != "float32":

        def cast(path, x):
            return x.astype(dtype) if getattr(path[-1], "key", None) == "kernel" else x

        params = jax.tree_util.tree_map_with_path(cast, params)
    return Model(cfg, params)
