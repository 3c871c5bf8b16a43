"""The one recurrence program: :func:`forward` (a pure function of jnp arrays), the chunk program that
``reconstruct`` and the ``Reconstructor`` run, pose chaining across resets, and :func:`query` (virtual cameras).

Everything here traces under ``jit``, ``vmap`` and ``grad``. A sequence is laid out as views by
:func:`schedule` (frames, resets, revisit passes), gathered into :class:`~ttsa3r_jax.core.recurrent.ViewInputs` and
scanned (:func:`~ttsa3r_jax.core.recurrent.scan_views`); :func:`run_views` adds the world poses and the derived
outputs. The carry between calls is a :class:`StreamState`: the recurrent carry and the pose chain.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import flax
import jax
import jax.numpy as jnp
import numpy as np

from .. import geometry
from ..errors import UserError
from ..model.config import ModelConfig
from . import gates as gates_lib
from .checks import reset_pose_param
from .predictions import add_camera_geometry, heads_for
from .recurrent import (
    GATE_OUTPUTS,
    RecurrentState,
    StepOptions,
    ViewInputs,
    broadcast_carry,
    encode_ray_map,
    initial_carry,
    scan_views,
    step,
    view_schedule,
)

# ---------------------------------------------------------------------------------------------------------------
# pose chaining


@flax.struct.dataclass
class PoseChain:
    """Where chunk-local poses sit in the world frame (the pose part of the carry).

    ``anchor (4, 4)``: world <- current chunk (anchored chaining) or the product of earlier reset views' poses
    (TTT3R demo chaining); ``last_local (4, 4)``: chunk-local pose of the last decoded view; ``new_chunk ()``: the
    state was reset after the last decoded view.
    """

    anchor: jax.Array
    last_local: jax.Array
    new_chunk: jax.Array

    @classmethod
    def start(cls) -> PoseChain:
        eye = jnp.eye(4, dtype=jnp.float32)
        return cls(anchor=eye, last_local=eye, new_chunk=jnp.zeros((), jnp.bool_))


@flax.struct.dataclass
class StreamState:
    """Everything a sequence carries from one view to the next: the recurrent carry and the pose chain (leading
    axes ``([B], [K])`` when batched or swept). ``reconstruct(..., return_final_state=True)`` returns it as
    ``pred.final_state``; :func:`query` reads it; the ``Reconstructor`` saves and restores it."""

    carry: RecurrentState
    chain: PoseChain


def start_state(params, cfg: ModelConfig, hw: tuple[int, int], lead: tuple = ()) -> StreamState:
    """The state before the first view, for frames of size ``hw`` (broadcast to leading axes ``lead``)."""
    n_tokens = (hw[0] // cfg.patch_size) * (hw[1] // cfg.patch_size)
    carry = broadcast_carry(initial_carry(params, cfg, n_tokens), lead)
    chain = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, lead + x.shape), PoseChain.start())
    return StreamState(carry=carry, chain=chain)


def chain_poses(chain: PoseChain, local, resets, valid, pose_chaining: str):
    """World poses of one sequence's ``local (V, 4, 4)`` views (``resets (V,)``, ``valid (V,)``: padding views,
    last, are False) and the chain after its last valid view (unchanged when none is valid):
    :func:`geometry.chain_reset_poses` / :func:`geometry.chain_reset_poses_ttt3r_demo` over the sequence so far.
    The one place where poses are chained."""
    eye = jnp.eye(4, dtype=local.dtype)
    local = jnp.where(valid[:, None, None], local, eye)
    n_views = jnp.sum(valid.astype(jnp.int32))
    last = jnp.maximum(n_views - 1, 0)
    resets = resets & valid
    if pose_chaining == "anchored":
        # the previous view leads the sequence, so a reset after it anchors this chunk's first view to it
        seq = jnp.concatenate([chain.last_local[None], local], axis=0)
        flags = jnp.concatenate([chain.new_chunk[None], resets], axis=0)
        world = geometry._matmul(chain.anchor, geometry.chain_reset_poses(seq, flags)[1:])
        anchor = geometry._matmul(world[last], geometry.invert_rigid(local[last]))
    else:
        # an identity view appended after the chunk reads off the product of its reset views' poses
        seq = jnp.concatenate([local, eye[None]], axis=0)
        flags = jnp.concatenate([resets, jnp.zeros((1,), bool)], axis=0)
        chained = geometry.chain_reset_poses_ttt3r_demo(seq, flags)
        world = geometry._matmul(chain.anchor, chained[:-1])
        anchor = geometry._matmul(chain.anchor, chained[-1])
    new = PoseChain(anchor=anchor, last_local=local[last], new_chunk=resets[last])
    any_valid = n_views > 0
    return world, jax.tree_util.tree_map(lambda n, o: jnp.where(any_valid, n, o), new, chain)


# ---------------------------------------------------------------------------------------------------------------
# the views of a sequence


@dataclasses.dataclass(frozen=True)
class Schedule:
    """A sequence laid out as views (numpy, static): ``frame (V,)`` the frame each view shows, ``reset_after (V,)``,
    ``duplicate (V,)`` (the re-decoded view after a reset, outputs dropped), ``pass_write (V,)`` (False for the
    revisit passes that ``freeze`` makes read-only) and ``kept (T,)`` the views whose outputs are returned
    (the last pass, duplicates dropped)."""

    frame: np.ndarray
    reset_after: np.ndarray
    duplicate: np.ndarray
    pass_write: np.ndarray
    kept: np.ndarray

    @property
    def num_views(self) -> int:
        return len(self.frame)


def check_revisit(revisit) -> int:
    if isinstance(revisit, bool) or not isinstance(revisit, (int, np.integer)) or revisit < 1:
        raise UserError(f"revisit must be an integer >= 1, got {revisit!r}")
    return int(revisit)


def check_resets(resets, num_frames: int | None = None) -> tuple[int, ...]:
    """``resets``: frame indices after which state and memory reset (None or empty: none)."""
    if resets is None:
        return ()
    if isinstance(resets, str):
        resets = [r for r in resets.split(",") if r.strip()]
    try:
        out = sorted({int(r) for r in resets})
    except (TypeError, ValueError):
        raise UserError(f"resets must be frame indices (integers), got {resets!r}") from None
    if any(r < 0 for r in out) or (num_frames is not None and any(r >= num_frames for r in out)):
        raise UserError(
            f"reset frame indices must lie in [0, {num_frames}), got {out}"
            if num_frames is not None
            else f"reset frame indices must be >= 0, got {out}"
        )
    return tuple(out)


def schedule(
    num_frames: int,
    reset_every: int | None = None,
    resets: Sequence[int] = (),
    revisit: int = 1,
    freeze: bool = False,
    start: int = 0,
) -> Schedule:
    """The views of ``num_frames`` frames shown ``revisit`` times (the official demo's and eval's ``--revisit``;
    ``freeze``: the passes after the first do not write). ``reset_every`` counts views of all passes from
    ``start``; ``resets`` are frame indices (applied in every pass)."""
    revisit = check_revisit(revisit)
    parts, write = [], []
    for p in range(revisit):
        frames, flags, dups = view_schedule(
            num_frames, reset_every, start=start + p * num_frames, resets=[r + start + p * num_frames for r in resets]
        )
        parts.append((frames, flags, dups))
        write.append(np.full(frames.shape, not (freeze and p > 0)))
    frame = np.concatenate([f for f, _, _ in parts])
    reset_after = np.concatenate([r for _, r, _ in parts])
    duplicate = np.concatenate([d for _, _, d in parts])
    offset = sum(len(f) for f, _, _ in parts[:-1])
    kept = (offset + np.flatnonzero(~parts[-1][2])).astype(np.int32)
    return Schedule(
        frame=frame.astype(np.int32),
        reset_after=reset_after,
        duplicate=duplicate,
        pass_write=np.concatenate(write),
        kept=kept,
    )


def gather_views(
    xp, sched: Schedule, images, ray_maps=None, image_mask=None, ray_mask=None, write_mask=None, frame_axis: int = 0
) -> ViewInputs:
    """Per-view inputs of ``sched`` from per-frame arrays (``xp``: ``numpy`` on the host, ``jax.numpy`` in a
    trace). ``images (T, H, W, 3)`` (``(B, T, ...)`` with ``frame_axis=1``); masks ``(T,)``, default all True.
    The view axis comes first. ``valid`` is left all True."""
    idx = sched.frame
    t = images.shape[frame_axis]
    ones = np.ones(t, bool)
    image_mask = ones if image_mask is None else image_mask
    write_mask = ones if write_mask is None else write_mask
    ray_mask = (ones if ray_maps is not None else ~ones) if ray_mask is None else ray_mask
    move = (lambda x: xp.moveaxis(x, frame_axis, 0)) if frame_axis else (lambda x: x)
    same = len(idx) == t and bool(np.all(idx == np.arange(t)))  # every frame once, in order: no copy
    take = (lambda x: x) if same else (lambda x: xp.take(x, idx, axis=frame_axis))
    image = move(take(images))
    rays = None if ray_maps is None else move(take(ray_maps))
    has_image = xp.take(xp.asarray(image_mask, bool), idx)
    has_ray = xp.take(xp.asarray(ray_mask, bool), idx)
    write = xp.take(xp.asarray(write_mask, bool), idx) & sched.pass_write
    valid = np.ones((len(idx),) + tuple(images.shape[:frame_axis]), bool)
    return ViewInputs(
        image=image,
        ray_map=rays,
        has_image=has_image,
        has_ray=has_ray,
        write=write,
        reset_after=sched.reset_after,
        valid=valid,
    )


# ---------------------------------------------------------------------------------------------------------------
# the program


def run_views(
    params,
    cfg: ModelConfig,
    gate: gates_lib.GateConfig,
    state: StreamState,
    views: ViewInputs,
    options: StepOptions,
    pose_chaining: str = "anchored",
    sweep: bool = False,
    batched: bool = False,
    stacking: str = "vmap",
    outputs: tuple[str, ...] | None = None,
):
    """Scan ``views`` from ``state``, chain the poses into the world frame and add the derived outputs (depth,
    focal, intrinsics). Returns ``(state, outputs)``, outputs with axes ``(V, [B], [K], ...)`` for every view
    (duplicates and padding included; padding is zero). ``outputs``: the names to return (None: all)."""
    carry, raw = scan_views(
        params, cfg, gate, state.carry, views, options, sweep=sweep, batched=batched, stacking=stacking
    )
    lead = int(batched) + int(sweep)
    local = geometry.pose_encoding_to_c2w(raw["camera_pose"])  # (V, [B], [K], 4, 4)
    local = jnp.moveaxis(local, 0, lead)
    valid = views.valid  # (V, [B])
    if sweep:
        valid = jnp.broadcast_to(valid[..., None], valid.shape + (gate.tau.shape[0],))
    valid = jnp.moveaxis(valid, 0, lead)
    fn = lambda ch, loc, ok: chain_poses(ch, loc, views.reset_after, ok, pose_chaining)
    for _ in range(lead):
        fn = jax.vmap(fn)
    world, chain = fn(state.chain, local, valid)
    raw["cam_to_world"] = jnp.moveaxis(world, lead, 0)
    out = add_camera_geometry(raw)
    if outputs is not None:
        out = {k: out[k] for k in outputs + (("pose_quat_norm",) if options.pose_quat_norm else ())}
    return StreamState(carry=carry, chain=chain), out


def make_gate(update, tau=gates_lib.DEFAULT_TAU, fusion: str = "mul", abs_after_mean=True) -> gates_lib.GateConfig:
    """A :class:`~ttsa3r_jax.core.gates.GateConfig` from names and values that may be traced (``tau`` and
    ``abs_after_mean`` under ``vmap`` / ``grad``); an existing GateConfig passes through."""
    if isinstance(update, gates_lib.GateConfig):
        return update
    if (
        not isinstance(tau, jax.core.Tracer)
        and not isinstance(abs_after_mean, jax.core.Tracer)
        and np.ndim(tau) == 0
        and np.ndim(abs_after_mean) == 0
        and not isinstance(tau, jax.Array)
    ):
        return gates_lib.gate_config(update, tau=float(tau), fusion=fusion, abs_after_mean=bool(abs_after_mean))
    base = gates_lib.gate_config(update, fusion=fusion)
    return base.replace(tau=jnp.asarray(tau, jnp.float32), abs_after_mean=jnp.asarray(abs_after_mean, jnp.bool_))


def step_options(
    update,
    outputs: Sequence[str] | None,
    return_states: bool = False,
    reset_pose=None,
    read_only: str = "freeze",
    rays: bool = False,
    pose_quat_norm: bool = False,
) -> StepOptions:
    """The step's static options for a run of ``update`` (a rule name, or a GateConfig / sweep: None) asking for
    ``outputs`` (None: all)."""
    gate_outputs = outputs is None or any(o in GATE_OUTPUTS for o in outputs)
    return StepOptions(
        pose_param_after_reset=reset_pose_param(reset_pose),
        return_states=return_states,
        heads=heads_for(outputs),
        read_only=read_only,
        rays=rays,
        static_rule=update if isinstance(update, str) else None,
        gate_outputs=gate_outputs,
        pose_quat_norm=pose_quat_norm,
    )


def forward(
    params,
    cfg: ModelConfig,
    images,
    *,
    update="cut3r",
    tau=gates_lib.DEFAULT_TAU,
    fusion: str = "mul",
    abs_after_mean=True,
    reset_every: int | None = None,
    resets: Sequence[int] = (),
    reset_pose: str | None = None,
    pose_chaining: str = "anchored",
    ray_maps=None,
    image_mask=None,
    ray_mask=None,
    write_mask=None,
    read_only: str = "freeze",
    revisit: int = 1,
    freeze: bool = False,
    outputs: Sequence[str] | None = None,
    return_states: bool = False,
    initial_state: StreamState | None = None,
    pose_quat_norm: bool = False,
):
    """Reconstruct one video: ``images (T, H, W, 3)`` in [-1, 1] -> ``(final_state, outputs)``.

    A pure function of jnp arrays (no host transfer, no checks beyond shapes): use it under ``jit`` (with
    ``functools.partial`` for ``cfg`` and the static keywords), ``vmap`` (e.g. over ``tau``, which may be traced)
    and ``grad``. ``outputs`` is a dict with the names of :class:`~ttsa3r_jax.Predictions`, each with a leading
    axis of T views (the last revisit pass, duplicates after resets dropped). ``final_state`` is a
    :class:`StreamState` (for :func:`query` or a following call's ``initial_state``).

    Views (CUT3R's view model): ``ray_maps (T, H, W, 6)`` (:func:`ttsa3r_jax.ray_map`) used where ``ray_mask
    (T,)`` holds (default: every view when ``ray_maps`` is given); ``image_mask (T,)`` (default all True; where
    False the image is ignored and may be NaN); ``write_mask (T,)`` (default True; False: the view is decoded
    from the state and writes neither state nor memory, official ``update=False``; a view without an image never
    writes); ``read_only``: "freeze" or "official" (:mod:`ttsa3r_jax.core.recurrent`). ``revisit=R``: the frames R
    times, ``freeze``: the later passes do not write. ``resets``: frame indices after which state and memory
    reset, beside ``reset_every``. Other arguments as :func:`ttsa3r_jax.reconstruct`.
    """
    sched = schedule(images.shape[0], reset_every, tuple(resets), revisit, freeze)
    gate = make_gate(update, tau, fusion, abs_after_mean)
    out_names = None if outputs is None else tuple(sorted(set(outputs)))
    options = step_options(
        update if isinstance(tau, (int, float)) else None,
        out_names,
        return_states,
        reset_pose,
        read_only,
        ray_maps is not None,
        pose_quat_norm,
    )
    views = gather_views(jnp, sched, jnp.asarray(images), ray_maps, image_mask, ray_mask, write_mask)
    views = views.replace(valid=jnp.asarray(views.valid), reset_after=jnp.asarray(views.reset_after))
    state = initial_state if initial_state is not None else start_state(params, cfg, tuple(images.shape[1:3]))
    state, out = run_views(params, cfg, gate, state, views, options, pose_chaining, outputs=out_names)
    if len(sched.kept) == sched.num_views:  # no duplicates, one pass: every view is returned (no copy)
        return state, out
    return state, {k: jnp.take(v, sched.kept, axis=0) for k, v in out.items()}


# ---------------------------------------------------------------------------------------------------------------
# virtual cameras


QUERY_OUTPUTS = (
    "pts3d_in_self_view",
    "conf_self",
    "pts3d_in_other_view",
    "conf",
    "rgb",
    "camera_pose",
    "cam_to_world",
    "depth",
    "focal",
    "intrinsics",
)


def query_views(params, cfg: ModelConfig, state: StreamState, ray_maps):
    """Decode ``ray_maps (K, H, W, 6)`` as virtual cameras against ``state`` (one sequence): the official
    ``inference_step`` (ray-map encoder, pose from the memory, decoders, heads), one camera at a time under
    ``vmap``; the state is not changed. Returns outputs with a leading K axis (:data:`QUERY_OUTPUTS`);
    ``cam_to_world`` maps the chunk-local pose through the state's pose chain."""
    hw = tuple(ray_maps.shape[1:3])
    options = StepOptions(pose_param_after_reset=False, static_rule="cut3r", gate_outputs=False)
    gate = gates_lib.gate_config("cut3r")

    # inference_step always reads the pose memory (never the pose_token parameter)
    carry = state.carry.replace(index=jnp.maximum(state.carry.index, 1), first=jnp.zeros((), jnp.bool_))

    def one(rm):
        feat, pos = encode_ray_map(params, cfg, rm)
        _, out = step(params, cfg, gate, carry, feat, pos, hw, options=options, write=False, has_image=False)
        return out

    out = jax.vmap(one)(ray_maps)
    local = geometry.pose_encoding_to_c2w(out["camera_pose"])
    out["cam_to_world"] = geometry._matmul(state.chain.anchor, local)
    out = add_camera_geometry(out)
    return {k: out[k] for k in QUERY_OUTPUTS if k in out}
