"""The one recurrence program: :func:`forward` (a pure function of jnp arrays), the chunk program that
``reconstruct`` and the ``Reconstructor`` run, pose chaining across resets, and :func:`query` (virtual cameras).

Everything here traces under ``jit``, ``vmap`` and ``grad``. A sequence is laid out as views by
:func:`schedule` (frames, resets, revisit passes), gathered into :class:`~ttsa3r_jax.core.recurrent.ViewInputs` and
scanned (:func:`~ttsa3r_jax.core.recurrent.scan_views`); :func:`run_views` adds the world poses and the derived
outputs. The carry between calls is a :class:`StreamState`: the recurrent carry and the pose chain.
"""

from __future__ import annotations

import dataclasses

import flax
import jax
import jax.numpy as jnp
import numpy as np

from .. import geometry
from ..model.config import ModelConfig
from . import gates as gates_lib
from .checks import Views
from .predictions import add_camera_geometry
from .recurrent import (
    RecurrentState,
    StepOptions,
    ViewInputs,
    broadcast_carry,
    encode_ray_map,
    initial_carry,
    scan_views,
    step,
)
from .spec import PoseChaining, RunSpec
from .stacking import Stacking, over_axis, resolve_stacking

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


def chain_poses(chain: PoseChain, local, resets, valid, pose_chaining: PoseChaining):
    """World poses of one sequence's ``local (V, 4, 4)`` views (``resets (V,)``, ``valid (V,)``: padding views,
    last, are False) and the chain after its last valid view (unchanged when none is valid):
    :func:`geometry.chain_reset_poses` / :func:`geometry.chain_reset_poses_ttt3r_demo` over the sequence so far.
    The one place where poses are chained."""
    eye = jnp.eye(4, dtype=local.dtype)
    local = jnp.where(valid[:, None, None], local, eye)
    n_views = jnp.sum(valid.astype(jnp.int32))
    last = jnp.maximum(n_views - 1, 0)
    resets = resets & valid
    if pose_chaining is PoseChaining.ANCHORED:
        # the previous view leads the sequence, so a reset after it anchors this chunk's first view to it
        seq = jnp.concatenate([chain.last_local[None], local], axis=0)
        flags = jnp.concatenate([chain.new_chunk[None], resets], axis=0)
        world = geometry.matmul(chain.anchor, geometry.chain_reset_poses(seq, flags)[1:])
        anchor = geometry.matmul(world[last], geometry.invert_rigid(local[last]))
    else:
        # an identity view appended after the chunk reads off the product of its reset views' poses
        seq = jnp.concatenate([local, eye[None]], axis=0)
        flags = jnp.concatenate([resets, jnp.zeros((1,), bool)], axis=0)
        chained = geometry.chain_reset_poses_ttt3r_demo(seq, flags)
        world = geometry.matmul(chain.anchor, chained[:-1])
        anchor = geometry.matmul(chain.anchor, chained[-1])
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


def schedule(num_frames: int, spec: RunSpec, start: int = 0) -> Schedule:
    """The views of ``num_frames`` frames as ``spec`` lays them out: shown ``spec.revisit`` times (the official
    demo's and eval's ``--revisit``; ``spec.freeze``: the passes after the first do not write), with resets.

    A frame after which the state resets (every frame whose index + 1, counted over all passes from ``start``, is
    a multiple of ``spec.reset_every``, the last frame included, and the frame indices of ``spec.resets`` in every
    pass) is followed by a reset and by a duplicate view of itself, exactly as TTT3R's
    ``prepare_input(reset_interval=N)`` lays the views out. ``start`` offsets the frame numbering (a chunk of a
    longer stream, whose ``spec.resets`` are then chunk-local)."""
    every, listed = spec.reset_every, set(spec.resets)
    frame, reset_after, duplicate, write, kept = [], [], [], [], []
    for p in range(spec.revisit):
        offset = start + p * num_frames
        for t in range(num_frames):
            is_reset = (bool(every) and (offset + t + 1) % every == 0) or t in listed
            if p == spec.revisit - 1:
                kept.append(len(frame))
            frame.append(t)
            reset_after.append(is_reset)
            duplicate.append(False)
            write.append(not (spec.freeze and p > 0))
            if is_reset:
                frame.append(t)
                reset_after.append(False)
                duplicate.append(True)
                write.append(not (spec.freeze and p > 0))
    return Schedule(
        frame=np.array(frame, np.int32),
        reset_after=np.array(reset_after, bool),
        duplicate=np.array(duplicate, bool),
        pass_write=np.array(write, bool),
        kept=np.array(kept, np.int32),
    )


def gather_views(xp, sched: Schedule, views: Views) -> ViewInputs:
    """Per-view inputs of ``sched`` from a sequence's :class:`~ttsa3r_jax.core.checks.Views` with a video axis
    (``images (B, T, H, W, 3)``; ``xp``: ``numpy`` on the host, ``jax.numpy`` in a trace). The view axis comes
    first: ``image (V, B, ...)``, ``valid (V, B)`` (a view past a video's length is not valid)."""
    idx = sched.frame
    t = views.images.shape[1]
    same = len(idx) == t and bool(np.all(idx == np.arange(t)))  # every frame once, in order: no copy
    take = (lambda x: x) if same else (lambda x: xp.take(x, idx, axis=1))
    move = lambda x: xp.moveaxis(x, 1, 0)
    image = move(take(views.images))
    rays = None if views.ray_maps is None else move(take(views.ray_maps))
    write = xp.take(xp.asarray(views.write_mask, bool), idx) & sched.pass_write
    valid = sched.frame[:, None] < np.asarray(views.lengths)[None, :]
    return ViewInputs(
        image=image,
        ray_map=rays,
        has_image=xp.take(xp.asarray(views.image_mask, bool), idx),
        has_ray=xp.take(xp.asarray(views.ray_mask, bool), idx),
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
    pose_chaining: PoseChaining,
    stacking: Stacking,
    outputs: tuple[str, ...] | None = None,
):
    """Scan ``views`` from ``state``, chain the poses into the world frame and add the derived outputs (depth,
    focal, intrinsics). Axes are always ``(V, B, K, ...)`` (``gate`` with a leading K axis, ``state`` with
    ``(B, K)``). Returns ``(state, outputs)`` for every view (duplicates and padding included; padding is zero).
    ``outputs``: the names to return (None: all)."""
    carry, raw = scan_views(params, cfg, gate, state.carry, views, options, stacking)
    n_k = gate.tau.shape[0]
    local = geometry.pose_encoding_to_c2w(raw["camera_pose"])  # (V, B, K, 4, 4)
    local = jnp.moveaxis(local, 0, 2)  # (B, K, V, 4, 4)
    valid = jnp.broadcast_to(views.valid[..., None], views.valid.shape + (n_k,))
    valid = jnp.moveaxis(valid, 0, 2)  # (B, K, V)

    def chain(ch, loc, ok):
        return chain_poses(ch, loc, views.reset_after, ok, pose_chaining)

    per_setting = over_axis(chain, n_k, Stacking.VMAP, (0, 0, 0))
    world, chained = over_axis(per_setting, valid.shape[0], Stacking.VMAP, (0, 0, 0))(state.chain, local, valid)
    raw["cam_to_world"] = jnp.moveaxis(world, 2, 0)
    # the derived outputs of each video and setting in its own shape (V, ...): the (iterative) Weiszfeld focal then
    # rounds as a single run's does, whatever is stacked around it
    per_setting = over_axis(add_camera_geometry, n_k, stacking, (0,))
    stacked = {k: jnp.moveaxis(v, 0, 2) for k, v in raw.items()}  # (B, K, V, ...)
    out = over_axis(per_setting, valid.shape[0], stacking, (0,))(stacked)
    out = {k: jnp.moveaxis(v, 2, 0) for k, v in out.items()}
    if outputs is not None:
        out = {k: out[k] for k in outputs + (("pose_quat_norm",) if options.pose_quat_norm else ())}
    return StreamState(carry=carry, chain=chained), out


def _sequence(
    params,
    cfg: ModelConfig,
    images,
    spec: RunSpec,
    ray_maps,
    image_mask,
    ray_mask,
    write_mask,
    tau,
    initial_state,
    train_signals: bool,
):
    """:func:`forward` with the trainer's extra signal (the pose head's quaternion norm)."""
    t = images.shape[0]
    sched = schedule(t, spec)
    gate = spec.stacked_gate()
    if tau is not None:  # data: may be traced
        gate = gate.replace(tau=jnp.broadcast_to(jnp.asarray(tau, jnp.float32), jnp.shape(gate.tau)))
    options = spec.step_options(train_signals=train_signals)
    ones = np.ones(t, bool)
    views = Views(
        images=jnp.asarray(images)[None],
        ray_maps=None if ray_maps is None else jnp.asarray(ray_maps)[None],
        image_mask=ones if image_mask is None else image_mask,
        ray_mask=(ones if ray_maps is not None else ~ones) if ray_mask is None else ray_mask,
        write_mask=ones if write_mask is None else write_mask,
        lengths=np.array([t]),
    )
    inputs = gather_views(jnp, sched, views)
    inputs = inputs.replace(valid=jnp.asarray(inputs.valid), reset_after=jnp.asarray(inputs.reset_after))
    n_k = gate.tau.shape[0]
    if initial_state is None:
        state = start_state(params, cfg, tuple(images.shape[1:3]), (1, n_k))
    else:
        lead = (1,) if spec.sweep else (1, 1)
        state = jax.tree_util.tree_map(lambda x: jnp.reshape(x, lead + jnp.shape(x)), initial_state)
    stacking = resolve_stacking(spec.stacking)
    state, out = run_views(params, cfg, gate, state, inputs, options, spec.pose_chaining, stacking, spec.outputs)
    drop = 1 if spec.sweep else 2  # the video axis (and the setting axis of a single run)
    state = jax.tree_util.tree_map(lambda x: jnp.reshape(x, x.shape[drop:]), state)
    out = {k: v[:, 0] if spec.sweep else v[:, 0, 0] for k, v in out.items()}  # (V, [K], ...)
    if len(sched.kept) != sched.num_views:  # duplicates after resets, earlier revisit passes
        out = {k: jnp.take(v, sched.kept, axis=0) for k, v in out.items()}
    if spec.sweep:
        out = {k: jnp.moveaxis(v, 0, 1) for k, v in out.items()}  # (K, T, ...)
    return state, out


def forward(
    params,
    cfg: ModelConfig,
    images,
    spec: RunSpec | None = None,
    *,
    ray_maps=None,
    image_mask=None,
    ray_mask=None,
    write_mask=None,
    tau=None,
    initial_state: StreamState | None = None,
):
    """Reconstruct one video: ``images (T, H, W, 3)`` in [-1, 1] -> ``(final_state, outputs)``, as ``spec``
    (:class:`~ttsa3r_jax.core.spec.RunSpec`; default: ``RunSpec()``, TTSA3R) says.

    A pure function of jnp arrays (no host transfer, no checks beyond shapes): use it under ``jit`` (with
    ``functools.partial`` for ``cfg`` and ``spec``, which are static), ``vmap`` (e.g. over ``tau``, which is data
    here and may be traced; it replaces the spec's) and ``grad``. ``outputs`` is a dict with the names of
    :class:`~ttsa3r_jax.Predictions`, each with a leading axis of T views (the last revisit pass, duplicates after
    resets dropped; a sweep spec adds a leading K axis). ``final_state`` is a :class:`StreamState` (for
    :func:`~ttsa3r_jax.query` or a following call's ``initial_state``).

    Views (CUT3R's view model): ``ray_maps (T, H, W, 6)`` (:func:`ttsa3r_jax.ray_map`) used where ``ray_mask
    (T,)`` holds (default: every view when ``ray_maps`` is given); ``image_mask (T,)`` (default all True; where
    False the image is ignored and may be NaN); ``write_mask (T,)`` (default True; False: the view is decoded
    from the state and writes neither state nor memory, official ``update=False``; a view without an image never
    writes).
    """
    spec = RunSpec() if spec is None else spec
    return _sequence(params, cfg, images, spec, ray_maps, image_mask, ray_mask, write_mask, tau, initial_state, False)


def train_forward(params, cfg: ModelConfig, images, spec: RunSpec):
    """The trainer's :func:`forward`: also returns ``pose_quat_norm (T,)``, the pose head's quaternion norm before
    normalisation (a training signal only)."""
    return _sequence(params, cfg, images, spec, None, None, None, None, None, None, True)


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
    out["cam_to_world"] = geometry.matmul(state.chain.anchor, local)
    out = add_camera_geometry(out)
    return {k: out[k] for k in QUERY_OUTPUTS if k in out}
