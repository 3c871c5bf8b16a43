"""Public entry points: ``reconstruct``, ``reconstruct_sweep`` and ``query``: the checked, jitted
:func:`ttsa3r_jax.core.sequence.run_views` over fixed-size chunks of views, with the host transfer.

Any sequence length runs through the same compiled chunk program (:data:`CHUNK_VIEWS` views; the state is carried
from chunk to chunk and padding views are skipped), so a new length compiles nothing. Loading lives in
:mod:`ttsa3r_jax.loading`, argument checks in :mod:`ttsa3r_jax.core.checks`, output names in
:mod:`ttsa3r_jax.core.predictions`; their public names are re-exported here.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import jax
import numpy as np

from . import sharding as sharding_lib
from .core import gates as gates_lib
from .core.checks import (
    check_outputs,  # noqa: F401
    check_pose_chaining,
    check_reset_every,
    check_stacking,
    check_views,
    pad_axis,
)
from .core.predictions import OUTPUTS, STATE_OUTPUTS, Predictions, add_camera_geometry, heads_for  # noqa: F401
from .core.recurrent import StepOptions, check_read_only
from .core.sequence import (
    QUERY_OUTPUTS,
    Schedule,
    StreamState,
    check_resets,
    check_revisit,
    gather_views,  # noqa: F401
    query_views,
    run_views,
    schedule,
    start_state,
    step_options,
)
from .errors import UserError
from .loading import Model, load_model, with_dtype  # noqa: F401  (re-exported)
from .memory import trim_after_compile
from .model.config import ModelConfig

CHUNK_VIEWS = 8  # views per call of the compiled chunk program (padding skipped: a short chunk costs its views)


@functools.lru_cache(maxsize=32)
def chunk_program(
    cfg: ModelConfig,
    options: StepOptions,
    sweep: bool,
    batched: bool,
    pose_chaining: str = "anchored",
    outputs: tuple[str, ...] | None = None,
    stacking: str = "vmap",
):
    """The jitted chunk ``(params, gate, state, views) -> (state, outputs)`` (:func:`sequence.run_views`); its
    program cache keys on the model config (numerics included), the step's options and the layout."""

    def run(params, gate, state, views):
        return run_views(
            params,
            cfg,
            gate,
            state,
            views,
            options,
            pose_chaining,
            sweep=sweep,
            batched=batched,
            stacking=stacking,
            outputs=outputs,
        )

    return jax.jit(run)


@functools.lru_cache(maxsize=32)
def start_program(cfg: ModelConfig, hw: tuple, lead: tuple = ()):
    """The jitted :func:`~ttsa3r_jax.core.sequence.start_state` for frames of size ``hw`` (eager Flax would trace the
    state's initialisation op by op on every call)."""
    return jax.jit(lambda params: start_state(params, cfg, hw, lead))


def run_schedule(
    model: Model,
    gate,
    sched: Schedule,
    imgs,
    ray_maps,
    image_mask,
    ray_mask,
    write_mask,
    options: StepOptions,
    pose_chaining: str,
    outputs,
    *,
    sweep: bool = False,
    lengths=None,
    stacking: str = "vmap",
    state: StreamState | None = None,
    mesh=None,
    n_sweep: int = 0,
    progress=None,
):
    """Run the views of ``sched`` through the chunk program, carrying ``state`` (None: a new sequence).
    Host arrays in; returns ``(final state, per-view host outputs (V, [B], [K], ...))``. ``progress``: called with
    the number of views done after every chunk."""
    batched = lengths is not None
    cfg = model.cfg
    hw = tuple(imgs.shape[-3:-1])
    lead = ((imgs.shape[0],) if batched else ()) + ((n_sweep,) if sweep else ())
    if state is None:
        state = start_program(cfg, hw, lead)(model.params)
    views = gather_views(np, sched, imgs, ray_maps, image_mask, ray_mask, write_mask, frame_axis=int(batched))
    if batched:
        views = views.replace(valid=sched.frame[:, None] < np.asarray(lengths)[None, :])
    fn = chunk_program(cfg, options, sweep, batched, pose_chaining, outputs, stacking)
    params = model.params
    if mesh is not None:
        params = sharding_lib.replicate(params, mesh)
        gate = jax.device_put(gate, sharding_lib.replicated(mesh))
        state = sharding_lib.place_batch(mesh, state, axis=0)
    n = sched.num_views
    chunks = []
    with trim_after_compile():
        for lo in range(0, n, CHUNK_VIEWS):
            part = jax.tree_util.tree_map(lambda x: pad_axis(np.asarray(x)[lo : lo + CHUNK_VIEWS], CHUNK_VIEWS), views)
            if mesh is not None:
                part = sharding_lib.place_views(mesh, part)
            state, out = fn(params, gate, state, part)
            chunks.append((min(CHUNK_VIEWS, n - lo), jax.device_get(out)))
            if progress is not None:
                progress(min(lo + CHUNK_VIEWS, n))
    out = {k: np.concatenate([o[k][:m] for m, o in chunks], axis=0) for k in chunks[0][1]}
    if batched:  # views past a video's length: zeros
        valid = views.valid
        out = {
            k: np.where(valid.reshape(valid.shape + (1,) * (v.ndim - 2)), v, 0).astype(v.dtype) for k, v in out.items()
        }
    return state, out


def _to_frames(out: dict, kept, lead: int, sweep: bool) -> dict:
    """Per-view outputs ``(V, [B], [K], ...)`` -> the kept views as ``([K], [B], T, ...)``."""
    res = {}
    for k, v in out.items():
        v = np.take(v, kept, axis=0)
        v = np.moveaxis(v, 0, lead)  # ([B], [K], T, ...)
        if sweep and lead == 2:
            v = np.moveaxis(v, 1, 0)  # (K, B, T, ...)
        res[k] = v
    return res


def reconstruct(
    model: Model,
    images,
    update: str = "cut3r",
    *,
    tau: float = gates_lib.DEFAULT_TAU,
    fusion: str = "mul",
    abs_after_mean: bool = True,
    reset_every: int | None = None,
    resets: Sequence[int] | None = None,
    reset_pose: str | None = None,
    pose_chaining: str = "anchored",
    lengths: Sequence[int] | None = None,
    return_states: bool = False,
    outputs: Sequence[str] | None = None,
    mesh=None,
    stacking: str | None = None,
    ray_maps=None,
    image_mask=None,
    ray_mask=None,
    write_mask=None,
    read_only: str = "freeze",
    revisit: int = 1,
    freeze: bool = False,
    return_final_state: bool = False,
) -> Predictions:
    """Reconstruct a video ``(T, H, W, 3)`` (or a batch ``(B, T, H, W, 3)`` with ``lengths``).

    ``update``: cut3r | ttt3r | ttsa3r | taum | scum. ``reset_every=N`` resets state and memory after every N-th
    frame, ``resets`` after the listed frame indices (TTT3R's reset path, poses chained into one world frame).
    ``reset_pose``: what the view after a reset uses as pose token: 'token' (the pose_token parameter, TTT3R) or
    'inquire' (read the reset memory, TTSA3R); default follows the rule's own official code. ``pose_chaining``:
    'anchored' (chunk k starts at the last pose of chunk k-1, its own first pose divided out) or 'ttt3r_demo'
    (TTT3R demo.prepare_output: left-multiplied by the product of earlier reset views' poses).
    ``outputs``: names of the outputs to compute and return (``api.OUTPUTS``; a list or a comma-separated string),
    e.g. ``("depth", "cam_to_world")``; only the head branches they need run. None (default): everything.

    Views (CUT3R's view model, :func:`ttsa3r_jax.forward`): ``ray_maps (T, H, W, 6)``
    (:func:`ttsa3r_jax.ray_map`, ``(B, T, ...)`` in a batch) used where ``ray_mask (T,)`` holds; ``image_mask
    (T,)`` (where False the image may be NaN); ``write_mask (T,)`` (False: decoded from the state, writes
    nothing); ``read_only`` "freeze" (default: such a view leaves the whole carry as it was) or "official" (each
    rule's official code: TTSA3R's still gates the state). ``revisit=R`` / ``freeze``: the official demo's and
    eval's revisit passes; the last pass is returned. ``return_final_state``: the state after the last view as
    ``pred.final_state`` (for :func:`query`).

    Every length runs through one compiled chunk program (``CHUNK_VIEWS`` views, the state carried between
    chunks, padding skipped). Arrays come back as numpy arrays on the host.
    ``mesh``: a ``jax.sharding.Mesh`` (``ttsa3r_jax.sharding.make_mesh()``) to split a batch over its devices
    (:mod:`ttsa3r_jax.sharding`; one jitted program, the batch axis placed with ``NamedSharding``).
    ``stacking``: how the videos of a batch share the program: ``"map"`` (one after the other: each video's result
    equals its own single run bit for bit) or ``"vmap"`` (batched arithmetic: equal up to float32 summation
    order); None: ``"map"`` on CPU, ``"vmap"`` on accelerators and over a mesh.
    """
    gate = gates_lib.gate_config(update, tau=tau, fusion=fusion, abs_after_mean=abs_after_mean)
    return _run(
        model,
        images,
        gate,
        update,
        reset_every,
        resets,
        reset_pose,
        pose_chaining,
        lengths,
        return_states,
        sweep=False,
        outputs=outputs,
        mesh=mesh,
        stacking=stacking,
        ray_maps=ray_maps,
        image_mask=image_mask,
        ray_mask=ray_mask,
        write_mask=write_mask,
        read_only=read_only,
        revisit=revisit,
        freeze=freeze,
        return_final_state=return_final_state,
    )


def reconstruct_sweep(
    model: Model,
    images,
    update="ttsa3r",
    *,
    tau=gates_lib.DEFAULT_TAU,
    fusion="mul",
    abs_after_mean=True,
    reset_every: int | None = None,
    resets=None,
    reset_pose: str | None = None,
    pose_chaining: str = "anchored",
    lengths: Sequence[int] | None = None,
    return_states: bool = False,
    outputs: Sequence[str] | None = None,
    mesh=None,
    stacking: str | None = None,
    ray_maps=None,
    image_mask=None,
    ray_mask=None,
    write_mask=None,
    read_only: str = "freeze",
    revisit: int = 1,
    freeze: bool = False,
    return_final_state: bool = False,
) -> Predictions:
    """Run K gate settings in one program: any of ``update``, ``tau``, ``fusion``, ``abs_after_mean`` may be a list
    (lists broadcast). The encoder runs once per view for all settings; only the recurrence runs per setting,
    as ``stacking`` says (see :func:`reconstruct`; on CPU by default one setting after the other, so each slice
    equals the single run with that setting bit for bit). Arrays gain a leading K axis."""
    gate, k = gates_lib.stack_gate_configs(update=update, tau=tau, fusion=fusion, abs_after_mean=abs_after_mean)
    return _run(
        model,
        images,
        gate,
        None,
        reset_every,
        resets,
        reset_pose,
        pose_chaining,
        lengths,
        return_states,
        sweep=True,
        outputs=outputs,
        mesh=mesh,
        stacking=stacking,
        ray_maps=ray_maps,
        image_mask=image_mask,
        ray_mask=ray_mask,
        write_mask=write_mask,
        read_only=read_only,
        revisit=revisit,
        freeze=freeze,
        return_final_state=return_final_state,
        n_sweep=k,
    )


def _run(
    model,
    images,
    gate,
    update,
    reset_every,
    resets,
    reset_pose,
    pose_chaining,
    lengths,
    return_states,
    sweep,
    outputs=None,
    mesh=None,
    stacking=None,
    ray_maps=None,
    image_mask=None,
    ray_mask=None,
    write_mask=None,
    read_only="freeze",
    revisit=1,
    freeze=False,
    return_final_state=False,
    n_sweep=0,
):
    if not isinstance(model, Model):
        raise TypeError(f"model must be a ttsa3r_jax.Model (from load_model), got {type(model).__name__}")
    check_pose_chaining(pose_chaining)
    check_read_only(read_only)
    revisit = check_revisit(revisit)
    cfg = model.cfg
    batched = lengths is not None
    views_in = check_views(
        images,
        cfg.patch_size,
        batched,
        ray_maps=ray_maps,
        image_mask=image_mask,
        ray_mask=ray_mask,
        write_mask=write_mask,
    )
    imgs = views_in["images"]
    reset_every = check_reset_every(reset_every)
    t = imgs.shape[-4]
    resets = check_resets(resets, t)
    outputs = check_outputs(outputs, return_states)
    stacking = check_stacking(stacking if mesh is None else (stacking or "vmap"))
    if batched:
        lengths = np.asarray(lengths)
        if lengths.ndim != 1 or lengths.shape[0] != imgs.shape[0]:
            raise UserError(f"lengths must list one length per video ({imgs.shape[0]}), got {lengths.tolist()}")
        if (lengths < 1).any() or (lengths > t).any():
            raise UserError(f"every length must be in [1, {t}] (frames in the batch), got {lengths.tolist()}")
    n_videos = imgs.shape[0] if batched else None
    rays = views_in["ray_maps"]
    if mesh is not None:  # batch padded to a multiple of the mesh's devices (ttsa3r_jax.sharding)
        if not batched:
            raise UserError("mesh= splits a batch of videos: pass lengths= (one video: a batch of one)")
        imgs, lengths, rays = sharding_lib.pad_batch(mesh, imgs, lengths, rays)
    # the rule stays traced (GateConfig.rule): one program serves every gate setting
    options = step_options(None, outputs, return_states, reset_pose, read_only, rays is not None)
    sched = schedule(t, reset_every, resets, revisit, freeze)
    # a single run has nothing to stack: one program whatever ``stacking`` says
    state, out = run_schedule(
        model,
        gate,
        sched,
        imgs,
        rays,
        views_in["image_mask"],
        views_in["ray_mask"],
        views_in["write_mask"],
        options,
        pose_chaining,
        outputs,
        sweep=sweep,
        lengths=lengths,
        stacking=stacking if (sweep or batched) else "vmap",
        mesh=mesh,
        n_sweep=n_sweep,
    )
    lead = int(batched) + int(sweep)
    pred = _to_frames(out, sched.kept, lead, sweep)
    if mesh is not None:
        pred = sharding_lib.unpad_batch(pred, n_videos, sweep)
    pred = Predictions(pred)
    if return_final_state:
        pred.final_state = state
    return pred


def query(model: Model, final_state: StreamState, ray_maps, outputs: Sequence[str] | None = None) -> Predictions:
    """Render virtual cameras from a reconstruction's state: ``ray_maps (K, H, W, 6)``
    (:func:`ttsa3r_jax.ray_map`, at the frames' size) -> :class:`Predictions` with a leading K axis
    (``pts3d_in_self_view``, ``conf_self``, ``pts3d_in_other_view``, ``conf``, ``rgb``, ``camera_pose``,
    ``cam_to_world``, ``depth``, ``focal``, ``intrinsics``). The official ``inference_step``: ray-map encoder,
    pose from the memory, decoders, heads; the state is unchanged. ``final_state``: ``pred.final_state`` of
    ``reconstruct(..., return_final_state=True)`` or ``Reconstructor.final_state`` (one sequence)."""
    if not isinstance(model, Model):
        raise TypeError(f"model must be a ttsa3r_jax.Model (from load_model), got {type(model).__name__}")
    if not isinstance(final_state, StreamState):
        raise TypeError(
            "final_state must be the StreamState of reconstruct(..., return_final_state=True) "
            f"(pred.final_state), got {type(final_state).__name__}"
        )
    if final_state.carry.index.ndim != 0:
        raise UserError(
            "query reads the state of one sequence; index a batched or swept state first "
            "(jax.tree_util.tree_map(lambda x: x[i], state))"
        )
    rays = np.asarray(ray_maps, np.float32)
    if rays.ndim != 4 or rays.shape[-1] != 6:
        raise UserError(f"ray_maps must have shape (K, H, W, 6), got {rays.shape}")
    n_tokens = final_state.carry.prev_feat.shape[0]
    p = model.cfg.patch_size
    if rays.shape[1] % p or rays.shape[2] % p or (rays.shape[1] // p) * (rays.shape[2] // p) != n_tokens:
        raise UserError(
            f"ray maps of {rays.shape[1]}x{rays.shape[2]} do not match the state's frame size "
            f"({n_tokens} patches of {p}px)"
        )
    if not np.isfinite(rays).all():
        raise UserError("ray_maps hold non-finite values")
    names = None if outputs is None else check_outputs(outputs, False)
    with trim_after_compile():
        out = jax.device_get(_query_program(model.cfg)(model.params, final_state, rays))
    if names is not None:
        unknown = [n for n in names if n not in out]
        if unknown:
            raise UserError(f"query returns {', '.join(QUERY_OUTPUTS)}; not {', '.join(unknown)}")
        out = {k: out[k] for k in names}
    return Predictions(out)


@functools.lru_cache(maxsize=8)
def _query_program(cfg: ModelConfig):
    return jax.jit(lambda params, state, rays: query_views(params, cfg, state, rays))
