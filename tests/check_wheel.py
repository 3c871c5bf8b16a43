"""The package as a user gets it: the wheel of a fresh clone (committed files only) installed into a clean venv
(no system site-packages, no repository on the path), then ``ttsa3r demo`` run from outside the repository.

    python tests/check_wheel.py [--keep DIR]

Dependencies come through pip's ordinary configuration and cache. Checks the wheel's contents too: the converter
as ``ttsa3r_convert`` (no top-level ``convert``), one layout of the default model, no test fixtures. Exit 0 when
all passed; each step's time is printed. Run by ``.ci/run`` after the suite (it takes minutes: installing jax and
the other dependencies into a new venv, then the demo's two compiles).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MAX_WHEEL_MB = 20.0


def _run(cmd, **kw):
    t0 = time.monotonic()
    proc = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, **kw)
    if proc.returncode:
        raise SystemExit(
            f"check_wheel: {' '.join(map(str, cmd))} failed ({proc.returncode}):\n"
            f"{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
        )
    return proc, time.monotonic() - t0


def check_contents(wheel: Path) -> list:
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names}
    problems = []
    if "ttsa3r_convert" not in tops or "convert" in tops:
        problems.append(f"top-level packages {sorted(tops)}: want ttsa3r_convert and no convert")
    model = sorted(n for n in names if n.startswith("ttsa3r_jax/examples/default_model/"))
    if model != [
        "ttsa3r_jax/examples/default_model/cut3r_small_synthetic.pth",
        "ttsa3r_jax/examples/default_model/model_card.json",
    ]:
        problems.append(f"default model files: {model}")
    if any(n.endswith("tiny_dpt.pth") or n.startswith("tests/") for n in names):
        problems.append("test fixtures in the wheel")
    for needed in (
        "ttsa3r_jax/examples/synthetic_room/ground_truth.npz",
        "ttsa3r_jax/kernels/attention_cpu.cc",
        "ttsa3r_jax/examples/frame_0001.jpg",
    ):
        if needed not in names:
            problems.append(f"missing {needed}")
    size_mb = wheel.stat().st_size / 2**20
    if size_mb > MAX_WHEEL_MB:
        problems.append(f"wheel is {size_mb:.1f} MiB (> {MAX_WHEEL_MB})")
    return problems


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--keep", default=None, help="work in DIR and keep it (default: a temporary folder)")
    args = ap.parse_args(argv)
    work = Path(args.keep or tempfile.mkdtemp(prefix="ttsa3r_wheel_"))
    work.mkdir(parents=True, exist_ok=True)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    base = getattr(sys, "_base_executable", sys.executable)  # the interpreter behind this venv
    try:
        src, dist, venv = work / "src", work / "dist", work / "venv"
        for d in (src, dist, venv):
            shutil.rmtree(d, ignore_errors=True)
        _, t = _run(["git", "clone", "--quiet", ROOT, src], env=env)
        print(f"clone: {t:.0f} s", flush=True)
        _, t = _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", dist, src], env=env)
        (wheel,) = dist.glob("ttsa3r_jax-*.whl")
        print(f"wheel: {wheel.name}, {wheel.stat().st_size / 2**20:.1f} MiB, {t:.0f} s", flush=True)
        problems = check_contents(wheel)
        if problems:
            raise SystemExit("check_wheel: " + "; ".join(problems))
        _run([base, "-m", "venv", venv], env=env)
        py = venv / "bin" / "python"
        _, t = _run([py, "-m", "pip", "install", "-q", wheel], env=env)
        print(f"install into a clean venv: {t:.0f} s", flush=True)
        outside = work / "elsewhere"
        outside.mkdir(exist_ok=True)
        probe = (
            "import importlib.util, sys, ttsa3r_jax, ttsa3r_convert; "
            "assert importlib.util.find_spec('convert') is None, 'a top-level convert module'; "
            "assert 'site-packages' in ttsa3r_jax.__file__, ttsa3r_jax.__file__; print(ttsa3r_jax.__file__)"
        )
        proc, _ = _run([py, "-c", probe], cwd=outside, env=env)
        print(f"imports from {proc.stdout.strip()}", flush=True)
        proc, t = _run(
            [venv / "bin" / "ttsa3r", "demo", "--out", outside / "demo", "--quiet"],
            cwd=outside,
            env=dict(env, TTSA3R_COMPILE_CACHE="off"),
        )
        metrics = json.loads((outside / "demo" / "metrics.json").read_text())
        print(
            f"ttsa3r demo: {t:.0f} s, trained Abs Rel {metrics['trained']['abs_rel']:.3f} vs random "
            f"{metrics['random']['abs_rel']:.3f}",
            flush=True,
        )
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)
    print("check_wheel: ok")
    return 0


if __name__ == "__main__":
    sys.exit(main())
