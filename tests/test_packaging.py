"""The wheel's contents, built from the committed files (a clone) with this venv's setuptools: the converter as
``ttsa3r_convert``, one layout of the default model, no fixtures. (``tests/check_wheel.py``, run by ``.ci/run``,
also installs it into a clean venv and runs ``ttsa3r demo`` there.)"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import check_wheel
import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.skipif(shutil.which("git") is None or not (ROOT / ".git").exists(), reason="needs git and a checkout")
def test_the_wheel_ships_the_converter_as_ttsa3r_convert_and_the_default_model_once(tmp_path):
    pytest.importorskip("setuptools")
    subprocess.run(["git", "clone", "--quiet", str(ROOT), str(tmp_path / "src")], check=True)
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(tmp_path / "dist"),
            str(tmp_path / "src"),
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "BuildBackendWarning" not in proc.stderr, proc.stderr[-3000:]
    (wheel,) = (tmp_path / "dist").glob("ttsa3r_jax-*.whl")
    assert check_wheel.check_contents(wheel) == []
