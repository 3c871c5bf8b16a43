"""The output layout of the official CUT3R ``demo.py`` (``ttsa3r run ... --layout official``).

Per frame ``i`` (0-based, in processing order), under the run folder::

    depth/%06d.npy    (H, W) float32: z of pts3d_in_self_view
    conf/%06d.npy     (H, W) float32: conf_self
    color/%06d.png    (H, W, 3) 8-bit RGB: the model input image, ``(0.5 * (img + 1) * 255).astype(uint8)`` in
                      float32 (truncated, as the demo does, so a value can be one below the rounded input)
    camera/%06d.npz   ``pose`` (4, 4) float32 camera-to-world (OpenCV axes) and ``intrinsics`` (3, 3) float32
                      ``[[f, 0, W//2], [0, f, H//2], [0, 0, 1]]`` with the model's Weiszfeld focal, unreplaced

The files are what the demo's ``prepare_output`` saves, so scripts written for that folder read ours unchanged.
The demo writes the poses of its single pass; ours are the run's ``cam_to_world`` (chained across resets when
``--reset-every`` is set). Each file is written atomically.
"""

from __future__ import annotations

import io
import os

import numpy as np

from .common import atomic_write_bytes, check_array

__all__ = ["OFFICIAL_FOLDERS", "official_colors", "write_official_frames"]

OFFICIAL_FOLDERS = ("depth", "conf", "color", "camera")


def official_colors(images) -> np.ndarray:
    """(T, H, W, 3) float32 images in [-1, 1] -> uint8 exactly as the demo converts them (float32, truncation)."""
    img = np.asarray(images, dtype=np.float32)
    return (np.float32(0.5) * (img + np.float32(1.0)) * np.float32(255)).astype(np.uint8)


def _npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a)
    return buf.getvalue()


def _npz_bytes(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _png_rgb_bytes(rgb: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:
        raise RuntimeError("OpenCV could not encode a PNG")
    return buf.tobytes()


def write_official_frames(root, first_index: int, images, depth, conf_self, cam_to_world, intrinsics) -> int:
    """Write frames ``first_index, first_index + 1, ...`` of the official demo layout into ``root``.

    ``images`` (T, H, W, 3) float32 model inputs in [-1, 1]; ``depth`` and ``conf_self`` (T, H, W);
    ``cam_to_world`` (T, 4, 4); ``intrinsics`` (T, 3, 3). Every argument is checked before any file is written;
    returns the number of frames written.
    """
    img = check_array(images, "images", 4, (3,), "(T,H,W,3)")
    t, h, w = img.shape[:3]
    arrays = {
        "depth": check_array(depth, "depth", 3, (), "(T,H,W)"),
        "conf_self": check_array(conf_self, "conf_self", 3, (), "(T,H,W)"),
        "cam_to_world": check_array(cam_to_world, "cam_to_world", 3, (4, 4), "(T,4,4)"),
        "intrinsics": check_array(intrinsics, "intrinsics", 3, (3, 3), "(T,3,3)"),
    }
    for name in ("depth", "conf_self"):
        if arrays[name].shape != (t, h, w):
            raise ValueError(f"{name} must have shape ({t},{h},{w}) like the images, got {arrays[name].shape}")
    for name in ("cam_to_world", "intrinsics"):
        if arrays[name].shape[0] != t:
            raise ValueError(f"{name} must have {t} entries like the images, got {arrays[name].shape[0]}")
    if isinstance(first_index, bool) or not isinstance(first_index, (int, np.integer)) or first_index < 0:
        raise ValueError(f"first_index must be an integer >= 0, got {first_index!r}")
    colors = official_colors(img)
    root = os.fspath(root)
    for j in range(t):
        stem = f"{int(first_index) + j:06d}"
        atomic_write_bytes(
            os.path.join(root, "depth", f"{stem}.npy"), _npy_bytes(arrays["depth"][j].astype(np.float32))
        )
        atomic_write_bytes(
            os.path.join(root, "conf", f"{stem}.npy"), _npy_bytes(arrays["conf_self"][j].astype(np.float32))
        )
        atomic_write_bytes(os.path.join(root, "color", f"{stem}.png"), _png_rgb_bytes(colors[j]))
        atomic_write_bytes(
            os.path.join(root, "camera", f"{stem}.npz"),
            _npz_bytes(
                pose=arrays["cam_to_world"][j].astype(np.float32), intrinsics=arrays["intrinsics"][j].astype(np.float32)
            ),
        )
    return t
