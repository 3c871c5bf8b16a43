"""The recurrence: a pure per-view step ``(carry, view) -> (carry, outputs)`` and its ``lax.scan``.

The carry (:class:`RecurrentState`) holds everything a step needs from the past, including the previous frame's
candidate state and encoder tokens that the TTSA3R gate compares against. Nothing lives on the Python side.

Resets follow the official TTT3R path: a view after which the state is reset is processed, then state and memory
return to their initial values and the SAME frame is decoded again as the first view of the next chunk (rate 1);
that duplicate's outputs are dropped. Views are laid out once, statically, by :func:`view_schedule`.
"""

from __future__ import annotations

from typing import Optional

import flax
import jax
import jax.numpy as jnp
import numpy as np

from . import gates as gates_lib
from .model.config import ModelConfig
from .model.network import CUT3RNet
from .model.postprocess import HEADS


@flax.struct.dataclass
class RecurrentState:
    state: jax.Array      # (S, D) persistent state S_{t-1}
    mem: jax.Array        # (M, 2D) pose-retriever memory
    prev_cand: jax.Array  # (S, D) candidate state of the previously decoded view
    prev_feat: jax.Array  # (N, C) encoder tokens of the previously decoded view
    index: jax.Array      # int32 (): views decoded so far (0 -> the very first view)
    first: jax.Array      # bool (): the next view starts a chunk (start of the sequence or right after a reset)


@flax.struct.dataclass
class StepOptions:
    """Static choices of the step (Python values; part of the compiled program).

    ``pose_param_after_reset``: what the first view after a reset uses as pose token. None (default) follows each
    rule's official code, per gate setting (traced, so a mixed sweep needs one program): cut3r/ttt3r use the
    ``pose_token`` parameter (TTT3R forward_recurrent_lighter), ttsa3r/taum/scum read the reset memory (TTSA3R
    forward_recurrent). True / False force one behaviour for every rule.
    """
    pose_param_after_reset: Optional[bool] = flax.struct.field(pytree_node=False, default=None)
    return_states: bool = flax.struct.field(pytree_node=False, default=False)
    heads: tuple = flax.struct.field(pytree_node=False, default=HEADS)  # head branches to run


def initial_carry(params, cfg: ModelConfig, num_tokens: int) -> RecurrentState:
    """Carry before the first view, for images with ``num_tokens`` patches."""
    state, mem = CUT3RNet(cfg).apply({"params": params}, method=CUT3RNet.initial_state)
    return RecurrentState(state=state, mem=mem, prev_cand=jnp.zeros_like(state),
                          prev_feat=jnp.zeros((num_tokens, cfg.enc_embed_dim), jnp.float32),
                          index=jnp.zeros((), jnp.int32), first=jnp.ones((), jnp.bool_))


def encode(params, cfg: ModelConfig, image):
    """``image (H, W, 3)`` in [-1, 1] -> encoder tokens ``(N, C)`` and patch positions ``(N, 2)``."""
    return CUT3RNet(cfg).apply({"params": params}, image, method=CUT3RNet.encode)


def step(params, cfg: ModelConfig, gate: gates_lib.GateConfig, carry: RecurrentState, feat, pos, hw,
         reset_after=False, valid=True, options: StepOptions = StepOptions(), initial=None, need_abs=None):
    """Decode one view with the update rule ``gate``; returns the next carry and the view's outputs.

    ``reset_after`` (bool): return state and memory to their initial values after this view.
    ``valid`` (bool): False for padding views of a batch; the carry then passes through unchanged.
    ``initial``: ``(state, memory)`` to reset to (computed from the params when None; pass it to avoid
    recomputing it every view). ``need_abs``: compute the mean of |logits| (default: where the gate reads it;
    a sweep passes one unbatched flag so that the choice stays a real branch under ``vmap``).
    """
    net = CUT3RNet(cfg)
    if options.pose_param_after_reset is None:
        ttt3r_path = (gate.rule == gates_lib.RULES.index("cut3r")) | (gate.rule == gates_lib.RULES.index("ttt3r"))
    else:
        ttt3r_path = jnp.asarray(options.pose_param_after_reset)
    use_pose_param = (carry.index == 0) | (carry.first & ttt3r_path)
    if need_abs is None:
        need_abs = ~jnp.asarray(gate.abs_after_mean)
    d = net.apply({"params": params}, carry.state, carry.mem, feat, pos, use_pose_param, hw,
                  options.heads, need_abs, method=CUT3RNet.decode)
    g = gates_lib.update_rate(gate, gates_lib.GateInputs(
        cand=d["cand"], prev_cand=carry.prev_cand, feat=feat, prev_feat=carry.prev_feat,
        logit_mean=d["logit_mean"], abs_logit_mean=d["abs_logit_mean"], first=carry.first))
    new_state = gates_lib.apply_update(g["update_rate"], d["cand"], carry.state)
    new_mem = d["mem"]  # the pose memory is always replaced, as officially
    init_state, init_mem = initial if initial is not None else net.apply({"params": params},
                                                                         method=CUT3RNet.initial_state)
    reset_after = jnp.asarray(reset_after, jnp.bool_)
    new_state = jnp.where(reset_after, init_state, new_state)
    new_mem = jnp.where(reset_after, init_mem, new_mem)
    nxt = RecurrentState(state=new_state, mem=new_mem, prev_cand=d["cand"], prev_feat=feat,
                         index=carry.index + 1, first=reset_after)
    valid = jnp.asarray(valid, jnp.bool_)
    nxt = jax.tree_util.tree_map(lambda n, o: jnp.where(valid, n, o), nxt, carry)

    out = dict(d["heads"])
    for key in ("update_rate", "temporal_mask", "spatial_mask", "state_change", "feat_dissimilarity",
                "spatial_signal", "ttt3r_logit_mean"):
        out[key] = g[key]
    if options.return_states:
        out.update(state_in=carry.state, state_cand=d["cand"], state_out=new_state, mem_in=carry.mem,
                   mem_cand=d["mem"], mem_out=new_mem, pose_in=d["pose_in"], pose_out=d["pose_out"])
    return nxt, out


def view_schedule(num_frames: int, reset_every: Optional[int], start: int = 0):
    """Static view layout for a sequence: ``(frame_of_view, reset_after, is_duplicate)`` numpy arrays.

    Without resets, views are the frames. With ``reset_every=N``, every frame whose (index + 1) is a multiple of N
    (the last frame included) is followed by a reset and by a duplicate view of itself, exactly as TTT3R's
    ``prepare_input(reset_interval=N)`` lays the views out. ``start`` offsets the frame numbering (for chunks of
    a longer stream); returned frame indices are relative to the chunk.
    """
    frames, resets, dups = [], [], []
    for t in range(num_frames):
        is_reset = bool(reset_every) and (start + t + 1) % reset_every == 0
        frames.append(t); resets.append(is_reset); dups.append(False)
        if is_reset:
            frames.append(t); resets.append(False); dups.append(True)
    return np.array(frames, np.int32), np.array(resets, bool), np.array(dups, bool)


def bucket_size(n: int, minimum: int = 4) -> int:
    """Padded length of a view or frame axis: the next power of two >= ``n`` (at least ``minimum``).

    Sequences are padded to these sizes (padding views are marked invalid and skipped), so one compiled program
    serves every length in a bucket and a new length compiles at most once per power of two.
    """
    return max(minimum, 1 << max(int(n) - 1, 0).bit_length())


def _over_leading(fn, in_axes, stacking: str):
    """``fn`` over the leading axis of the arguments whose ``in_axes`` entry is 0 (others passed whole): ``vmap``,
    or ``lax.map`` (sequential) for ``"map"``."""
    if stacking == "vmap":
        return jax.vmap(fn, in_axes=in_axes)
    mapped_at = [i for i, a in enumerate(in_axes) if a == 0]

    def looped(*args):
        def one(xs):
            full = list(args)
            for i, x in zip(mapped_at, xs):
                full[i] = x
            return fn(*full)

        return jax.lax.map(one, tuple(args[i] for i in mapped_at))

    return looped


def scan_views(params, cfg: ModelConfig, gate: gates_lib.GateConfig, images, view_frames, view_resets,
               view_valid, options: StepOptions, sweep: bool = False, carry: Optional[RecurrentState] = None,
               batched: bool = False, stacking: str = "vmap"):
    """Scan over views: encode each view's frame once, then run the recurrent step (over a stacked ``gate`` when
    ``sweep``, and over videos when ``batched``; ``stacking`` says how: ``"vmap"`` or ``"map"``, see
    :func:`ttsa3r_jax.validation.default_stacking`).

    ``images (T, H, W, 3)`` (``(B, T, H, W, 3)`` when batched); ``view_frames`` / ``view_resets`` ``(V,)`` (indices
    into the frame axis; shared by the videos of a batch); ``view_valid`` ``(V,)`` (``(B, V)`` when batched).
    Views that are invalid for every video (padding up to a bucket size) must come last: the loop runs only over
    the views before them (a ``fori_loop`` with a traced trip count; their outputs stay zero and the carry is
    untouched). In a batch, a view valid for some videos only is computed for all and the others keep their carry
    (``step``'s ``valid``).
    ``carry``: state to start from (a previous chunk's final carry); None starts a new sequence.
    Returns ``(final carry, stacked outputs)`` with output axes ``(V, [B], [K], ...)`` (and the carry
    ``([B], [K], ...)``).
    """
    hw = images.shape[-3:-1]
    initial = CUT3RNet(cfg).apply({"params": params}, method=CUT3RNet.initial_state)
    if carry is None:
        n_tokens = (hw[0] // cfg.patch_size) * (hw[1] // cfg.patch_size)
        carry = initial_carry(params, cfg, n_tokens)
        lead = ((images.shape[0],) if batched else ()) + ((gate.tau.shape[0],) if sweep else ())
        carry = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, lead + x.shape), carry)
    view_frames = jnp.asarray(view_frames)
    view_resets = jnp.asarray(view_resets)
    view_valid = jnp.asarray(view_valid, jnp.bool_)
    valid_xs = view_valid.T if batched else view_valid  # (V, B) or (V,)
    n_views = view_frames.shape[0]
    need_abs = jnp.any(~jnp.asarray(gate.abs_after_mean))  # one flag for all settings of a sweep

    def run(c, frame, reset_after, valid):
        if batched:
            feat, pos = _over_leading(lambda im: encode(params, cfg, im), (0,), stacking)(images[:, frame])
            pos = pos[0]
        else:
            feat, pos = encode(params, cfg, images[frame])

        def rec(c1, g, f, v):
            return step(params, cfg, g, c1, f, pos, hw, reset_after, v, options, initial, need_abs)

        if sweep:
            rec = _over_leading(rec, (0, 0, None, None), stacking)
        if batched:
            rec = _over_leading(rec, (0, None, 0, 0), stacking)
        return rec(c, gate, feat, valid)

    # Trace the step once: its jaxpr gives the output shapes for the buffers and is replayed as the loop body
    # (tracing the Flax network is most of a compile's Python time; a second trace would double it).
    args = (carry, view_frames[0], view_resets[0], valid_xs[0])
    traced, shapes = jax.make_jaxpr(run, return_shape=True)(*args)
    out_tree = jax.tree_util.tree_structure(shapes)
    outs = jax.tree_util.tree_map(lambda s: jnp.zeros((n_views,) + s.shape, s.dtype), shapes[1])

    def run_traced(*a):
        flat = jax.core.eval_jaxpr(traced.jaxpr, traced.consts, *jax.tree_util.tree_leaves(a))
        return jax.tree_util.tree_unflatten(out_tree, flat)

    def body(i, state):
        c, buffers = state
        c, out = run_traced(c, view_frames[i], view_resets[i], valid_xs[i])
        buffers = jax.tree_util.tree_map(lambda b, o: jax.lax.dynamic_update_index_in_dim(b, o, i, 0), buffers, out)
        return c, buffers

    n_run = jnp.sum(jnp.any(valid_xs, axis=-1) if batched else valid_xs).astype(jnp.int32)
    return jax.lax.fori_loop(0, n_run, body, (carry, outs))
