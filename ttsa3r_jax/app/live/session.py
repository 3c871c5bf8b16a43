"""``ttsa3r live SOURCE``: reconstruct a live source as it comes, into the run folder ``ttsa3r run`` writes.

The loop takes up to one chunk of frames from the :class:`~ttsa3r_jax.app.live.sources.Capture` (whatever has
arrived: one frame when the model keeps up), pushes them through the run's
:class:`~ttsa3r_jax.streaming.Reconstructor` (``run_job.reconstructor_for``), gives the predictions to the
:class:`~ttsa3r_jax.app.run_writer.RunWriter` chunk by chunk as ``ttsa3r run`` does, then to the sinks (the live
viewer, a Rerun stream), and records each frame's latency from capture to display.

The stream ends at the end of the source (end of file, camera closed), after ``max_frames`` frames or
``duration`` seconds, when the source fails (the error is named in ``run_info.json`` and on stderr) or on Ctrl-C;
the run folder of the frames seen is then written whole, with ``run_info.json["live"]`` saying how the stream
ended, how many frames were read, dropped and left unprocessed, the resets asked for, and the latencies. A second
Ctrl-C while it is written aborts: the writer's staging folder is discarded and nothing is left.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ...errors import UserError
from ...images import crop_geometry
from ...provenance import load_model_cached
from .. import exports
from ..options import RunOptions
from ..run_job import CAMERAS_NAME, reconstructor_for
from ..run_writer import RunResult, RunWriter, check_output_dir, run_provenance
from ..video import FrameChunk
from .sources import Capture, Captured, open_source

__all__ = ["LiveOptions", "LiveStatus", "live_job", "StopOnSigint", "ENDINGS"]

#: how a live stream can end (run_info.json["live"]["ended"])
ENDINGS = (
    "end of file",
    "end of folder",
    "camera closed",
    "stream ended",
    "max_frames",
    "duration",
    "interrupted",
    "source failed",
)


@dataclasses.dataclass
class LiveOptions:
    """What a live run adds to :class:`~ttsa3r_jax.app.options.RunOptions`."""

    keep_all: bool = False  # queue every frame (at most ``queue`` waiting) instead of the newest winning
    queue: int = 256
    duration: float | None = None  # seconds of stream, from the first frame read
    follow: bool = False  # a folder: watch it for new images
    pace: bool = True  # a video file: play it at its frame rate (False: as fast as it decodes)

    def validate(self) -> LiveOptions:
        if self.duration is not None and not (self.duration > 0 and np.isfinite(self.duration)):
            raise UserError(f"--duration must be a positive number of seconds, got {self.duration!r}")
        if isinstance(self.queue, bool) or not isinstance(self.queue, int) or self.queue < 1:
            raise UserError(f"--queue must be an integer >= 1, got {self.queue!r}")
        return self


@dataclasses.dataclass
class LiveStatus:
    """The numbers the viewer's status panel shows, after each chunk."""

    frames: int = 0
    chunks: int = 0
    read: int = 0
    dropped: int = 0
    model_fps: float | None = None  # frames per second of model time, the first (compiling) chunk left out
    source_fps: float | None = None  # frames read per second, measured
    latency_s: float | None = None  # capture to display, the chunk's last frame
    paused: bool = False
    resets: tuple = ()


class StopOnSigint:
    """While active (a ``with`` block in the main thread): the first SIGINT sets :attr:`requested` (the stream
    ends cleanly), a second one raises KeyboardInterrupt (abort). Elsewhere: a no-op."""

    def __init__(self, log: Callable[[str], None]):
        self.requested = threading.Event()
        self.log = log
        self._previous = None

    def _handler(self, signum, frame) -> None:
        if self.requested.is_set():
            raise KeyboardInterrupt
        self.requested.set()
        self.log("stopping: the run folder of the frames seen is being written (Ctrl-C again to abort)")

    def __enter__(self) -> StopOnSigint:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None


class Controls:
    """What the viewer asks of the loop: pause/resume and a reset of the state at the current frame."""

    def __init__(self):
        self.paused = threading.Event()
        self.reset_requested = threading.Event()


def _stack(items: list[Captured]) -> FrameChunk:
    frames = [c.frame for c in items]
    return FrameChunk(
        images=np.stack([f.image for f in frames]),
        rgb=np.stack([f.rgb for f in frames]),
        indices=np.array([f.index for f in frames], np.int64),
        names=[f.name for f in frames],
        timestamps=np.array([f.timestamp for f in frames], np.float64),
    )


def _save_state(folder: Path, rec, opts: RunOptions, writer: RunWriter) -> None:
    """``state/`` as ``ttsa3r run`` writes it without ``--poses``: the Reconstructor's final state and
    ``cameras.json`` (frame size, first frame's intrinsics at that size)."""
    rec.save(folder)
    meta = {
        "frame_size": list(writer.frame_size),
        "intrinsics": np.asarray(writer.intrinsics[0], np.float64).tolist(),
        "size": opts.size,
        "square_ok": opts.square_ok,
        "source_size": None,
        "input_to_run": None,
    }
    exports.atomic_write_bytes(folder / CAMERAS_NAME, (json.dumps(meta, indent=2) + "\n").encode())


def _percentiles(values: list[float]) -> dict:
    if not values:
        return {"median": None, "p95": None, "max": None, "count": 0}
    a = np.asarray(values, np.float64)
    return {
        "median": round(float(np.median(a)), 4),
        "p95": round(float(np.percentile(a, 95)), 4),
        "max": round(float(a.max()), 4),
        "count": len(a),
    }


def check_live_options(opts: RunOptions, live: LiveOptions) -> None:
    """The run options a live source cannot honour, refused before anything runs."""
    if opts.spec.revisit != 1 or opts.spec.freeze:
        raise UserError("--revisit/--freeze show the frames again: a live source is seen once (use ttsa3r run)")
    if opts.poses is not None:
        raise UserError("--poses is not supported with a live source (use ttsa3r run on the recorded frames)")
    live.validate()


def live_job(
    source_spec,
    checkpoint,
    out,
    options: RunOptions | None = None,
    live: LiveOptions | None = None,
    *,
    model=None,
    log: Callable[[str], None] = print,
    sinks: tuple = (),
    controls: Controls | None = None,
    finalize: Callable[[Path], None] | None = None,
    command: str = "live",
) -> RunResult:
    """Reconstruct the live source ``source_spec`` (see :func:`~ttsa3r_jax.app.live.sources.open_source`) with
    ``checkpoint`` into the run folder ``out``; returns the run's result once the stream has ended.

    ``sinks``: objects with ``add_chunk(predictions, chunk, first_frame)`` and ``status(LiveStatus)``, called after
    each chunk is written (the live viewer, a Rerun stream). ``controls``: pause/reset asked by the viewer.
    ``finalize``: as ``RunWriter``'s. A second Ctrl-C (KeyboardInterrupt) leaves nothing of ``out``."""
    opts = (options or RunOptions()).validate()
    live = live or LiveOptions()
    check_live_options(opts, live)
    spec = os.fspath(source_spec)
    protected = (checkpoint,) + ((spec,) if os.path.exists(spec) else ())
    out = check_output_dir(out, opts.overwrite, protected=protected)
    source = open_source(spec, follow=live.follow, frame_interval=opts.frame_interval, pace=live.pace)
    controls = controls or Controls()
    try:
        if model is None:
            model = load_model_cached(checkpoint)
        rec = reconstructor_for(model, opts)
        info = run_provenance(source, model, checkpoint, opts)
        info["command"] = command
        if source.kind in ("camera", "stream"):  # not a path
            info["input"] = source.path
        capture = Capture(
            source,
            size=opts.size,
            square_ok=opts.square_ok,
            chunk=opts.chunk_size,
            keep_all=live.keep_all,
            capacity=live.queue,
        )
        with (
            StopOnSigint(log) as stop,
            RunWriter(
                out,
                opts,
                info=info,
                title=f"{Path(spec).name or spec}: {opts.spec.update}",
                finalize=finalize,
                log=log,
                save_state=(lambda folder: _save_state(folder, rec, opts, writer)) if opts.save_state else None,
            ) as writer,
        ):
            _warm_up(model, opts, source, log)
            return _loop(capture, rec, writer, opts, live, stop, controls, sinks, log, spec)
    finally:
        source.close()


def _warm_up(model, opts: RunOptions, source, log) -> None:
    """Compile the chunk program before the first frame is read, where the source says its frame size (a camera,
    a stream, a video), so the first frames do not wait for the compiler: one black frame through a scratch
    Reconstructor of the same settings (the run's own starts untouched)."""
    size = getattr(source, "size_hw", None)
    if not size or min(size) <= 0:
        return
    (_, _), box = crop_geometry(size[1], size[0], opts.size, opts.square_ok)
    hw = (int(round(box[3])) - int(round(box[1])), int(round(box[2])) - int(round(box[0])))
    t0 = time.perf_counter()
    reconstructor_for(model, opts).push_chunk(np.zeros((1, *hw, 3), np.float32))
    log(f"compiled for {hw[1]}x{hw[0]} frames in {time.perf_counter() - t0:.1f} s; reading {source.describe()}")


def _loop(capture, rec, writer, opts, live, stop, controls, sinks, log, spec) -> RunResult:
    status = LiveStatus()
    latencies: list[float] = []
    compute_s, steady_s, steady_frames = 0.0, 0.0, 0
    resets: list[int] = []
    ended, error, last_log, last_shown = None, None, 0.0, None
    capture.start()
    try:
        while True:
            if stop.requested.is_set():
                ended = "interrupted"
                break
            if opts.max_frames is not None and writer.num_frames >= opts.max_frames:
                ended = "max_frames"
                break
            if live.duration is not None and capture.first_read is not None:
                if time.monotonic() - capture.first_read >= live.duration:
                    ended = "duration"
                    break
            if controls.paused.is_set():
                status.paused = True
                time.sleep(0.05)
                continue
            status.paused = False
            n = (
                opts.chunk_size
                if opts.max_frames is None
                else min(opts.chunk_size, opts.max_frames - writer.num_frames)
            )
            got = capture.take(n, timeout=0.1)
            if not got:
                if capture.done and capture.waiting == 0:
                    ended, error = capture.ended, capture.error
                    break
                continue
            if controls.reset_requested.is_set():
                controls.reset_requested.clear()
                resets.append(rec.add_reset())  # after the next frame pushed
                log(f"reset of the state after frame {resets[-1]}")
            chunk = _stack(got)
            t0 = time.perf_counter()
            pred = {k: np.asarray(v) for k, v in rec.push_chunk(chunk.images).items()}
            dt = time.perf_counter() - t0
            compute_s += dt
            if status.chunks > 0:
                steady_s, steady_frames = steady_s + dt, steady_frames + len(chunk)
            first = writer.num_frames
            writer.add_chunk(pred, chunk)
            status.frames, status.chunks = writer.num_frames, status.chunks + 1
            status.read, status.dropped = capture.frames_read, capture.dropped
            status.model_fps = steady_frames / steady_s if steady_s > 0 else None
            status.source_fps, status.resets = capture.source_fps, tuple(resets)
            for sink in sinks:
                sink.add_chunk(pred, chunk, first)
            shown = last_shown = time.monotonic()
            latencies.extend(shown - c.captured for c in got)
            status.latency_s = shown - got[-1].captured
            for sink in sinks:
                sink.status(status)
            if status.chunks == 1 or shown - last_log >= 2.0:  # a line every 2 s at most
                last_log = shown
                log(
                    f"frames {status.frames} (read {status.read}, dropped {status.dropped}); "
                    f"capture to display {status.latency_s * 1000:.0f} ms"
                )
    finally:
        capture.stop()
    if error is not None:
        what = f"{type(error).__name__}: {error}" if not isinstance(error, UserError) else str(error)
        error = " ".join(what.split())
        log(f"ttsa3r: the source failed after {writer.num_frames} frames: {error}")
        print(f"ttsa3r: the source failed after {writer.num_frames} frames: {error}", file=sys.stderr)
    if writer.num_frames == 0:
        raise UserError(f"{spec}: no frames were processed" + (f" (the source failed: {error})" if error else ""))
    writer.info["live"] = {
        "source": spec,
        "source_kind": capture.source.kind,
        "ended": ended,
        "error": error,
        "frames_read": capture.frames_read,
        "frames_dropped": capture.dropped,
        "frames_unprocessed": capture.waiting,
        "keep_all": live.keep_all,
        "resets_requested": resets,
        "source_fps_measured": None if capture.source_fps is None else round(capture.source_fps, 3),
        "model_fps_after_first_chunk": None if status.model_fps is None else round(status.model_fps, 3),
        "capture_to_display_latency_s": _percentiles(latencies),
        "stream_seconds": None if last_shown is None else round(last_shown - capture.first_read, 3),
    }
    log(
        f"stream ended ({ended}): {writer.num_frames} frames processed, {capture.frames_read} read, "
        f"{capture.dropped} dropped"
    )
    return writer.finish(compute_s)
