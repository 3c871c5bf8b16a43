"""Live frame sources and the capture thread that reads them, so capture never waits for the model.

A source yields raw frames (an RGB array or an image path, with its index, name and timestamp) and says why it
ended; :class:`Capture` reads it on its own thread, preprocesses each kept frame exactly as ``ttsa3r run`` does
(:func:`ttsa3r_jax.images.preprocess_frame`, :func:`ttsa3r_jax.app.video.to_uint8`), stamps the moment it was read,
and hands frames to the model loop:

* by default the newest frames win: the buffer holds at most one chunk, and a frame pushed out of it before the
  model took it is counted in :attr:`Capture.dropped`;
* with ``keep_all`` every frame is kept: the buffer holds at most ``capacity`` frames and the capture waits while
  it is full (bounded memory; a camera then drops frames in its driver, a file waits).

Sources (:func:`open_source`): a camera (``0``, ``/dev/video0``), a network stream OpenCV reads (``rtsp://``,
``http://`` MJPEG), a video file played at its own frame rate, a folder of images (with ``follow``: watched for
new images). Frame names, indices and timestamps are those of :class:`~ttsa3r_jax.app.video.FrameSource` for a
video file or a folder, so a live run of either writes the run folder ``ttsa3r run`` writes when nothing is dropped.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import os
import threading
import time
from collections.abc import Iterator

import numpy as np

from ...errors import UserError
from ...images import IMAGE_EXTENSIONS, preprocess_frame
from ..video import Frame, to_uint8

__all__ = ["Captured", "Capture", "OpenCVSource", "FolderSource", "open_source", "SOURCE_KINDS"]

#: what a live SOURCE can be
SOURCE_KINDS = ("camera", "stream", "video", "images")


@dataclasses.dataclass
class Captured:
    """A preprocessed frame and the ``time.monotonic()`` its raw frame was read at."""

    frame: Frame
    captured: float


def _open_quietly(cv2, target):
    """``cv2.VideoCapture(target)`` without OpenCV's own warnings on stderr (a camera that is not there: the
    error names it once)."""
    logging = getattr(getattr(cv2, "utils", None), "logging", None)
    if logging is None:
        return cv2.VideoCapture(target)
    level = logging.getLogLevel()
    logging.setLogLevel(logging.LOG_LEVEL_ERROR)
    try:
        return cv2.VideoCapture(target)
    finally:
        logging.setLogLevel(level)


class OpenCVSource:
    """A camera index or device, a network stream URL, or a video file, read with ``cv2.VideoCapture``.

    A video file is played at its own frame rate (``pace``; its frame ``i`` is due ``i / fps`` seconds after the
    first); a camera or a stream delivers frames at its own pace. UserError when OpenCV cannot open it."""

    def __init__(self, spec: str, *, frame_interval: int = 1, pace: bool = True):
        import cv2

        self.spec = spec
        if spec.isdigit():
            self.kind, target = "camera", int(spec)
        elif spec.startswith("/dev/"):
            self.kind, target = "camera", spec
        elif "://" in spec:
            self.kind, target = "stream", spec
        elif os.path.isfile(spec):
            self.kind, target = "video", spec
        else:
            raise FileNotFoundError(
                f"live source not found: {spec} (expected a camera index such as 0, /dev/videoN, an rtsp:// or "
                "http:// URL, a video file, or an image folder)"
            )
        self.path = os.path.abspath(spec) if self.kind == "video" else spec
        self.frame_interval, self.pace = int(frame_interval), bool(pace)
        cap = _open_quietly(cv2, target)
        if not cap.isOpened():
            cap.release()
            raise UserError(f"cannot open {self.kind} {spec}: OpenCV cannot read it")
        self._capture = cap
        fps = cap.get(cv2.CAP_PROP_FPS)
        self.source_fps = float(fps) if math.isfinite(fps) and 0 < fps < 1000 else None
        self.size_hw = (int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)), int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)))
        self.num_frames = None
        self.files = None  # frames without file names (known cameras: by order)
        self.end_reason: str | None = None

    def describe(self) -> str:
        fps = f"{self.source_fps:.3g} fps" if self.source_fps else "unknown fps"
        played = ", played at its frame rate" if self.kind == "video" and self.pace else ""
        return f"{self.kind} {self.spec} ({fps}{played})"

    def original_size(self) -> tuple[int, int]:
        return self.size_hw

    def raw_frames(self, stop: threading.Event) -> Iterator[tuple]:
        """``(rgb, index, name, timestamp)`` of the kept frames until the source ends (``end_reason``)."""
        cap, index, start = self._capture, 0, None
        ended = {"video": "end of file", "camera": "camera closed", "stream": "stream ended"}[self.kind]
        while not stop.is_set():
            if self.pace and self.kind == "video" and self.source_fps and start is not None:
                due = start + index / self.source_fps
                if stop.wait(max(0.0, due - time.monotonic())):
                    break
            if index % self.frame_interval:
                ok, bgr = cap.grab(), None
            else:
                ok, bgr = cap.read()
                ok = ok and bgr is not None
            if start is None:
                start = time.monotonic()
            if not ok:
                self.end_reason = ended
                return
            if bgr is not None:
                if bgr.ndim == 2:
                    bgr = np.repeat(bgr[..., None], 3, axis=2)
                rgb = np.ascontiguousarray(bgr[..., 2::-1])
                if self.kind == "video":
                    ts = index / self.source_fps if self.source_fps else float(index)
                else:
                    ts = time.monotonic() - start
                yield rgb, index, f"{self.spec}#{index}", ts
            index += 1
        self.end_reason = "stopped"

    def close(self) -> None:
        if self._capture is not None:
            self._capture.release()
            self._capture = None


class FolderSource:
    """The images of a folder in name order (``ttsa3r run``'s order); with ``follow``, then the images that appear
    in it, each once its size has stopped changing between two looks ``poll_s`` apart."""

    kind = "images"

    def __init__(self, path: str, *, follow: bool = False, frame_interval: int = 1, poll_s: float = 0.05):
        if not os.path.isdir(path):
            raise NotADirectoryError(f"not a folder: {path}")
        self.path, self.follow = path, bool(follow)
        self.frame_interval, self.poll_s = int(frame_interval), float(poll_s)
        self.source_fps = None
        self.num_frames = None
        self.end_reason: str | None = None
        self._first: str | None = None
        # the frames read, as ttsa3r run lists them (known cameras match them by name); a followed folder's: unknown
        self.files = None if follow else self._listing()[:: self.frame_interval]
        if not follow and not self.files:
            raise FileNotFoundError(f"no image files ({', '.join(IMAGE_EXTENSIONS)}) found for directory {path}")

    def _listing(self) -> list[str]:
        names = [os.path.join(self.path, n) for n in os.listdir(self.path)]
        return sorted(p for p in names if p.lower().endswith(IMAGE_EXTENSIONS) and os.path.isfile(p))

    def describe(self) -> str:
        return f"folder {self.path}" + (" (followed: new images as they appear)" if self.follow else "")

    def original_size(self) -> tuple[int, int]:
        import PIL.Image
        from PIL.ImageOps import exif_transpose

        if self._first is None:
            raise UserError(f"{self.path}: no image read yet")
        with PIL.Image.open(self._first) as img:
            w, h = exif_transpose(img).size
        return h, w

    def raw_frames(self, stop: threading.Event) -> Iterator[tuple]:
        seen: set[str] = set()
        sizes: dict[str, int] = {}
        position = 0
        while not stop.is_set():
            ready = []
            for p in self._listing():
                if p in seen:
                    continue
                try:
                    size = os.path.getsize(p)
                except OSError:
                    continue
                if not self.follow or (size > 0 and sizes.get(p) == size):
                    ready.append(p)
                sizes[p] = size
            for p in ready:
                seen.add(p)
                sizes.pop(p, None)
                if position % self.frame_interval == 0:
                    if self._first is None:
                        self._first = p
                    yield p, position, p, float(position)
                position += 1
                if stop.is_set():
                    break
            if not self.follow:
                self.end_reason = "end of folder"
                return
            stop.wait(self.poll_s)
        self.end_reason = "stopped"

    def close(self) -> None:
        pass


def open_source(spec, *, follow: bool = False, frame_interval: int = 1, pace: bool = True):
    """The live source ``spec`` names (see the module docstring); ``follow`` is for folders only."""
    spec = os.fspath(spec)
    if os.path.isdir(spec):
        return FolderSource(spec, follow=follow, frame_interval=frame_interval)
    if follow:
        raise UserError(f"--follow watches a folder; {spec} is not one")
    return OpenCVSource(spec, frame_interval=frame_interval, pace=pace)


class Capture:
    """Reads ``source`` on its own thread into a bounded buffer (see the module docstring).

    ``chunk``: the frames the model takes at once (the newest-wins buffer's size); ``keep_all``/``capacity``: keep
    every frame, at most ``capacity`` waiting. After :attr:`done`, :attr:`ended` says why the source stopped and
    :attr:`error` holds the exception of a source that failed (its frames so far were delivered)."""

    def __init__(self, source, *, size: int, square_ok: bool, chunk: int, keep_all: bool = False, capacity: int = 64):
        self.source, self.size, self.square_ok = source, size, square_ok
        self.keep_all = bool(keep_all)
        self.capacity = max(int(capacity), int(chunk)) if keep_all else int(chunk)
        self.frames_read = 0
        self.dropped = 0
        self.ended: str | None = None
        self.error: BaseException | None = None
        self.first_read: float | None = None
        self.last_read: float | None = None
        self.prepare_s = 0.0  # seconds spent preprocessing frames (this thread)
        self._buf: collections.deque[Captured] = collections.deque()
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._done = threading.Event()
        self._shape = None
        self._thread = threading.Thread(target=self._run, name="ttsa3r-live-capture", daemon=True)

    @property
    def done(self) -> bool:
        """The source ended (or failed, or was stopped) and its last frame is in the buffer."""
        return self._done.is_set()

    @property
    def source_fps(self) -> float | None:
        """Frames read per second, measured (None before two frames)."""
        if self.frames_read < 2 or self.first_read is None or self.last_read <= self.first_read:
            return None
        return (self.frames_read - 1) / (self.last_read - self.first_read)

    def start(self) -> Capture:
        self._thread.start()
        return self

    def _prepare(self, raw, index, name, timestamp) -> Frame:
        image = preprocess_frame(raw, self.size, self.square_ok)
        if self._shape is None:
            self._shape = image.shape
        elif image.shape != self._shape:
            raise UserError(
                f"{name} preprocesses to {image.shape[1]}x{image.shape[0]} (WxH) but the first frame gave "
                f"{self._shape[1]}x{self._shape[0]}: all frames need one size"
            )
        return Frame(image=image, rgb=to_uint8(image), index=int(index), name=name, timestamp=float(timestamp))

    def _run(self) -> None:
        try:
            for raw, index, name, timestamp in self.source.raw_frames(self._stop):
                captured = time.monotonic()
                item = Captured(self._prepare(raw, index, name, timestamp), captured)
                self.prepare_s += time.monotonic() - captured
                with self._cond:
                    while self.keep_all and len(self._buf) >= self.capacity and not self._stop.is_set():
                        self._cond.wait(0.1)
                    if not self.keep_all and len(self._buf) >= self.capacity:
                        self._buf.popleft()
                        self.dropped += 1
                    self._buf.append(item)
                    self.frames_read += 1
                    self.first_read = captured if self.first_read is None else self.first_read
                    self.last_read = captured
                    self._cond.notify_all()
            self.ended = self.source.end_reason or "stopped"
        except BaseException as err:  # a source failing mid-stream ends the stream; the error is named
            self.error, self.ended = err, "source failed"
        finally:
            with self._cond:
                self._done.set()
                self._cond.notify_all()

    def take(self, n: int, timeout: float) -> list[Captured]:
        """Up to ``n`` frames, oldest first; waits up to ``timeout`` seconds for the first one ([] if none)."""
        with self._cond:
            if not self._buf and not self._done.is_set():
                self._cond.wait(timeout)
            out = [self._buf.popleft() for _ in range(min(n, len(self._buf)))]
            self._cond.notify_all()
            return out

    @property
    def waiting(self) -> int:
        """Frames read and not taken."""
        with self._cond:
            return len(self._buf)

    def stop(self, timeout: float = 5.0) -> None:
        """Stop reading and release the source (a read that blocks longer than ``timeout`` is left to its
        daemon thread)."""
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread.is_alive():
            self._thread.join(timeout)
        if not self._thread.is_alive():
            self.source.close()
