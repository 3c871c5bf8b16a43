"""``benchmarks/accelerator_check.py`` cannot rot: its dry run (CPU, the tiny fixture checkpoint, 64x32) goes through
every case and writes the report; a spent budget skips what is left and says so; a wrong --official path is refused
before anything runs."""

import json
import os
import subprocess
import sys

import pytest
from helpers import FIXTURES

SCRIPT = FIXTURES.parent.parent / "benchmarks" / "accelerator_check.py"
CASES = ("f32 all", "f32 depth+pose", "bf16 all", "bf16 depth+pose", "f32 all B4", "f32 all sweep4")


def _run(tmp_path, *args):
    out = tmp_path / "report.json"
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "--dry-run", "--out", str(out), *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=900,
    )
    return proc, (json.loads(out.read_text()) if out.is_file() else None)


@pytest.mark.slow  # eight tiny-model compiles on CPU (~2.5 min of CPU)
def test_dry_run_measures_every_case(tmp_path):
    proc, report = _run(tmp_path, "--budget", "1200")
    assert proc.returncode == 0, proc.stderr[-3000:]
    env = report["environment"]
    assert env["backend"] == "cpu" and env["cpu_kernel"]["available"] is False
    assert "TTSA3R_CPU_ATTENTION=0" in env["cpu_kernel"]["reason"]
    cases = report["ours"]["64x32"]
    expected = CASES + (
        ("f32 all encode per_view", "f32 all encode batched") if "not" not in report["encode_views"] else ()
    )
    for name in expected:
        assert cases[name]["fps"] > 0 and cases[name]["first_call_s"] > 0, (name, cases[name])
    assert cases["f32 all B4"]["frames"] == 4 * cases["f32 all"]["frames"]
    assert report["official"] == {"skipped": "no --official PATH given"}
    assert "B4 / B1 throughput" in proc.stdout and "sweep4 / one run time" in proc.stdout


def test_a_spent_budget_skips_what_is_left_and_says_so(tmp_path):
    proc, report = _run(tmp_path, "--budget", "0")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert report["checkpoint"]["skipped"].startswith("deadline")
    assert report["parity"]["skipped"] and not any(report["ours"].values())
    assert f"of a {report['budget_s']:.0f} s budget" in proc.stdout


def test_an_official_path_that_is_no_clone_is_refused(tmp_path):
    proc, report = _run(tmp_path, "--official", str(tmp_path / "nowhere"))
    assert proc.returncode == 2 and report is None
    assert "accelerator_check: error:" in proc.stderr and "no such directory" in proc.stderr
