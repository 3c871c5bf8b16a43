"""The ``ttsa3r live`` subcommand, and ``ttsa3r run --view``'s viewer that opens before the first chunk."""

from __future__ import annotations

import argparse
import os
import sys
import time

from ...errors import UserError
from ..options import (
    add_model_options,
    add_output_options,
    add_view_options,
    image_size,
    port,
    positive_float,
    positive_int,
    run_options,
)

__all__ = ["add_live_parser", "run_with_live_viewer", "live_viewable"]


def add_live_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "live",
        help="reconstruct a camera, a network stream, a video at its frame rate or a growing folder as it comes",
        description="Reconstruct a live source as it comes and watch it grow (--view, --rerun-connect): a camera "
        "(0, /dev/video0), a network stream OpenCV reads (rtsp://, http:// MJPEG), a video file played at its "
        "own frame rate, or a folder of images (--follow: watched for new ones). Frames are read on their own "
        "thread; when the model is slower than the source the newest frames win and the dropped ones are "
        "counted (--keep-all queues them instead, in bounded memory). The model, rule, reset and output options "
        "are those of 'ttsa3r run'.",
        epilog="The stream ends at the end of the source, after --max-frames or --duration, when the source "
        "fails, or on Ctrl-C; DIR is then the complete run folder of the frames seen (the files 'ttsa3r run' "
        "writes; run_info.json's 'live' says how the stream ended and how many frames were dropped). A second "
        "Ctrl-C aborts and leaves nothing. Example: ttsa3r live 0 --checkpoint cut3r_512 --out out/desk --view",
    )
    p.add_argument(
        "source",
        metavar="SOURCE",
        help="camera index (0) or device (/dev/video0), rtsp:// or http:// URL, video file, or image folder",
    )
    p.add_argument(
        "--checkpoint", required=True, metavar="PATH", help="official .pth checkpoint or a 'ttsa3r convert' directory"
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (must not exist or be empty)")
    p.add_argument(
        "--size", type=image_size, default=512, metavar="{512,224}", help="model resolution (as 'ttsa3r run')"
    )
    add_model_options(p)
    add_view_options(p)
    add_output_options(p)
    g = p.add_argument_group("live source")
    g.add_argument("--follow", action="store_true", help="SOURCE is a folder: watch it for new images")
    g.add_argument(
        "--keep-all",
        action="store_true",
        help="process every frame: frames wait in a queue of at most --queue frames (the capture waits while it "
        "is full) instead of the newest winning",
    )
    g.add_argument("--queue", type=positive_int, default=256, metavar="N", help="with --keep-all: most frames waiting")
    g.add_argument("--duration", type=positive_float, default=None, metavar="S", help="end the stream after S seconds")
    g = p.add_argument_group("watching (optional extras)")
    g.add_argument("--view", action="store_true", help="serve the live viewer (viser, extra 'viewer')")
    g.add_argument("--port", type=port, default=8080, metavar="P", help="viewer port (default: %(default)s; 0: free)")
    g.add_argument(
        "--view-points",
        type=positive_int,
        default=300_000,
        metavar="N",
        help="the viewer's point budget: older points are thinned to keep at most N (default: %(default)s)",
    )
    g.add_argument(
        "--rerun-connect",
        default=None,
        metavar="ADDR",
        help="send each chunk to a running Rerun viewer at ADDR (e.g. rerun+http://127.0.0.1:9876/proxy), with the "
        "entities of the .rrd recording (rerun-sdk, extra 'rerun')",
    )
    g.add_argument(
        "--rerun-serve",
        action="store_true",
        help="serve the stream to Rerun viewers over gRPC from this process (the URL is printed)",
    )
    p.set_defaults(_ttsa3r_handler=cmd_live)
    return p


def _sinks(args, opts, controls, log, *, rerun: bool) -> list:
    from .viewer import LiveViewer

    sinks = []
    try:
        if args.view:
            v = LiveViewer(
                controls,
                port=args.port,
                max_points=getattr(args, "view_points", 300_000),
                stride=opts.stride,
                conf_threshold=opts.conf_threshold,
            )
            sinks.append(v)
            log(f"ttsa3r live viewer: {v.url}")
        if rerun and (args.rerun_connect or args.rerun_serve):
            from .rerun_stream import RerunStream

            r = RerunStream(
                connect=args.rerun_connect,
                serve=args.rerun_serve,
                conf_threshold=opts.conf_threshold,
                stride=opts.stride,
            )
            sinks.append(r)
            log(f"rerun: streaming to {r.url}")
    except BaseException:
        for s in sinks:
            s.close()
        raise
    return sinks


def _check_extras(args) -> None:
    from ..viewer.gui import viser_missing

    if args.view and viser_missing():
        raise UserError(viser_missing())
    if getattr(args, "rerun_connect", None) or getattr(args, "rerun_serve", False):
        from ..rerun_log import rerun_missing

        if rerun_missing():
            raise UserError(rerun_missing())
        if args.rerun_connect and args.rerun_serve:
            raise UserError("--rerun-connect and --rerun-serve: give one")


def cmd_live(args) -> int:
    from .session import Controls, LiveOptions, check_live_options, live_job

    log = (lambda msg: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr, flush=True))
    opts = run_options(args).validate()
    live = LiveOptions(keep_all=args.keep_all, queue=args.queue, duration=args.duration, follow=args.follow)
    check_live_options(opts, live)
    _check_extras(args)
    controls = Controls()
    sinks = _sinks(args, opts, controls, log, rerun=True)
    try:
        result = live_job(
            args.source, args.checkpoint, args.out, opts, live, log=log, sinks=tuple(sinks), controls=controls
        )
        if not args.quiet:
            print(f"{result.num_frames} frames, {result.num_points} points, {result.seconds:.1f} s -> {result.out_dir}")
        if args.view:
            log("the stream has ended; the viewer stays open (Ctrl-C to close it)")
            try:
                while True:
                    time.sleep(3600)
            except KeyboardInterrupt:
                pass
    finally:
        for s in sinks:
            s.close()
    return 0


def live_viewable(input_path, opts) -> bool:
    """Whether ``ttsa3r run --view`` can show the run as it grows: a folder or a video file, one pass, no known
    cameras (otherwise the viewer opens on the finished run)."""
    from ...images import IMAGE_EXTENSIONS

    path = os.fspath(input_path)
    readable = os.path.isdir(path) or (os.path.isfile(path) and not path.lower().endswith(IMAGE_EXTENSIONS))
    return readable and opts.spec.revisit == 1 and not opts.spec.freeze and opts.poses is None


def run_with_live_viewer(args, opts, log, finalize):
    """``ttsa3r run INPUT --view``: the input read as fast as it decodes, every frame kept, the live viewer open
    before the first chunk; returns the run's result (the caller then serves the finished run's viewer)."""
    from .session import Controls, LiveOptions, live_job

    controls = Controls()
    sinks = _sinks(args, opts, controls, log, rerun=False)
    try:
        return live_job(
            args.input,
            args.checkpoint,
            args.out,
            opts,
            LiveOptions(keep_all=True, pace=False),
            log=log,
            sinks=tuple(sinks),
            controls=controls,
            finalize=finalize,
            command="run",
        )
    finally:
        for s in sinks:
            s.close()
