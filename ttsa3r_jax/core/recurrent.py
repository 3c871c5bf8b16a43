"""The recurrence: a pure per-view step ``(carry, view) -> (carry, outputs)`` and its ``lax.scan``.

The carry (:class:`RecurrentState`) holds everything a step needs from the past, including the previous view's
candidate state and tokens that the TTSA3R gate compares against. Nothing lives on the Python side.

A view (CUT3R's view model) carries an image, a ray map (a camera as per-pixel origin and direction), or both,
and a ``write`` flag (the official ``update``): a view that does not write is decoded from the state and leaves
it as it was (``read_only="freeze"``), or does what each rule's official code does (``read_only="official"``:
cut3r and ttt3r freeze; TTSA3R's official code still applies its gated update to the state, freezes only the
pose memory and advances its previous-view signals). A view without an image never writes.

Resets follow the official TTT3R path: a view after which the state is reset is processed, then state and memory
return to their initial values and the SAME view is decoded again as the first view of the next chunk (rate 1);
that duplicate's outputs are dropped. Views are laid out once, statically, by
:func:`ttsa3r_jax.core.sequence.schedule`.
"""

from __future__ import annotations

import flax
import jax
import jax.numpy as jnp

from ..model.config import ModelConfig
from ..model.encoder import patch_positions
from ..model.network import CUT3RNet
from ..model.postprocess import HEADS
from . import gates as gates_lib
from .predictions import GATE_OUTPUTS
from .stacking import over_axis


@flax.struct.dataclass
class RecurrentState:
    state: jax.Array  # (S, D) persistent state S_{t-1}
    mem: jax.Array  # (M, 2D) pose-retriever memory
    prev_cand: jax.Array  # (S, D) candidate state of the previously decoded view
    prev_feat: jax.Array  # (N, C) tokens of the previously decoded view
    index: jax.Array  # int32 (): views written so far (0 -> the very first view)
    first: jax.Array  # bool (): the next view starts a chunk (start of the sequence or right after a reset)


@flax.struct.dataclass
class StepOptions:
    """Static choices of the step (Python values; part of the compiled program).

    ``pose_param_after_reset``: what the first view after a reset uses as pose token. None (default) follows each
    rule's official code, per gate setting (traced, so a mixed sweep needs one program): cut3r/ttt3r use the
    ``pose_token`` parameter (TTT3R forward_recurrent_lighter), ttsa3r/taum/scum read the reset memory (TTSA3R
    forward_recurrent). True / False force one behaviour for every rule.
    ``read_only``: what a view that does not write does to the carry (module docstring).
    ``static_rule``: the rule's name when every setting uses it (lets the program drop the other rules' signals);
    None: the traced ``GateConfig.rule`` picks. ``gate_outputs``: compute the gate signals as outputs.
    ``pose_quat_norm``: also return the pose head's quaternion norm before normalisation (training).
    """

    pose_param_after_reset: bool | None = flax.struct.field(pytree_node=False, default=None)
    return_states: bool = flax.struct.field(pytree_node=False, default=False)
    heads: tuple = flax.struct.field(pytree_node=False, default=HEADS)  # head branches to run
    read_only: str = flax.struct.field(pytree_node=False, default="freeze")
    static_rule: str | None = flax.struct.field(pytree_node=False, default=None)
    gate_outputs: bool = flax.struct.field(pytree_node=False, default=True)
    pose_quat_norm: bool = flax.struct.field(pytree_node=False, default=False)


@flax.struct.dataclass
class ViewInputs:
    """The views of a scan, leading axis V (then the videos of a batch, B, for ``image``, ``ray_map`` and
    ``valid``).

    ``image (V, [B], H, W, 3)``; ``ray_map (V, [B], H, W, 6)`` or None (no view has one); ``has_image``,
    ``has_ray``, ``write``, ``reset_after`` ``(V,)`` bool; ``valid (V, [B])`` bool (False: padding, skipped).
    """

    image: jax.Array
    ray_map: jax.Array | None
    has_image: jax.Array
    has_ray: jax.Array
    write: jax.Array
    reset_after: jax.Array
    valid: jax.Array


def initial_carry(params, cfg: ModelConfig, num_tokens: int) -> RecurrentState:
    """Carry before the first view, for images with ``num_tokens`` patches."""
    state, mem = CUT3RNet(cfg).apply({"params": params}, method=CUT3RNet.initial_state)
    return RecurrentState(
        state=state,
        mem=mem,
        prev_cand=jnp.zeros_like(state),
        prev_feat=jnp.zeros((num_tokens, cfg.enc_embed_dim), jnp.float32),
        index=jnp.zeros((), jnp.int32),
        first=jnp.ones((), jnp.bool_),
    )


def encode(params, cfg: ModelConfig, image):
    """``image (H, W, 3)`` in [-1, 1] -> encoder tokens ``(N, C)`` and patch positions ``(N, 2)``."""
    return CUT3RNet(cfg).apply({"params": params}, image, method=CUT3RNet.encode)


def encode_ray_map(params, cfg: ModelConfig, ray_map):
    """``ray_map (H, W, 6)`` -> ray-map encoder tokens ``(N, C)`` and patch positions ``(N, 2)``."""
    return CUT3RNet(cfg).apply({"params": params}, ray_map, method=CUT3RNet.encode_ray_map)


def encode_view(params, cfg: ModelConfig, image, ray_map, has_image, has_ray):
    """A view's tokens as the official recurrent paths build them: the image tokens, the ray-map tokens, or their
    sum (at the image's positions; both grids are the same); no masked tokens. ``ray_map`` None: image only.
    Each encoder runs only where its input is present (``lax.cond``); an absent image may hold anything (NaN)."""
    hw = image.shape[:2]
    n = (hw[0] // cfg.patch_size) * (hw[1] // cfg.patch_size)
    zeros = jnp.zeros((n, cfg.enc_embed_dim), jnp.float32)
    if ray_map is None:
        feat, pos = encode(params, cfg, image)
        return feat, pos
    pos = patch_positions(hw[0] // cfg.patch_size, hw[1] // cfg.patch_size)
    has_image, has_ray = jnp.asarray(has_image, jnp.bool_), jnp.asarray(has_ray, jnp.bool_)
    img = jax.lax.cond(
        has_image, lambda x: encode(params, cfg, x)[0], lambda x: zeros, jnp.where(has_image, image, 0.0)
    )
    ray = jax.lax.cond(
        has_ray, lambda x: encode_ray_map(params, cfg, x)[0], lambda x: zeros, jnp.where(has_ray, ray_map, 0.0)
    )
    feat = jnp.where(has_image & has_ray, img + ray, jnp.where(has_image, img, ray))
    return feat, pos


def step(
    params,
    cfg: ModelConfig,
    gate: gates_lib.GateConfig,
    carry: RecurrentState,
    feat,
    pos,
    hw,
    reset_after=False,
    valid=True,
    options: StepOptions | None = None,
    initial=None,
    need_abs=None,
    write=True,
    has_image=True,
):
    """Decode one view with the update rule ``gate``; returns the next carry and the view's outputs.

    ``reset_after`` (bool): return state and memory to their initial values after this view.
    ``valid`` (bool): False for padding views of a batch; the carry then passes through unchanged.
    ``write`` (bool, official ``update``) and ``has_image`` (bool): the view writes state and memory only where
    both hold; otherwise ``options.read_only`` says what happens (module docstring).
    ``initial``: ``(state, memory)`` to reset to (computed from the params when None; pass it to avoid
    recomputing it every view). ``need_abs``: compute the mean of |logits| (default: where the gate reads it;
    a sweep passes one unbatched flag so that the choice stays a real branch under ``vmap``).
    """
    net = CUT3RNet(cfg)
    options = StepOptions() if options is None else options
    if options.pose_param_after_reset is None:
        ttt3r_path = (gate.rule == gates_lib.RULES.index("cut3r")) | (gate.rule == gates_lib.RULES.index("ttt3r"))
    else:
        ttt3r_path = jnp.asarray(options.pose_param_after_reset)
    use_pose_param = (carry.index == 0) | (carry.first & ttt3r_path)
    fast_cut3r = options.static_rule == "cut3r" and not options.gate_outputs
    if need_abs is None:
        need_abs = False if fast_cut3r else ~jnp.asarray(gate.abs_after_mean)
    args = (carry.state, carry.mem, feat, pos, use_pose_param, hw, options.heads, need_abs)
    if options.pose_quat_norm:
        d, sown = net.apply({"params": params}, *args, method=CUT3RNet.decode, mutable=["intermediates"])
    else:
        d = net.apply({"params": params}, *args, method=CUT3RNet.decode)
    if fast_cut3r:  # cut3r's rate is 1 everywhere; the other rules' signals are not computed
        g = {"update_rate": jnp.ones(d["cand"].shape[:1], jnp.float32)}
    else:
        g = gates_lib.update_rate(
            gate,
            gates_lib.GateInputs(
                cand=d["cand"],
                prev_cand=carry.prev_cand,
                feat=feat,
                prev_feat=carry.prev_feat,
                logit_mean=d["logit_mean"],
                abs_logit_mean=d["abs_logit_mean"],
                first=carry.first,
            ),
        )
    writes = jnp.asarray(write, jnp.bool_) & jnp.asarray(has_image, jnp.bool_)
    updated = gates_lib.apply_update(g["update_rate"], d["cand"], carry.state)
    if options.read_only == "freeze":
        # a view that does not write leaves the whole carry as it was
        new_state = jnp.where(writes, updated, carry.state)
        new_mem = jnp.where(writes, d["mem"], carry.mem)
        new_prev_cand = jnp.where(writes, d["cand"], carry.prev_cand)
        new_prev_feat = jnp.where(writes, feat, carry.prev_feat)
        new_index = carry.index + writes.astype(jnp.int32)
        new_first = jnp.where(writes, False, carry.first)
    else:
        # official: the memory is frozen; cut3r/ttt3r freeze the state, the TTSA3R family gates it on every view
        # after a chunk's first; the previous-view signals advance on every view
        ttsa_family = gate.rule >= gates_lib.RULES.index("ttsa3r")
        state_writes = writes | (ttsa_family & ~carry.first)
        new_state = jnp.where(state_writes, updated, carry.state)
        new_mem = jnp.where(writes, d["mem"], carry.mem)
        new_prev_cand, new_prev_feat = d["cand"], feat
        new_index = carry.index + 1
        new_first = jnp.zeros((), jnp.bool_)
    init_state, init_mem = (
        initial if initial is not None else net.apply({"params": params}, method=CUT3RNet.initial_state)
    )
    reset_after = jnp.asarray(reset_after, jnp.bool_)
    new_state = jnp.where(reset_after, init_state, new_state)
    new_mem = jnp.where(reset_after, init_mem, new_mem)
    nxt = RecurrentState(
        state=new_state,
        mem=new_mem,
        prev_cand=new_prev_cand,
        prev_feat=new_prev_feat,
        index=new_index,
        first=reset_after | new_first,
    )
    valid = jnp.asarray(valid, jnp.bool_)
    nxt = jax.tree_util.tree_map(lambda n, o: jnp.where(valid, n, o), nxt, carry)

    out = dict(d["heads"])
    if not fast_cut3r and options.gate_outputs:
        for key in GATE_OUTPUTS:
            out[key] = g[key]
    if options.pose_quat_norm:
        (out["pose_quat_norm"],) = jax.tree_util.tree_leaves(sown["intermediates"])
    if options.return_states:
        out.update(
            state_in=carry.state,
            state_cand=d["cand"],
            state_out=new_state,
            mem_in=carry.mem,
            mem_cand=d["mem"],
            mem_out=new_mem,
            pose_in=d["pose_in"],
            pose_out=d["pose_out"],
        )
    return nxt, out


def broadcast_carry(carry: RecurrentState, lead: tuple) -> RecurrentState:
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, lead + x.shape), carry)


def resolve_encode_views(cfg: ModelConfig, backend: str | None = None) -> str:
    """ "batched" or "per_view" for ``cfg.encode_views`` ("auto": batched on accelerators, per-view on CPU)."""
    if cfg.encode_views != "auto":
        return cfg.encode_views
    return "per_view" if (backend or jax.default_backend()) == "cpu" else "batched"


def scan_views(
    params,
    cfg: ModelConfig,
    gate: gates_lib.GateConfig,
    carry: RecurrentState,
    views: ViewInputs,
    options: StepOptions,
    stacking,
):
    """``lax.scan`` of :func:`step` over ``views`` (:class:`ViewInputs`), starting from ``carry``: each view is
    encoded (:func:`encode_view`), then decoded by the recurrent step for every video of the batch (B) and every
    setting of the gate (K; ``gate`` has a leading K axis), mapped as ``stacking`` says
    (:func:`ttsa3r_jax.core.stacking.over_axis`; an axis of size 1 runs the unstacked computation).

    Axes are always ``(V, B, K, ...)``: the carry has leading ``(B, K)``, images and ray maps ``(V, B, ...)``,
    ``valid`` ``(V, B)``; the outputs come back as ``(V, B, K, ...)``. A view that is invalid for every video
    (padding) is skipped by a ``lax.cond``: it costs nothing, its outputs are zero and the carry passes through. A
    view valid for some videos only is computed for all and the others keep their carry (``step``'s ``valid``).
    With ``cfg.encode_views`` resolving to "batched", a chunk without padding encodes its views in one batched call
    before the scan (a chunk with padding encodes per view, so padding stays free). Reverse-differentiable.
    """
    n_b, n_k = views.valid.shape[1], gate.tau.shape[0]
    hw = views.image.shape[-3:-1]
    initial = CUT3RNet(cfg).apply({"params": params}, method=CUT3RNet.initial_state)
    fast_cut3r = options.static_rule == "cut3r" and not options.gate_outputs
    need_abs = False if fast_cut3r else jnp.any(~jnp.asarray(gate.abs_after_mean))  # one flag for all settings
    has_rays = views.ray_map is not None

    def encode_one(v):
        """A view's tokens for every video: ``(B, N, C)`` and the positions ``(N, 2)``."""

        def enc(im, rm):
            return encode_view(params, cfg, im, rm, v.has_image, v.has_ray)

        if has_rays:
            feat, pos = over_axis(enc, n_b, stacking, (0, 0))(v.image, v.ray_map)
        else:
            feat, pos = over_axis(lambda im: enc(im, None), n_b, stacking, (0,))(v.image)
        return feat, pos[0]

    def decode(params, gate, c, v, feat, pos):
        def rec(c1, g, f, ok):
            return step(
                params,
                cfg,
                g,
                c1,
                f,
                pos,
                hw,
                v.reset_after,
                ok,
                options,
                initial,
                need_abs,
                write=v.write,
                has_image=v.has_image,
            )

        per_setting = over_axis(rec, n_k, stacking, (0, 0, None, None))
        return over_axis(per_setting, n_b, stacking, (0, None, 0, 0))(c, gate, feat, v.valid)

    def run(params, gate, c, v):
        feat, pos = encode_one(v)
        return decode(params, gate, c, v, feat, pos)

    # one trace of the view's computation, shared by the shapes of the skipped branch and the scan body (jit's
    # trace cache)
    run = jax.jit(run)
    first = jax.tree_util.tree_map(lambda x: x[0], views)
    _, out_shapes = jax.eval_shape(run, params, gate, carry, first)

    def per_view(params, gate, c, v):
        """The view encoded and decoded, or skipped (padding for every video: zero outputs, the carry kept)."""

        def skip(params, gate, c, v):
            return c, jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), out_shapes)

        return jax.lax.cond(jnp.any(v.valid), run, skip, params, gate, c, v)

    if resolve_encode_views(cfg) == "per_view":
        return jax.lax.scan(lambda c, v: per_view(params, gate, c, v), carry, views)

    # batched: every view of a chunk without padding encoded at once (vmap over V), then the scan decodes
    full = jnp.all(views.valid)
    n_tokens = (hw[0] // cfg.patch_size) * (hw[1] // cfg.patch_size)
    feat_shape = (views.valid.shape[0], n_b, n_tokens, cfg.enc_embed_dim)
    feats = jax.lax.cond(
        full,
        lambda vs: jax.vmap(lambda v: encode_one(v)[0])(vs),
        lambda vs: jnp.zeros(feat_shape, jnp.float32),
        views,
    )
    pos = patch_positions(hw[0] // cfg.patch_size, hw[1] // cfg.patch_size)

    def body_batched(c, xs):
        v, f = xs
        return jax.lax.cond(full, lambda p, g, c, v: decode(p, g, c, v, f, pos), per_view, params, gate, c, v)

    return jax.lax.scan(body_batched, carry, (views, feats))
