"""Test set-up: float32 at full matmul precision, the session's model fixtures and the compile report (what tests
share otherwise is in ``tests/helpers.py``)."""

from __future__ import annotations

import os

import jax
import pytest
from helpers import FIXTURES

jax.config.update("jax_default_matmul_precision", "highest")
# The CLI turns JAX's persistent compilation cache on; in the suite it stays off (hermetic, and compile counts
# mean what they say). tests/test_outputs_and_compile.py tests the cache in a subprocess with its own folder.
os.environ.setdefault("TTSA3R_COMPILE_CACHE", "off")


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
