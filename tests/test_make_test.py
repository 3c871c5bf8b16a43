"""``make test``: pytest-xdist workers with the suite's hang guards. A test past ``timeout`` (pytest-timeout) fails
with its stack while the suite goes on; a run past ``TEST_TIMEOUT_MIN`` is stopped with exit 124 and says so."""

from __future__ import annotations

import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

pytestmark = pytest.mark.skipif(
    shutil.which("make") is None or shutil.which("timeout") is None, reason="needs make and coreutils timeout"
)


def _make_test(tmp_path, *pytest_args, limit_min=5.0):
    """``make test`` on hanging modules in ``tmp_path`` (outside tests/: neither the project's conftest nor its
    pytest settings apply), with this interpreter's venv and without remaking it."""
    for name in ("a", "b"):
        (tmp_path / f"test_hang_{name}.py").write_text(
            "import time\n\n\ndef test_quick():\n    pass\n\n\ndef test_hangs():\n    time.sleep(600)\n"
        )
    args = " ".join([str(tmp_path), "-p", "no:cacheprovider", *pytest_args])
    cmd = [
        "make",
        "-s",
        "-C",
        str(ROOT),
        "-o",
        ".venv/.installed",
        "test",
        f"BIN={Path(sys.executable).parent}",
        f"TEST_TIMEOUT_MIN={limit_min}",
        f"PYTEST_ARGS={args}",
    ]
    start = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 2, out[-3000:]  # make's status for a failed recipe; the recipe's own is in its line
    return int(out.rsplit("Error ", 1)[1].split()[0]), out, time.monotonic() - start


def test_a_hung_test_fails_with_its_stack_and_the_suite_goes_on(tmp_path):
    rc, out, took = _make_test(tmp_path, "-o", "timeout=3")
    assert rc == 1 and took < 60, (rc, took, out[-3000:])
    assert "2 workers [4 items]" in out  # xdist, whole modules to each worker
    assert out.count("Timeout (>3.0s) from pytest-timeout") >= 2, out[-3000:]
    assert "test_hang_a.py::test_hangs" in out and "test_hang_b.py::test_hangs" in out
    assert "2 failed, 2 passed" in out


def test_a_run_past_the_suite_limit_is_stopped_with_124(tmp_path):
    rc, out, took = _make_test(tmp_path, "-o", "timeout=0", "-o", "faulthandler_timeout=2", limit_min=0.1)
    assert rc == 124 and took < 60, (rc, took, out[-3000:])
    assert "make test: stopped at the suite's limit of 0.1 min" in out
    assert out.count("Timeout (0:00:02)!") >= 2 and "in test_hangs" in out  # faulthandler: where each test stood
