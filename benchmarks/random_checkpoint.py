"""Deterministic random-weight checkpoint in the official CUT3R ``.pth`` layout, built from a key manifest.

    python benchmarks/random_checkpoint.py --manifest tests/fixtures/tiny_dpt_weights_manifest.json --out /tmp/tiny.pth
    python benchmarks/random_checkpoint.py --manifest tests/fixtures/full_512_dpt_manifest.json \\
        --out /tmp/full.pth --seed 0

A manifest is a JSON object with ``keys`` (state-dict key -> ``{"shape", "dtype", "alias_of"?}``) and the model
constructor string under ``model`` or ``config`` (both fixture manifests in ``tests/fixtures`` work). The output is

    torch.save({"model": state_dict, "args": argparse.Namespace(model=<constructor string>, exp_name=..., seed=...),
                "epoch": 0}, out)

which is what CUT3R's training code writes and what the official ``load_model`` (``torch.load`` then
``eval(ckpt["args"].model)`` and ``load_state_dict(ckpt["model"], strict=False)``), ``ttsa3r_jax.load_model`` and
``ttsa3r_convert.converter.read_official`` read. With torch >= 2.6 the official loader needs
``torch.serialization.add_safe_globals([argparse.Namespace])`` first (``torch.load`` defaults to weights_only).

Values (not the official initialisation, but of the same scale, so activations stay O(1) at any model size):

* LayerNorm weights (every 1-D ``*.weight``) 1, LayerNorm biases 0;
* other biases (Linear, Conv2d, ConvTranspose2d) ``0.02 * N(0, 1)``, so a mis-mapped bias is visible in a comparison;
* Linear weights ``N(0, 1) / sqrt(in_features)``; Conv2d weights ``0.8 * N(0, 1) / sqrt(in_channels*kh*kw)``;
  ConvTranspose2d weights (the DPT ``act_postprocess.{0,1}.1``, stride = kernel) ``0.8 * N(0, 1) / sqrt(in_channels)``.
  The DPT heads are chains of ReLU convolutions with residual sums and no normalisation, so their output scale is
  a power of the conv gain: on the tiny model 1.0 gives points up to 1e5, 0.6 points of 1e-2, 0.8 points and
  confidences of order 1 (the head has the same fixed widths at every model size);
* ``register_tokens.weight`` (an ``nn.Embedding``) ``N(0, 1)``; ``pose_token``, ``masked_img_token``,
  ``masked_ray_map_token`` ``0.02 * N(0, 1)``; ``pose_retriever.mem`` and ``pose_retriever.masked_token``
  ``0.2 * N(0, 1)`` (the scales of the official constructor).

Each tensor is drawn from its own ``numpy.random.Generator`` seeded with ``(seed, sha256(key))``, so a tensor does
not depend on the order of the keys or on which other keys exist. ``alias_of`` keys (the DPT
``scratch.layer_rn.K`` entries) are the same tensor object as their target, exactly like the official
``model.state_dict()``; ``torch.save`` then stores that storage once. Tensors are generated one by one straight
into the dict that is saved, so memory stays at about one copy of the checkpoint.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import sys
import time
from collections import OrderedDict
from pathlib import Path

import numpy as np

__all__ = ["load_manifest", "model_string", "tensor_for_key", "build_state_dict", "write_checkpoint", "main"]

# Bare parameters (not Linear/Conv/LayerNorm) and their standard deviation.
PARAM_STD = {
    "pose_token": 0.02,
    "masked_img_token": 0.02,
    "masked_ray_map_token": 0.02,
    "pose_retriever.mem": 0.2,
    "pose_retriever.masked_token": 0.2,
    "register_tokens.weight": 1.0,
}
BIAS_STD = 0.02
CONV_GAIN = 0.8
# ConvTranspose2d weights are (in_channels, out_channels, kh, kw): fan-in is dim 0, not dims 1..3.
CONV_TRANSPOSE = re.compile(r"\.act_postprocess\.[01]\.1\.weight$")

_TORCH_DTYPES = ("float32", "float16", "bfloat16", "float64")


def load_manifest(path: str | os.PathLike) -> dict:
    """Read a manifest and check it has a ``keys`` table and a model constructor string."""
    with open(path) as f:
        manifest = json.load(f)
    if not isinstance(manifest, dict) or not isinstance(manifest.get("keys"), dict) or not manifest["keys"]:
        raise ValueError(f"{path}: not a state-dict manifest (expected a JSON object with a non-empty 'keys' table)")
    if model_string(manifest) is None:
        raise ValueError(f"{path}: no model constructor string (expected a 'model' or 'config' entry)")
    for key, spec in manifest["keys"].items():
        if "shape" not in spec or "dtype" not in spec:
            raise ValueError(f"{path}: key {key!r} has no shape/dtype")
        if spec["dtype"] not in _TORCH_DTYPES:
            raise ValueError(f"{path}: key {key!r} has unsupported dtype {spec['dtype']!r}")
        alias = spec.get("alias_of")
        if alias is not None and (alias not in manifest["keys"] or manifest["keys"][alias]["shape"] != spec["shape"]):
            raise ValueError(f"{path}: key {key!r} aliases {alias!r}, which is missing or of another shape")
    return manifest


def model_string(manifest: dict) -> str | None:
    """The ``ARCroco3DStereo(ARCroco3DStereoConfig(...))`` string of a manifest (``model`` or ``config`` entry)."""
    for name in ("model", "config"):
        value = manifest.get(name)
        if isinstance(value, str) and value.startswith("ARCroco3DStereo("):
            return value
    return None


def _rng(seed: int, key: str) -> np.random.Generator:
    digest = hashlib.sha256(key.encode("utf-8")).digest()
    words = np.frombuffer(digest, dtype="<u4").tolist()
    return np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, *words]))


def _kind_and_std(key: str, shape: tuple[int, ...]) -> tuple[str, float]:
    """("const1" | "const0" | "normal", std) for one key."""
    if key in PARAM_STD:
        return "normal", PARAM_STD[key]
    leaf = key.rpartition(".")[2]
    if leaf == "bias":
        if re.search(r"(^|\.)(enc_|dec_)?norm(\d|_y|_state|_ray_map)?(\.norm)?$", key.rpartition(".")[0]):
            return "const0", 0.0  # LayerNorm bias
        return "normal", BIAS_STD
    if leaf == "weight":
        if len(shape) == 1:
            return "const1", 0.0  # LayerNorm weight: the only 1-D weights in this architecture
        fan_in = shape[0] if CONV_TRANSPOSE.search(key) else int(np.prod(shape[1:]))
        gain = CONV_GAIN if len(shape) == 4 else 1.0
        return "normal", gain / np.sqrt(max(fan_in, 1))
    return "normal", 0.02  # any other bare parameter


def tensor_for_key(key: str, shape, dtype: str = "float32", seed: int = 0) -> np.ndarray:
    """The float32 numpy values of one key (deterministic in ``(seed, key, shape)``)."""
    shape = tuple(int(s) for s in shape)
    kind, std = _kind_and_std(key, shape)
    if kind == "const1":
        return np.ones(shape, np.float32)
    if kind == "const0":
        return np.zeros(shape, np.float32)
    arr = _rng(seed, key).standard_normal(shape, dtype=np.float32)
    arr *= np.float32(std)
    return arr


def build_state_dict(manifest: dict, seed: int = 0, progress=None) -> OrderedDict[str, object]:
    """Torch tensors in manifest order; alias keys share their target's tensor."""
    import torch

    keys = manifest["keys"]
    out: OrderedDict[str, object] = OrderedDict()
    for i, (key, spec) in enumerate(keys.items(), 1):
        alias = spec.get("alias_of")
        if alias is not None:
            if alias not in out:  # target listed later: build it now (it is the same values either way)
                out[alias] = _torch_tensor(alias, keys[alias], seed, torch)
            out[key] = out[alias]
        elif key not in out:
            out[key] = _torch_tensor(key, spec, seed, torch)
        if progress:
            progress(i, len(keys))
    # restore manifest order (an alias target built early was inserted out of order)
    return OrderedDict((k, out[k]) for k in keys)


def _torch_tensor(key, spec, seed, torch):
    t = torch.from_numpy(tensor_for_key(key, spec["shape"], spec["dtype"], seed))
    want = getattr(torch, spec["dtype"])
    return t if t.dtype == want else t.to(want)


def write_checkpoint(
    manifest: dict, out: str | os.PathLike, seed: int = 0, exp_name: str = "random_checkpoint", progress=None
) -> dict:
    """Generate and ``torch.save`` the checkpoint; returns a small summary."""
    import torch

    state_dict = build_state_dict(manifest, seed, progress)
    args = argparse.Namespace(model=model_string(manifest), exp_name=exp_name, seed=int(seed))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".partial")
    torch.save({"model": state_dict, "args": args, "epoch": 0}, tmp)
    os.replace(tmp, out)
    unique = {id(t): t for t in state_dict.values()}
    return {
        "out": str(out),
        "keys": len(state_dict),
        "unique_tensors": len(unique),
        "parameters": int(sum(t.numel() for t in unique.values())),
        "bytes": out.stat().st_size,
        "model": args.model,
        "seed": int(seed),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--manifest", required=True, help="JSON manifest (key -> shape/dtype, plus the model string)")
    p.add_argument("--out", required=True, help="output .pth path")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    try:
        manifest = load_manifest(args.manifest)
    except (OSError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    summary = write_checkpoint(manifest, args.out, args.seed, exp_name=Path(args.manifest).stem)
    print(
        f"wrote {summary['out']}: {summary['keys']} keys ({summary['unique_tensors']} tensors), "
        f"{summary['parameters']:,} parameters, {summary['bytes'] / 2**20:.1f} MiB, seed {summary['seed']}, "
        f"{time.perf_counter() - t0:.1f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
