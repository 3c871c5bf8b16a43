"""Public entry points: ``load_model``, ``reconstruct``, ``reconstruct_sweep`` and the ``Predictions`` they return.

Every check of the arguments happens here, before anything is traced or compiled.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from pathlib import Path
from typing import Any, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from . import gates as gates_lib
from . import geometry
from .config import ModelConfig
from .postprocess import HEADS
from .recurrent import StepOptions, bucket_size, scan_views, view_schedule


@dataclasses.dataclass(frozen=True)
class Model:
    """A CUT3R network: its configuration and its plain params dict (what the converter writes)."""
    cfg: ModelConfig
    params: Any


def load_model(path: str | os.PathLike, encoder_fp16_rope: Optional[bool] = None,
               dtype: str = "float32") -> Model:
    """Load an official ``.pth`` checkpoint (converted in memory) or a directory written by the converter.

    ``dtype``: compute dtype of the matmuls and convolutions. "float32" (default) is the parity path;
    "bfloat16" is an opt-in for accelerators (weight matrices stored in bfloat16, half the memory; LayerNorm,
    softmax, gates and output activations in float32; errors against float32 in benchmarks/RESULTS.md).
    """
    from convert.converter import load_converted, read_official, state_dict_to_params

    from .config import COMPUTE_DTYPES

    if dtype not in COMPUTE_DTYPES:
        raise ValueError(f"dtype must be one of {', '.join(COMPUTE_DTYPES)}, got {dtype!r}")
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
    _return_freed_memory()
    return model


def _return_freed_memory() -> None:
    """Hand the heap that conversion freed back to the OS (glibc keeps it otherwise): measured 0.2 GiB less RSS
    after loading the released model, and a 0.1 GiB lower peak for the first reconstruct at 512x384."""
    import gc

    gc.collect()
    try:
        import ctypes
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass  # not glibc: nothing to do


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


class Predictions(dict):
    """Per-frame arrays by official key name; also readable as attributes (``pred.depth``)."""

    def __getattr__(self, name):
        try:
            return self[name]
        except KeyError:
            raise AttributeError(f"no prediction named {name!r}; available: {', '.join(sorted(self))}") from None

    def __dir__(self):
        return list(super().__dir__()) + list(self)


def _check_images(images, patch: int, batched: bool) -> np.ndarray:
    if isinstance(images, (list, tuple)):
        raise TypeError("images must be an array (T, H, W, 3); use ttsa3r_jax.load_images(paths) to read files")
    shape = tuple(np.shape(images))
    want = "(B, T, H, W, 3)" if batched else "(T, H, W, 3)"
    if len(shape) != (5 if batched else 4):
        raise ValueError(f"images must have shape {want} in [-1, 1], got {shape}")
    if shape[-1] != 3:
        if shape[-3] == 3:
            raise ValueError(f"images have shape {shape}, which looks like official (T, 3, H, W) tensors; "
                             f"pass channels-last {want} arrays (e.g. images.transpose(0, 2, 3, 1))")
        raise ValueError(f"images must have 3 colour channels last, got shape {shape}")
    if shape[-4] == 0:
        raise ValueError("images hold no frames (T = 0)")
    h, w = shape[-3], shape[-2]
    if h % patch or w % patch or h == 0 or w == 0:
        raise ValueError(f"image size {h}x{w} (HxW) must be a positive multiple of the patch size {patch}; "
                         "load_images crops to such sizes")
    dtype = np.asarray(images).dtype if not isinstance(images, jax.Array) else images.dtype
    if not np.issubdtype(dtype, np.floating):
        raise ValueError(f"images must be float in [-1, 1] (as load_images returns), got dtype {dtype}")
    arr = np.asarray(images, np.float32)
    check_image_values(arr)
    return arr


def check_image_values(arr: np.ndarray) -> None:
    """Refuse non-finite pixels and values outside [-1, 1] beyond rounding (host-side, no compile)."""
    if not np.isfinite(arr).all():
        raise ValueError(f"images hold {int(np.size(arr) - np.isfinite(arr).sum())} non-finite values (NaN or inf); "
                         "pass images in [-1, 1] as ttsa3r_jax.load_images returns them")
    lo, hi = float(arr.min()), float(arr.max())
    if lo < -1.0 - IMAGE_RANGE_SLACK or hi > 1.0 + IMAGE_RANGE_SLACK:
        hint = " (these look like 0..255 pixel values)" if hi > 2.0 else ""
        raise ValueError(f"images must lie in [-1, 1], got values in [{lo:.4g}, {hi:.4g}]{hint}; "
                         "ttsa3r_jax.load_images (or images.preprocess_frame) normalises them")


IMAGE_RANGE_SLACK = 1e-3  # rounding of resized or re-encoded images may step just past +-1


def _check_reset_every(reset_every) -> Optional[int]:
    if reset_every is None:
        return None
    if isinstance(reset_every, bool) or not isinstance(reset_every, (int, np.integer)) or reset_every < 1:
        raise ValueError(f"reset_every must be an integer >= 1 or None, got {reset_every!r}")
    return int(reset_every)


def _reset_pose_param(reset_pose: Optional[str]) -> Optional[bool]:
    """``StepOptions.pose_param_after_reset`` for the user's ``reset_pose`` (None: each rule's official path)."""
    if reset_pose is None:
        return None
    if reset_pose not in ("token", "inquire"):
        raise ValueError(f"reset_pose must be 'token', 'inquire' or None, got {reset_pose!r}")
    return reset_pose == "token"


# Every output by name, and the head branch it needs (None: always computed, cheap).
OUTPUTS = {
    "pts3d_in_self_view": "self", "conf_self": "self", "depth": "self", "focal": "self", "intrinsics": "self",
    "pts3d_in_other_view": "cross", "conf": "cross",
    "rgb": "rgb",
    "camera_pose": None, "cam_to_world": None,
    "update_rate": None, "temporal_mask": None, "spatial_mask": None, "state_change": None,
    "feat_dissimilarity": None, "spatial_signal": None, "ttt3r_logit_mean": None,
}
STATE_OUTPUTS = ("state_in", "state_cand", "state_out", "mem_in", "mem_cand", "mem_out", "pose_in", "pose_out")


def _check_outputs(outputs, return_states: bool) -> Optional[tuple[str, ...]]:
    """Requested outputs as a sorted tuple (None: all of them)."""
    if outputs is None:
        return None
    if isinstance(outputs, str):
        outputs = [o for o in outputs.split(",") if o]
    outputs = tuple(sorted(set(outputs)))
    allowed = tuple(OUTPUTS) + (STATE_OUTPUTS if return_states else ())
    bad = [o for o in outputs if o not in allowed]
    if bad or not outputs:
        raise ValueError(f"unknown output(s) {', '.join(bad) or '(none requested)'}; choose from "
                         f"{', '.join(allowed)}")
    return outputs


def heads_for(outputs: Optional[Sequence[str]]) -> tuple[str, ...]:
    """The head branches (``postprocess.HEADS`` order) that the requested outputs need."""
    if outputs is None:
        return HEADS
    need = {OUTPUTS.get(o) for o in outputs}
    return tuple(h for h in HEADS if h in need)


POSE_CHAININGS = ("anchored", "ttt3r_demo")


def derive(raw: dict, view_resets, kept, time_axis: int, pose_chaining: str) -> dict:
    """Inside the jit: keep the non-duplicate views, chain poses across resets, add cam_to_world, depth, focal
    and intrinsics. ``view_resets (V,)`` bool and ``kept (T,)`` view indices are traced arrays."""
    out = {k: jnp.take(v, kept, axis=time_axis) for k, v in raw.items()}
    # chain along the view axis, moved next to the 4x4 axes: (..., V, 4, 4)
    c2w_local = jnp.moveaxis(geometry.pose_encoding_to_c2w(raw["camera_pose"]), time_axis, -3)
    if pose_chaining == "anchored":
        resets = jnp.broadcast_to(view_resets, c2w_local.shape[:-2])
        c2w = jnp.take(geometry.chain_reset_poses(c2w_local, resets), kept, axis=-3)
    else:
        resets = jnp.broadcast_to(jnp.take(view_resets, kept), c2w_local.shape[:-3] + kept.shape)
        c2w = geometry.chain_reset_poses_ttt3r_demo(jnp.take(c2w_local, kept, axis=-3), resets)
    out["cam_to_world"] = jnp.moveaxis(c2w, -3, time_axis)
    return add_camera_geometry(out)


def add_camera_geometry(out: dict) -> dict:
    """Add ``depth`` (z of the self-view points), the official Weiszfeld ``focal`` and ``intrinsics`` (traceable;
    nothing is added when the self-view points were not computed)."""
    if "pts3d_in_self_view" in out:
        pts = out["pts3d_in_self_view"]
        out["depth"] = geometry.depth_from_pts3d(pts)
        out["focal"] = geometry.estimate_focal_weiszfeld(pts)
        out["intrinsics"] = geometry.intrinsics_from_focal(out["focal"], pts.shape[-3], pts.shape[-2])
    return out


@functools.lru_cache(maxsize=32)
def _compiled(cfg: ModelConfig, options: StepOptions, sweep: bool, batched: bool, pose_chaining: str = "anchored",
              outputs: Optional[tuple[str, ...]] = None):
    """One jitted program: scan, axis layout, derived outputs, batch masking, selection of ``outputs``.

    Arguments ``(params, gate, images, frames, resets, valid, kept, keep_t)``: images padded to a bucket of frames,
    view arrays padded to a bucket of views (padding invalid), ``kept`` the kept view of each frame (padded),
    ``keep_t`` ``([B], T)`` which frames are real. Output axes ``([K], [B], T, ...)``.
    """
    def run(params, gate, images, frames, resets, valid, kept, keep_t):
        raw = scan_views(params, cfg, gate, images, frames, resets, valid, options, sweep, batched=batched)[1]
        # (V, [B], [K], ...) -> ([K], [B], V, ...)
        lead = int(batched) + int(sweep)
        raw = jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, 0, lead), raw)
        if sweep:
            raw = jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, lead - 1, 0), raw)
        pred = derive(raw, resets, kept, lead, pose_chaining)
        if batched:
            mask = keep_t[None] if sweep else keep_t
            pred = {k: jnp.where(mask.reshape(mask.shape + (1,) * (v.ndim - mask.ndim)), v, 0)
                    for k, v in pred.items()}
        if outputs is not None:
            pred = {k: pred[k] for k in outputs}
        return pred

    return jax.jit(run)


def _pad_axis(x: np.ndarray, size: int, axis: int = 0) -> np.ndarray:
    pad = [(0, 0)] * x.ndim
    pad[axis] = (0, size - x.shape[axis])
    return np.pad(x, pad)


def reconstruct(model: Model, images, update: str = "cut3r", *, tau: float = gates_lib.DEFAULT_TAU,
                fusion: str = "mul", abs_after_mean: bool = True, reset_every: Optional[int] = None,
                reset_pose: Optional[str] = None, pose_chaining: str = "anchored",
                lengths: Optional[Sequence[int]] = None, return_states: bool = False,
                outputs: Optional[Sequence[str]] = None) -> Predictions:
    """Reconstruct a video ``(T, H, W, 3)`` (or a batch ``(B, T, H, W, 3)`` with ``lengths``) in one jitted scan.

    ``update``: cut3r | ttt3r | ttsa3r | taum | scum. ``reset_every=N`` resets state and memory after every N-th
    frame (TTT3R's reset path, poses chained into one world frame). ``reset_pose``: what the view after a reset
    uses as pose token: 'token' (the pose_token parameter, TTT3R) or 'inquire' (read the reset memory, TTSA3R);
    default follows the rule's own official code. ``pose_chaining``: 'anchored' (chunk k starts at the last pose of
    chunk k-1, its own first pose divided out) or 'ttt3r_demo' (TTT3R demo.prepare_output: left-multiplied by the
    product of earlier reset views' poses).
    ``outputs``: names of the outputs to compute and return (``api.OUTPUTS``; a list or a comma-separated string),
    e.g. ``("depth", "cam_to_world")``; only the head branches they need run (depth + poses skip the world-frame
    and colour heads). None (default): everything. Requested outputs equal those of a full run.

    Sequences are padded to a power-of-two number of frames and views (padding views are skipped), so one
    compiled program serves every length of a bucket. Arrays come back as numpy arrays on the host.
    """
    gate = gates_lib.gate_config(update, tau=tau, fusion=fusion, abs_after_mean=abs_after_mean)
    return _run(model, images, gate, update, reset_every, reset_pose, pose_chaining, lengths, return_states,
                sweep=False, outputs=outputs)


def reconstruct_sweep(model: Model, images, update="ttsa3r", *, tau=gates_lib.DEFAULT_TAU, fusion="mul",
                      abs_after_mean=True, reset_every: Optional[int] = None, reset_pose: Optional[str] = None,
                      pose_chaining: str = "anchored", lengths: Optional[Sequence[int]] = None,
                      return_states: bool = False, outputs: Optional[Sequence[str]] = None) -> Predictions:
    """Run K gate settings at once: any of ``update``, ``tau``, ``fusion``, ``abs_after_mean`` may be a list (lists
    broadcast). The encoder runs once per frame; only the recurrence is vmapped. Arrays gain a leading K axis."""
    gate, _ = gates_lib.stack_gate_configs(update=update, tau=tau, fusion=fusion, abs_after_mean=abs_after_mean)
    return _run(model, images, gate, update, reset_every, reset_pose, pose_chaining, lengths, return_states,
                sweep=True, outputs=outputs)


def _run(model, images, gate, update, reset_every, reset_pose, pose_chaining, lengths, return_states, sweep,
         outputs=None):
    if not isinstance(model, Model):
        raise TypeError(f"model must be a ttsa3r_jax.Model (from load_model), got {type(model).__name__}")
    if pose_chaining not in POSE_CHAININGS:
        raise ValueError(f"pose_chaining must be one of {', '.join(POSE_CHAININGS)}, got {pose_chaining!r}")
    cfg = model.cfg
    batched = lengths is not None
    imgs = _check_images(images, cfg.patch_size, batched)
    reset_every = _check_reset_every(reset_every)
    outputs = _check_outputs(outputs, return_states)
    t = imgs.shape[-4]
    if batched:
        lengths = np.asarray(lengths)
        if lengths.ndim != 1 or lengths.shape[0] != imgs.shape[0]:
            raise ValueError(f"lengths must list one length per video ({imgs.shape[0]}), got {lengths.tolist()}")
        if (lengths < 1).any() or (lengths > t).any():
            raise ValueError(f"every length must be in [1, {t}] (frames in the batch), got {lengths.tolist()}")
    options = StepOptions(pose_param_after_reset=_reset_pose_param(reset_pose),
                          return_states=return_states, heads=heads_for(outputs))
    frames, resets, dups = view_schedule(t, reset_every)
    # Pad frames and views to buckets: one compiled program serves every length of a bucket.
    n_views, t_pad = len(frames), bucket_size(t)
    v_pad = bucket_size(n_views)
    kept = _pad_axis(np.flatnonzero(~dups).astype(np.int32), t_pad)
    if batched:
        valid = frames[None, :] < lengths[:, None]
        keep_t = np.arange(t_pad)[None, :] < lengths[:, None]
    else:
        valid = np.ones(frames.shape, bool)
        keep_t = np.arange(t_pad) < t
    valid = _pad_axis(valid, v_pad, axis=-1)
    frames, resets = _pad_axis(frames, v_pad), _pad_axis(resets, v_pad)
    imgs = _pad_axis(imgs, t_pad, axis=-4)
    fn = _compiled(cfg, options, sweep, batched, pose_chaining, outputs)
    pred = jax.device_get(fn(model.params, gate, imgs, frames, resets, valid, kept, keep_t))
    time_axis = int(batched) + int(sweep)
    index = (slice(None),) * time_axis + (slice(0, t),)
    return Predictions({k: v[index] for k, v in pred.items()})
