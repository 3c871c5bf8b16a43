"""The ``ttsa3r batch`` job: many videos / image folders through one model, a device-sized batch at a time.

A manifest (a text file, one input per line, or a glob) lists the inputs. Each process of the job takes a disjoint
share of the manifest (entry ``k`` goes to process ``k % N``), reads the first frame of each of its inputs to learn
its model-resolution frame size, groups the inputs by that size (within a size, by length, so that batched videos
need little padding), and reconstructs ``--batch-size`` of them at a time with one
:func:`ttsa3r_jax.reconstruct` call whose batch axis is split over this process's devices
(:mod:`ttsa3r_jax.sharding`). Each input's predictions then go, chunk by chunk, to the run writer
(:class:`~ttsa3r_jax.app.run_writer.RunWriter`), so ``DIR/<name>/`` holds the files ``ttsa3r run INPUT --out
DIR/<name> --no-state`` writes, produced in a hidden sibling and renamed when complete. The output options of
``ttsa3r run`` apply to every input alike (``--layout colmap``, ``--source-resolution``, ``--ply-confidence``,
``--conf-percentile``, ``--intrinsics`` of one camera, ``--scale-distance`` between each input's own frames I and
J); ``--metric-poses``, a trajectory of one input's frames, is refused (:func:`refuse_options`).

Resuming: an input whose ``DIR/<name>/run_info.json`` exists is finished and skipped; a killed run leaves at most
hidden ``.<name>.partial-*`` folders, removed when that input is redone. An input that cannot be read or written
is reported (status ``failed``) and the others go on. ``DIR/summary.csv`` lists every input of the manifest:
input, frames, fps, status (ok, skipped = finished by an earlier run, failed), error, output.
"""

from __future__ import annotations

import csv
import dataclasses
import glob
import hashlib
import io
import json
import os
import re
import shutil
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from .. import sharding
from ..api import reconstruct
from ..errors import UserError
from ..provenance import load_model_cached
from .distributed import add_distributed_arguments, initialize, setup_from_args
from .exports import atomic_write_bytes
from .options import RunOptions, add_model_options, add_output_options, image_size, positive_int, run_options
from .run_job import export_spec
from .run_writer import RUN_INFO_NAME, RunWriter, is_run_output, run_provenance
from .video import FrameSource

__all__ = [
    "read_manifest",
    "output_names",
    "process_share",
    "BatchResult",
    "run_batch",
    "SUMMARY_NAME",
    "SUMMARY_FIELDS",
    "refuse_options",
]

SUMMARY_NAME = "summary.csv"
SUMMARY_FIELDS = ("input", "frames", "fps", "status", "error", "output")
_PARTS_DIR = ".summary-parts"


# ---------------------------------------------------------------------------------------------------------------------
# the work list
# ---------------------------------------------------------------------------------------------------------------------


def read_manifest(spec) -> list[str]:
    """Inputs named by ``spec``: a text file (one video / image folder / glob per line; blank lines and lines
    starting with '#' ignored; relative paths are relative to the manifest's folder) or a glob of videos and image
    folders. Duplicates are dropped (first kept). Raises FileNotFoundError / ValueError."""
    spec = os.fspath(spec)
    if os.path.isfile(spec):
        try:
            text = Path(spec).read_text(encoding="utf-8")
        except UnicodeDecodeError:
            raise UserError(
                f"manifest {spec} is not a UTF-8 text file (one input per line; to process one video use 'ttsa3r run')"
            ) from None
        base = os.path.dirname(spec)
        entries = [line.strip() for line in text.splitlines()]
        entries = [os.path.normpath(os.path.join(base, e)) for e in entries if e and not e.startswith("#")]
        where = f"manifest {spec}"
    elif os.path.isdir(spec):
        raise UserError(f"{spec} is a directory; pass a manifest file or a quoted glob such as '{spec}/*'")
    elif glob.has_magic(spec):
        entries = sorted(glob.glob(spec))
        where = f"glob {spec!r}"
    else:
        raise FileNotFoundError(f"manifest not found: {spec} (expected a text file of inputs or a glob)")
    inputs = list(dict.fromkeys(entries))
    if not inputs:
        raise UserError(f"{where} lists no inputs")
    return inputs


def output_names(inputs: list[str]) -> list[str]:
    """One output folder name per input: its file / folder name without extension (characters other than
    letters, digits, '.', '-', '_' replaced by '_'); names shared by several inputs get ``-<8 hex of the path>``."""

    def stem(path: str) -> str:
        p = Path(path.rstrip("/\\") or path)
        while glob.has_magic(str(p)) and p.parent != p:  # a glob of images: named after its folder
            p = p.parent
        name = p.name if p.is_dir() or not p.suffix else p.stem
        name = re.sub(r"[^A-Za-z0-9._-]", "_", name).lstrip(".") or "input"
        return name

    stems = [stem(p) for p in inputs]
    counts: dict[str, int] = {}
    for s in stems:
        counts[s] = counts.get(s, 0) + 1
    lowered: dict[str, int] = {}
    for s in stems:  # also case-insensitive file systems
        lowered[s.lower()] = lowered.get(s.lower(), 0) + 1
    return [
        s if lowered[s.lower()] == 1 else f"{s}-{hashlib.sha1(os.path.abspath(p).encode()).hexdigest()[:8]}"
        for s, p in zip(stems, inputs)
    ]


def process_share(n_inputs: int, num_processes: int, process_id: int) -> list[int]:
    """Manifest indices handled by process ``process_id`` of ``num_processes`` (disjoint, together all)."""
    if not 0 <= process_id < num_processes:
        raise UserError(f"process id {process_id} is not in [0, {num_processes})")
    return list(range(process_id, n_inputs, num_processes))


# ---------------------------------------------------------------------------------------------------------------------
# rows of the summary
# ---------------------------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Row:
    index: int
    input: str
    output: str
    frames: int | None = None
    fps: float | None = None
    status: str = "pending"
    error: str = ""

    def csv(self) -> dict:
        return {
            "input": self.input,
            "frames": "" if self.frames is None else self.frames,
            "fps": "" if self.fps is None or not np.isfinite(self.fps) else f"{self.fps:.4g}",
            "status": self.status,
            "error": self.error,
            "output": self.output,
        }


@dataclasses.dataclass
class BatchResult:
    out_dir: Path
    rows: list  # of Row, this process's share (all inputs on process 0 of a multi-process run)
    failed: int
    summary: Path | None


def _write_csv(path: Path, rows: list) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=SUMMARY_FIELDS, lineterminator="\n")
    w.writeheader()
    for r in sorted(rows, key=lambda r: r.index):
        w.writerow(r.csv())
    atomic_write_bytes(path, buf.getvalue().encode())


def _read_csv(path: Path, index_of: dict) -> list:
    rows = []
    with open(path, newline="") as f:
        for d in csv.DictReader(f):
            rows.append(
                Row(
                    index=index_of.get(d["input"], len(index_of)),
                    input=d["input"],
                    output=d["output"],
                    frames=int(d["frames"]) if d["frames"] else None,
                    fps=float(d["fps"]) if d["fps"] else None,
                    status=d["status"],
                    error=d["error"],
                )
            )
    return rows


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split()) or type(err).__name__
    return text if isinstance(err, (ValueError, OSError)) else f"{type(err).__name__}: {text}"


# ---------------------------------------------------------------------------------------------------------------------
# inputs
# ---------------------------------------------------------------------------------------------------------------------


def _load_frames(path: str, opts):
    """``(source, chunks)``: the (closed) FrameSource of one input and its frames, read once in run-sized chunks."""

    source = FrameSource(
        path, size=opts.size, frame_interval=opts.frame_interval, max_frames=opts.max_frames, square_ok=opts.square_ok
    )
    try:
        chunks = list(source.chunks(opts.chunk_size))
    finally:
        source.close()
    if not chunks:
        raise UserError(f"{path}: no frames to process")
    return source, chunks


def _stream_order(pred: dict) -> dict:
    """The predictions' keys in the order the streaming Reconstructor gives them (sorted), so predictions.npz lists
    them as ``ttsa3r run`` does (tests/test_run_writer.py)."""
    return {k: pred[k] for k in sorted(pred)}


def _probe(path: str, opts) -> tuple[tuple[int, int], int]:
    """(model-resolution frame size (H, W), estimated number of frames) from the input's first frame."""

    source = FrameSource(
        path, size=opts.size, frame_interval=opts.frame_interval, max_frames=opts.max_frames, square_ok=opts.square_ok
    )
    try:
        frames = source.frames()
        first = next(frames, None)
        frames.close()
    finally:
        source.close()
    if first is None:
        raise UserError(f"{path}: no frames to process")
    return tuple(first.image.shape[:2]), int(source.num_frames or 0)


def _clean_partials(out_dir: Path, name: str) -> None:
    """Remove what a killed run left of this input (hidden staging folders of the run writer)."""
    for p in out_dir.glob(f".{glob.escape(name)}.partial-*"):
        shutil.rmtree(p, ignore_errors=True)


def _finished(folder: Path) -> dict | None:
    if not is_run_output(folder):
        return None
    try:
        return json.loads((folder / RUN_INFO_NAME).read_text())
    except (OSError, ValueError):
        return None


# ---------------------------------------------------------------------------------------------------------------------
# the job
# ---------------------------------------------------------------------------------------------------------------------


def run_batch(
    manifest,
    checkpoint,
    out,
    options=None,
    *,
    batch_size: int | None = None,
    mesh=None,
    process_id: int = 0,
    num_processes: int = 1,
    barrier: Callable[[str], None] | None = None,
    log: Callable[[str], None] = print,
) -> BatchResult:
    """Reconstruct every input of ``manifest`` (this process's share) into ``out/<name>/``.

    ``options``: :class:`~ttsa3r_jax.app.run_job.RunOptions` (the ``ttsa3r run`` flags; ``overwrite`` is ignored:
    finished inputs are skipped). ``batch_size``: inputs per reconstruct call (default: the mesh's device count).
    ``mesh``: devices to split each batch over (default: every device of this process). ``barrier(name)``: waits
    for every process (multi-process runs; process 0 then merges the summaries).
    """
    from tqdm import tqdm

    # save_state: a batch's reconstruct call keeps no streaming state (run_info says so)
    opts = dataclasses.replace(options or RunOptions(), progress=False, overwrite=False, save_state=False).validate()
    refuse_options(opts)
    show = (options or RunOptions()).progress
    inputs = read_manifest(manifest)
    names = output_names(inputs)
    share = process_share(len(inputs), num_processes, process_id)
    out_dir = Path(out).expanduser().resolve()
    if out_dir.exists() and not out_dir.is_dir():
        raise FileExistsError(f"output {out_dir} exists and is not a directory")
    ckpt = Path(checkpoint).expanduser()
    if not ckpt.exists():
        raise FileNotFoundError(f"checkpoint not found: {checkpoint}")
    if any(
        out_dir == Path(p).expanduser().resolve() or out_dir in Path(p).expanduser().resolve().parents
        for p in [checkpoint] + [inputs[i] for i in share]
    ):
        raise UserError(f"output directory {out_dir} must not be or contain the checkpoint or an input")
    out_dir.mkdir(parents=True, exist_ok=True)
    model = load_model_cached(checkpoint)
    mesh = sharding.make_mesh() if mesh is None else sharding.check_mesh(mesh)
    if batch_size is None:
        batch_size = sharding.mesh_size(mesh)
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise UserError(f"--batch-size must be an integer >= 1, got {batch_size!r}")

    rows = {i: Row(index=i, input=inputs[i], output=names[i]) for i in share}
    part = (
        out_dir / _PARTS_DIR / f"process-{process_id:05d}-of-{num_processes:05d}.csv"
        if num_processes > 1
        else out_dir / SUMMARY_NAME
    )
    part.parent.mkdir(exist_ok=True)

    def save_rows():
        _write_csv(part, list(rows.values()))

    # 1. finished inputs and frame sizes
    groups: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for i in share:
        row, folder = rows[i], out_dir / names[i]
        info = _finished(folder)
        if info is not None:
            row.status, row.frames = "skipped", info.get("frames")
            row.fps = (info.get("timing") or {}).get("model_fps")
            continue
        if folder.exists() and (not folder.is_dir() or any(folder.iterdir())):
            row.status, row.error = "failed", f"{folder} exists and is not a finished ttsa3r run output"
            continue
        try:
            hw, n_est = _probe(inputs[i], opts)
        except Exception as err:  # a broken input: reported, the others go on
            row.status, row.error = "failed", _one_line(err)
            continue
        groups.setdefault(hw, []).append((n_est, i))
    save_rows()
    todo = [i for g in groups.values() for _, i in g]
    n_skipped = sum(r.status == "skipped" for r in rows.values())
    if n_skipped:
        log(f"batch: {n_skipped} of {len(share)} input(s) already finished in {out_dir}, skipped")

    bar_in = tqdm(
        total=len(todo), unit="input", desc="inputs", disable=not show, position=0, file=sys.stderr, dynamic_ncols=True
    )
    bar_fr = tqdm(
        total=0, unit="frame", desc="frames", disable=not show, position=1, file=sys.stderr, dynamic_ncols=True
    )
    try:
        for hw in sorted(groups):
            members = [i for _, i in sorted(groups[hw])]
            for start in range(0, len(members), batch_size):
                _run_one_batch(
                    members[start : start + batch_size],
                    inputs,
                    names,
                    rows,
                    out_dir,
                    model,
                    checkpoint,
                    opts,
                    mesh,
                    bar_in,
                    bar_fr,
                )
                save_rows()
    finally:
        bar_fr.close()
        bar_in.close()
        save_rows()

    result_rows = list(rows.values())
    summary = part if num_processes == 1 else None
    if num_processes > 1:
        if barrier is not None:
            barrier("ttsa3r_batch_done")
        if process_id == 0:
            index_of = {p: k for k, p in enumerate(inputs)}
            merged = []
            for p in sorted((out_dir / _PARTS_DIR).glob(f"process-*-of-{num_processes:05d}.csv")):
                merged.extend(_read_csv(p, index_of))
            seen = {r.index for r in merged}
            merged.extend(
                Row(index=k, input=inputs[k], output=names[k], status="missing", error="no process reported this input")
                for k in range(len(inputs))
                if k not in seen
            )
            summary = out_dir / SUMMARY_NAME
            _write_csv(summary, merged)
            result_rows = sorted(merged, key=lambda r: r.index)
    missing = sum(r.status == "missing" for r in result_rows)
    if missing:
        log(
            f"batch: {missing} input(s) not reported by any process in {out_dir / _PARTS_DIR} (another host's "
            "disk?); their rows say 'missing'"
        )
    failed = sum(r.status == "failed" for r in result_rows)
    return BatchResult(out_dir=out_dir, rows=sorted(result_rows, key=lambda r: r.index), failed=failed, summary=summary)


def refuse_options(opts: RunOptions) -> None:
    """The run options a batch cannot honour, refused before anything is read or written: the trajectories of one
    input (``--poses``, ``--metric-poses``)."""
    if opts.poses is not None:
        raise UserError("ttsa3r batch takes no --poses (a trajectory belongs to one input): use 'ttsa3r run'")
    if opts.metric_poses is not None:
        raise UserError(
            "ttsa3r batch takes no --metric-poses (a metric trajectory belongs to one input): use 'ttsa3r run' "
            "for each input, or --scale-distance I,J,D, which scales every input by its own frames I and J"
        )


def _run_one_batch(members, inputs, names, rows, out_dir, model, checkpoint, opts, mesh, bar_in, bar_fr):
    loaded = {}
    for i in members:
        try:
            loaded[i] = _load_frames(inputs[i], opts)
        except Exception as err:
            rows[i].status, rows[i].error = "failed", _one_line(err)
            bar_in.update(1)
    if not loaded:
        return
    order = list(loaded)
    lengths = [sum(len(c) for c in loaded[i][1]) for i in order]
    bar_fr.total += sum(lengths)
    bar_fr.refresh()
    t_max = max(lengths)
    first = loaded[order[0]][1][0].images
    images = np.zeros((len(order), t_max) + first.shape[1:], np.float32)
    for b, i in enumerate(order):
        images[b, : lengths[b]] = np.concatenate([c.images for c in loaded[i][1]])
    t0 = time.perf_counter()
    try:
        pred = reconstruct(model, images, export_spec(opts.spec), lengths=lengths, mesh=mesh)
    except Exception as err:
        for i in order:
            rows[i].status, rows[i].error = "failed", f"batch of {len(order)} failed: {_one_line(err)}"
        bar_in.update(len(order))
        bar_fr.update(sum(lengths))
        return
    compute_s = time.perf_counter() - t0
    del images
    note = (
        f"ttsa3r batch: this input's share (by frames) of one reconstruct call over {len(order)} input(s) on "
        f"{sharding.mesh_size(mesh)} device(s); includes JIT compilation"
    )
    for b, i in enumerate(order):
        row, n = rows[i], lengths[b]
        share_s = compute_s * n / sum(lengths)  # this input's share of the batch's model time, by frames
        source, chunks = loaded[i]
        try:
            _clean_partials(out_dir, names[i])
            mine = _stream_order({k: np.asarray(v[b, :n]) for k, v in pred.items()})
            with RunWriter(
                out_dir / names[i],
                opts,
                info=run_provenance(source, model, checkpoint, opts),
                title=f"{Path(source.path).name}: {opts.spec.update}",
                log=lambda msg: None,
            ) as writer:
                done = 0
                for chunk in chunks:
                    done += writer.add_chunk({k: v[done : done + len(chunk)] for k, v in mine.items()}, chunk)
                writer.finish(
                    share_s,
                    timing={"model_seconds": round(share_s, 3), "model_fps": round(n / share_s, 4), "note": note},
                )
            row.status, row.frames, row.fps, row.error = "ok", n, n / share_s, ""
        except Exception as err:
            row.status, row.error = "failed", _one_line(err)
        loaded[i] = None  # frees the frames
        bar_in.update(1)
        bar_fr.update(n)


# ---------------------------------------------------------------------------------------------------------------------
# command line (registered by ttsa3r_jax.app.cli)
# ---------------------------------------------------------------------------------------------------------------------


def add_batch_parser(sub) -> None:
    """The ``ttsa3r batch`` subcommand: the ``run`` flags plus batching and distributed ones."""

    p = sub.add_parser(
        "batch",
        help="reconstruct many videos / image folders listed in a manifest, a device-sized batch at a time",
        description="Reconstruct every input of MANIFEST (a text file with one video, image folder or glob per "
        "line, or a quoted glob of videos and image folders) into DIR/<name>/, each folder holding "
        "what 'ttsa3r run INPUT --out DIR/<name>' writes. Inputs are grouped by their model-resolution "
        "frame size and reconstructed --batch-size at a time, the batch split over this process's "
        "devices. Finished inputs are skipped (resume by running the same command again); a broken "
        "input is reported in DIR/summary.csv and the others go on.",
        epilog="Exit status: 0 when every input finished, 1 when some input failed (see DIR/summary.csv), "
        "2 on a usage error. Several processes: run the same command in each, adding --coordinator "
        "HOST:PORT --num-processes N --process-id I; process I takes manifest entries I, I+N, ...",
    )
    p.add_argument(
        "manifest",
        metavar="MANIFEST",
        help="text file of inputs (one per line, '#' comments) or a quoted glob such as 'videos/*.mp4'",
    )
    p.add_argument(
        "--checkpoint",
        required=True,
        metavar="PATH",
        help="official .pth checkpoint or a directory written by 'ttsa3r convert'",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (created; reused to resume)")
    p.add_argument(
        "--size",
        type=image_size,
        default=512,
        metavar="{512,224}",
        help="model resolution, as for 'ttsa3r run' (default: %(default)s)",
    )
    p.add_argument(
        "--batch-size",
        type=positive_int,
        default=None,
        metavar="B",
        help="inputs per reconstruct call (default: this process's device count); padded to a "
        "multiple of the device count",
    )
    add_model_options(p)
    p.add_argument(
        "--intrinsics",
        default=None,
        metavar="fx,fy,cx,cy|FILE",
        help="intrinsics of every input's frames (one camera for all inputs; a file of one line per frame needs "
        "inputs of that many frames), mapped through the loader's resize and crop: the exports, unprojection and "
        "point cloud use them and each frame's pose is solved with them from the predicted points, as in 'ttsa3r run'",
    )
    add_output_options(p)
    add_distributed_arguments(p)
    p.set_defaults(_ttsa3r_handler=cmd_batch)


def cmd_batch(args) -> int:
    if args.overwrite:
        raise UserError("ttsa3r batch resumes and never overwrites: delete DIR/<name> to redo an input")
    setup = setup_from_args(args)
    process_id, num_processes, barrier = initialize(setup)
    log = (lambda msg: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr))
    opts = run_options(args, overwrite=False)
    result = run_batch(
        args.manifest,
        args.checkpoint,
        args.out,
        opts,
        batch_size=args.batch_size,
        process_id=process_id,
        num_processes=num_processes,
        barrier=barrier,
        log=log,
    )
    rows = result.rows
    counts = {s: sum(r.status == s for r in rows) for s in ("ok", "skipped", "failed", "missing")}
    where = f" -> {result.summary}" if result.summary else ""
    if not args.quiet:
        who = f"process {process_id}/{num_processes}: " if num_processes > 1 else ""
        print(
            f"{who}{counts['ok']} done, {counts['skipped']} already done, {counts['failed']} failed{where}",
            file=sys.stderr,
        )
    if result.failed:
        bad = [r for r in rows if r.status == "failed"]
        print(
            f"ttsa3r: error: {len(bad)} of {len(rows)} input(s) failed, first {bad[0].input}: {bad[0].error}{where}",
            file=sys.stderr,
        )
        return 1
    return 0
