"""Frame sources for the command line: a video file, a folder of images or a glob, read lazily in chunks.

A :class:`FrameSource` never holds the whole input: video frames are decoded one by one with OpenCV (BGR -> RGB),
skipped frames are only grabbed (not decoded), and each kept frame goes through
:func:`ttsa3r_jax.images.preprocess_frame`, i.e. exactly the official resize-and-crop pipeline. Every chunk carries
the model inputs (float32 in [-1, 1]) and the same frames as uint8 RGB at model resolution (for point colours,
previews and exported images; ``uint8 == round((img + 1) / 2 * 255)``, which is exact).
"""

from __future__ import annotations

import dataclasses
import glob
import math
import os
from collections.abc import Iterator

import numpy as np

from ..errors import UserError
from ..images import IMAGE_EXTENSIONS, list_image_files, preprocess_frame

__all__ = ["Frame", "FrameChunk", "FrameSource", "to_uint8"]


def to_uint8(images: np.ndarray) -> np.ndarray:
    """Model inputs in [-1, 1] -> uint8 RGB: ``round((img + 1) / 2 * 255)``; exact inverse of the normalisation."""
    return np.clip(np.rint((np.asarray(images, np.float64) + 1.0) * 127.5), 0, 255).astype(np.uint8)


@dataclasses.dataclass
class Frame:
    """One preprocessed frame: model input, its uint8 colours, where it came from."""

    image: np.ndarray  # (H, W, 3) float32 in [-1, 1]
    rgb: np.ndarray  # (H, W, 3) uint8
    index: int  # position in the source (video frame number, or index in the sorted file list)
    name: str  # file path, or "<video>#<frame number>"
    timestamp: float  # seconds from the video's start (video fps known) else the source index


@dataclasses.dataclass
class FrameChunk:
    """Up to ``chunk_size`` consecutive frames, stacked."""

    images: np.ndarray  # (n, H, W, 3) float32 in [-1, 1]
    rgb: np.ndarray  # (n, H, W, 3) uint8
    indices: np.ndarray  # (n,) int64 source indices
    names: list[str]
    timestamps: np.ndarray  # (n,) float64

    def __len__(self) -> int:
        return len(self.names)


def _check_positive_int(value, name: str, allow_none: bool = False) -> int | None:
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise UserError(f"{name} must be an integer >= 1, got {value!r}")
    return int(value)


class FrameSource:
    """``FrameSource(path, size=512, frame_interval=1, max_frames=None)``: frames of a video, folder or glob.

    ``frame_interval=K`` keeps source frames 0, K, 2K, ...; ``max_frames=N`` stops after N kept frames.
    ``num_frames`` is the number of frames that will be yielded: exact for images, the container's frame count
    for videos (an estimate; None when the container does not say). Iterate with :meth:`frames` or :meth:`chunks`.
    Raises FileNotFoundError for a missing input and ValueError for an unreadable video, on construction.
    """

    def __init__(
        self, path, size: int = 512, frame_interval: int = 1, max_frames: int | None = None, square_ok: bool = False
    ):
        self.path = os.fspath(path)
        self.size = size
        self.square_ok = square_ok
        self.frame_interval = _check_positive_int(frame_interval, "frame_interval")
        self.max_frames = _check_positive_int(max_frames, "max_frames", allow_none=True)
        self.source_fps: float | None = None
        self.files: list[str] | None = None
        self._capture = None
        if os.path.isdir(self.path) or (not os.path.exists(self.path) and glob.has_magic(self.path)):
            self.kind = "images"
            self.files = list_image_files(self.path)
        elif os.path.isfile(self.path):
            if self.path.lower().endswith(IMAGE_EXTENSIONS):
                self.kind = "images"
                self.files = [self.path]
            else:
                self.kind = "video"
                self._open_video()
        else:
            raise FileNotFoundError(f"input not found: {self.path} (expected a video file, an image folder or a glob)")
        if self.files is not None:
            self.files = self.files[:: self.frame_interval][: self.max_frames]
            self.num_frames: int | None = len(self.files)
            self.source_frame_count: int | None = None
        else:
            self.num_frames = self._video_frames_estimate()

    # --- video -----------------------------------------------------------------------------------------------------
    def _open_video(self) -> None:
        import cv2

        cap = cv2.VideoCapture(self.path)
        if not cap.isOpened():
            cap.release()
            raise UserError(f"cannot open video {self.path}: OpenCV cannot decode this file")
        self._capture = cap
        fps = cap.get(cv2.CAP_PROP_FPS)
        self.source_fps = float(fps) if math.isfinite(fps) and fps > 0 else None

    def _video_frames_estimate(self) -> int | None:
        import cv2

        count = int(self._capture.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        self.source_frame_count = count if count > 0 else None
        if count <= 0:
            return None
        kept = -(-count // self.frame_interval)
        return min(kept, self.max_frames) if self.max_frames else kept

    def _video_frames(self) -> Iterator[Frame]:
        cap = self._capture
        if cap is None:
            raise ValueError(f"video {self.path} was already read or closed")
        taken, index = 0, 0
        try:
            while self.max_frames is None or taken < self.max_frames:
                if index % self.frame_interval:
                    if not cap.grab():
                        break
                else:
                    ok, bgr = cap.read()
                    if not ok or bgr is None:
                        break
                    if bgr.ndim == 2:
                        bgr = np.repeat(bgr[..., None], 3, axis=2)
                    rgb = np.ascontiguousarray(bgr[..., 2::-1])
                    ts = index / self.source_fps if self.source_fps else float(index)
                    yield self._make(rgb, index, f"{self.path}#{index}", ts)
                    taken += 1
                index += 1
        finally:
            self.close()
        if taken == 0:
            raise UserError(f"video {self.path} has no decodable frames")

    # --- common ----------------------------------------------------------------------------------------------------
    def _make(self, rgb_or_path, index: int, name: str, timestamp: float) -> Frame:
        image = preprocess_frame(rgb_or_path, self.size, self.square_ok)
        return Frame(image=image, rgb=to_uint8(image), index=index, name=name, timestamp=float(timestamp))

    def frames(self) -> Iterator[Frame]:
        """Yield the kept frames one by one; all must preprocess to one size (ValueError naming the odd one)."""
        if self.kind == "video":
            it = self._video_frames()
        else:
            it = (
                self._make(p, i * self.frame_interval, p, float(i * self.frame_interval))
                for i, p in enumerate(self.files)
            )
        first_shape = None
        for frame in it:
            if first_shape is None:
                first_shape = frame.image.shape
            elif frame.image.shape != first_shape:
                raise UserError(
                    f"{frame.name} preprocesses to {frame.image.shape[1]}x{frame.image.shape[0]} (WxH) "
                    f"but the first frame gave {first_shape[1]}x{first_shape[0]}: all frames need one size"
                )
            yield frame

    def chunks(self, chunk_size: int = 16) -> Iterator[FrameChunk]:
        """Yield :class:`FrameChunk` s of ``chunk_size`` frames (the last one may be shorter)."""
        chunk_size = _check_positive_int(chunk_size, "chunk_size")
        buf: list[Frame] = []
        for frame in self.frames():
            buf.append(frame)
            if len(buf) == chunk_size:
                yield _stack(buf)
                buf = []
        if buf:
            yield _stack(buf)

    def original_size(self) -> tuple[int, int]:
        """``(height, width)`` of the first frame before the loader's resize and crop (EXIF orientation applied)."""
        if self.kind == "video":
            import cv2

            if self._capture is None:
                raise ValueError(f"video {self.path} was already read or closed")
            return (int(self._capture.get(cv2.CAP_PROP_FRAME_HEIGHT)), int(self._capture.get(cv2.CAP_PROP_FRAME_WIDTH)))
        import PIL.Image
        from PIL.ImageOps import exif_transpose

        with PIL.Image.open(self.files[0]) as img:
            w, h = exif_transpose(img).size
        return h, w

    def describe(self) -> str:
        """One line naming the input, e.g. ``video clip.mp4 (30.0 fps, 300 frames)``."""
        if self.kind == "video":
            fps = f"{self.source_fps:.3g} fps" if self.source_fps else "unknown fps"
            count = f"{self.source_frame_count} frames" if self.source_frame_count else "unknown length"
            return f"video {self.path} ({fps}, {count})"
        return f"{len(self.files)} image(s) from {self.path}"

    def close(self) -> None:
        """Release the video decoder (no-op for images)."""
        if self._capture is not None:
            self._capture.release()
            self._capture = None

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _stack(frames: list[Frame]) -> FrameChunk:
    return FrameChunk(
        images=np.stack([f.image for f in frames]),
        rgb=np.stack([f.rgb for f in frames]),
        indices=np.array([f.index for f in frames], np.int64),
        names=[f.name for f in frames],
        timestamps=np.array([f.timestamp for f in frames], np.float64),
    )
