"""Public entry points: ``reconstruct``, ``reconstruct_sweep`` and ``query``: the checked, jitted
:func:`ttsa3r_jax.core.sequence.run_views` over fixed-size chunks of views, with the host transfer.

Any sequence length runs through the same compiled chunk program (:data:`CHUNK_VIEWS` views; the state is carried
from chunk to chunk and padding views are skipped), so a new length compiles nothing. Loading lives in
:mod:`ttsa3r_jax.loading`, argument checks in :mod:`ttsa3r_jax.core.checks`, output names in
:mod:`ttsa3r_jax.core.predictions`; their public names are re-exported here.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence

import jax
import numpy as np

from . import sharding as sharding_lib
from .core.checks import Views, check_views, pad_axis
from .core.predictions import OUTPUTS, STATE_OUTPUTS, Predictions
from .core.recurrent import StepOptions
from .core.sequence import (
    QUERY_OUTPUTS,
    Schedule,
    StreamState,
    gather_views,
    query_views,
    run_views,
    schedule,
    start_state,
)
from .core.spec import PoseChaining, RunSpec, check_outputs
from .core.stacking import Stacking, resolve_stacking
from .errors import UserError
from .loading import Model, load_model, with_dtype
from .memory import trim_after_compile
from .model.config import ModelConfig

__all__ = [
    "reconstruct",
    "reconstruct_sweep",
    "query",
    "RunSpec",
    "Model",
    "load_model",
    "with_dtype",
    "OUTPUTS",
    "STATE_OUTPUTS",
    "CHUNK_VIEWS",
    "run_spec",
]

CHUNK_VIEWS = 8  # views per call of the compiled chunk program (padding skipped: a short chunk costs its views)


def run_spec(spec: RunSpec | str | None = None, **settings) -> RunSpec:
    """The :class:`RunSpec` of an entry point's arguments: ``spec`` (a RunSpec, or a rule's name as shorthand for
    ``RunSpec(update=name)``; None: the defaults) with the keyword ``settings`` (RunSpec's fields) applied."""
    if spec is None or isinstance(spec, str):
        settings = {"update": spec, **settings} if isinstance(spec, str) else settings
        spec = RunSpec()
    elif not isinstance(spec, RunSpec):
        raise TypeError(f"spec must be a ttsa3r_jax.RunSpec or an update rule's name, got {type(spec).__name__}")
    fields = {f.name for f in dataclasses.fields(RunSpec)}
    unknown = sorted(set(settings) - fields)
    if unknown:
        raise TypeError(
            f"unknown setting(s) {', '.join(unknown)}; the settings are RunSpec's: {', '.join(sorted(fields))}"
        )
    return spec.replace(**settings) if settings else spec


@functools.lru_cache(maxsize=32)
def chunk_program(
    cfg: ModelConfig,
    options: StepOptions,
    pose_chaining: PoseChaining,
    outputs: tuple[str, ...] | None,
    stacking: Stacking,
):
    """The jitted chunk ``(params, gate, state, views) -> (state, outputs)`` (:func:`sequence.run_views`, axes
    ``(V, B, K, ...)``); its program cache keys on the model config (numerics included), the step's options and
    the layout. The carried state is donated: each chunk's state replaces the one before in place."""

    def run(params, gate, state, views):
        return run_views(params, cfg, gate, state, views, options, pose_chaining, stacking, outputs)

    return jax.jit(run, donate_argnums=(2,))


@functools.lru_cache(maxsize=32)
def start_program(cfg: ModelConfig, hw: tuple, lead: tuple = ()):
    """The jitted :func:`~ttsa3r_jax.core.sequence.start_state` for frames of size ``hw`` (eager Flax would trace
    the state's initialisation op by op on every call)."""
    return jax.jit(lambda params: start_state(params, cfg, hw, lead))


def run_schedule(
    model: Model,
    spec: RunSpec,
    sched: Schedule,
    views: Views,
    *,
    state: StreamState | None = None,
    mesh=None,
    progress=None,
):
    """Run the views of ``sched`` through the chunk program, carrying ``state`` (None: a new sequence; leading
    axes ``(B, K)``). ``views`` must have the video axis (:meth:`Views.with_batch_axis`). Returns
    ``(final state, per-view host outputs (V, B, K, ...))``, zero past a video's length. ``progress``: called
    with the number of views done after every chunk."""
    cfg = model.cfg
    gate = spec.stacked_gate()
    n_videos, n_k = views.images.shape[0], gate.tau.shape[0]
    if state is None:
        state = start_program(cfg, views.frame_size, (n_videos, n_k))(model.params)
    inputs = gather_views(np, sched, views)
    stacking = resolve_stacking(spec.stacking, mesh=mesh is not None)
    # the rule stays data (GateConfig.rule): one program serves every gate setting and rule
    fn = chunk_program(cfg, spec.step_options(traced_gate=True), spec.pose_chaining, spec.outputs, stacking)
    params = model.params
    if mesh is not None:
        params = sharding_lib.replicate(params, mesh)
        gate = jax.device_put(gate, sharding_lib.replicated(mesh))
        state = sharding_lib.place_batch(mesh, state, axis=0)
    n = sched.num_views
    chunks = []
    with trim_after_compile():
        for lo in range(0, n, CHUNK_VIEWS):
            part = jax.tree_util.tree_map(
                lambda x, lo=lo: pad_axis(np.asarray(x)[lo : lo + CHUNK_VIEWS], CHUNK_VIEWS), inputs
            )
            if mesh is not None:
                part = sharding_lib.place_views(mesh, part)
            state, out = fn(params, gate, state, part)
            chunks.append((min(CHUNK_VIEWS, n - lo), jax.device_get(out)))
            if progress is not None:
                progress(min(lo + CHUNK_VIEWS, n))
    out = {k: np.concatenate([o[k][:m] for m, o in chunks], axis=0) for k in chunks[0][1]}
    valid = inputs.valid
    if not valid.all():  # views past a video's length: zeros
        out = {
            k: np.where(valid.reshape(valid.shape + (1,) * (v.ndim - 2)), v, 0).astype(v.dtype) for k, v in out.items()
        }
    return state, out


def to_frames(out: dict, kept, views: Views, spec: RunSpec) -> dict:
    """Per-view outputs ``(V, B, K, ...)`` -> the kept views as ``([K], [B], T, ...)``: the video axis only for a
    batch, the setting axis only for a sweep (the API's layout)."""
    res = {}
    for k, v in out.items():
        v = np.moveaxis(np.take(v, kept, axis=0), 0, 2)  # (B, K, T, ...)
        v = np.moveaxis(v, 1, 0)  # (K, B, T, ...)
        if not views.batched:
            v = v[:, 0]
        if not spec.sweep:
            v = v[0]
        res[k] = v
    return res


def squeeze_state(state: StreamState, views: Views, spec: RunSpec) -> StreamState:
    """The carried state with the API's leading axes: ``([B], [K])``."""
    index = (slice(None) if views.batched else 0, slice(None) if spec.sweep else 0)
    return jax.tree_util.tree_map(lambda x: x[index], state)


def reconstruct(
    model: Model,
    images,
    spec: RunSpec | str | None = None,
    *,
    lengths: Sequence[int] | None = None,
    ray_maps=None,
    image_mask=None,
    ray_mask=None,
    write_mask=None,
    mesh=None,
    **settings,
) -> Predictions:
    """Reconstruct a video ``images (T, H, W, 3)`` in [-1, 1] (or a batch ``(B, T, H, W, 3)`` with ``lengths``,
    one length per video) as ``spec`` says: a :class:`RunSpec` (its docstring documents every setting), a rule's
    name (``reconstruct(model, images, "ttt3r")``), or None, the defaults: **TTSA3R**, tau = 1.5, fusion
    ``mul``. Keyword ``settings`` are RunSpec's fields (``reconstruct(model, images, update="cut3r",
    reset_every=100)``) and replace the spec's. A spec with a sweep (a tuple in a gate field) gives every output a
    leading K axis, as :func:`reconstruct_sweep`.

    Views (CUT3R's view model, :func:`ttsa3r_jax.forward`): ``ray_maps (T, H, W, 6)`` (:func:`ttsa3r_jax.ray_map`,
    ``(B, T, ...)`` in a batch) used where ``ray_mask (T,)`` holds; ``image_mask (T,)`` (where False the image may
    be NaN); ``write_mask (T,)`` (False: decoded from the state, writes nothing).

    Every length runs through one compiled chunk program (``CHUNK_VIEWS`` views, the state carried between
    chunks, padding skipped). Arrays come back as numpy arrays on the host, ``([K], [B], T, ...)``.
    ``mesh``: a ``jax.sharding.Mesh`` (``ttsa3r_jax.sharding.make_mesh()``) to split a batch over its devices
    (one jitted program, the batch axis placed with ``NamedSharding``).
    """
    if not isinstance(model, Model):
        raise TypeError(f"model must be a ttsa3r_jax.Model (from load_model), got {type(model).__name__}")
    spec = run_spec(spec, **settings)
    views = check_views(
        images,
        model.cfg.patch_size,
        lengths=lengths,
        ray_maps=ray_maps,
        image_mask=image_mask,
        ray_mask=ray_mask,
        write_mask=write_mask,
    )
    bad = [r for r in spec.resets if r >= views.num_frames]
    if bad:
        raise UserError(f"reset frame indices must lie in [0, {views.num_frames}), got {list(spec.resets)}")
    stacked = views.with_batch_axis()
    n_videos = stacked.images.shape[0]
    if mesh is not None:  # batch padded to a multiple of the mesh's devices (ttsa3r_jax.sharding)
        if not views.batched:
            raise UserError("mesh= splits a batch of videos: pass lengths= (one video: a batch of one)")
        imgs, lens, rays = sharding_lib.pad_batch(mesh, stacked.images, stacked.lengths, stacked.ray_maps)
        stacked = dataclasses.replace(stacked, images=imgs, lengths=lens, ray_maps=rays)
    sched = schedule(views.num_frames, spec)
    state, out = run_schedule(model, spec, sched, stacked, mesh=mesh)
    if mesh is not None:
        out = {k: v[:, :n_videos] for k, v in out.items()}
        state = jax.tree_util.tree_map(lambda x: x[:n_videos], state)
    pred = Predictions(to_frames(out, sched.kept, views, spec))
    if spec.return_final_state:
        pred.final_state = squeeze_state(state, views, spec)
    return pred


def reconstruct_sweep(model: Model, images, spec: RunSpec | str | None = None, **kwargs) -> Predictions:
    """:func:`reconstruct` over K gate settings in one program: any of ``update``, ``tau``, ``fusion``,
    ``abs_after_mean`` may be a list (lists broadcast; a scalar is a list of one). The encoder runs once per view
    for all settings; only the recurrence runs per setting (on CPU one setting after the other, so each slice
    equals the single run with that setting bit for bit: ``RunSpec.stacking``). Arrays gain a leading K axis."""
    spec = run_spec(spec, **{k: v for k, v in kwargs.items() if k in _SETTING_NAMES})
    as_sweep = {
        n: getattr(spec, n) if isinstance(getattr(spec, n), tuple) else (getattr(spec, n),)
        for n in ("update", "tau", "fusion", "abs_after_mean")
    }
    rest = {k: v for k, v in kwargs.items() if k not in _SETTING_NAMES}
    return reconstruct(model, images, spec.replace(**as_sweep), **rest)


_SETTING_NAMES = frozenset(f.name for f in dataclasses.fields(RunSpec))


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
    names = None if outputs is None else check_outputs(outputs)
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
