"""``ttsa3r batch``: a manifest of videos / image folders with the tiny model, compared with ``ttsa3r run``.

Inputs at --size 64: a 4-frame video and a 3-image folder (both 64x32 at model resolution, one group), a folder of
two square images (64x48, its own group) and a corrupt video. The module runs one in-process batch; the slow
tests add a killed-and-resumed run and a two-process run (local coordinator on 127.0.0.1).
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from ttsa3r_jax.app.batch import output_names, process_share, read_manifest
from ttsa3r_jax.app.cli import main

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
TINY = HERE / "fixtures" / "tiny_dpt.pth"
EXAMPLES = ROOT / "ttsa3r_jax" / "examples"
COMMON = ["--checkpoint", str(TINY), "--size", "64", "--chunk-size", "4", "--stride", "1", "--quiet"]
# streamed chunks vs one batched reconstruct call: the bar of test_cli's chunked-run test
BAR = 1e-4


def _write_video(path: Path, n: int, w: int = 96, h: int = 48) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (w, h))
    assert writer.isOpened()
    rng = np.random.default_rng(1)
    yy, xx = np.mgrid[0:h, 0:w]
    for k in range(n):
        frame = np.stack([(xx * 2 + 9 * k) % 256, (yy * 4 + 5 * k) % 256, (xx + yy + 7 * k) % 256], -1)
        writer.write(np.clip(frame + rng.normal(0, 8, frame.shape), 0, 255).astype(np.uint8))
    writer.release()


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("batch_inputs")
    _write_video(root / "clipA.avi", 4)
    (root / "folderB").mkdir()
    for p in sorted(EXAMPLES.glob("*.jpg"))[:3]:
        shutil.copy(p, root / "folderB" / p.name)
    (root / "square").mkdir()
    for k, p in enumerate(sorted(EXAMPLES.glob("*.jpg"))[3:5]):
        img = cv2.imread(str(p))
        cv2.imwrite(str(root / "square" / f"sq_{k}.png"), cv2.resize(img[:, : img.shape[0]], (48, 48)))
    (root / "broken.avi").write_bytes(b"this is not a video" * 64)
    manifest = root / "manifest.txt"
    manifest.write_text("# two 64x32 inputs, a square one, a corrupt video\nclipA.avi\nfolderB\n\nbroken.avi\nsquare\n")
    return root, manifest


def _summary(out: Path) -> dict:
    with open(out / "summary.csv", newline="") as f:
        return {Path(r["input"]).name: r for r in csv.DictReader(f)}


@pytest.fixture(scope="module")
def batch_run(inputs, tmp_path_factory):
    root, manifest = inputs
    out = tmp_path_factory.mktemp("batch") / "out"
    rc = main(["batch", str(manifest), "--out", str(out)] + COMMON)
    return out, rc


@pytest.fixture(scope="module")
def run_outputs(inputs, tmp_path_factory):
    """``ttsa3r run --no-state`` of the two 64x32 inputs: what the batch must have written for them (a batch's
    reconstruct call keeps no streaming state to save)."""
    root, _ = inputs
    base = tmp_path_factory.mktemp("runs")
    for name in ("clipA.avi", "folderB"):
        assert (
            main(
                ["run", os.path.normpath(str(root / name)), "--out", str(base / name.split(".")[0]), "--no-state"]
                + COMMON
            )
            == 0
        )
    return base


# ---------------------------------------------------------------------------------------------------------------------
# comparing two output folders
# ---------------------------------------------------------------------------------------------------------------------


def _files(d: Path) -> set:
    return {str(p.relative_to(d)) for p in d.rglob("*") if p.is_file()}


def _numbers_close(a: str, b: str, what: str) -> None:
    ta, tb = a.split(), b.split()
    assert len(ta) == len(tb), what
    for x, y in zip(ta, tb):
        x, y = x.strip(',[]{}"'), y.strip(',[]{}"')
        try:
            fx, fy = float(x), float(y)
        except ValueError:
            assert x == y, f"{what}: {x!r} != {y!r}"
            continue
        assert abs(fx - fy) <= BAR * max(1.0, abs(fy)), f"{what}: {fx} vs {fy}"


def assert_same_run_output(got: Path, ref: Path, bar: float = BAR) -> None:
    assert _files(got) == _files(ref)
    with np.load(got / "predictions.npz") as zg, np.load(ref / "predictions.npz") as zr:
        assert sorted(zg.files) == sorted(zr.files)
        for k in zr.files:
            g, r = zg[k], zr[k]
            assert g.dtype == r.dtype and g.shape == r.shape, k
            if k in ("source_index", "timestamp", "focal_replaced"):
                np.testing.assert_array_equal(g, r, err_msg=k)
            else:
                r64 = r.astype(np.float64)
                err = np.max(np.abs(g.astype(np.float64) - r64)) / max(1.0, np.max(np.abs(r64)))
                assert err <= bar, (k, err)
    for name in sorted(_files(ref)):
        if name.startswith("images/"):
            assert (got / name).read_bytes() == (ref / name).read_bytes(), name
        elif name.startswith("depth/"):
            dg, dr = (cv2.imread(str(d / name), cv2.IMREAD_UNCHANGED).astype(np.int64) for d in (got, ref))
            assert np.max(np.abs(dg - dr)) <= 1, name  # uint16 counts: at most one count of rounding
        elif name.endswith(".png"):
            a, b = (cv2.imread(str(d / name)).astype(np.int64) for d in (got, ref))
            assert a.shape == b.shape, name
            # colour-mapped previews and the summary plot: a rounding flip moves a pixel by a colour-map step
            differ = np.abs(a - b).max(axis=-1)
            assert (differ > 0).mean() <= 0.01, name
            if "preview" in name:
                assert differ.max() <= 8, name
        elif name.endswith((".txt", ".json")) and name != "run_info.json":
            _numbers_close((got / name).read_text(), (ref / name).read_text(), name)
    ig, ir = (json.loads((d / "run_info.json").read_text()) for d in (got, ref))
    for key in ("timing", "created_unix", "device"):
        ig.pop(key), ir.pop(key)
    ig["options"].pop("progress"), ir["options"].pop("progress")
    assert ig == ir
    pg, pr = (_read_ply(d / "pointcloud.ply") for d in (got, ref))
    assert pg.shape == pr.shape  # same points kept by the confidence filter and the sample
    for c in ("red", "green", "blue"):
        np.testing.assert_array_equal(pg[c], pr[c])
    for c in "xyz":
        assert np.max(np.abs(pg[c] - pr[c])) <= BAR * max(1.0, np.max(np.abs(pr[c]))), c
    (jg, bg), (jr, br) = (_read_glb(d / "scene.glb") for d in (got, ref))
    assert len(bg) == len(br) and jg.keys() == jr.keys()
    assert [a["count"] for a in jg["accessors"]] == [a["count"] for a in jr["accessors"]]


def _read_ply(path: Path) -> np.ndarray:
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    n = int(next(line.split()[2] for line in data[:end].decode().splitlines() if line.startswith("element vertex")))
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    return np.frombuffer(data, dtype, count=n, offset=end)


def _read_glb(path: Path) -> tuple[dict, bytes]:
    data = path.read_bytes()
    n_json = int.from_bytes(data[12:16], "little")
    gltf = json.loads(data[20 : 20 + n_json])
    return gltf, data[20 + n_json + 8 :]


# ---------------------------------------------------------------------------------------------------------------------
# the tests
# ---------------------------------------------------------------------------------------------------------------------


def test_manifest_names_and_shares(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "a").mkdir()
    (tmp_path / "clip.mp4").write_bytes(b"")
    m = tmp_path / "list.txt"
    m.write_text("# comment\na\n  b  \n\nx/a\nclip.mp4\na\n")
    got = read_manifest(m)
    assert got == [str(tmp_path / p) for p in ("a", "b", "x/a", "clip.mp4")]
    names = output_names(got)
    assert names[1] == "b" and names[3] == "clip"
    assert names[0].startswith("a-") and names[2].startswith("a-") and names[0] != names[2]
    assert output_names(["x/frames/*.jpg", "y/my clip.mp4"]) == ["frames", "my_clip"]
    assert sorted(read_manifest(str(tmp_path / "*"))) == sorted(str(p) for p in tmp_path.iterdir())
    shares = [process_share(7, 3, i) for i in range(3)]
    assert sorted(sum(shares, [])) == list(range(7)) and shares[1] == [1, 4]
    with pytest.raises(ValueError, match="lists no inputs"):
        (tmp_path / "empty.txt").write_text("# nothing\n")
        read_manifest(tmp_path / "empty.txt")
    with pytest.raises(FileNotFoundError):
        read_manifest(tmp_path / "missing.txt")


def test_usage_errors(tmp_path, capsys):
    assert main(["batch", str(tmp_path / "nope.txt"), "--out", str(tmp_path / "o")] + COMMON) == 2
    assert main(["batch", str(tmp_path), "--out", str(tmp_path / "o")] + COMMON) == 2
    assert main(["batch", "x", "--out", str(tmp_path / "o"), "--coordinator", "127.0.0.1:1"] + COMMON) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("ttsa3r: error: ") for line in err), err
    assert "needs --num-processes" in err[2]
    assert not (tmp_path / "o").exists()


@pytest.mark.slow  # the module's batch run: three compiles of the tiny model
def test_broken_input_reported_rest_finished(batch_run, capsys):
    out, rc = batch_run
    assert rc == 1  # some input failed
    rows = _summary(out)
    assert list(rows) == ["clipA.avi", "folderB", "broken.avi", "square"]  # manifest order
    assert rows["broken.avi"]["status"] == "failed" and "broken.avi" in rows["broken.avi"]["error"]
    for name, frames in (("clipA.avi", 4), ("folderB", 3), ("square", 2)):
        assert rows[name]["status"] == "ok" and rows[name]["error"] == "", rows[name]
        assert int(rows[name]["frames"]) == frames and float(rows[name]["fps"]) > 0
        assert (out / rows[name]["output"] / "run_info.json").is_file()
    assert not (out / "broken").exists()
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no staging folders left
    with np.load(out / "square" / "predictions.npz") as z:
        assert z["depth"].shape == (2, 48, 64)  # square frames crop to 4:3 at model resolution


@pytest.mark.slow  # the module's batch run: three compiles of the tiny model
def test_outputs_equal_ttsa3r_run(batch_run, run_outputs):
    out, _ = batch_run
    assert_same_run_output(out / "clipA", run_outputs / "clipA")
    assert_same_run_output(out / "folderB", run_outputs / "folderB")


@pytest.mark.slow  # the module's batch run: three compiles of the tiny model
def test_rerun_skips_finished_and_redoes_unfinished(batch_run, inputs, tmp_path):
    """A resumed run: finished inputs untouched, an unfinished one (its folder missing, a killed run's staging
    folder left) redone."""
    out, _ = batch_run
    root, manifest = inputs
    work = tmp_path / "out"
    shutil.copytree(out, work)
    shutil.rmtree(work / "folderB")
    (work / ".folderB.partial-killed").mkdir()
    (work / ".folderB.partial-killed" / "junk.raw").write_bytes(b"x")
    before = {n: (work / n / "run_info.json").stat().st_mtime_ns for n in ("clipA", "square")}
    rc = main(["batch", str(manifest), "--out", str(work)] + COMMON)
    assert rc == 1  # the broken input still fails
    rows = _summary(work)
    assert rows["clipA.avi"]["status"] == "skipped" and rows["square"]["status"] == "skipped"
    assert rows["clipA.avi"]["frames"] == "4"
    assert rows["folderB"]["status"] == "ok" and rows["broken.avi"]["status"] == "failed"
    assert {n: (work / n / "run_info.json").stat().st_mtime_ns for n in ("clipA", "square")} == before
    assert not (work / ".folderB.partial-killed").exists()
    assert_same_run_output(work / "folderB", out / "folderB")


@pytest.mark.slow  # the module's batch run: three compiles of the tiny model
def test_all_good_exit_zero(inputs, batch_run, tmp_path):
    """Every input finished (here: all skipped) -> exit status 0; a glob works as the manifest."""
    out, _ = batch_run
    root, _ = inputs
    work = tmp_path / "out"
    shutil.copytree(out, work)
    assert main(["batch", str(root / "[cfs]*"), "--out", str(work)] + COMMON) == 0
    rows = _summary(work)
    assert set(rows) == {"clipA.avi", "folderB", "square"} and {r["status"] for r in rows.values()} == {"skipped"}


def _cli(*args) -> list:
    return [sys.executable, "-m", "ttsa3r_jax", "batch", *map(str, args)]


@pytest.fixture(scope="module")
def xla_cache(tmp_path_factory):
    """One persistent compilation cache for this module's ``ttsa3r batch`` subprocesses (fresh per pytest run),
    as the CLI has by default: a later process loads the programs an earlier one compiled."""
    return tmp_path_factory.mktemp("xla_cache")


def _env(cache, **extra) -> dict:
    env = dict(os.environ, TTSA3R_COMPILE_CACHE=str(cache), JAX_PLATFORMS="cpu", **extra)
    env.pop("XLA_FLAGS", None)
    return env


def _finished_folders(out: Path) -> list:
    """Committed input folders (a hidden .NAME.partial-* staging folder may hold run_info.json too)."""
    return [p.parent for p in out.glob("*/run_info.json") if not p.parent.name.startswith(".")]


@pytest.mark.slow
def test_killed_run_resumes_without_redoing(inputs, batch_run, tmp_path, xla_cache):
    """SIGKILL a batch process once its first input is finished; the rerun skips that input, does the rest."""
    root, manifest = inputs
    out = tmp_path / "out"
    proc = subprocess.Popen(
        _cli(manifest, "--out", out, *COMMON),
        env=_env(xla_cache),
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.time() + 600
        done = []
        while time.time() < deadline and proc.poll() is None:
            done = _finished_folders(out)
            if done:
                break
            time.sleep(0.05)
        assert done, f"no input finished before the deadline (rc {proc.poll()})"
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    first = done[0]
    stamp = (first / "run_info.json").stat().st_mtime_ns
    finished = {p.name for p in _finished_folders(out)}
    assert len(finished) < 3, "the kill came too late to leave work undone"
    rc = main(["batch", str(manifest), "--out", str(out)] + COMMON)
    assert rc == 1
    rows = _summary(out)
    for name in ("clipA.avi", "folderB", "square"):
        want = "skipped" if rows[name]["output"] in finished else "ok"
        assert rows[name]["status"] == want, rows[name]
    assert (first / "run_info.json").stat().st_mtime_ns == stamp
    assert not [p for p in out.iterdir() if p.name.startswith(".")]
    for name in ("clipA", "folderB", "square"):
        assert_same_run_output(out / name, batch_run[0] / name)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_equal_one(inputs, batch_run, tmp_path, xla_cache):
    """Two local processes (jax.distributed, coordinator on 127.0.0.1) split the manifest; outputs and summary
    equal the one-process run's."""
    root, manifest = inputs
    out = tmp_path / "out"
    port = _free_port()
    procs = [
        subprocess.Popen(
            _cli(
                manifest,
                "--out",
                out,
                *COMMON,
                "--coordinator",
                f"127.0.0.1:{port}",
                "--num-processes",
                2,
                "--process-id",
                i,
            ),
            env=_env(xla_cache),
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    results = [p.communicate(timeout=900) for p in procs]
    codes = [p.returncode for p in procs]
    # process 0 (clipA, broken.avi) and process 1 (folderB, square): process 0 saw the failure
    assert codes[0] == 1 and codes[1] == 0, (codes, results)
    assert "broken.avi" in results[0][1]
    ref = batch_run[0]
    got, want = _summary(out), _summary(ref)
    assert list(got) == list(want)
    for name in want:
        assert got[name]["status"] == want[name]["status"] and got[name]["frames"] == want[name]["frames"]
    for name in ("clipA", "folderB", "square"):  # the same programs ran: equal to float32 rounding
        assert_same_run_output(out / name, ref / name, bar=1e-6)


def test_distributed_setup_from_flags_and_env(monkeypatch):
    import argparse

    from ttsa3r_jax.app.distributed import setup_from_args
    from ttsa3r_jax.errors import UserError

    def ns(**kw):
        base = dict(coordinator=None, num_processes=None, process_id=None, distributed=False)
        return argparse.Namespace(**{**base, **kw})

    for var in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
        monkeypatch.delenv(var, raising=False)
    assert not setup_from_args(ns()).enabled  # one process: nothing initialised
    s = setup_from_args(ns(coordinator="127.0.0.1:1234", num_processes=2, process_id=1))
    assert s.enabled and (s.coordinator, s.num_processes, s.process_id) == ("127.0.0.1:1234", 2, 1)
    monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "10.0.0.1:999")
    monkeypatch.setenv("JAX_NUM_PROCESSES", "4")
    monkeypatch.setenv("JAX_PROCESS_ID", "3")
    s = setup_from_args(ns())
    assert (s.coordinator, s.num_processes, s.process_id) == ("10.0.0.1:999", 4, 3)
    s = setup_from_args(ns(process_id=0))  # flags win over the environment
    assert s.process_id == 0 and s.num_processes == 4
    assert setup_from_args(ns(distributed=True, coordinator=None)).auto
    for kw, msg in (
        (dict(process_id=4), "process-id"),
        (dict(coordinator="nohost"), "HOST:PORT"),
        (dict(num_processes=0), "num-processes"),
    ):
        with pytest.raises(UserError, match=msg):
            setup_from_args(ns(**kw))
    monkeypatch.setenv("JAX_NUM_PROCESSES", "two")
    with pytest.raises(UserError, match="JAX_NUM_PROCESSES"):
        setup_from_args(ns())
    monkeypatch.delenv("JAX_COORDINATOR_ADDRESS")
    monkeypatch.setenv("JAX_NUM_PROCESSES", "2")
    with pytest.raises(UserError, match="needs --coordinator"):
        setup_from_args(ns())
