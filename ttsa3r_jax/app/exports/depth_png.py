"""Per-frame images: 16-bit depth PNGs (write and read back) and colour-mapped PNG previews."""

from __future__ import annotations

import os

import numpy as np

from ..colormaps import colorize
from .common import atomic_write_bytes, check_array, shape_str

__all__ = ["write_depth_png16", "read_depth_png16", "write_preview_png"]


def write_depth_png16(path, depth, scale: float = 1000.0) -> None:
    """Write depth (H,W) as a 16-bit PNG storing round(depth*scale) clipped to [0,65535].

    With depth in metres and scale 1000 the stored unit is millimetres (max 65.535 m). 0 marks invalid pixels:
    non-finite or non-positive depth, and anything that rounds to 0.
    """
    import cv2

    d = check_array(depth, "depth", 2, (), "(H,W)").astype(np.float64)
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be a positive number, got {scale!r}")
    valid = np.isfinite(d) & (d > 0)
    q = np.where(valid, np.rint(np.where(valid, d, 0.0) * scale), 0.0)
    q = np.clip(q, 0, 65535).astype(np.uint16)
    ok, buf = cv2.imencode(".png", q)
    if not ok:
        raise ValueError(f"OpenCV could not encode a 16-bit PNG of shape {shape_str(q.shape)}")
    atomic_write_bytes(path, buf.tobytes())


def read_depth_png16(path, scale: float = 1000.0) -> np.ndarray:
    """Read a 16-bit depth PNG written by write_depth_png16: float32 (H,W) = value/scale, 0 where invalid."""
    import cv2

    if not os.path.isfile(path):
        raise FileNotFoundError(f"depth PNG not found: {path}")
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be a positive number, got {scale!r}")
    img = cv2.imdecode(np.fromfile(path, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or img.dtype != np.uint16 or img.ndim != 2:
        desc = "undecodable" if img is None else f"dtype {img.dtype}, shape {shape_str(img.shape)}"
        raise ValueError(f"{path} is not a single-channel 16-bit PNG ({desc})")
    return (img.astype(np.float64) / scale).astype(np.float32)


def write_preview_png(path, values, vmin: float | None = None, vmax: float | None = None, cmap: str = "turbo") -> None:
    """Write a colour-mapped 8-bit RGB PNG preview of a (H,W) map (depth, confidence) using `colorize`."""
    import cv2

    rgb = colorize(values, vmin=vmin, vmax=vmax, cmap=cmap)
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:
        raise ValueError(f"OpenCV could not encode a PNG of shape {shape_str(rgb.shape)}")
    atomic_write_bytes(path, buf.tobytes())
