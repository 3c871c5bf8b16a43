"""Parity and property tests of the state-update rules in ttsa3r_jax.core.gates against the official golden data."""

import argparse
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ttsa3r_jax.core import gates
from ttsa3r_jax.core.gates import GateInputs, apply_update, gate_config, stack_gate_configs, update_rate
from ttsa3r_jax.core.spec import RunSpec

jax.config.update("jax_default_matmul_precision", "highest")

FIXTURES = Path(__file__).parent / "fixtures"
BAR = 1e-5  # max abs err / max |golden|
update_rate_jit = jax.jit(update_rate)  # one compile per input shape keeps the parity loops fast


def load(name: str) -> dict[str, np.ndarray]:
    path = FIXTURES / name
    if not path.exists():
        raise FileNotFoundError(f"missing golden fixture {path}")
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


class Parity:
    """Collects (ours, golden) pairs per quantity over all frames; judges max abs err / max |golden| over the lot."""

    def __init__(self, title: str):
        self.title = title
        self.pairs: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}

    def add(self, key: str, got, golden) -> None:
        got, golden = np.asarray(got, np.float64), np.asarray(golden, np.float64)
        assert got.shape == golden.shape, f"{key}: shape {got.shape} != golden {golden.shape}"
        assert np.all(np.isfinite(golden)), f"{key}: golden slice has non-finite values"
        self.pairs.setdefault(key, []).append((got, golden))

    def check(self, bar: float = BAR) -> dict[str, tuple[float, float]]:
        measured = {}
        for key, pairs in self.pairs.items():
            abs_err = max(float(np.max(np.abs(g - w))) for g, w in pairs)
            scale = max(float(np.max(np.abs(w))) for _, w in pairs)
            measured[key] = (abs_err, abs_err / max(scale, 1e-30))
        lines = [f"  {k:22s} max abs {a:.3e}  max rel {r:.3e}" for k, (a, r) in measured.items()]
        print(f"\n{self.title} (rel = max abs err / max |golden|)\n" + "\n".join(lines))
        failed = [k for k, (_, r) in measured.items() if not r <= bar]
        assert not failed, f"{self.title}: {failed} above {bar:.0e}:\n" + "\n".join(lines)
        return measured


def inputs_from_logits(logits, cand, prev_cand, feat, prev_feat, first=False) -> GateInputs:
    logit_mean, abs_logit_mean = gates.cross_attention_summary(jnp.asarray(logits))
    return GateInputs(
        cand=jnp.asarray(cand),
        prev_cand=jnp.asarray(prev_cand),
        feat=jnp.asarray(feat),
        prev_feat=jnp.asarray(prev_feat),
        logit_mean=logit_mean,
        abs_logit_mean=abs_logit_mean,
        first=jnp.asarray(first),
    )


def views_to_frames(reset_flag: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Frame index of each processed view and the official `first` flag (view 0, or the view after a reset view)."""
    first = np.zeros(len(reset_flag), bool)
    frame = np.zeros(len(reset_flag), int)
    for v in range(len(reset_flag)):
        first[v] = v == 0 or bool(reset_flag[v - 1])
        frame[v] = 0 if v == 0 else frame[v - 1] + (0 if first[v] else 1)  # the view after a reset repeats its frame
    return frame, first


# ----------------------------------------------------------------------------------------------------------------
# Golden parity
# ----------------------------------------------------------------------------------------------------------------


def test_dpt_ttsa3r_matches_official():
    inp, gold = load("tiny_dpt_inputs.npz"), load("tiny_dpt_ttsa3r.npz")
    feat = inp["enc_feat"]
    gate = gate_config("ttsa3r")
    report = Parity("tiny_dpt ttsa3r, t=1..5")
    for t in range(1, feat.shape[0]):
        x = inputs_from_logits(
            gold["cross_attn_state_logits"][t], gold["state_cand"][t], gold["state_cand"][t - 1], feat[t], feat[t - 1]
        )
        out = update_rate_jit(gate, x)
        report.add("update_rate", out["update_rate"], gold["update_rate"][t])
        for key in ("temporal_mask", "spatial_mask", "state_change", "feat_dissimilarity", "spatial_signal"):
            report.add(key, out[key], gold[f"ttsa_{key}"][t])
        report.add(
            "attn_magnitude", gates.attention_magnitude(x.logit_mean, x.abs_logit_mean), gold["ttsa_attn_magnitude"][t]
        )
        new_state = apply_update(
            out["update_rate"], jnp.asarray(gold["state_cand"][t]), jnp.asarray(gold["state_in"][t])
        )
        report.add("state_out", new_state, gold["state_out"][t])
    report.check()


def test_dpt_ttt3r_matches_official():
    inp, gold = load("tiny_dpt_inputs.npz"), load("tiny_dpt_ttt3r.npz")
    feat = inp["enc_feat"]
    gate = gate_config("ttt3r")
    report = Parity("tiny_dpt ttt3r, t=1..5")
    for t in range(1, feat.shape[0]):
        x = inputs_from_logits(
            gold["cross_attn_state_logits"][t], gold["state_cand"][t], gold["state_cand"][t - 1], feat[t], feat[t - 1]
        )
        out = update_rate_jit(gate, x)
        report.add("update_rate", out["update_rate"], gold["update_rate"][t])
        report.add("ttt3r_logit_mean", out["ttt3r_logit_mean"], gold["ttt3r_attn_logit_mean"][t])
        new_state = apply_update(
            out["update_rate"], jnp.asarray(gold["state_cand"][t]), jnp.asarray(gold["state_in"][t])
        )
        report.add("state_out", new_state, gold["state_out"][t])
    report.check()


def test_linear_ttsa3r_matches_official():
    """No per-layer logits are stored for tiny_linear: feed the stored |mean logits| as a non-negative logit mean."""
    inp, gold = load("tiny_linear_inputs.npz"), load("tiny_linear_ttsa3r.npz")
    feat = inp["enc_feat"]
    gate = gate_config("ttsa3r")
    report = Parity("tiny_linear ttsa3r, t=1..3")
    for t in range(1, feat.shape[0]):
        mag = gold["ttsa_attn_magnitude"][t]
        logit_mean = jnp.asarray(np.concatenate([np.zeros((mag.shape[0], 1), np.float32), mag], axis=1))
        x = GateInputs(
            cand=jnp.asarray(gold["state_cand"][t]),
            prev_cand=jnp.asarray(gold["state_cand"][t - 1]),
            feat=jnp.asarray(feat[t]),
            prev_feat=jnp.asarray(feat[t - 1]),
            logit_mean=logit_mean,
            abs_logit_mean=logit_mean,
            first=jnp.asarray(False),
        )
        out = update_rate_jit(gate, x)
        report.add("update_rate", out["update_rate"], gold["update_rate"][t])
        for key in ("temporal_mask", "spatial_mask", "state_change", "feat_dissimilarity", "spatial_signal"):
            report.add(key, out[key], gold[f"ttsa_{key}"][t])
        new_state = apply_update(
            out["update_rate"], jnp.asarray(gold["state_cand"][t]), jnp.asarray(gold["state_in"][t])
        )
        report.add("state_out", new_state, gold["state_out"][t])
    report.check()


@pytest.mark.parametrize(
    "name", ["tiny_dpt_cut3r.npz", "tiny_dpt_ttt3r.npz", "tiny_dpt_ttsa3r.npz", "tiny_linear_ttsa3r.npz"]
)
def test_apply_update_reproduces_official_state(name):
    """With the golden rate, op-by-op apply_update is bit-identical to state_out; jitted it stays within the bar."""
    gold = load(name)
    report = Parity(f"{name} apply_update with golden update_rate, jit")
    jitted = jax.jit(apply_update)
    for t in range(gold["state_out"].shape[0]):
        args = [jnp.asarray(gold[k][t]) for k in ("update_rate", "state_cand", "state_in")]
        np.testing.assert_array_equal(np.asarray(apply_update(*args)), gold["state_out"][t], err_msg=f"{name} t={t}")
        report.add("state_out", jitted(*args), gold["state_out"][t])
    report.check()


def test_feat_dissimilarity_error_is_float32_rounding_of_one_minus_cos():
    """1 - cos cancels near cos = 1, so per frame the error is judged against ulp(1.0), not against max |golden|."""
    inp, gold = load("tiny_dpt_inputs.npz"), load("tiny_dpt_ttsa3r.npz")
    feat, ulp1 = inp["enc_feat"], float(np.spacing(np.float32(1)))
    for t in range(1, feat.shape[0]):
        got = np.asarray(gates.feat_dissimilarity(jnp.asarray(feat[t]), jnp.asarray(feat[t - 1])))
        err = float(np.max(np.abs(got - gold["ttsa_feat_dissimilarity"][t])))
        assert err <= 4 * ulp1, f"t={t}: max abs err {err:.3e} > 4 ulp(1) = {4 * ulp1:.3e}"


def test_reset_views_ttsa3r_row_by_row():
    """Reset run: `first` follows the previous view's reset flag; the stored spatial signal stands in for the logits."""
    inp, gold = load("tiny_dpt_inputs.npz"), load("tiny_dpt_ttsa3r_reset3.npz")
    frame, first = views_to_frames(gold["reset_flag"])
    np.testing.assert_array_equal(np.isnan(gold["ttsa_temporal_mask"]).all(axis=1), first)
    feat = inp["enc_feat"][frame]
    gate = gate_config("ttsa3r")
    report = Parity(f"tiny_dpt ttsa3r_reset3, first views {np.flatnonzero(first).tolist()}")
    n_img = feat.shape[1]
    for v in range(len(frame)):
        prev = max(v - 1, 0)
        dissim = np.asarray(gates.feat_dissimilarity(jnp.asarray(feat[v]), jnp.asarray(feat[prev])))
        signal = np.nan_to_num(gold["ttsa_spatial_signal"][v])
        # a magnitude constant over image tokens whose max product with the dissimilarity is the stored signal
        mag = signal[:, None] / max(float(dissim.max()), 1e-12) * np.ones((1, n_img), np.float32)
        logit_mean = jnp.asarray(np.concatenate([np.zeros_like(signal)[:, None], mag], axis=1).astype(np.float32))
        x = GateInputs(
            cand=jnp.asarray(gold["state_cand"][v]),
            prev_cand=jnp.asarray(gold["state_cand"][prev]),
            feat=jnp.asarray(feat[v]),
            prev_feat=jnp.asarray(feat[prev]),
            logit_mean=logit_mean,
            abs_logit_mean=logit_mean,
            first=jnp.asarray(first[v]),
        )
        out = update_rate_jit(gate, x)
        if first[v]:
            assert np.all(np.asarray(out["update_rate"]) == 1.0), f"view {v}: first view must have rate exactly 1"
            np.testing.assert_array_equal(gold["update_rate"][v], 1.0)
            continue
        report.add("update_rate", out["update_rate"], gold["update_rate"][v])
        for key in ("temporal_mask", "spatial_mask", "state_change", "feat_dissimilarity", "spatial_signal"):
            report.add(key, out[key], gold[f"ttsa_{key}"][v])
    report.check()


def test_reset_views_ttt3r_row_by_row():
    gold = load("tiny_dpt_ttt3r_reset3.npz")
    _, first = views_to_frames(gold["reset_flag"])
    np.testing.assert_array_equal(np.isnan(gold["ttt3r_attn_logit_mean"]).all(axis=1), first)
    gate = gate_config("ttt3r")
    n_img = 18  # any token count works: a constant logit row has that constant as its mean
    zeros_feat = jnp.zeros((n_img, 8))
    report = Parity(f"tiny_dpt ttt3r_reset3, first views {np.flatnonzero(first).tolist()}")
    for v in range(len(first)):
        mean = np.nan_to_num(gold["ttt3r_attn_logit_mean"][v])
        logit_mean = jnp.asarray(np.repeat(mean[:, None], n_img + 1, axis=1))
        x = GateInputs(
            cand=jnp.asarray(gold["state_cand"][v]),
            prev_cand=jnp.asarray(gold["state_cand"][max(v - 1, 0)]),
            feat=zeros_feat,
            prev_feat=zeros_feat,
            logit_mean=logit_mean,
            abs_logit_mean=jnp.abs(logit_mean),
            first=jnp.asarray(first[v]),
        )
        out = update_rate_jit(gate, x)
        if first[v]:
            assert np.all(np.asarray(out["update_rate"]) == 1.0), f"view {v}: first view must have rate exactly 1"
            np.testing.assert_array_equal(gold["update_rate"][v], 1.0)
            continue
        report.add("update_rate", out["update_rate"], gold["update_rate"][v])
    report.check()


# ----------------------------------------------------------------------------------------------------------------
# Formulas of the non-official variants (expected values in float64 numpy)
# ----------------------------------------------------------------------------------------------------------------


def random_inputs(seed=0, s=12, d=16, n=9, c=20, layers=3, h=4):
    rng = np.random.default_rng(seed)
    arr = lambda *shape: rng.standard_normal(shape).astype(np.float32)
    logits = arr(layers, h, s, n + 1) * 2.0
    x = inputs_from_logits(logits, arr(s, d), arr(s, d), arr(n, c), arr(n, c))
    return x, logits


def numpy_gates(x: GateInputs, logits: np.ndarray, tau: float, abs_after_mean: bool) -> dict[str, np.ndarray]:
    sig = lambda z: 1.0 / (1.0 + np.exp(-z))
    f64 = lambda a: np.asarray(a, np.float64)
    cand, prev_cand, feat, prev_feat, lg = map(f64, (x.cand, x.prev_cand, x.feat, x.prev_feat, logits))
    c = np.linalg.norm(cand - prev_cand, axis=-1)
    temporal = sig(c / c.mean() - tau)
    unit = lambda a: a / np.linalg.norm(a, axis=-1, keepdims=True)
    dissim = 1.0 - np.sum(unit(feat) * unit(prev_feat), axis=-1)
    mag = np.abs(lg.mean(axis=(0, 1)))[:, 1:] if abs_after_mean else np.abs(lg).mean(axis=(0, 1))[:, 1:]
    spatial = sig(np.max(mag * dissim[None, :], axis=-1))
    return {"temporal": temporal, "spatial": spatial, "ttt3r": sig(lg.mean(axis=(0, 1, 3)))}


@pytest.mark.parametrize("abs_after_mean", [True, False])
@pytest.mark.parametrize("tau", [1.5, 0.25])
def test_rule_and_fusion_formulas(tau, abs_after_mean):
    x, logits = random_inputs()
    ref = numpy_gates(x, logits, tau, abs_after_mean)
    t, s = ref["temporal"], ref["spatial"]
    expected = {
        ("ttsa3r", "mul"): t * s,
        ("ttsa3r", "avg"): (t + s) / 2,
        ("ttsa3r", "max"): np.maximum(t, s),
        ("ttsa3r", "min"): np.minimum(t, s),
        ("taum", "mul"): t,
        ("scum", "mul"): s,
        ("ttt3r", "mul"): ref["ttt3r"],
        ("cut3r", "mul"): np.ones_like(t),
    }
    report = Parity(f"formulas, tau={tau}, abs_after_mean={abs_after_mean}")
    for (rule, fusion), want in expected.items():
        out = update_rate_jit(gate_config(rule, tau=tau, fusion=fusion, abs_after_mean=abs_after_mean), x)
        report.add(f"{rule}/{fusion}", out["update_rate"], want)
        report.add("temporal_mask", out["temporal_mask"], t)
        report.add("spatial_mask", out["spatial_mask"], s)
    report.check()


def test_paper_magnitude_differs_from_official():
    x, _ = random_inputs(seed=1)
    official = update_rate(gate_config("scum", abs_after_mean=True), x)["spatial_signal"]
    paper = update_rate(gate_config("scum", abs_after_mean=False), x)["spatial_signal"]
    # mean(|l|) >= |mean(l)| elementwise, strictly so for mixed-sign logits
    assert np.all(np.asarray(paper) >= np.asarray(official) - 1e-6)
    assert float(np.max(np.asarray(paper) - np.asarray(official))) > 1e-2


def test_apply_update_formula():
    rng = np.random.default_rng(3)
    rate = rng.uniform(size=7).astype(np.float32)
    cand, old = rng.standard_normal((2, 7, 5)).astype(np.float32)
    got = np.asarray(apply_update(jnp.asarray(rate), jnp.asarray(cand), jnp.asarray(old)))
    want = cand * rate[:, None] + old * (np.float32(1) - rate[:, None])  # float32, same op order
    np.testing.assert_array_equal(got, want)
    with pytest.raises(ValueError, match="apply_update shapes"):
        apply_update(jnp.asarray(rate[:3]), jnp.asarray(cand), jnp.asarray(old))


# ----------------------------------------------------------------------------------------------------------------
# Sweeps: vmap over stacked configs, no retracing
# ----------------------------------------------------------------------------------------------------------------


SWEEP = dict(
    update=["cut3r", "ttt3r", "ttsa3r", "ttsa3r", "ttsa3r", "ttsa3r", "taum", "scum", "ttsa3r"],
    tau=[1.5, 1.5, 1.5, 1.0, 0.0, 1.5, 0.5, 1.5, 1.5],
    fusion=["mul", "mul", "mul", "avg", "max", "min", "mul", "mul", "mul"],
    abs_after_mean=[True, True, True, True, True, True, True, True, False],
)


def test_vmap_over_stacked_configs_equals_single_calls():
    x, _ = random_inputs(seed=2)
    stacked, k = stack_gate_configs(**SWEEP)
    assert k == len(SWEEP["update"]) and stacked.rule.shape == (k,)
    batched = jax.jit(jax.vmap(update_rate, in_axes=(0, None)))(stacked, x)
    single = jax.jit(update_rate)
    rates = []
    for i in range(k):
        cfg = gate_config(
            SWEEP["update"][i],
            tau=SWEEP["tau"][i],
            fusion=SWEEP["fusion"][i],
            abs_after_mean=SWEEP["abs_after_mean"][i],
        )
        one = single(cfg, x)
        for key, value in one.items():
            np.testing.assert_array_equal(np.asarray(batched[key][i]), np.asarray(value), err_msg=f"config {i} {key}")
        rates.append(np.asarray(one["update_rate"]))
    # the sweep is not degenerate: all nine configurations give different rates
    assert len({r.tobytes() for r in rates}) == k


def test_broadcasting_of_sweep_lists():
    stacked, k = stack_gate_configs(update="ttsa3r", tau=np.float32([1.0, 1.5, 2.0]), fusion=["max"])
    assert k == 3
    np.testing.assert_array_equal(np.asarray(stacked.tau), np.float32([1.0, 1.5, 2.0]))
    np.testing.assert_array_equal(np.asarray(stacked.rule), [gates.RULES.index("ttsa3r")] * 3)
    np.testing.assert_array_equal(np.asarray(stacked.fusion), [gates.FUSIONS.index("max")] * 3)
    np.testing.assert_array_equal(np.asarray(stacked.abs_after_mean), [True] * 3)


def test_jit_does_not_retrace_across_configs():
    traces = []

    @jax.jit
    def rate_of(gate, x):
        traces.append(1)  # Python side effect: runs once per trace
        return update_rate(gate, x)["update_rate"]

    x, _ = random_inputs(seed=4)
    results = [
        np.asarray(rate_of(gate_config(u, tau=t, fusion=f, abs_after_mean=a), x)) for u, t, f, a in zip(*SWEEP.values())
    ]
    assert len(traces) == 1, f"traced {len(traces)} times for {len(results)} configs"
    assert len({r.tobytes() for r in results}) == len(results)


# ----------------------------------------------------------------------------------------------------------------
# First frame and NaN safety
# ----------------------------------------------------------------------------------------------------------------


def float_fields(x: GateInputs) -> dict[str, jax.Array]:
    names = ("cand", "prev_cand", "feat", "prev_feat", "logit_mean", "abs_logit_mean")
    return {name: getattr(x, name) for name in names}


def degenerate_first_inputs(first=True) -> GateInputs:
    """Frame-0 style inputs where the official formulas would divide 0 by 0: no state change, zero previous features."""
    x, _ = random_inputs(seed=5)
    return x.replace(prev_cand=x.cand, prev_feat=jnp.zeros_like(x.prev_feat), first=jnp.asarray(first))


@pytest.mark.parametrize("rule", gates.RULES)
def test_first_frame_rate_is_one_without_nans(rule):
    x = degenerate_first_inputs()
    gate = gate_config(rule)
    out = jax.jit(update_rate)(gate, x)
    assert np.all(np.asarray(out["update_rate"]) == 1.0)
    assert np.all(np.asarray(out["temporal_mask"]) == 1.0) and np.all(np.asarray(out["spatial_mask"]) == 1.0)
    for key, value in out.items():
        assert np.all(np.isfinite(np.asarray(value))), f"{key} not finite on a first frame"

    def total(fields):
        return sum(jnp.sum(v) for v in update_rate(gate, x.replace(**fields)).values())

    grads = jax.jit(jax.grad(total))(float_fields(x))
    for name, g in grads.items():
        assert np.all(np.isfinite(np.asarray(g))), f"gradient wrt {name} not finite on a first frame"


def test_gradients_finite_on_regular_frame():
    x, _ = random_inputs(seed=6)
    grads = jax.grad(lambda f: jnp.sum(update_rate(gate_config("ttsa3r"), x.replace(**f))["update_rate"]))(
        float_fields(x)
    )
    for name in ("cand", "prev_cand", "feat", "prev_feat", "logit_mean"):
        g = np.asarray(grads[name])
        assert np.all(np.isfinite(g)) and np.max(np.abs(g)) > 0, f"gradient wrt {name}"


def test_zero_state_change_on_regular_frame_is_finite():
    """Official code gives 0/0 here; the guard treats an all-zero change as a uniform ratio of 1."""
    x = degenerate_first_inputs(first=False)
    out = update_rate(gate_config("taum", tau=1.5), x)
    np.testing.assert_allclose(np.asarray(out["update_rate"]), 1.0 / (1.0 + np.exp(0.5)), rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(out["feat_dissimilarity"]), 1.0)  # zero-norm previous tokens


# ----------------------------------------------------------------------------------------------------------------
# Validation
# ----------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(update="ttt4r"), "unknown update rule 'ttt4r'; valid names: cut3r, ttt3r, ttsa3r, taum, scum"),
        (dict(fusion="sum"), "unknown fusion 'sum'; valid names: mul, avg, max, min"),
        (dict(tau=float("nan")), "tau must be finite"),
        (dict(tau=float("inf")), "tau must be finite"),
        (dict(tau="1.5"), "tau must be a finite real number"),
        (dict(tau=1j), "tau must be a finite real number"),
        (dict(update=3), "unknown update rule 3"),
        (dict(abs_after_mean=1), "abs_after_mean must be True or False"),
    ],
)
def test_gate_config_rejects_bad_values(kwargs, match):
    with pytest.raises(ValueError, match=match.replace("(", r"\(")):
        gate_config(**kwargs)
    with pytest.raises(ValueError, match=match.replace("(", r"\(")):
        stack_gate_configs(**{k: [v] for k, v in kwargs.items()})


def test_bad_config_fails_before_anything_is_traced():
    events = []

    def listener(name, duration, **kwargs):
        events.append(name)

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        jax.jit(lambda v: v * 7.0 - 2.0)(jnp.ones(5))  # positive control: this does trace and compile
        assert any("compile" in e for e in events), "compile events are not observable"
        events.clear()
        for kwargs in (dict(update="nope"), dict(fusion="nope"), dict(tau=float("nan"))):
            with pytest.raises(ValueError):
                gate_config(**kwargs)
        with pytest.raises(ValueError):
            stack_gate_configs(update=["ttsa3r", "taum"], tau=[1.0, 1.5, 2.0])
        assert not [e for e in events if "compile" in e], f"validation traced/compiled: {events}"
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)


def test_stack_rejects_mismatched_lengths():
    with pytest.raises(ValueError, match="length 1 or a common length"):
        stack_gate_configs(update=["ttsa3r", "taum"], tau=[1.0, 1.5, 2.0])
    with pytest.raises(ValueError, match="must not be empty"):
        stack_gate_configs(tau=[])


def test_update_rate_rejects_bad_shapes():
    x, _ = random_inputs()
    with pytest.raises(ValueError, match="logit_mean shape"):
        update_rate(gate_config(), x.replace(logit_mean=x.logit_mean[:, 1:]))
    with pytest.raises(ValueError, match="prev_cand shape"):
        update_rate(gate_config(), x.replace(prev_cand=x.prev_cand[1:]))
    with pytest.raises(ValueError, match="vmap update_rate over stacked configs"):
        update_rate(stack_gate_configs(tau=[1.0, 2.0])[0], x)


def test_tau_has_one_check_for_api_cli_and_eval():
    """tau: finite and >= 0, the same rule in gate_config, sweeps, the run options and the CLI flag."""
    from ttsa3r_jax.app.options import RunOptions
    from ttsa3r_jax.app.options import tau as tau_flag
    from ttsa3r_jax.eval.common import expand_settings

    gate_config("ttsa3r", tau=0.0)
    for bad in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="tau must be"):
            gate_config("ttsa3r", tau=bad)
        with pytest.raises(ValueError, match="tau must be"):
            stack_gate_configs(tau=[1.0, bad])
        with pytest.raises(ValueError, match="tau must be"):
            RunOptions(spec=RunSpec(tau=bad)).validate()
        with pytest.raises(ValueError, match="tau must be"):
            expand_settings(["ttsa3r"], [bad])
        with pytest.raises(argparse.ArgumentTypeError, match="tau must be"):
            tau_flag(str(bad))
