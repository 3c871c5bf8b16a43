"""Shared test set-up: float32 at full matmul precision, golden-file access and the error measure used everywhere."""

from __future__ import annotations

from pathlib import Path

import os

import jax
import numpy as np
import pytest

jax.config.update("jax_default_matmul_precision", "highest")
# The CLI turns JAX's persistent compilation cache on; in the suite it stays off (hermetic, and compile counts
# mean what they say). tests/test_outputs_and_compile.py tests the cache in a subprocess with its own folder.
os.environ.setdefault("TTSA3R_COMPILE_CACHE", "off")

FIXTURES = Path(__file__).parent / "fixtures"
EXAMPLES = Path(__file__).parent.parent / "ttsa3r_jax" / "examples"

# Parity bars, max abs error / max |golden| (issue: 1e-5 for states, 1e-4 for head outputs).
HEAD_KEYS = ("pts3d_in_self_view", "conf_self", "rgb", "camera_pose", "pts3d_in_other_view", "conf")
STATE_BAR = 1e-5
HEAD_BAR = 1e-4
# Encoder tokens: the official float16 rounding of q/k around RoPE turns float32 reordering noise into flipped
# roundings; even a float64 evaluation lands at ~5e-5 of the golden (test_parity_tiny_dpt.test_encoder_tokens).
ENCODER_BAR = 1e-4
# Free-running pose tokens read mean(F_t) and inherit that noise (teacher-forced they meet STATE_BAR).
POSE_FREE_BAR = 3e-5
# Free-running states of the gated tiny_dpt runs: the TTSA3R goldens' decoder outputs come from SDPA (ours: explicit
# softmax, like TTT3R) and F_t carries the noise above; together 1.01e-5 on one frame of tiny_dpt ttsa3r.
FREE_STATE_BAR = 2e-5


def golden(name: str) -> dict:
    with np.load(FIXTURES / name, allow_pickle=False) as f:
        return {k: f[k] for k in f.files}


def rel_err(ours, ref) -> tuple[float, float]:
    """(max abs error, max abs error / max |ref|) over the finite entries of ``ref``; never a mean."""
    ours = np.asarray(ours, np.float64)
    ref = np.asarray(ref, np.float64)
    assert ours.shape == ref.shape, f"shape {ours.shape} != golden {ref.shape}"
    finite = np.isfinite(ref)
    assert finite.any()
    err = np.abs(ours - ref)[finite]
    assert np.isfinite(err).all(), "non-finite values where the golden is finite"
    abs_err = float(err.max())
    return abs_err, abs_err / float(np.abs(ref[finite]).max())


def assert_rel(ours, ref, bar: float, what: str) -> float:
    abs_err, rel = rel_err(ours, ref)
    assert rel <= bar, f"{what}: max abs {abs_err:.3g}, max abs / max |golden| {rel:.3g} > {bar:g}"
    return rel


def max_rel_predictions(a: dict, b: dict, check_focal: bool = True) -> float:
    """Worst relative error over every prediction but the focal: with random weights the Weiszfeld focal is a tiny
    (~1e-3 px), ill-conditioned estimate dominated by pixels with z ~ 0, so 1e-5 changes of the points move it by
    10 %. With ``check_focal`` each focal is instead checked bit for bit against its own points (not possible for
    predictions stacked from several calls, whose focals were estimated in other batch shapes)."""
    from ttsa3r_jax.geometry import estimate_focal_weiszfeld
    for p in (a, b) if check_focal else ():
        np.testing.assert_array_equal(np.asarray(p["focal"]),
                                      np.asarray(estimate_focal_weiszfeld(p["pts3d_in_self_view"])))
    return max(rel_err(a[k], b[k])[1] for k in b if k not in ("focal", "intrinsics"))


@pytest.fixture(scope="session")
def tiny_dpt():
    import ttsa3r_jax
    return ttsa3r_jax.load_model(FIXTURES / "tiny_dpt.pth")


@pytest.fixture(scope="session")
def tiny_linear():
    import ttsa3r_jax
    return ttsa3r_jax.load_model(FIXTURES / "tiny_linear.pth")


def _needs_torch(item) -> bool:
    """A test needs PyTorch when its module imports it at the top (``torch = pytest.importorskip("torch")``), it
    asks for a ``torch`` fixture, or its body calls ``pytest.importorskip("torch")``."""
    import inspect

    if inspect.ismodule(getattr(getattr(item, "module", None), "torch", None)):
        return True
    if "torch" in getattr(item, "fixturenames", ()):
        return True
    try:
        return 'importorskip("torch")' in inspect.getsource(item.function)
    except (AttributeError, OSError, TypeError):
        return False


def pytest_collection_modifyitems(config, items):
    # The `torch` marker (pyproject): `pytest -m "not torch"` runs what needs no PyTorch.
    for item in items:
        if _needs_torch(item):
            item.add_marker(pytest.mark.torch)
    _keep_shard(config, items)


# Where the suite's time goes (it is mostly XLA compiles): backend compile seconds per test, reported at the end
# (with the size of the API's program cache, whose evictions would mean compiling a program twice).
_COMPILE = {"total": 0.0, "count": 0, "per_test": {}}


def _on_duration(event, duration, **_):
    if event == "/jax/core/compile/backend_compile_duration":
        _COMPILE["total"] += duration
        _COMPILE["count"] += 1


jax.monitoring.register_event_duration_secs_listener(_on_duration)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    before = _COMPILE["total"]  # setup (module fixtures included), call and teardown
    yield
    spent = _COMPILE["total"] - before
    if spent > 0:
        _COMPILE["per_test"][item.nodeid] = spent


def pytest_terminal_summary(terminalreporter):
    if not _COMPILE["count"]:
        return
    from ttsa3r_jax import api

    rep = terminalreporter
    rep.write_sep("-", f"XLA compiles in this process: {_COMPILE['count']}, {_COMPILE['total']:.0f} s "
                       f"(subprocesses not counted); API program cache {api._compiled.cache_info()}")
    top = sorted(_COMPILE["per_test"].items(), key=lambda kv: -kv[1])[:15]
    for node, secs in top:
        rep.write_line(f"{secs:7.1f} s  {node}")


# ---------------------------------------------------------------------------------------------------------------
# Suite shards (tests/run_suite.py, `make test`): TTSA3R_TEST_SHARD="i/n" keeps the test modules of shard i of n.
# Whole modules go to one shard (their module fixtures compile once), spread largest first onto the lightest
# shard by the seconds below (measured on the 2-core machine; a module not listed counts _DEFAULT_SECONDS). The
# weights only balance the shards: a stale figure makes one shard finish later, never a test go missing (every
# module lands in exactly one shard; tests/test_run_suite.py checks the split).
MODULE_SECONDS = {  # 2026-12-17, the two-process run of `make test` (each process beside the other)
    "test_api.py": 418, "test_outputs_and_compile.py": 253, "test_batch.py": 207, "test_sharding.py": 206,
    "test_training.py": 154, "test_demo.py": 128, "test_crosscheck_report.py": 106,
    "test_bf16_and_fused_attention.py": 98, "test_streaming.py": 93, "test_global_alignment.py": 90,
    "test_eval_runner.py": 76, "test_fuzz_checkpoints.py": 75, "test_parity_gated.py": 72,
    "test_default_model.py": 71, "test_convert.py": 70, "test_layers_as_products.py": 68, "test_cli.py": 60,
    "test_notebooks.py": 46, "test_parity_tiny_dpt.py": 36, "test_gates.py": 34, "test_parity_tiny_linear.py": 31,
    "test_modules_vs_torch.py": 26, "test_geometry.py": 17, "test_memory.py": 17, "test_viewer.py": 40,
    "test_run_suite.py": 20,  # 2026-12-18: the viewer with Chromium installed (as in CI), the suite-limit tests
}
_DEFAULT_SECONDS = 5


def shard_of_modules(modules, n: int) -> dict:
    """``{module file name: shard index}``: largest first onto the shard with the least seconds so far."""
    load = [0.0] * n
    out = {}
    for name in sorted(modules, key=lambda m: (-MODULE_SECONDS.get(m, _DEFAULT_SECONDS), m)):
        i = min(range(n), key=lambda j: (load[j], j))
        out[name] = i
        load[i] += MODULE_SECONDS.get(name, _DEFAULT_SECONDS)
    return out


def parse_shard(value: str) -> tuple[int, int]:
    try:
        i, n = (int(v) for v in value.split("/"))
    except ValueError:
        raise pytest.UsageError(f"TTSA3R_TEST_SHARD must be 'i/n' (e.g. 0/2), got {value!r}") from None
    if not (n >= 1 and 0 <= i < n):
        raise pytest.UsageError(f"TTSA3R_TEST_SHARD {value!r}: need 0 <= i < n")
    return i, n


def _keep_shard(config, items):
    value = os.environ.get("TTSA3R_TEST_SHARD")
    if not value:
        return
    i, n = parse_shard(value)
    owner = shard_of_modules({item.path.name for item in items}, n)
    keep = [item for item in items if owner[item.path.name] == i]
    drop = [item for item in items if owner[item.path.name] != i]
    if drop:
        config.hook.pytest_deselected(items=drop)
        items[:] = keep
