"""Fuzz suite: hostile and damaged checkpoints end in one clear error, in bounded memory and time.

The cases come from ``tests/fuzz_checkpoints.py`` (deterministic, built from the tiny fixture). Two worker
subprocesses (one per core) each build their share one file at a time under ``tmp_path`` and replay it under an
address-space limit; each case goes through what ``ttsa3r convert`` does before writing (``read_official`` then
``state_dict_to_params``).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections import Counter, defaultdict
from pathlib import Path

import pytest
from fuzz_checkpoints import generate

ROOT = Path(__file__).resolve().parents[1]
WORKERS = 2
ADDRESS_SPACE = 6 << 30  # a worker with JAX imported and the tiny model traced maps ~1.8 GiB
CASE_SECONDS = 20.0  # per case (typical: milliseconds; a trace of a new tiny config: seconds)
# RSS high-water mark above the case's starting RSS: converting the tiny model itself peaks at ~235 MiB (its
# overlapping pooled views expand 7 MB of records into 230 MB of parameters); the bombs ask for GiBs (2**31 bytes).
CASE_PEAK = 512 << 20
CLEAR = ("checkpoint_error", "config_error", "conversion_error")
CLI_CASES = ("stride_amplification", "container_bombs", "config_bombs")

pytestmark = pytest.mark.slow  # ~1 min of CPU (two workers), several minutes on a loaded machine


@pytest.fixture(scope="module")
def fuzz_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fuzz")
    t0 = time.perf_counter()
    cases = generate()  # names and builders only; each worker builds its own share, one file at a time
    # the command line on a few hostile files: the first error case of each class below, and the negative width
    cli = [next(c.name for c in cases if c.cls == cls and c.expect == "error") for cls in CLI_CASES]
    cli.append(next(c.name for c in cases if "dec_embed_dim_neg" in c.name))
    procs = []
    for w in range(WORKERS):
        (tmp / f"spec_{w}.json").write_text(
            json.dumps({"worker": w, "workers": WORKERS, "tmp": str(tmp), "cli": cli[w::WORKERS]})
        )
        procs.append(
            subprocess.Popen(
                [
                    sys.executable,
                    str(Path(__file__).with_name("fuzz_checkpoints.py")),
                    "worker",
                    str(tmp / f"spec_{w}.json"),
                    str(tmp / f"results_{w}.jsonl"),
                    str(ADDRESS_SPACE),
                    str(CASE_SECONDS),
                ],
                cwd=ROOT,
                env=dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT)),
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
        )
    # meanwhile, the real console entry point once: exit status 2, one error line, nothing written
    hostile = tmp / "console_case.pth"
    hostile.write_bytes(next(c for c in cases if "enc_depth_1e6" in c.name).data)
    dst = tmp / "out_console"
    console = subprocess.run(
        [sys.executable, "-m", "ttsa3r_jax", "convert", str(hostile), str(dst)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env=dict(os.environ, JAX_PLATFORMS="cpu"),
        timeout=300,
    )
    hostile.unlink()
    errors = []
    for w, proc in enumerate(procs):
        out, err = proc.communicate(timeout=900)
        if proc.returncode != 0:
            errors.append(f"worker {w} exited {proc.returncode}: {err[-3000:]}")
    results = []
    for w in range(WORKERS):
        path = tmp / f"results_{w}.jsonl"
        if path.exists():
            results += [json.loads(line) for line in path.read_text().splitlines()]
    elapsed = time.perf_counter() - t0
    return {
        "cases": cases,
        "results": results,
        "errors": errors,
        "console": console,
        "console_dst": dst,
        "elapsed": elapsed,
        "tmp": tmp,
    }


def test_fuzz_cases_end_in_one_clear_error(fuzz_run):
    assert not fuzz_run["errors"], fuzz_run["errors"]
    cases = fuzz_run["cases"]
    assert len(cases) >= 150
    assert [c.name for c in generate()] == [c.name for c in cases]  # deterministic
    results = {r["name"]: r for r in fuzz_run["results"] if "name" in r}
    assert set(results) == {c.name for c in cases}, "some cases never reported (a worker crashed or was killed)"
    problems = []
    tally: dict[str, Counter] = defaultdict(Counter)
    for case in cases:
        r = results[case.name]
        tally[case.cls][r["outcome"]] += 1
        where = f"{case.name}: {r['outcome']} {r.get('type', '')} {r.get('message', '')[:200]}"
        if r["outcome"] == "ok":
            if case.expect == "error":
                problems.append(f"{where}: loaded, but a clear error was expected")
            elif not r["well_formed"]:
                problems.append(f"{where}: loaded an incomplete or misshaped parameter tree")
            elif case.expect == "ok" and not r["identical"]:
                problems.append(f"{where}: a harmless rewrite loaded different weights or config")
        elif r["outcome"] in CLEAR:
            if case.expect == "ok":
                problems.append(f"{where}: a harmless rewrite was refused")
            if not r["message"].strip():
                problems.append(f"{where}: empty error message")
            if "MemoryError" in r["chain"] or "MemoryError" in r["message"]:
                problems.append(f"{where}: ran out of memory (the address-space limit caught it, not a check)")
        else:
            problems.append(f"{where}\n{r.get('traceback', '')}")
        if r["seconds"] > CASE_SECONDS:
            problems.append(f"{where}: took {r['seconds']:.1f} s")
        if r["peak_over_start"] is not None and r["peak_over_start"] > CASE_PEAK:
            problems.append(f"{where}: peak RSS {r['peak_over_start'] / 2**20:.0f} MiB above its start")
    summary = {cls: dict(c) for cls, c in tally.items()}
    loads = [results[c.name] for c in cases if results[c.name]["outcome"] == "ok"]
    print(
        f"\nfuzz: {len(cases)} cases in {fuzz_run['elapsed']:.1f} s; {len(loads)} loaded (all well-formed, "
        f"{sum(r['identical'] for r in loads)} bit-identical to the fixture); outcomes by class: {json.dumps(summary)}"
    )
    assert not problems, "\n".join(problems[:30])
    loaded = sum(c["ok"] for c in tally.values())
    assert loaded == sum(1 for c in cases if results[c.name]["outcome"] == "ok")
    assert tally["baseline"]["ok"] == 3 and tally["record_shuffles"]["ok"] == 5  # the harmless rewrites load
    # every targeted class is refused in every case
    for cls in (
        "stride_amplification",
        "bad_strides",
        "view_past_storage",
        "container_bombs",
        "config_bombs",
        "wrong_dtypes",
        "structure",
        "truncation",
    ):
        assert tally[cls]["ok"] <= sum(1 for c in cases if c.cls == cls and c.expect != "error"), cls
    assert all(results[c.name]["peak_over_start"] is not None for c in cases[:1]), "VmHWM could not be reset"


def test_fuzz_command_line_gives_one_error_line(fuzz_run):
    clis = [r for r in fuzz_run["results"] if "cli" in r]
    assert len(clis) == len(CLI_CASES) + 1
    for r in clis:
        lines = r["stderr"].strip().splitlines()
        assert r["rc"] == 2, r
        assert len(lines) == 1 and lines[0].startswith("ttsa3r: error: ") and len(lines[0]) > 20, r
        assert not r["dst_exists"], r
    console = fuzz_run["console"]
    lines = console.stderr.strip().splitlines()
    assert console.returncode == 2, console.stderr[-2000:]
    assert len(lines) == 1 and lines[0].startswith("ttsa3r: error: ") and "enc_depth" in lines[0], lines
    assert not fuzz_run["console_dst"].exists()
    left = [p.name for p in fuzz_run["tmp"].iterdir() if p.suffix == ".pth" or "out_" in p.name]
    assert not left, left  # no output directory (partial or not) and no case file left behind
