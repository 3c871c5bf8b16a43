"""Fuzz suite: hostile and damaged camera files and saved states end in one clear error, never a traceback and never
a silently wrong result.

For each reader (TUM, COLMAP ``images.txt`` + ``cameras.txt``, nerfstudio ``transforms.json``, an intrinsics file
and ``--intrinsics`` text, a run's ``state/cameras.json`` and ``stream.json``) a seeded generator damages a valid
file: truncations, byte flips, bytes that are not UTF-8, binary data, wrong token counts, out-of-range values,
wrong JSON types at every field, deep nesting, huge numbers, duplicate keys. Each case must end in a
:class:`UserError` (or, where the damage may leave a valid file, read a well-formed result), quickly and in bounded
memory. A few go through the command line: exit 2, one ``ttsa3r: error:`` line, nothing written. The saved state's
own orbax folder is damaged file by file in a slow test (it needs a stream of the tiny model).
"""

from __future__ import annotations

import copy
import json
import random
import shutil
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from helpers import FIXTURES

from ttsa3r_jax.app import exports
from ttsa3r_jax.app import known_cameras as kc
from ttsa3r_jax.app.query_job import read_cameras_meta
from ttsa3r_jax.errors import UserError
from ttsa3r_jax.geometry import quaternion_to_rotation
from ttsa3r_jax.streaming import read_stream_meta

SEED = 0
CASE_SECONDS = 2.0  # per case (typical: a millisecond)
CASE_PEAK = 64 << 20  # Python allocations per case (the files are kilobytes)
N = 6
PATHS_PER_FILE = 14  # JSON fields given wrong types and values, drawn per file (transforms.json has ~130)


def _cameras():
    rng = np.random.default_rng(SEED)
    q = rng.normal(size=(N, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    c2w = np.tile(np.eye(4), (N, 1, 1))
    c2w[:, :3, :3] = quaternion_to_rotation(q)
    c2w[:, :3, 3] = rng.normal(size=(N, 3))
    k = np.tile(np.array([[50.0, 0, 32], [0, 50.0, 16], [0, 0, 1]]), (N, 1, 1))
    return c2w, k


def _base_files(root: Path) -> dict[str, Path]:
    """One valid file per reader, written by the run's own exporters where it has one."""
    c2w, k = _cameras()
    names = [f"frame_{i:05d}.png" for i in range(N)]
    exports.write_tum(root / "traj.txt", c2w)
    exports.write_colmap_text(root / "colmap", c2w, k, (32, 64), names)
    exports.write_transforms_json(root / "transforms.json", c2w, k, (32, 64), [f"images/{n}" for n in names])
    (root / "intrinsics.txt").write_text("# fx fy cx cy\n50 50 32 16\n")
    (root / "cameras.json").write_text(
        json.dumps(
            {
                "frame_size": [32, 64],
                "intrinsics": k[0].tolist(),
                "size": 64,
                "square_ok": False,
                "source_size": [480, 640],
                "input_to_run": np.linalg.inv(c2w[0]).tolist(),
            }
        )
    )
    stream = root / "stream"
    (stream / "state").mkdir(parents=True)
    (stream / "stream.json").write_text(
        json.dumps(
            {
                "frame_size": [32, 64],
                "frames_seen": 6,
                "passes": {"index": 0, "start": 0, "first_frames": 6},
                "settings": {"update": "ttt3r", "tau": 1.5},
                "weights_digest": "0" * 32,
            }
        )
    )
    return {
        "tum": root / "traj.txt",
        "colmap_images": root / "colmap" / "images.txt",
        "colmap_cameras": root / "colmap" / "cameras.txt",
        "transforms": root / "transforms.json",
        "intrinsics_file": root / "intrinsics.txt",
        "cameras_json": root / "cameras.json",
        "stream_json": stream / "stream.json",
    }


def _read(reader: str, files: dict[str, Path]):
    """What the command line does with the file of ``reader``."""
    if reader in ("tum", "transforms"):
        return kc.read_trajectory(files[reader])
    if reader in ("colmap_images", "colmap_cameras"):
        return kc.read_trajectory(files["colmap_images"])
    if reader == "intrinsics_file":
        return kc.parse_intrinsics(str(files[reader]), N)
    if reader == "cameras_json":
        return read_cameras_meta(files[reader])
    return read_stream_meta(files[reader].parent)


def _json_paths(value, prefix=()):
    if isinstance(value, dict):
        for k, v in value.items():
            yield prefix + (k,)
            yield from _json_paths(v, prefix + (k,))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield prefix + (i,)
            yield from _json_paths(v, prefix + (i,))


def _set(doc, path, value):
    doc = copy.deepcopy(doc)
    node = doc
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value
    return doc


# fields a reader does not read (distortion, free-form settings): any value is fine there
_UNREAD = {
    "transforms": {"k1", "k2", "p1", "p2"},
    "stream_json": {"settings", "first_frames"},
    "cameras_json": set(),
}
# fields that may be null
_NULLABLE = {"source_size", "input_to_run", "first_frames"}


def generate(files: dict[str, Path]) -> list[tuple[str, str, str, bytes, str]]:
    """``(name, reader, class, bytes, expect)``: ``expect`` is "error", "ok" (reads what the valid file reads) or
    "any" (an error, or a well-formed result: random damage may hit bytes that do not matter)."""
    rng = random.Random(SEED)
    cases = []
    for reader, path in files.items():
        data = path.read_bytes()

        def add(cls, blob, expect, tag="", reader=reader):
            cases.append((f"{reader}/{cls}{tag}", reader, cls, blob, expect))

        add("baseline", data, "ok")
        add("bom", b"\xef\xbb\xbf" + data, "ok")
        add("crlf", data.replace(b"\n", b"\r\n"), "ok")
        add("empty", b"", "error")
        add("binary", bytes(rng.randrange(256) for _ in range(512)), "error")
        for i in range(3):
            at = rng.randrange(len(data))
            add("not_utf8", data[:at] + b"\xff\xfe" + data[at:], "error", f"_{i}")
            add("nul_byte", data[:at] + b"\x00" + data[at:], "error", f"_{i}")
            add("latin1_name", data[:at] + "é".encode("latin-1") + data[at:], "error", f"_{i}")
        for i in range(8):
            add("truncation", data[: rng.randrange(len(data))], "any", f"_{i}")
        for i in range(12):
            b = bytearray(data)
            for _ in range(rng.randrange(1, 4)):
                j = rng.randrange(len(b))
                b[j] ^= 1 << rng.randrange(8)
            add("byte_flip", bytes(b), "any", f"_{i}")
        if path.suffix == ".json":
            doc = json.loads(data)
            unread = _UNREAD.get(reader, set())
            paths = list(_json_paths(doc))
            paths = sorted(rng.sample(paths, min(len(paths), PATHS_PER_FILE)), key=paths.index)
            for p in paths:
                orig = _value(doc, p)
                for j, bad in enumerate(("x", None, True, [], {}, -1, 0.5)):
                    if type(bad) is type(orig) or (isinstance(orig, float) and type(bad) is int):
                        continue
                    if isinstance(orig, (int, float)) and isinstance(bad, (int, float)) and not isinstance(bad, bool):
                        continue  # a number for a number: out_of_range below
                    expect = "any" if set(p) & unread or (bad is None and p[-1] in _NULLABLE) else "error"
                    add("wrong_type", json.dumps(_set(doc, p, bad)).encode(), expect, f"_{_p(p)}_{j}")
            for p in paths:
                orig = _value(doc, p)
                if isinstance(orig, (int, float)) and not isinstance(orig, bool) and not set(p) & unread:
                    for j, bad in enumerate((float("nan"), float("inf"), 10**400, -(10**30))):
                        blob = _replace_value(doc, p, bad)
                        add("out_of_range", blob, "any" if j == 3 else "error", f"_{_p(p)}_{j}")
            for key in list(doc) if isinstance(doc, dict) else []:
                expect = (
                    "any" if key in unread or key in ("passes", "camera_model", "k1", "k2", "p1", "p2") else "error"
                )
                if reader == "transforms" and key in ("fl_x", "fl_y", "cx", "cy", "w", "h"):
                    expect = "any"  # without intrinsics the trajectory is still valid (when all go)
                add("missing_field", json.dumps({k: v for k, v in doc.items() if k != key}).encode(), expect, f"_{key}")
            add("deep_nesting", b'{"frames": ' + b"[" * 100_000 + b"]" * 100_000 + b"}", "error")
            add("deep_nesting_shallow", b'{"frames": ' + b"[" * 40 + b"]" * 40 + b"}", "error")
            add("huge_int", data.replace(b"6", b"6" + b"9" * 5000, 1), "error" if b"6" in data else "any")
            add("duplicate_key", b'{"a": 1, "a": 2, ' + data.lstrip()[1:], "error")
            add("not_an_object", b"[1, 2, 3]", "error")
        else:
            lines = data.decode().split("\n")
            data_lines = [i for i, ln in enumerate(lines) if ln.strip() and not ln.startswith("#")]
            for i in range(4):
                j = rng.choice(data_lines)
                toks = lines[j].split()
                cut = lines[:j] + [" ".join(toks[:-1])] + lines[j + 1 :]
                add("wrong_count", "\n".join(cut).encode(), "error", f"_fewer_{i}")
                more = lines[:j] + [lines[j] + " 7"] + lines[j + 1 :]
                add("wrong_count", "\n".join(more).encode(), "error", f"_more_{i}")
            for i, bad in enumerate(("nan", "inf", "1e999", "1_0", "0x10", "١٢")):
                j = rng.choice(data_lines)
                toks = lines[j].split()
                t = rng.randrange(1, len(toks)) if reader != "colmap_images" else rng.randrange(1, 8)
                toks[t] = bad
                add("out_of_range", "\n".join(lines[:j] + [" ".join(toks)] + lines[j + 1 :]).encode(), "error", f"_{i}")
            add("only_comments", b"# nothing\n\n# here\n", "error")
    # targeted values: the same checks whichever file the intrinsics come from
    cams = files["colmap_cameras"].read_text()
    for bad, why in (("-50", "neg_focal"), ("0", "zero_focal"), ("nan", "nan_focal")):
        add_case = cams.replace("PINHOLE 64 32 50", f"PINHOLE 64 32 {bad}")
        cases.append((f"colmap_cameras/value_{why}", "colmap_cameras", "out_of_range", add_case.encode(), "error"))
    for i, w in enumerate(("0", "-64", "64.5")):
        blob = cams.replace("PINHOLE 64 32", f"PINHOLE {w} 32").encode()
        cases.append((f"colmap_cameras/size_{i}", "colmap_cameras", "out_of_range", blob, "error"))
    cases.append(
        (
            "colmap_cameras/unknown_model",
            "colmap_cameras",
            "wrong_type",
            cams.replace("PINHOLE", "SUPERCAM").encode(),
            "error",
        )
    )
    cases.append(
        (
            "colmap_cameras/fisheye_model",
            "colmap_cameras",
            "wrong_type",
            cams.replace("PINHOLE 64 32 50 50 32 16", "OPENCV_FISHEYE 64 32 50 50 32 16 0 0 0 0").encode(),
            "error",
        )
    )
    meta = json.loads(files["transforms"].read_text())
    for key, bad in (("fl_x", -50.0), ("fl_y", 0.0), ("cx", float("nan")), ("w", 0), ("h", -3)):
        cases.append(
            (f"transforms/value_{key}", "transforms", "out_of_range", _replace_value(meta, (key,), bad), "error")
        )
    for i, text in enumerate(("0 50 32 16", "50 -1 32 16", "50 50 nan 16", "1 0 0\n0 1 0\n0 0 2", "50 50 32")):
        cases.append((f"intrinsics_file/value_{i}", "intrinsics_file", "out_of_range", text.encode(), "error"))
    return cases


def _value(doc, path):
    for p in path:
        doc = doc[p]
    return doc


def _p(path) -> str:
    return ".".join(str(p) for p in path)


def _replace_value(doc, path, bad) -> bytes:
    """``doc`` as JSON with the value at ``path`` written as ``bad`` (NaN/Infinity and huge integers as Python's
    json writes them)."""
    marker = "__FUZZ_VALUE__"
    text = json.dumps(_set(doc, path, marker))
    literal = None
    if isinstance(bad, float) and not np.isfinite(bad):
        literal = "NaN" if bad != bad else "Infinity" if bad > 0 else "-Infinity"
    return text.replace(f'"{marker}"', literal or json.dumps(bad)).encode()


def _well_formed(reader: str, result) -> str | None:
    if reader in ("tum", "transforms", "colmap_images", "colmap_cameras"):
        kc.check_rigid(result.c2w, "result")
        if result.intrinsics is not None:
            kc.check_intrinsics(result.intrinsics, "result")
        if result.names is not None and len(result.names) != len(result):
            return "names and poses differ in count"
    elif reader == "intrinsics_file":
        kc.check_intrinsics(result, "result")
    return None


def _same(a, b) -> bool:
    if isinstance(a, kc.KnownCameras):
        return (
            np.array_equal(a.c2w, b.c2w)
            and a.names == b.names
            and a.image_size == b.image_size
            and ((a.intrinsics is None and b.intrinsics is None) or np.array_equal(a.intrinsics, b.intrinsics))
        )
    if isinstance(a, np.ndarray):
        return np.array_equal(a, b)
    return a == b


def test_fuzz_camera_readers_end_in_one_clear_error(tmp_path):
    base_dir = tmp_path / "base"
    base_dir.mkdir()
    files = _base_files(base_dir)
    cases = generate(files)
    assert 300 <= len(cases) <= 1000, len(cases)
    assert [c[0] for c in generate(files)] == [c[0] for c in cases]  # deterministic
    baseline = {reader: _read(reader, files) for reader in files}
    t_all = time.perf_counter()
    problems, tally = [], {}
    tracemalloc.start()
    work = tmp_path / "case"
    shutil.copytree(base_dir, work)
    case_files = _base_files_at(work, files, base_dir)
    before = sorted(p.relative_to(work) for p in work.rglob("*"))
    for name, reader, cls, blob, expect in cases:
        original = case_files[reader].read_bytes()
        case_files[reader].write_bytes(blob)
        tracemalloc.reset_peak()
        start_mem = tracemalloc.get_traced_memory()[0]
        t0 = time.perf_counter()
        try:
            result, outcome = _read(reader, case_files), "ok"
        except UserError as err:
            result, outcome = str(err), "error"
        except Exception as err:  # what the fuzz is looking for
            result, outcome = f"{type(err).__name__}: {err}", "bug"
        seconds = time.perf_counter() - t0
        peak = tracemalloc.get_traced_memory()[1] - start_mem
        tally.setdefault(cls, {}).setdefault(outcome, 0)
        tally[cls][outcome] += 1
        where = f"{name}: {outcome} {str(result)[:200]}"
        if outcome == "bug":
            problems.append(where)
        elif outcome == "error":
            if expect == "ok":
                problems.append(f"{where}: a valid file was refused")
            if "\n" in result.strip() or len(result) < 15:
                problems.append(f"{where}: not one informative line")
            elif str(case_files[reader]) not in result and str(case_files[reader].parent) not in result:
                problems.append(f"{where}: the message does not name the file")
        else:
            if expect == "error":
                problems.append(f"{where}: read, but a clear error was expected")
            elif expect == "ok" and not _same(result, baseline[reader]):
                problems.append(f"{where}: a harmless rewrite read something else")
            else:
                try:
                    bad = _well_formed(reader, result)
                except UserError as err:
                    bad = str(err)
                if bad:
                    problems.append(f"{where}: read an ill-formed result ({bad})")
        if seconds > CASE_SECONDS:
            problems.append(f"{where}: took {seconds:.2f} s")
        if peak > CASE_PEAK:
            problems.append(f"{where}: allocated {peak / 2**20:.0f} MiB")
        if sorted(p.relative_to(work) for p in work.rglob("*")) != before:
            problems.append(f"{where}: wrote files")
            break
        case_files[reader].write_bytes(original)
    tracemalloc.stop()
    elapsed = time.perf_counter() - t_all
    print(f"\ncamera fuzz: {len(cases)} cases in {elapsed:.1f} s; outcomes by class: {json.dumps(tally)}")
    assert not problems, "\n".join(problems[:40])
    for cls in ("not_utf8", "nul_byte", "binary", "empty", "wrong_count", "deep_nesting", "duplicate_key"):
        assert tally.get(cls, {}).get("ok", 0) == 0, cls
    assert tally["bom"] == {"ok": len(files)} and tally["crlf"] == {"ok": len(files)}
    assert elapsed < 30


def _base_files_at(work: Path, files: dict[str, Path], base: Path) -> dict[str, Path]:
    return {k: work / p.relative_to(base) for k, p in files.items()}


@pytest.mark.parametrize(
    "text", ["50,50,nan,16", "50,50,32", "0,1,2,3", "a,b,c,d", "1e999,50,32,16", "50,50,32,16,1", "", ",,,"]
)
def test_fuzz_intrinsics_text(text):
    with pytest.raises(UserError, match="--intrinsics"):
        kc.parse_intrinsics(text)


TINY = FIXTURES / "tiny_dpt.pth"
EXAMPLES = Path(__file__).resolve().parents[1] / "ttsa3r_jax" / "examples"


@pytest.mark.parametrize("kind", ["binary_tum", "deep_json", "colmap_latin1", "nan_intrinsics_file"])
def test_fuzz_command_line_one_error_line_nothing_written(tmp_path, capsys, kind):
    from ttsa3r_jax.app.cli import main

    files = _base_files(tmp_path)
    poses, intrinsics = files["tum"], "50,50,32,16"
    if kind == "binary_tum":
        poses.write_bytes(bytes(random.Random(1).randrange(256) for _ in range(300)))
    elif kind == "deep_json":
        poses = files["transforms"]
        poses.write_bytes(b'{"frames": ' + b"[" * 50_000 + b"]" * 50_000 + b"}")
    elif kind == "colmap_latin1":
        poses = files["colmap_images"]
        poses.write_bytes(poses.read_bytes().replace(b"frame_00002", "främe_00002".encode("latin-1")))
    else:
        files["intrinsics_file"].write_text("50 50 nan 16\n")
        intrinsics = str(files["intrinsics_file"])
    out = tmp_path / "out"
    argv = ["run", str(EXAMPLES), "--checkpoint", str(TINY), "--out", str(out), "--size", "64", "--quiet"]
    rc = main(argv + ["--poses", str(poses), "--intrinsics", intrinsics])
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("ttsa3r: error: "), err
    assert not out.exists() and not any(p.name.startswith(".out") for p in tmp_path.iterdir())


@pytest.mark.slow  # a stream of the tiny model is pushed and saved (compiles), then restored per case
def test_fuzz_damaged_state_folder(tmp_path, tiny_dpt):
    """Every file of a saved state deleted, truncated or byte-flipped, and stream.json / cameras.json garbled: one
    UserError naming the folder, or (a file orbax does not read) the very state that was saved."""
    import jax

    from ttsa3r_jax import load_images
    from ttsa3r_jax.app.query_job import load_run_state
    from ttsa3r_jax.streaming import Reconstructor, params_digest

    run = tmp_path / "run"
    state = run / "state"
    rec = Reconstructor(tiny_dpt, "ttt3r")
    rec.push_chunk(load_images(EXAMPLES, size=64)[:2])
    rec.save(state)
    meta = json.loads((state / "stream.json").read_text())
    tree = jax.tree_util.tree_map(np.asarray, {"carry": rec.final_state.carry, "chain": rec.final_state.chain})
    meta.setdefault("state_digest", params_digest(tree))  # what save records, so that flipped data is caught
    (state / "stream.json").write_text(json.dumps(meta))
    (state / "cameras.json").write_text(
        json.dumps(
            {
                "frame_size": list(rec.frame_size),
                "intrinsics": [[50.0, 0, 32], [0, 50.0, 16], [0, 0, 1]],
                "size": 64,
                "square_ok": False,
                "source_size": None,
                "input_to_run": None,
            }
        )
    )
    ref = jax.tree_util.tree_leaves(load_run_state(run, tiny_dpt)[0].final_state)
    rng = random.Random(SEED)
    cases = []
    for f in sorted(p.relative_to(run) for p in state.rglob("*") if p.is_file()):
        cases += [(f"delete {f}", f, None), (f"truncate {f}", f, "truncate"), (f"flip {f}", f, "flip")]
    for key in meta:
        cases.append((f"stream.json without {key}", Path("state/stream.json"), ("drop", key)))
    cases.append(("stream.json settings not an object", Path("state/stream.json"), ("set", "settings", [1])))
    cases.append(("stream.json update unknown", Path("state/stream.json"), ("update", "no_such_rule")))
    cases.append(("cameras.json frame_size other", Path("state/cameras.json"), ("cam", "frame_size", [64, 64])))
    problems = []
    for name, rel, how in cases:
        work = tmp_path / "case"
        shutil.rmtree(work, ignore_errors=True)
        shutil.copytree(run, work)
        target = work / rel
        if how is None:
            target.unlink()
        elif how == "truncate":
            target.write_bytes(target.read_bytes()[: len(target.read_bytes()) // 2])
        elif how == "flip":
            b = bytearray(target.read_bytes())
            for _ in range(3):
                i = rng.randrange(len(b))
                b[i] ^= 1 << rng.randrange(8)
            target.write_bytes(bytes(b))
        else:
            doc = json.loads(target.read_text())
            if how[0] == "drop":
                del doc[how[1]]
            elif how[0] == "update":
                doc["settings"]["update"] = how[1]
            else:
                doc[how[1]] = how[2]
            target.write_text(json.dumps(doc))
        try:
            got = jax.tree_util.tree_leaves(load_run_state(work, tiny_dpt)[0].final_state)
            if not all(np.array_equal(a, b) for a, b in zip(ref, got)):
                problems.append(f"{name}: restored a different state, silently")
        except UserError as err:
            if str(work) not in str(err) or "\n" in str(err):
                problems.append(f"{name}: {err} (does not name the folder in one line)")
        except Exception as err:  # what the fuzz is looking for
            problems.append(f"{name}: {type(err).__name__}: {err}")
    assert len(cases) >= 30
    assert not problems, "\n".join(problems)
