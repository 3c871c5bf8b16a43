"""The ``ttsa3r`` command line: ``convert``, ``run``, ``demo`` and ``eval``.

Heavy imports (jax, the model) happen inside the command handlers, so ``--help`` is instant. Expected failures
(missing files, unreadable videos, bad checkpoints, bad option values: `ttsa3r_jax.errors.UserError`, OS file
errors, checkpoint errors) print one line ``ttsa3r: error: ...`` and exit with status 2; set ``TTSA3R_TRACEBACK=1``
to see the traceback of such errors too. Anything else (a plain ``ValueError`` included) is a bug: its traceback
is printed with a "this is a bug" line and the exit status is 1.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path

__all__ = ["main", "build_parser"]

from ..core.gates import RULES
from .options import (
    DEMO_SIZE,
    add_model_options,
    add_output_options,
    add_view_options,
    image_size,
    port,
    positive_int,
    run_options,
)


class _OneLineErrorParser(argparse.ArgumentParser):
    """argparse parser whose usage errors are one line: ``ttsa3r: error: <message> (see <prog> --help)``."""

    def error(self, message):
        raise _UsageError(f"{message} (see '{self.prog} --help')")


class _UsageError(Exception):
    pass


# ---------------------------------------------------------------------------------------------------------------------
# parser
# ---------------------------------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    """The full ``ttsa3r`` argument parser (subcommands convert, run, demo, eval)."""
    parser = _OneLineErrorParser(
        prog="ttsa3r",
        description="Streaming 3D reconstruction with CUT3R / TTT3R / TTSA3R in JAX.",
        epilog="Run 'ttsa3r COMMAND --help' for the options of a command. Try 'ttsa3r demo' first.",
    )
    from .. import __version__

    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument(
        "--no-compile-cache",
        action="store_true",
        help="do not use JAX's persistent compilation cache (default location "
        "$TTSA3R_COMPILE_CACHE or ~/.cache/ttsa3r_jax/xla; TTSA3R_COMPILE_CACHE=off also "
        "turns it off)",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser(
        "convert",
        help="convert an official CUT3R .pth checkpoint into a JAX model directory",
        description="Convert an official CUT3R/TTT3R .pth checkpoint (no torch needed) into a "
        "directory (config.json + orbax params) that --checkpoint and load_model read.",
    )
    p.add_argument("src", metavar="SRC.pth", help="official checkpoint, e.g. cut3r_512_dpt_4_64.pth")
    p.add_argument("dst", metavar="DST_DIR", help="directory to create")
    p.add_argument("--overwrite", action="store_true", help="replace DST_DIR if it exists and is not empty")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(_ttsa3r_handler=_cmd_convert)

    p = sub.add_parser(
        "run",
        help="reconstruct a video, an image folder or a glob",
        description="Reconstruct a video file (anything OpenCV reads), a folder of images or a quoted glob, "
        "streaming it chunk by chunk through the model, and write depth maps, previews, cameras "
        "(TUM, COLMAP text, nerfstudio transforms.json), a fused point cloud (PLY, GLB with camera "
        "frusta), predictions.npz, summary.png and run_info.json into DIR.",
        epilog="DIR is written as a hidden temporary sibling and renamed at the end, so it is either complete "
        "or absent. Example: ttsa3r run clip.mp4 --checkpoint cut3r_512 --out out/clip --frame-interval 2",
    )
    p.add_argument("input", metavar="INPUT", help="video file, image folder, or glob such as 'frames/*.jpg'")
    p.add_argument(
        "--checkpoint",
        required=True,
        metavar="PATH",
        help="official .pth checkpoint or a directory written by 'ttsa3r convert'",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (must not exist or be empty)")
    p.add_argument(
        "--size",
        type=image_size,
        default=512,
        metavar="{512,224}",
        help="model resolution: 512 (long side, for the 512 DPT models; default) or 224 (square "
        "crop, for the 224 linear model); other multiples of 16 work for experiments",
    )
    add_model_options(p)
    add_view_options(p)
    add_output_options(p)
    _add_viewer_options(p)
    p.add_argument(
        "--global-align",
        action="store_true",
        help="instead of one streaming pass, run the official demo_ga.py global alignment (pair "
        "predictions of forward/backward frame sequences, MST init, 300 Adam iterations, "
        "clean_pointcloud) and write the exports of the aligned result plus ga_loss.png; at most "
        "16 frames (pairs grow as n^2; see ttsa3r_jax/app/ga_job.py)",
    )
    p.set_defaults(_ttsa3r_handler=_cmd_run)

    p = sub.add_parser(
        "demo",
        help="reconstruct the bundled synthetic sequence with the bundled trained model and score it",
        description="Run the bundled example end to end as a user would: convert the bundled default model "
        "(a small CUT3R trained here on synthetic rooms, official .pth layout) and reconstruct the "
        "bundled held-out synthetic sequence (16 frames, 128x128) with 'ttsa3r run', then print "
        "depth Abs Rel and delta<1.25 (one median scale for the sequence) and the camera "
        "trajectory error (ATE after Sim(3) alignment) against the ground truth, per frame and "
        "overall, beside random weights of the same architecture; they are written to "
        "DIR/metrics.json too. --photos instead runs the trained model on the 6 example photos "
        "(out of its domain: no ground truth, no metrics).",
    )
    p.add_argument(
        "--out",
        default="demo_output",
        metavar="DIR",
        help="output directory (default: %(default)s); replaced if it holds an earlier run's output",
    )
    p.add_argument(
        "--photos",
        action="store_true",
        help="reconstruct the 6 example photos instead (real photos are out of the synthetic-trained "
        "model's domain; no ground truth)",
    )
    p.add_argument(
        "--size",
        type=image_size,
        default=DEMO_SIZE,
        metavar="N",
        help=f"long side of the frames (default: {DEMO_SIZE}, the default model's training resolution; "
        "square frames stay square; predicted depth is resized to the 128x128 ground truth for "
        "the metrics when N differs)",
    )
    p.add_argument("--update", choices=RULES, default="ttsa3r", help="state update rule (default: ttsa3r)")
    p.add_argument(
        "--chunk-size", type=positive_int, default=16, metavar="N", help="frames per jitted step (default: %(default)s)"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar, no messages and no per-frame table")
    p.set_defaults(_ttsa3r_handler=_cmd_demo)

    _add_view(sub)
    _add_query(sub)
    from .live.cli import add_live_parser  # ttsa3r live: cameras, streams, growing folders (app/live/)

    add_live_parser(sub)
    from .batch import add_batch_parser  # ttsa3r batch: many inputs, device-sized batches (app/batch.py)

    add_batch_parser(sub)
    _add_eval(sub)
    from .train_job import add_train_parser  # ttsa3r train (training/; the job lives in app/train_job.py)

    add_train_parser(sub)
    return parser


def _add_eval(sub) -> None:
    """Wire ``ttsa3r_jax.eval.cli`` as the eval subcommand, or a stub that reports it missing."""
    try:
        from ..eval.cli import add_eval_parser, run_eval
    except ModuleNotFoundError as err:
        if err.name not in ("ttsa3r_jax.eval.cli", "ttsa3r_jax.eval"):
            raise
        reason = f"{err}"
        p = sub.add_parser("eval", help="benchmark evaluation (not available in this installation)", add_help=False)
        p.add_argument("rest", nargs=argparse.REMAINDER)
        p.set_defaults(_ttsa3r_handler=lambda args: _fail(f"the eval command is not available ({reason})"))
        return
    before = set(sub.choices)
    returned = add_eval_parser(sub)
    p = returned if isinstance(returned, argparse.ArgumentParser) else sub.choices.get("eval")
    if p is None:
        added = set(sub.choices) - before
        p = sub.choices[added.pop()] if added else None
    if p is not None:
        p.set_defaults(_ttsa3r_handler=run_eval)


# ---------------------------------------------------------------------------------------------------------------------
# handlers
# ---------------------------------------------------------------------------------------------------------------------


class _Failure(Exception):
    pass


def _fail(message: str) -> int:
    raise _Failure(message)


def _cmd_convert(args) -> int:
    from tqdm import tqdm

    from ttsa3r_convert.converter import convert_checkpoint

    from .run_job import check_output_dir

    src = Path(args.src)
    if not src.is_file():
        raise FileNotFoundError(f"checkpoint not found: {src}")
    dst = check_output_dir(args.dst, args.overwrite, protected=(src,))
    bars = []  # created on the first tensor, so a checkpoint that fails to read prints only the error line

    def progress(done, total):
        if not bars:
            bars.append(tqdm(total=total, unit="tensor", desc="converting", disable=args.quiet, file=sys.stderr))
        bars[0].update(done - bars[0].n)

    try:
        summary = convert_checkpoint(src, dst, overwrite=args.overwrite, progress=progress)
    finally:
        for bar in bars:
            bar.close()
    unused = summary["unused_keys"]
    print(f"converted {src} ({summary['n_checkpoint_keys']} tensors)")
    print(f"  parameters : {summary['n_parameters']:,}")
    print(f"  config     : {summary['config']}")
    if unused:
        print(f"  unused keys: {len(unused)} (deliberately skipped)")
        for key, reason in sorted(unused.items()):
            print(f"    {key}: {reason}")
    else:
        print("  unused keys: none")
    print(f"  destination: {summary['destination']}")
    return 0


def _cmd_run(args) -> int:
    from .live.cli import live_viewable, run_with_live_viewer
    from .run_job import run_job

    log = (lambda msg: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr))
    finalize, view = _viewer_hooks(args, log)  # extras and the .rrd path are checked before anything runs
    options = run_options(args)
    if getattr(args, "global_align", False):
        from .ga_job import run_ga_job  # same outputs, from the globally aligned result

        result = run_ga_job(args.input, args.checkpoint, args.out, options, log=log, finalize=finalize)
    elif view is not None and live_viewable(args.input, options.validate()):  # the viewer opens before chunk 1
        result = run_with_live_viewer(args, options, log, finalize)
    else:
        result = run_job(args.input, args.checkpoint, args.out, options, log=log, finalize=finalize)
    if not args.quiet:
        print(
            f"{result.num_frames} frames at {result.frame_size[1]}x{result.frame_size[0]} (WxH), "
            f"{result.num_points} points, {result.seconds:.1f} s -> {result.out_dir}"
        )
    if view is not None:
        view(result.out_dir)
    return 0


# ---------------------------------------------------------------------------------------------------------------------
# viewer (viser) and Rerun recording: optional extras
# ---------------------------------------------------------------------------------------------------------------------


def _add_viewer_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("viewer and recording (optional extras)")
    g.add_argument(
        "--view",
        action="store_true",
        help="open the interactive viewer (viser, extra 'viewer') on the output at the end",
    )
    g.add_argument(
        "--port",
        type=port,
        default=8080,
        metavar="P",
        help="viewer port on localhost, with --view (default: %(default)s; 0 picks a free port)",
    )
    g.add_argument(
        "--rerun",
        default=None,
        metavar="FILE.rrd",
        help="also write a Rerun recording (rerun-sdk, extra 'rerun'): per-frame image, depth, "
        "confidence, points and pinhole camera with its pose on a 'frame' timeline",
    )


def _add_query(sub) -> None:
    p = sub.add_parser(
        "query",
        help="render virtual cameras from the state a 'ttsa3r run' saved",
        description="Render each camera of a trajectory from the final state saved by 'ttsa3r run' in "
        "OUT_DIR/state/ (CUT3R's inference_step: the camera's ray map is decoded against the state, "
        "which is not changed): depth PNG16, colour PNG, a PLY of the points in the run's world, "
        "predictions.npz and a contact sheet query.png in QDIR.",
        epilog="TRAJ poses are in the run's world frame (the run's own trajectory_tum.txt, transforms.json or "
        "colmap/images.txt are), or in the frame of the --poses trajectory of the run, which is mapped "
        "the same way. A run put in metres (--metric-poses, --scale-distance) takes TRAJ in metres and answers in "
        "metres (its run_info.json's metric_scale). Example: ttsa3r query out/clip --poses novel.txt "
        "--checkpoint cut3r_512 --out q",
    )
    p.add_argument("out_dir", metavar="OUT_DIR", help="a directory written by 'ttsa3r run' (with its state/)")
    p.add_argument(
        "--poses",
        required=True,
        metavar="TRAJ",
        help="camera-to-world poses of the virtual cameras (TUM, COLMAP images.txt, transforms.json)",
    )
    p.add_argument(
        "--intrinsics",
        default=None,
        metavar="fx,fy,cx,cy|FILE",
        help="their intrinsics, for the run's input frames (default: those in TRAJ when they belong "
        "to the run's frame size, else the run's first frame's)",
    )
    p.add_argument("--checkpoint", required=True, metavar="PATH", help="the checkpoint of the run")
    p.add_argument("--out", required=True, metavar="QDIR", help="output directory (must not exist or be empty)")
    p.add_argument(
        "--conf-threshold",
        type=float,
        default=1.5,
        metavar="C",
        help="points with conf_self >= C go into points.ply (default: %(default)s)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace QDIR if it exists and is not empty")
    p.add_argument("--quiet", action="store_true", help="no messages")
    p.set_defaults(_ttsa3r_handler=_cmd_query)


def _cmd_query(args) -> int:
    from .query_job import query_job

    log = (lambda msg: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr))
    query_job(
        args.out_dir,
        args.poses,
        args.checkpoint,
        args.out,
        intrinsics=args.intrinsics,
        conf_threshold=args.conf_threshold,
        overwrite=args.overwrite,
        log=log,
    )
    return 0


def _add_view(sub) -> None:
    p = sub.add_parser(
        "view",
        help="interactive 3D viewer of a 'ttsa3r run' output directory (viser)",
        description="Serve an interactive viewer (viser, optional extra 'viewer') of a 'ttsa3r run' output "
        "directory on localhost: fused point cloud with confidence and point-size controls, camera "
        "frusta with their images, frame slider with playback, world-frame vs self-view points, "
        "trajectory. Stop it with Ctrl-C.",
    )
    p.add_argument("out_dir", metavar="OUT_DIR", help="a directory written by 'ttsa3r run'")
    p.add_argument(
        "--port",
        type=port,
        default=8080,
        metavar="P",
        help="port on localhost (default: %(default)s; 0 picks a free port)",
    )
    p.add_argument(
        "--max-points",
        type=positive_int,
        default=1_000_000,
        metavar="N",
        help="most points drawn at once (default: %(default)s)",
    )
    p.add_argument(
        "--checkpoint",
        default=None,
        metavar="PATH",
        help="the run's checkpoint: adds a 'render from this viewpoint' button that queries the run's "
        "saved state (OUT_DIR/state/) at the viewer's camera and shows the result in place",
    )
    p.set_defaults(_ttsa3r_handler=_cmd_view)


def _serve_viewer(out_dir, port: int, max_points: int = 1_000_000, checkpoint=None) -> None:
    from .viewer.gui import serve

    serve(out_dir, port=port, max_points=max_points, checkpoint=checkpoint, log=lambda msg: print(msg, flush=True))


def _cmd_view(args) -> int:
    from .viewer.gui import viser_missing
    from .viewer.run_output import RunOutput

    RunOutput.open(args.out_dir)  # a clear error for a directory that is not a run output, before the extra
    missing = viser_missing()
    if missing:
        _fail(missing)
    if args.checkpoint is not None:
        from .viewer.queries import NovelViews

        NovelViews(args.out_dir, args.checkpoint)  # a run without a saved state: one clear error, before serving
    _serve_viewer(args.out_dir, args.port, args.max_points, args.checkpoint)
    return 0


def _viewer_hooks(args, log):
    """(finalize, view) for run_job from --rerun / --view, after checking the extras and the .rrd path."""
    finalize = view = None
    if getattr(args, "view", False):
        from .viewer.gui import viser_missing

        missing = viser_missing()
        if missing:
            _fail(missing)
        port = args.port
        view = lambda out_dir: _serve_viewer(out_dir, port)
    if getattr(args, "rerun", None):
        from .rerun_log import check_rrd_path, rerun_missing, write_recording

        missing = rerun_missing()
        if missing:
            _fail(missing)
        rrd = check_rrd_path(args.rerun, overwrite=args.overwrite)
        out = Path(args.out).expanduser().resolve()

        def finalize(tmp_dir):
            # a recording inside the output directory is written into its temporary copy
            target = Path(tmp_dir) / rrd.relative_to(out) if out in rrd.parents else rrd
            write_recording(tmp_dir, target)
            log(f"rerun recording: {rrd}")

    return finalize, view


def _cmd_demo(args) -> int:
    from .demo import run_demo

    return run_demo(
        out=args.out,
        photos=args.photos,
        size=args.size,
        update=args.update,
        chunk_size=args.chunk_size,
        quiet=args.quiet,
    )


# ---------------------------------------------------------------------------------------------------------------------
# entry point
# ---------------------------------------------------------------------------------------------------------------------


def _expected_errors() -> tuple:
    """User errors: printed as one line, exit 2. A plain ValueError is not among them (it may be a bug)."""
    from ..errors import UserError

    # CheckpointError, ConversionError and ConfigError are UserErrors
    return (
        UserError,
        FileNotFoundError,
        FileExistsError,
        NotADirectoryError,
        IsADirectoryError,
        PermissionError,
        _Failure,
    )


def compile_cache_dir() -> Path | None:
    """Where compiled programs are kept between runs (None: turned off by TTSA3R_COMPILE_CACHE=off)."""
    value = os.environ.get("TTSA3R_COMPILE_CACHE", "")
    if value.lower() in ("0", "off", "no", "false"):
        return None
    return Path(value).expanduser() if value else Path.home() / ".cache" / "ttsa3r_jax" / "xla"


def enable_compile_cache() -> Path | None:
    """Turn on JAX's persistent compilation cache, so a second ``ttsa3r run`` of the same shapes starts in seconds
    (every program that took over a second to compile is stored). Returns the directory (None when off)."""
    path = compile_cache_dir()
    if path is None:
        return None
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None  # read-only home: run without the cache
    import jax

    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path


def _one_line(message: str) -> str:
    return " ".join(str(message).split())


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``ttsa3r`` command line; returns the exit status (0 ok, 2 on a usage or input error, 1 on an
    internal error, which is printed with its traceback)."""
    try:
        args = build_parser().parse_args(argv)
    except _UsageError as err:
        print(f"ttsa3r: error: {_one_line(err)}", file=sys.stderr)
        return 2
    except SystemExit as exit_:  # --help / --version
        return exit_.code if isinstance(exit_.code, int) else 0
    if not args.no_compile_cache:
        enable_compile_cache()
    try:
        return int(args._ttsa3r_handler(args) or 0)
    except _expected_errors() as err:
        if os.environ.get("TTSA3R_TRACEBACK"):
            raise
        message = _one_line(err) or type(err).__name__
        if isinstance(err, OSError) and err.filename and str(err.filename) not in message:
            message = f"{message}: {err.filename}"
        print(f"ttsa3r: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("ttsa3r: interrupted", file=sys.stderr)
        return 130
    except Exception:  # not a user error: a defect; show where it happened
        import traceback

        traceback.print_exc()
        print(
            f"ttsa3r: internal error: this is a bug in ttsa3r_jax, not a problem with your input; please report "
            f"it with the traceback above (command: {getattr(args, 'command', None) or '?'})",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
