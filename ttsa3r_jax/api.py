"""Public entry points: ``reconstruct`` and ``reconstruct_sweep`` (one jitted scan over a video or a batch).

Loading lives in :mod:`ttsa3r_jax.loading`, argument checks in :mod:`ttsa3r_jax.validation`, output names and
derived outputs in :mod:`ttsa3r_jax.predictions`; their public names are re-exported here.
"""

from __future__ import annotations

import functools
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from . import gates as gates_lib
from .errors import UserError
from .loading import Model, load_model, with_dtype  # noqa: F401  (re-exported)
from .memory import trim_after_compile
from .model import layers
from .model.config import ModelConfig
from .predictions import OUTPUTS, STATE_OUTPUTS, Predictions, add_camera_geometry, derive, heads_for  # noqa: F401
from .recurrent import StepOptions, bucket_size, scan_views, view_schedule
from .validation import (POSE_CHAININGS, check_image_values, check_images, check_outputs,  # noqa: F401
                         check_pose_chaining, check_reset_every, check_stacking, pad_axis, reset_pose_param)


@functools.lru_cache(maxsize=32)
def _compiled(cfg: ModelConfig, options: StepOptions, sweep: bool, batched: bool, pose_chaining: str = "anchored",
              outputs: Optional[tuple[str, ...]] = None, stacking: str = "vmap", trace_settings: tuple = ()):
    """One jitted program: scan, axis layout, derived outputs, batch masking, selection of ``outputs``
    (``trace_settings``: :func:`ttsa3r_jax.model.layers.trace_settings`, only a cache key).

    Arguments ``(params, gate, images, frames, resets, valid, kept, keep_t)``: images padded to a bucket of frames,
    view arrays padded to a bucket of views (padding invalid), ``kept`` the kept view of each frame (padded),
    ``keep_t`` ``([B], T)`` which frames are real. Output axes ``([K], [B], T, ...)``.
    """
    def run(params, gate, images, frames, resets, valid, kept, keep_t):
        raw = scan_views(params, cfg, gate, images, frames, resets, valid, options, sweep, batched=batched,
                         stacking=stacking)[1]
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


def reconstruct(model: Model, images, update: str = "cut3r", *, tau: float = gates_lib.DEFAULT_TAU,
                fusion: str = "mul", abs_after_mean: bool = True, reset_every: Optional[int] = None,
                reset_pose: Optional[str] = None, pose_chaining: str = "anchored",
                lengths: Optional[Sequence[int]] = None, return_states: bool = False,
                outputs: Optional[Sequence[str]] = None, mesh=None, stacking: Optional[str] = None,
                mesh_program: str = "per_device") -> Predictions:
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
    ``mesh``: a ``jax.sharding.Mesh`` (``ttsa3r_jax.sharding.make_mesh()``) to split a batch over its devices
    (:mod:`ttsa3r_jax.sharding`). ``mesh_program``: ``"per_device"`` (default: each device runs the one-device
    program on its share, so the result equals one device's bit for bit; compiled once per device) or ``"spmd"``
    (one ``shard_map`` program compiled once; float32 roundings differ from one device's, ~2e-6 on CPU).
    ``stacking``: how the videos of a batch share the program: ``"map"`` (one after the other: each video's result
    equals its own single run bit for bit, whatever the batch size or the device count) or ``"vmap"`` (batched
    arithmetic: equal up to float32 summation order); None: ``"map"`` on CPU, ``"vmap"`` on accelerators
    (:func:`ttsa3r_jax.validation.default_stacking`).
    """
    gate = gates_lib.gate_config(update, tau=tau, fusion=fusion, abs_after_mean=abs_after_mean)
    return _run(model, images, gate, reset_every, reset_pose, pose_chaining, lengths, return_states,
                sweep=False, outputs=outputs, mesh=mesh, stacking=stacking, mesh_program=mesh_program)


def reconstruct_sweep(model: Model, images, update="ttsa3r", *, tau=gates_lib.DEFAULT_TAU, fusion="mul",
                      abs_after_mean=True, reset_every: Optional[int] = None, reset_pose: Optional[str] = None,
                      pose_chaining: str = "anchored", lengths: Optional[Sequence[int]] = None,
                      return_states: bool = False, outputs: Optional[Sequence[str]] = None,
                      mesh=None, stacking: Optional[str] = None, mesh_program: str = "per_device") -> Predictions:
    """Run K gate settings in one program: any of ``update``, ``tau``, ``fusion``, ``abs_after_mean`` may be a list
    (lists broadcast). The encoder runs once per frame for all settings; only the recurrence runs per setting,
    as ``stacking`` says (see :func:`reconstruct`; on CPU by default one setting after the other, so each slice
    equals the single run with that setting bit for bit). Arrays gain a leading K axis."""
    gate, _ = gates_lib.stack_gate_configs(update=update, tau=tau, fusion=fusion, abs_after_mean=abs_after_mean)
    return _run(model, images, gate, reset_every, reset_pose, pose_chaining, lengths, return_states,
                sweep=True, outputs=outputs, mesh=mesh, stacking=stacking, mesh_program=mesh_program)


def _run(model, images, gate, reset_every, reset_pose, pose_chaining, lengths, return_states, sweep,
         outputs=None, mesh=None, stacking=None, mesh_program="per_device"):
    if not isinstance(model, Model):
        raise TypeError(f"model must be a ttsa3r_jax.Model (from load_model), got {type(model).__name__}")
    check_pose_chaining(pose_chaining)
    cfg = model.cfg
    batched = lengths is not None
    imgs = check_images(images, cfg.patch_size, batched)
    reset_every = check_reset_every(reset_every)
    outputs = check_outputs(outputs, return_states)
    stacking = check_stacking(stacking)
    t = imgs.shape[-4]
    if batched:
        lengths = np.asarray(lengths)
        if lengths.ndim != 1 or lengths.shape[0] != imgs.shape[0]:
            raise UserError(f"lengths must list one length per video ({imgs.shape[0]}), got {lengths.tolist()}")
        if (lengths < 1).any() or (lengths > t).any():
            raise UserError(f"every length must be in [1, {t}] (frames in the batch), got {lengths.tolist()}")
    if mesh is not None:  # batch padded to a multiple of the mesh's devices (ttsa3r_jax.sharding)
        from . import sharding
        sharding.check_mesh_program(mesh_program)
        imgs, lengths, n_videos = sharding.pad_batch(mesh, imgs, lengths)
    options = StepOptions(pose_param_after_reset=reset_pose_param(reset_pose),
                          return_states=return_states, heads=heads_for(outputs))
    frames, resets, dups = view_schedule(t, reset_every)
    # Pad frames and views to buckets: one compiled program serves every length of a bucket.
    n_views, t_pad = len(frames), bucket_size(t)
    v_pad = bucket_size(n_views)
    kept = pad_axis(np.flatnonzero(~dups).astype(np.int32), t_pad)
    if batched:
        valid = frames[None, :] < lengths[:, None]
        keep_t = np.arange(t_pad)[None, :] < lengths[:, None]
    else:
        valid = np.ones(frames.shape, bool)
        keep_t = np.arange(t_pad) < t
    valid = pad_axis(valid, v_pad, axis=-1)
    frames, resets = pad_axis(frames, v_pad), pad_axis(resets, v_pad)
    imgs = pad_axis(imgs, t_pad, axis=-4)
    # a single run has nothing to stack: one program whatever ``stacking`` says
    fn = _compiled(cfg, options, sweep, batched, pose_chaining, outputs, stacking if (sweep or batched) else "vmap",
                   layers.trace_settings())
    args = (model.params, gate, imgs, frames, resets, valid, kept, keep_t)
    with trim_after_compile():
        pred = fn(*args) if mesh is None else sharding.call(mesh, fn, sweep, *args, program=mesh_program)
        pred = jax.device_get(pred)
    if mesh is not None:
        pred = sharding.unpad_batch(pred, n_videos, sweep)
    time_axis = int(batched) + int(sweep)
    index = (slice(None),) * time_axis + (slice(0, t),)
    return Predictions({k: v[index] for k, v in pred.items()})
