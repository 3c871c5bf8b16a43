"""The input frames at their original size, and the mapping between them and the model's frames
(``ttsa3r run --source-resolution``).

The loader (:func:`ttsa3r_jax.images.crop_geometry`) resizes a ``w0 x h0`` frame to ``w x h`` (factors
``sx = w / w0``, ``sy = h / h0``) and crops the box whose top-left corner is ``(left, top)`` (rounded as Pillow
rounds it). A source pixel centre ``(x, y)`` therefore sits at the model pixel

    u = (x + 0.5) * sx - 0.5 - left,    v = (y + 0.5) * sy - 0.5 - top

(the mapping of :func:`ttsa3r_jax.images.intrinsics_after_crop`). :func:`depth_to_source` samples the model's depth
there bilinearly; source pixels outside the crop (``u`` or ``v`` beyond the model frame's half-pixel border) get 0,
invalid. :func:`intrinsics_to_source` is the inverse of ``intrinsics_after_crop``.
"""

from __future__ import annotations

import os

import numpy as np

from ..errors import UserError
from ..images import crop_geometry

__all__ = ["CropMapping", "SourceFrames", "intrinsics_to_source", "depth_to_source"]


class CropMapping:
    """The loader's resize and crop of ``(h0, w0)`` source frames at ``size`` as numbers: ``sx, sy, left, top``
    and the model frame's ``(h, w)``."""

    def __init__(self, source_hw, size: int, square_ok: bool):
        self.h0, self.w0 = (int(v) for v in source_hw)
        (w, h), box = crop_geometry(self.w0, self.h0, size, square_ok)
        self.sx, self.sy = w / self.w0, h / self.h0
        box = [int(round(v)) for v in box]
        self.left, self.top = box[0], box[1]
        self.hw = (box[3] - box[1], box[2] - box[0])


def intrinsics_to_source(k, mapping: CropMapping) -> np.ndarray:
    """Intrinsics ``(..., 3, 3)`` of the model's frames -> those of the source frames (inverse of
    ``intrinsics_after_crop``): ``f / s``, ``(c + left + 0.5) / s - 0.5`` per axis."""
    k = np.asarray(k, np.float64)
    out = k.copy()
    out[..., 0, 0] = k[..., 0, 0] / mapping.sx
    out[..., 0, 1] = k[..., 0, 1] / mapping.sx
    out[..., 1, 1] = k[..., 1, 1] / mapping.sy
    out[..., 0, 2] = (k[..., 0, 2] + mapping.left + 0.5) / mapping.sx - 0.5
    out[..., 1, 2] = (k[..., 1, 2] + mapping.top + 0.5) / mapping.sy - 0.5
    return out


def depth_to_source(depth, mapping: CropMapping) -> np.ndarray:
    """A model frame's ``(h, w)`` depth at the source frame's ``(h0, w0)`` pixels (module docstring): bilinear,
    0 outside the crop and wherever a sampled neighbour is invalid (<= 0 or not finite). float32."""
    import cv2

    d = np.asarray(depth, np.float32)
    if d.shape != mapping.hw:
        raise ValueError(f"depth is {d.shape}, the model frames are {mapping.hw}")
    valid = np.isfinite(d) & (d > 0)
    u = (np.arange(mapping.w0, dtype=np.float32) + 0.5) * mapping.sx - 0.5 - mapping.left
    v = (np.arange(mapping.h0, dtype=np.float32) + 0.5) * mapping.sy - 0.5 - mapping.top
    map_x = np.broadcast_to(u[None, :], (mapping.h0, mapping.w0)).astype(np.float32)
    map_y = np.broadcast_to(v[:, None], (mapping.h0, mapping.w0)).astype(np.float32)
    filled = np.where(valid, d, 0).astype(np.float32)
    out = cv2.remap(filled, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    ok = cv2.remap(valid.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    h, w = mapping.hw
    inside = (map_x >= -0.5) & (map_x <= w - 0.5) & (map_y >= -0.5) & (map_y <= h - 0.5)
    return np.where(inside & (ok > 1 - 1e-4), out, 0).astype(np.float32)


class SourceFrames:
    """The run's frames at their original size, by the names the frame source gives them: an image file's path
    (read again, EXIF orientation applied) or ``VIDEO#N`` (decoded again, in order). All must share one size."""

    def __init__(self):
        self.size: tuple[int, int] | None = None
        self._video, self._video_path, self._next = None, None, 0

    def read(self, name: str) -> np.ndarray:
        """The (h0, w0, 3) uint8 RGB frame called ``name``."""
        if os.path.isfile(name):
            rgb = _read_image(name)
        elif "#" in name and os.path.isfile(name.rsplit("#", 1)[0]):
            path, index = name.rsplit("#", 1)
            rgb = self._read_video(path, int(index))
        else:
            raise UserError(f"--source-resolution: cannot read the input frame {name!r} again")
        if self.size is None:
            self.size = rgb.shape[:2]
        elif rgb.shape[:2] != self.size:
            raise UserError(
                f"--source-resolution: {name} is {rgb.shape[1]}x{rgb.shape[0]}, the first frame "
                f"{self.size[1]}x{self.size[0]} (all input frames need one size)"
            )
        return rgb

    def _read_video(self, path: str, index: int) -> np.ndarray:
        import cv2

        if self._video is None or path != self._video_path or index < self._next:
            self.close()
            self._video, self._video_path, self._next = cv2.VideoCapture(path), path, 0
        while self._next < index:
            if not self._video.grab():
                break
            self._next += 1
        ok, bgr = self._video.read()
        if not ok or bgr is None:
            raise UserError(f"--source-resolution: cannot decode frame {index} of {path} again")
        self._next += 1
        if bgr.ndim == 2:
            bgr = np.repeat(bgr[..., None], 3, axis=2)
        return np.ascontiguousarray(bgr[..., 2::-1])

    def close(self) -> None:
        if self._video is not None:
            self._video.release()
            self._video = None


def _read_image(path: str) -> np.ndarray:
    import PIL.Image
    from PIL.ImageOps import exif_transpose

    with PIL.Image.open(path) as img:
        return np.asarray(exif_transpose(img).convert("RGB"), np.uint8)
