"""``ttsa3r live SOURCE``: reconstruct a live source as it comes, into the run folder ``ttsa3r run`` writes.

The loop takes up to one chunk of frames from the :class:`~ttsa3r_jax.app.live.sources.Capture` (whatever has
arrived: one frame when the model keeps up) and pushes them through the run's
:class:`~ttsa3r_jax.streaming.Reconstructor` (``run_job.reconstructor_for``; with ``--poses`` their ray maps,
``run_job.KnownRays``, each frame's pose found by its position among the source's frames). A second thread
(:class:`~ttsa3r_jax.app.live.pipeline.ChunkWorker`) gives each chunk's predictions, in order, to the
:class:`~ttsa3r_jax.app.run_writer.RunWriter` as ``ttsa3r run`` does, then to the sinks (the live viewer, a Rerun
stream), while the next chunk is in the model, and records each frame's latency from capture to display.

The stream ends at the end of the source (end of file, camera closed), after ``max_frames`` frames or
``duration`` seconds, when the source fails (the error is named in ``run_info.json`` and on stderr) or on Ctrl-C;
the run folder of the frames seen is then written whole, with ``run_info.json["live"]`` saying how the stream
ended, how many frames were read, dropped and left unprocessed, the resets asked for, and the latencies. A second
Ctrl-C while it is written aborts: the writer's staging folder is discarded and nothing is left.
"""

from __future__ import annotations

import dataclasses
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
from .. import known_cameras as kc
from ..options import RunOptions
from ..run_job import KnownRays, reconstructor_for, save_state, size_note
from ..run_writer import RunResult, RunWriter, check_output_dir, run_provenance
from ..video import FrameChunk
from .pipeline import ChunkWorker, LatencySample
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


def check_live_options(opts: RunOptions, live: LiveOptions) -> None:
    """The run options a live source cannot honour, refused before anything runs."""
    if opts.spec.revisit != 1 or opts.spec.freeze:
        raise UserError("--revisit/--freeze show the frames again: a live source is seen once (use ttsa3r run)")
    if opts.poses is not None:
        kc.read_trajectory(opts.poses)  # a damaged file fails before anything runs (the frames are matched later)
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
    if source.files is not None and opts.max_frames is not None:  # the frames --poses are matched to, as run's
        source.files = source.files[: opts.max_frames]
    controls = controls or Controls()
    try:
        if model is None:
            model = load_model_cached(checkpoint)
        note = size_note(model.cfg, opts.size)
        if note:
            log(note)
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
        loop = _Loop(capture, rec, opts, live, controls, sinks, log, spec)
        with (
            StopOnSigint(log) as loop.stop,
            RunWriter(
                out,
                opts,
                info=info,
                title=f"{Path(spec).name or spec}: {opts.spec.update}",
                finalize=finalize,
                log=log,
                save_state=(lambda folder: save_state(folder, rec, opts, loop.rays, writer))
                if opts.save_state
                else None,
            ) as writer,
        ):
            _warm_up(model, opts, source, log)
            return loop.run(writer)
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


class _Loop:
    """The model loop (the main thread: frames from the capture, the Reconstructor) and what the worker thread
    does with each chunk (:class:`~ttsa3r_jax.app.live.pipeline.ChunkWorker`: the run writer, then the sinks)."""

    def __init__(self, capture, rec, opts: RunOptions, live: LiveOptions, controls, sinks, log, spec):
        self.capture, self.rec, self.opts, self.live = capture, rec, opts, live
        self.controls, self.sinks, self.log, self.spec = controls, sinks, log, spec
        self.stop: StopOnSigint | None = None
        self.rays: KnownRays | None = None  # --poses: made when the first frame has come (its size, its position)
        self.status = LiveStatus()
        self.latencies = LatencySample()
        self.seconds = {"model": 0.0, "writer": 0.0, "sinks": 0.0}
        self.steady_s, self.steady_frames, self.pushed = 0.0, 0, 0
        self.resets: list[int] = []
        self.last_log, self.last_shown = 0.0, None

    def run(self, writer: RunWriter) -> RunResult:
        capture, opts, live, stop, controls = self.capture, self.opts, self.live, self.stop, self.controls
        ended, error = None, None
        capture.start()
        try:
            with ChunkWorker(lambda item: self._show(writer, *item)) as worker:
                while True:
                    worker.check()
                    if stop.requested.is_set():
                        ended = "interrupted"
                        break
                    if opts.max_frames is not None and self.pushed >= opts.max_frames:
                        ended = "max_frames"
                        break
                    if live.duration is not None and capture.first_read is not None:
                        if time.monotonic() - capture.first_read >= live.duration:
                            ended = "duration"
                            break
                    if controls.paused.is_set():
                        self.status.paused = True
                        time.sleep(0.05)
                        continue
                    self.status.paused = False
                    n = (
                        opts.chunk_size
                        if opts.max_frames is None
                        else min(opts.chunk_size, opts.max_frames - self.pushed)
                    )
                    got = capture.take(n, timeout=0.1)
                    if not got:
                        if capture.done and capture.waiting == 0:
                            ended, error = capture.ended, capture.error
                            break
                        continue
                    worker.put(self._push(got))
                worker.drain()  # the chunks pushed are written and shown, in order
        finally:
            capture.stop()
        return self._finish(writer, ended, error)

    def _push(self, got: list[Captured]) -> tuple:
        """The model on one chunk (this thread); returns what the worker needs."""
        opts, rec = self.opts, self.rec
        if self.controls.reset_requested.is_set():
            self.controls.reset_requested.clear()
            self.resets.append(rec.add_reset())  # after the next frame pushed
            self.log(f"reset of the state after frame {self.resets[-1]}")
        chunk = _stack(got)
        kw = {}
        if opts.poses is not None:
            positions = chunk.indices // opts.frame_interval  # among the source's kept frames (dropped ones too)
            if self.rays is None:
                self.rays = KnownRays(opts, self.capture.source, first=int(positions[0]))
            kw["ray_maps"] = self.rays.for_frames(positions, chunk.images.shape[1:3])
        t0 = time.perf_counter()
        pred = {k: np.asarray(v) for k, v in rec.push_chunk(chunk.images, **kw).items()}
        dt = time.perf_counter() - t0
        self.seconds["model"] += dt
        if self.pushed > 0:  # the first chunk may compile (a folder's frame size is known only then)
            self.steady_s, self.steady_frames = self.steady_s + dt, self.steady_frames + len(chunk)
        self.pushed += len(chunk)
        return pred, chunk, got

    def _show(self, writer: RunWriter, pred: dict, chunk: FrameChunk, got: list[Captured]) -> None:
        """One chunk to the run writer, then to the sinks (the worker thread)."""
        status, capture = self.status, self.capture
        t0 = time.perf_counter()
        first = writer.num_frames
        writer.add_chunk(pred, chunk)
        t1 = time.perf_counter()
        status.frames, status.chunks = writer.num_frames, status.chunks + 1
        status.read, status.dropped = capture.frames_read, capture.dropped
        status.model_fps = self.steady_frames / self.steady_s if self.steady_s > 0 else None
        status.source_fps, status.resets = capture.source_fps, tuple(self.resets)
        for sink in self.sinks:
            sink.add_chunk(pred, chunk, first)
        shown = self.last_shown = time.monotonic()
        for c in got:
            self.latencies.add(shown - c.captured)
        status.latency_s = shown - got[-1].captured
        for sink in self.sinks:
            sink.status(status)
        self.seconds["writer"] += t1 - t0
        self.seconds["sinks"] += time.perf_counter() - t1
        if status.chunks == 1 or shown - self.last_log >= 2.0:  # a line every 2 s at most
            self.last_log = shown
            self.log(
                f"frames {status.frames} (read {status.read}, dropped {status.dropped}); "
                f"capture to display {status.latency_s * 1000:.0f} ms"
            )

    def _finish(self, writer: RunWriter, ended, error) -> RunResult:
        capture, status = self.capture, self.status
        if error is not None:
            what = f"{type(error).__name__}: {error}" if not isinstance(error, UserError) else str(error)
            error = " ".join(what.split())
            self.log(f"ttsa3r: the source failed after {writer.num_frames} frames: {error}")
            print(f"ttsa3r: the source failed after {writer.num_frames} frames: {error}", file=sys.stderr)
        if writer.num_frames == 0:
            raise UserError(
                f"{self.spec}: no frames were processed" + (f" (the source failed: {error})" if error else "")
            )
        stream_s = None if self.last_shown is None else self.last_shown - capture.first_read
        writer.info["live"] = {
            "source": self.spec,
            "source_kind": capture.source.kind,
            "ended": ended,
            "error": error,
            "frames_read": capture.frames_read,
            "frames_dropped": capture.dropped,
            "frames_unprocessed": capture.waiting,
            "keep_all": self.live.keep_all,
            "resets_requested": self.resets,
            "source_fps_measured": None if capture.source_fps is None else round(capture.source_fps, 3),
            "model_fps_after_first_chunk": None if status.model_fps is None else round(status.model_fps, 3),
            "capture_to_display_latency_s": self.latencies.summary(),
            "stream_seconds": None if stream_s is None else round(stream_s, 3),
            # where the stream's time went: the model (the main thread), the run writer and the sinks (the worker
            # thread, overlapping the next chunk's model call), the frames' preprocessing (the capture thread)
            "seconds": {k: round(v, 3) for k, v in (self.seconds | {"capture": capture.prepare_s}).items()},
        }
        self.log(
            f"stream ended ({ended}): {writer.num_frames} frames processed, {capture.frames_read} read, "
            f"{capture.dropped} dropped"
        )
        return writer.finish(self.seconds["model"])
