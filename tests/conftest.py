"""Shared test set-up: float32 at full matmul precision, golden-file access and the error measure used everywhere."""

from __future__ import annotations

import os
from pathlib import Path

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
        np.testing.assert_array_equal(
            np.asarray(p["focal"]), np.asarray(estimate_focal_weiszfeld(p["pts3d_in_self_view"]))
        )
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


# Where the suite's time goes (it is mostly XLA compiles): backend compile seconds per test, reported at the end
# (with the size of the API's program cache, whose evictions would mean compiling a program twice). Under
# pytest-xdist (make test) each worker counts its own and sends the figures to the controller, which reports them.
_COMPILE = {"total": 0.0, "count": 0, "per_test": {}, "caches": []}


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


def _program_cache() -> str:
    import sys

    api = sys.modules.get("ttsa3r_jax.api")  # not imported: no program was cached
    return str(api.chunk_program.cache_info()) if api is not None else "not used"


def pytest_sessionfinish(session):
    workeroutput = getattr(session.config, "workeroutput", None)  # set on an xdist worker only
    if workeroutput is not None:
        workeroutput["ttsa3r_compile"] = dict(
            total=_COMPILE["total"], count=_COMPILE["count"], per_test=_COMPILE["per_test"], cache=_program_cache()
        )


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node, error):
    """xdist controller: add up a finished worker's compile figures."""
    got = getattr(node, "workeroutput", {}).get("ttsa3r_compile")
    if got:
        _COMPILE["total"] += got["total"]
        _COMPILE["count"] += got["count"]
        _COMPILE["per_test"].update(got["per_test"])
        _COMPILE["caches"].append(f"{node.gateway.id}: {got['cache']}")


def pytest_terminal_summary(terminalreporter):
    if not _COMPILE["count"]:
        return
    caches = "; ".join(_COMPILE["caches"]) or _program_cache()
    where = f"{len(_COMPILE['caches'])} workers" if _COMPILE["caches"] else "this process"
    rep = terminalreporter
    rep.write_sep(
        "-",
        f"XLA compiles in {where}: {_COMPILE['count']}, {_COMPILE['total']:.0f} s "
        f"(subprocesses not counted); API program cache {caches}",
    )
    top = sorted(_COMPILE["per_test"].items(), key=lambda kv: -kv[1])[:15]
    for node, secs in top:
        rep.write_line(f"{secs:7.1f} s  {node}")


def eval_parser():
    """The ``ttsa3r eval`` command line alone (its subcommand parsers)."""
    import argparse

    from ttsa3r_jax.eval import cli

    parser = argparse.ArgumentParser(prog="ttsa3r")
    cli.add_eval_parser(parser.add_subparsers(dest="command", required=True))
    return parser


def eval_cli(*argv) -> int:
    """``ttsa3r eval ARGV`` on the tiny checkpoint at size 64, quiet; returns the exit status."""
    from ttsa3r_jax.eval import cli

    args = eval_parser().parse_args(
        ["eval", *map(str, argv), "--checkpoint", str(FIXTURES / "tiny_dpt.pth"), "--size", "64", "--quiet"]
    )
    return cli.run_eval(args)
