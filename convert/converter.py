"""Official ``.pth`` state dict <-> Flax params pytree, strictly, and the on-disk converted model format.

Converted model directory: ``config.json`` (the official config string plus our numerics flags) and ``params/``
(an orbax checkpoint of the plain params dict). Restored against the abstract tree built with ``jax.eval_shape``.
"""

from __future__ import annotations

import functools
import json
import os
import shutil
import tempfile
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path

import jax
import numpy as np
from flax.traverse_util import flatten_dict, unflatten_dict

from ttsa3r_jax.errors import UserError
from ttsa3r_jax.model.config import ModelConfig, config_to_string, parse_config_string
from ttsa3r_jax.model.network import abstract_params

from .key_table import WEIGHT_LEAF, alias_target, classify, flax_shape, to_flax, to_torch
from .pth_reader import CheckpointError, read_checkpoint, release_pages

FORMAT_VERSION = 1
# orbax's OCDBT store buffers a data file in memory until it reaches this size (default 2 GB: the whole released
# model); 64 MiB files keep the writer's own memory small.
_DATA_FILE_BYTES = 64 << 20
# A released model's constructor string is ~1 KB; parsing a huge one (an AST per character) is refused unread.
_MAX_CONFIG_CHARS = 1 << 16


class ConversionError(UserError):
    """The checkpoint does not fit the model: lists every problem at once."""


def _problems_message(problems: Mapping[str, list[str]]) -> str:
    lines = []
    for title, items in problems.items():
        if items:
            shown = items[:40]
            more = f" ... and {len(items) - 40} more" if len(items) > 40 else ""
            lines.append(f"{title} ({len(items)}): " + ", ".join(shown) + more)
    return "checkpoint does not match the model: " + "; ".join(lines)


def state_dict_to_params(
    state_dict: Mapping[str, np.ndarray],
    cfg: ModelConfig,
    progress: Callable[[int, int], None] | None = None,
    finalize: Callable[[np.ndarray], object] | None = None,
):
    """Map an official state dict to the Flax params tree of ``cfg``; raise listing every mismatch.

    ``progress(done, total)`` is called after each tensor. ``finalize`` (e.g. ``jax.device_put``) is applied to
    each converted tensor, after which the checkpoint pages behind it are released (one copy held at a time).
    Returns ``(params, unused)`` where ``unused`` maps deliberately skipped keys to the reason. Shapes and dtypes
    are checked on the checkpoint's views before any tensor is copied (a hostile view of a huge declared size is a
    mismatch, never materialised).
    """
    target = _target_leaves(cfg)
    filled: dict[tuple, np.ndarray] = {}
    unused: dict[str, str] = {}
    problems: dict[str, list[str]] = {
        "keys with no place in the model": [],
        "shape mismatches": [],
        "dtype mismatches": [],
        "keys matched twice": [],
        "aliases that differ from their target": [],
    }
    sd = {k[len("module.") :] if k.startswith("module.") else k: v for k, v in state_dict.items()}
    for done, (key, value) in enumerate(sd.items(), 1):
        if progress:
            progress(done, len(sd))
        original = alias_target(key)
        if original is not None:
            if original not in sd or not _same_tensor(sd[original], value, original, target):
                problems["aliases that differ from their target"].append(key)
            else:
                unused[key] = f"same tensor as {original} (DPT scratch.layer_rn alias)"
            continue
        try:
            path, kind = classify(key)
        except KeyError:
            problems["keys with no place in the model"].append(key)
            continue
        if path not in target:
            problems["keys with no place in the model"].append(key)
            continue
        if path in filled:
            problems["keys matched twice"].append(key)
            continue
        value = np.asarray(value)
        want = target[path]
        try:
            shape = flax_shape(kind, value.shape)
        except ValueError:  # a rank the layout change cannot apply to
            shape = None
        if shape != tuple(want.shape):
            problems["shape mismatches"].append(
                f"{key} {tuple(value.shape)} -> {'/'.join(path)} expects {tuple(want.shape)} (torch layout {kind})"
            )
            continue
        if value.dtype != want.dtype:
            problems["dtype mismatches"].append(f"{key} is {value.dtype}, expected {want.dtype}")
            continue
        arr = to_flax(kind, value)
        if finalize is not None:
            arr = finalize(arr)
            release_pages(value)
        filled[path] = arr
    missing = ["/".join(p) for p in target if p not in filled]
    problems["model parameters not in the checkpoint"] = missing
    if any(problems.values()):
        raise ConversionError(_problems_message(problems))
    return unflatten_dict(filled), unused


@functools.lru_cache(maxsize=8)
def _target_leaves(cfg: ModelConfig) -> dict:
    """Flattened abstract params of ``cfg`` (traced once per config; a trace of the tiny model takes seconds)."""
    return flatten_dict(abstract_params(cfg))


def official_key(path: tuple[str, ...]) -> str:
    """The official state-dict key of a Flax parameter path: the key table read backwards, checked by reading it
    forwards again (``classify(official_key(p))[0] == p``)."""
    *modules, leaf = path

    def torch_module(parts) -> str:
        out = []
        for part in parts:  # "enc_blocks_3" -> "enc_blocks.3", "act_postprocess_0_1" -> "act_postprocess.0.1"
            pieces = part.split("_")
            tail = []
            while len(pieces) > 1 and pieces[-1].isdigit():
                tail.insert(0, pieces.pop())
            out.append(".".join(["_".join(pieces)] + tail))
        return ".".join(out)

    candidates = [torch_module(path)]  # a bare parameter (pose_token, pose_retriever.mem, ...)
    if leaf == "bias" or leaf in WEIGHT_LEAF.values():
        module = torch_module(modules)
        candidates.insert(0, f"{module}.{'bias' if leaf == 'bias' else 'weight'}")
    for key in candidates:
        try:
            if classify(key)[0] == tuple(path):
                return key
        except KeyError:
            pass
    raise KeyError(f"no official key maps to the parameter {'/'.join(path)}")


def _fits(key: str, shape, target) -> bool:
    """Whether a tensor of torch ``shape`` fits the model leaf that ``key`` maps to (no data touched)."""
    try:
        path, kind = classify(key)
        return path in target and flax_shape(kind, shape) == tuple(target[path].shape)
    except (KeyError, ValueError):
        return False


def _same_tensor(a, b, key: str, target) -> bool:
    """Whether an alias equals its target: the same view of the same bytes, or equal values. Values are compared
    only for a tensor of the model's size (a hostile view of a huge declared size is never read in full)."""
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape or a.dtype != b.dtype or not _fits(key, a.shape, target):
        return False
    return a.__array_interface__ == b.__array_interface__ or bool(np.array_equal(a, b))


def params_to_state_dict(params, key_order: Iterable[str] | None = None) -> dict[str, np.ndarray]:
    """Inverse map (official layout, official key names); aliases are not re-created.

    ``key_order`` lists the official keys to write, in order (e.g. ``list(state_dict)`` of the checkpoint, so the
    result compares key by key); by default every parameter in the canonical order of the table: the Flax params
    tree's own order, each leaf under its official key (:func:`official_key`).
    """
    flat = flatten_dict(params)
    out: dict[str, np.ndarray] = {}
    if key_order is None:
        key_order = [official_key(path) for path in flat]
    for key in key_order:
        if alias_target(key) is not None:
            continue
        path, kind = classify(key)
        out[key] = to_torch(kind, np.asarray(flat[path]))
    return out


def _check_nesting(path, text: str, limit: int = 16) -> None:
    """Refuse constructor strings nested deeper than any real one (``---...1``, ``((((...``) before Python's
    parser, which fails on those with a MemoryError or RecursionError rather than a syntax error."""
    depth = run = worst = 0
    for ch in text:
        if ch in "([{":
            depth += 1
            worst = max(worst, depth)
        elif ch in ")]}":
            depth -= 1
        if ch in "+-~":
            run += 1
            worst = max(worst, run)
        elif not ch.isspace():
            run = 0
    if worst > limit:
        raise CheckpointError(f"{path}: model configuration string is nested {worst} deep (at most {limit})")


def read_official(path: str | os.PathLike):
    """Read an official checkpoint: ``(cfg, state_dict, checkpoint)``."""
    ckpt = read_checkpoint(path)
    if ckpt.model_config is None:
        raise CheckpointError(
            f"{path}: no model configuration (args.model) in the checkpoint; not a CUT3R training checkpoint"
        )
    text = ckpt.model_config
    if len(text) > _MAX_CONFIG_CHARS:
        raise CheckpointError(
            f"{path}: model configuration string is {len(text)} characters long (at most {_MAX_CONFIG_CHARS})"
        )
    _check_nesting(path, text)
    try:
        cfg = parse_config_string(text)
    except ValueError:
        raise  # a config error naming the field
    except (RecursionError, MemoryError, TypeError, ArithmeticError) as err:
        raise CheckpointError(
            f"{path}: model configuration string cannot be parsed "
            f"({type(err).__name__}: {' '.join(str(err).split())[:200]})"
        ) from None
    return cfg, ckpt.state_dict, ckpt


def save_converted(
    dst: str | os.PathLike, params, cfg: ModelConfig, extra_meta: dict | None = None, overwrite: bool = False
) -> Path:
    """Write ``dst/config.json`` and ``dst/params`` atomically (a temporary sibling directory renamed at the end)."""

    dst = Path(dst).resolve()
    occupied = (dst.is_dir() and any(dst.iterdir())) or (dst.exists() and not dst.is_dir())
    if occupied:
        if not overwrite or not dst.is_dir():
            raise FileExistsError(f"{dst} already exists and is not empty (pass overwrite=True / --overwrite)")
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dst.name}.partial-", dir=dst.parent))
    try:
        meta = {
            "format_version": FORMAT_VERSION,
            "model_config": config_to_string(cfg),
            "encoder_fp16_rope": cfg.encoder_fp16_rope,
        }
        meta.update(extra_meta or {})
        (tmp / "config.json").write_text(json.dumps(meta, indent=2))
        _save_params(tmp / "params", jax.tree_util.tree_map(np.asarray, params))
        if dst.exists():
            shutil.rmtree(dst)
        os.replace(tmp, dst)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return dst


def _save_params(path: Path, params) -> None:
    """The orbax checkpoint of a numpy params tree (what ``StandardCheckpointer`` writes and restores), written
    without a second copy of the weights: orbax's numpy handler deep-copies every array before writing unless
    told not to (our save is synchronous, nothing can change the arrays meanwhile), and its OCDBT store holds a
    data file in memory until it is complete (64 MiB files instead of one of 2 GB)."""
    import orbax.checkpoint as ocp

    try:
        registry = ocp.type_handlers.create_type_handler_registry(
            (np.ndarray, ocp.type_handlers.NumpyHandler(deepcopy_host_arrays=False))
        )
        handler = ocp.PyTreeCheckpointHandler(type_handler_registry=registry, save_concurrent_gb=1)
        save_args = ocp.args.PyTreeSave(params, ocdbt_target_data_file_size=_DATA_FILE_BYTES)
    except (TypeError, AttributeError):  # an orbax without these options: the same format, more memory
        with ocp.StandardCheckpointer() as ckptr:
            ckptr.save(path, params)
        return
    with ocp.Checkpointer(handler) as ckptr:
        ckptr.save(path, args=save_args)


def load_converted(src: str | os.PathLike):
    """``(cfg, params)`` from a directory written by :func:`save_converted`."""
    import orbax.checkpoint as ocp

    src = Path(src).resolve()
    meta_path = src / "config.json"
    if not meta_path.is_file() or not (src / "params").is_dir():
        pths = sorted(p.name for p in src.glob("*.pth")) if src.is_dir() else []
        hint = f"; it holds {', '.join(pths)}: pass that file as the checkpoint" if pths else ""
        raise FileNotFoundError(f"{src} is not a converted model directory (expected config.json and params/){hint}")
    meta = json.loads(meta_path.read_text())
    cfg = parse_config_string(meta["model_config"]).replace(encoder_fp16_rope=bool(meta.get("encoder_fp16_rope", True)))
    abstract = abstract_params(cfg)
    with ocp.StandardCheckpointer() as ckptr:
        params = ckptr.restore(src / "params", abstract)
    # orbax gives numpy arrays for an abstract target without shardings; a jitted call would then copy every
    # weight to the device on every call (and hold a second copy). Put them on the device once, leaf by leaf.
    flat = flatten_dict(params)
    for key in list(flat):
        flat[key] = jax.device_put(flat[key])
    return cfg, unflatten_dict(flat)


def convert_checkpoint(src, dst, overwrite: bool = False, progress: Callable[[int, int], None] | None = None):
    """Convert an official ``.pth`` into a model directory; returns a summary dict.

    ``progress(done, total)`` is called after each tensor is mapped.
    """
    cfg, sd, ckpt = read_official(src)
    # Each converted tensor owns its memory and the checkpoint pages behind it are released at once, so the
    # conversion holds one copy of the weights (the checkpoint's views would otherwise stay resident beside it).
    params, unused = state_dict_to_params(
        sd, cfg, progress=progress, finalize=lambda a: a if a.flags.owndata else np.array(a)
    )
    n_params = int(sum(np.size(x) for x in jax.tree_util.tree_leaves(params)))
    save_converted(
        dst,
        params,
        cfg,
        {"source": str(Path(src).name), "n_parameters": n_params, "unused_keys": unused},
        overwrite=overwrite,
    )
    return {
        "config": config_to_string(cfg),
        "n_parameters": n_params,
        "n_checkpoint_keys": len(sd),
        "unused_keys": unused,
        "destination": str(Path(dst).resolve()),
    }
