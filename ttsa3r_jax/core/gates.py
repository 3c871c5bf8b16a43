"""State-update rules of CUT3R / TTT3R / TTSA3R as pure, jit- and vmap-friendly functions.

Every rule yields a per-state-token rate r in [0, 1] and the state is updated as S_t = r * S~_t + (1 - r) * S_{t-1}.
All candidate rates are computed on every call (they cost O(S * N)) and the active one is picked with the traced
`GateConfig.rule` / `GateConfig.fusion` indices, so one compiled program serves every configuration of a sweep.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import flax
import jax
import jax.numpy as jnp
import numpy as np

from ..errors import UserError

RULES = ("cut3r", "ttt3r", "ttsa3r", "taum", "scum")
FUSIONS = ("mul", "avg", "max", "min")
DEFAULT_TAU = 1.5  # official TTSA3R temporal threshold
DEFAULT_RULE = "ttsa3r"
DEFAULT_FUSION = "mul"  # official TTSA3R fusion of its temporal and spatial rates


@flax.struct.dataclass
class GateConfig:
    """Which update rule to apply; every field is an array so configs can be traced, stacked and vmapped."""

    rule: jax.Array  # int32 scalar, index into RULES
    fusion: jax.Array  # int32 scalar, index into FUSIONS (ttsa3r only)
    tau: jax.Array  # float32 scalar, TAUM threshold
    abs_after_mean: jax.Array  # bool scalar: |mean(logits)| (official code) vs mean(|logits|) (paper)


@flax.struct.dataclass
class GateInputs:
    """Per-frame tensors the update rules read (one decoded frame, batch size 1)."""

    cand: jax.Array  # (S, D) candidate state S~_t
    prev_cand: jax.Array  # (S, D) candidate state of the previous decoded frame
    feat: jax.Array  # (N, C) encoder tokens F_t after enc_norm
    prev_feat: jax.Array  # (N, C) encoder tokens of the previous frame
    logit_mean: jax.Array  # (S, 1+N) mean over layers and heads of the state cross-attention logits; key 0 = pose
    abs_logit_mean: jax.Array  # (S, 1+N) mean over layers and heads of |logits|
    first: jax.Array  # bool scalar: first frame of a sequence or after a reset -> rate 1


# ----------------------------------------------------------------------------------------------------------------
# Config construction (plain Python, validated before anything is traced)
# ----------------------------------------------------------------------------------------------------------------


def _index_of(name, valid: tuple[str, ...], what: str) -> int:
    if not isinstance(name, str) or name not in valid:
        raise UserError(f"unknown {what} {name!r}; valid names: {', '.join(valid)}")
    return valid.index(name)


def rule_index(name) -> int:
    """The index of an update rule's name in :data:`RULES` (UserError naming the valid ones)."""
    return _index_of(name, RULES, "update rule")


def fusion_index(name) -> int:
    """The index of a fusion's name in :data:`FUSIONS`."""
    return _index_of(name, FUSIONS, "fusion")


def check_tau(tau) -> float:
    """The one check of tau (API, sweeps, CLI, evaluation): a finite real number >= 0. TAUM compares the
    non-negative ratio delta / mean(delta) with tau; 0 (every gate at least half open) is the ablation's end point,
    a negative threshold lies below anything the ratio can be."""
    is_real = (
        np.ndim(tau) == 0
        and np.issubdtype(np.asarray(tau).dtype, np.number)
        and not np.issubdtype(np.asarray(tau).dtype, np.complexfloating)
    )
    if isinstance(tau, bool) or not is_real:
        raise UserError(f"tau must be a finite real number >= 0, got {tau!r}")
    if not math.isfinite(float(tau)):
        raise UserError(f"tau must be finite, got {tau!r}")
    if float(tau) < 0:
        raise UserError(f"tau must be >= 0, got {tau!r}")
    return float(tau)


def check_abs_after_mean(flag) -> bool:
    """The one check of ``abs_after_mean`` (API, sweeps, the run spec): a Python or numpy bool."""
    if not isinstance(flag, bool | np.bool_):
        raise UserError(f"abs_after_mean must be True or False, got {flag!r}")
    return bool(flag)


def gate_config(
    update: str = DEFAULT_RULE, tau: float = DEFAULT_TAU, fusion: str = DEFAULT_FUSION, abs_after_mean: bool = True
) -> GateConfig:
    """Build a validated GateConfig from names; raises ValueError on an unknown rule/fusion or a bad tau."""
    rule_i = _index_of(update, RULES, "update rule")
    fusion_i = _index_of(fusion, FUSIONS, "fusion")
    tau_f = check_tau(tau)
    flag = check_abs_after_mean(abs_after_mean)
    return GateConfig(
        rule=jnp.asarray(rule_i, jnp.int32),
        fusion=jnp.asarray(fusion_i, jnp.int32),
        tau=jnp.asarray(tau_f, jnp.float32),
        abs_after_mean=jnp.asarray(flag, jnp.bool_),
    )


def _as_list(value) -> list:
    if isinstance(value, (list, tuple)):
        items = list(value)
    elif not isinstance(value, str) and np.ndim(value) == 1:  # numpy / jax vector
        items = np.asarray(value).tolist()
    else:
        return [value]
    if not items:
        raise UserError("gate sweep lists must not be empty")
    return items


def stack_gate_configs(
    update: str | Sequence[str] = "ttsa3r",
    tau: float | Sequence[float] = DEFAULT_TAU,
    fusion: str | Sequence[str] = "mul",
    abs_after_mean: bool | Sequence[bool] = True,
) -> tuple[GateConfig, int]:
    """Stack K configs along a leading axis for vmap sweeps; scalars and length-1 lists broadcast to length K."""
    columns = {
        "update": _as_list(update),
        "tau": _as_list(tau),
        "fusion": _as_list(fusion),
        "abs_after_mean": _as_list(abs_after_mean),
    }
    lengths = {name: len(col) for name, col in columns.items()}
    k = max(lengths.values())
    bad = {name: n for name, n in lengths.items() if n not in (1, k)}
    if bad:
        raise UserError(f"gate sweep lists must have length 1 or a common length; got lengths {lengths}")
    columns = {name: col * k if len(col) == 1 else col for name, col in columns.items()}
    rules = [_index_of(u, RULES, "update rule") for u in columns["update"]]  # validate everything first
    fusions = [_index_of(f, FUSIONS, "fusion") for f in columns["fusion"]]
    taus = [check_tau(t) for t in columns["tau"]]
    flags = [check_abs_after_mean(a) for a in columns["abs_after_mean"]]
    stacked = GateConfig(
        rule=jnp.asarray(rules, jnp.int32),
        fusion=jnp.asarray(fusions, jnp.int32),
        tau=jnp.asarray(taus, jnp.float32),
        abs_after_mean=jnp.asarray(flags, jnp.bool_),
    )
    return stacked, k


# ----------------------------------------------------------------------------------------------------------------
# Signals
# ----------------------------------------------------------------------------------------------------------------


def _safe_l2(x: jax.Array) -> jax.Array:
    """L2 norm over the last axis, sqrt(sum x^2); 0 at the zero vector with a finite (zero) gradient there."""
    sq = jnp.sum(x * x, axis=-1)
    positive = sq > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def cross_attention_summary(logits: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(L, H, S, 1+N) pre-softmax logits -> (mean over L and H, mean over L and H of |logits|), each (S, 1+N)."""
    if logits.ndim != 4:
        raise ValueError(f"expected logits of shape (L, H, S, 1+N), got {logits.shape}")
    return jnp.mean(logits, axis=(0, 1)), jnp.mean(jnp.abs(logits), axis=(0, 1))


def state_change(cand: jax.Array, prev_cand: jax.Array) -> jax.Array:
    """c: per-token L2 distance between this and the previous candidate state, (S,)."""
    return _safe_l2(cand - prev_cand)


def feat_dissimilarity(feat: jax.Array, prev_feat: jax.Array) -> jax.Array:
    """1 - cosine(F_t, F_{t-1}) per image token, (N,); vectors are unit-normalised first, without an eps.

    A zero-norm token (official code: NaN) is treated as the zero vector, i.e. dissimilarity 1.
    """

    def unit(x):
        n = _safe_l2(x)[..., None]
        return x / jnp.where(n > 0, n, 1.0)

    return 1.0 - jnp.sum(unit(feat) * unit(prev_feat), axis=-1)


def attention_magnitude(logit_mean: jax.Array, abs_logit_mean: jax.Array, abs_after_mean=True) -> jax.Array:
    """Per (state, image token) attention magnitude, pose key dropped, (S, N).

    abs_after_mean=True: |mean(logits)| (official TTSA3R code); False: mean(|logits|) (paper equation).
    """
    return jnp.where(abs_after_mean, jnp.abs(logit_mean[:, 1:]), abs_logit_mean[:, 1:])


def temporal_signal(change: jax.Array, tau) -> jax.Array:
    """TAUM pre-sigmoid signal c / mean_S(c) - tau; if c is 0 everywhere (official: 0/0) the ratio is taken as 1."""
    mean_c = jnp.mean(change)
    positive = mean_c > 0
    # An element-wise select as divisor keeps this a true IEEE division, as in the official code. Dividing by a
    # broadcast scalar would be rewritten by XLA into a multiply by the reciprocal, which the CPU backend then fuses
    # with `- tau` into an FMA or not depending on the program's shapes, so vmapped sweeps would differ by an ulp.
    denom = jnp.where(positive & (change >= 0), mean_c, 1.0)
    ratio = jnp.where(positive, change / denom, 1.0)
    return ratio - tau


def _check_inputs(gate: GateConfig, x: GateInputs) -> None:
    for name in ("rule", "fusion", "tau", "abs_after_mean"):
        if jnp.ndim(getattr(gate, name)) != 0:
            raise ValueError(
                f"GateConfig.{name} must be a scalar (got shape {jnp.shape(getattr(gate, name))}); "
                "vmap update_rate over stacked configs"
            )
    s, d = x.cand.shape
    n, c = x.feat.shape
    if x.prev_cand.shape != (s, d):
        raise ValueError(f"prev_cand shape {x.prev_cand.shape} != cand shape {(s, d)}")
    if x.prev_feat.shape != (n, c):
        raise ValueError(f"prev_feat shape {x.prev_feat.shape} != feat shape {(n, c)}")
    for name in ("logit_mean", "abs_logit_mean"):
        if getattr(x, name).shape != (s, n + 1):
            raise ValueError(f"{name} shape {getattr(x, name).shape} != (S, 1+N) = {(s, n + 1)}")
    if jnp.shape(x.first) != ():
        raise ValueError(f"first must be a scalar, got shape {jnp.shape(x.first)}")


def update_rate(gate: GateConfig, x: GateInputs) -> dict[str, jax.Array]:
    """Per-state-token update rate of the configured rule plus the signals behind it (NaN-free for finite inputs).

    On a first frame the rate and both masks are 1 and the frame-difference signals (state_change,
    feat_dissimilarity, spatial_signal) are reported as 0; gradients stay finite there as well.
    """
    _check_inputs(gate, x)
    first = jnp.asarray(x.first, jnp.bool_)

    ttt3r_logit = jnp.mean(x.logit_mean, axis=-1)  # all 1+N keys, pose key included
    ttt3r_rate = jax.nn.sigmoid(ttt3r_logit)

    change = state_change(x.cand, x.prev_cand)
    temporal = jax.nn.sigmoid(temporal_signal(change, gate.tau))

    dissim = feat_dissimilarity(x.feat, x.prev_feat)
    magnitude = attention_magnitude(x.logit_mean, x.abs_logit_mean, gate.abs_after_mean)
    spatial_sig = jnp.max(magnitude * dissim[None, :], axis=-1)
    spatial = jax.nn.sigmoid(spatial_sig)

    fused = jnp.stack(
        [temporal * spatial, (temporal + spatial) * 0.5, jnp.maximum(temporal, spatial), jnp.minimum(temporal, spatial)]
    )[gate.fusion]
    ones = jnp.ones_like(temporal)
    rate = jnp.stack([ones, ttt3r_rate, fused, temporal, spatial])[gate.rule]

    zero_s = jnp.zeros_like(change)
    return {
        "update_rate": jnp.where(first, ones, rate),
        "temporal_mask": jnp.where(first, ones, temporal),
        "spatial_mask": jnp.where(first, ones, spatial),
        "state_change": jnp.where(first, zero_s, change),
        "feat_dissimilarity": jnp.where(first, jnp.zeros_like(dissim), dissim),
        "spatial_signal": jnp.where(first, zero_s, spatial_sig),
        "ttt3r_logit_mean": ttt3r_logit,
    }


def apply_update(rate: jax.Array, cand: jax.Array, old: jax.Array) -> jax.Array:
    """Gated state update rate * cand + (1 - rate) * old, per token, in the official float op order.

    Evaluated op by op this is bit-identical to the official update; inside jit XLA may fuse it into an FMA (1 ulp).
    """
    if rate.shape != cand.shape[:1] or cand.shape != old.shape:
        raise ValueError(f"apply_update shapes: rate {rate.shape}, cand {cand.shape}, old {old.shape}")
    r = rate[:, None]
    return cand * r + old * (1.0 - r)
