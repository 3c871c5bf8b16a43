"""Shared by every exporter: atomic file writing, argument checks (all before anything touches the filesystem),
colour conversion and the number format of the text files."""

from __future__ import annotations

import os
import uuid
from collections.abc import Sequence

import numpy as np

__all__ = [
    "atomic_write_bytes",
    "atomic_write_text",
    "colors_to_uint8",
    "fmt",
    "shape_str",
    "check_array",
    "check_len",
    "check_points_colors",
    "check_poses",
    "check_intrinsics",
    "check_image_size",
    "check_names",
]


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write `data` to `path` via a temporary sibling file and an atomic rename (parent dirs are created)."""
    path = os.fspath(path)
    parent = os.path.dirname(os.path.abspath(path))
    os.makedirs(parent, exist_ok=True)
    tmp = os.path.join(parent, f".{os.path.basename(path)}.{uuid.uuid4().hex[:12]}.tmp")
    # os.open with mode 0o666 lets the process umask decide the final permissions (mkstemp would force 0600).
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def atomic_write_text(path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def shape_str(shape) -> str:
    return "(" + ",".join(str(s) for s in shape) + ")"


def check_array(x, name: str, ndim: int, tail: tuple = (), expected: str = "") -> np.ndarray:
    """Return `x` as an ndarray with `ndim` dims whose trailing dims equal `tail`; ValueError naming `name`
    otherwise."""
    a = np.asarray(x)
    if a.ndim != ndim or (tail and tuple(a.shape[ndim - len(tail) :]) != tuple(tail)):
        raise ValueError(f"{name} must have shape {expected}, got {shape_str(a.shape)}")
    if a.dtype == object or not (np.issubdtype(a.dtype, np.number) or a.dtype == bool):
        raise ValueError(f"{name} must be a numeric array, got dtype {a.dtype}")
    return a


def check_len(a: np.ndarray, n: int, name: str, expected: str) -> None:
    if a.shape[0] != n:
        raise ValueError(
            f"{name} must have shape {expected} with the same first dimension {n}, got {shape_str(a.shape)}"
        )


def check_points_colors(points, colors_u8) -> tuple[np.ndarray, np.ndarray]:
    pts = check_array(points, "points", 2, (3,), "(P,3)")
    col = check_array(colors_u8, "colors_u8", 2, (3,), "(P,3)")
    check_len(col, pts.shape[0], "colors_u8", "(P,3)")
    if col.dtype != np.uint8:
        if not np.issubdtype(col.dtype, np.integer):
            raise ValueError(
                f"colors_u8 must be an integer array with values in [0,255], got dtype {col.dtype} "
                "(use colors_to_uint8 for float colours in [0,1])"
            )
        if col.size and (col.min() < 0 or col.max() > 255):
            raise ValueError("colors_u8 values must lie in [0,255]")
    return pts.astype(np.float32), col.astype(np.uint8)


def check_poses(cam_to_world, name: str = "cam_to_world") -> np.ndarray:
    """Validate (T,4,4) rigid camera-to-world matrices and return them as float64."""
    c2w = check_array(cam_to_world, name, 3, (4, 4), "(T,4,4)").astype(np.float64)
    if not np.all(np.isfinite(c2w)):
        raise ValueError(f"{name} contains non-finite values")
    if c2w.shape[0] and np.max(np.abs(c2w[:, 3, :] - np.array([0.0, 0.0, 0.0, 1.0]))) > 1e-5:
        raise ValueError(f"{name} last rows must be [0,0,0,1]")
    rot = c2w[:, :3, :3]
    if c2w.shape[0]:
        err = np.max(np.abs(np.einsum("tji,tjk->tik", rot, rot) - np.eye(3)))
        if err > 1e-3 or np.any(np.linalg.det(rot) <= 0):
            raise ValueError(f"{name} rotations must be orthonormal with det +1 (max |R^T R - I| = {err:.2e})")
    return c2w


def check_intrinsics(intrinsics, n: int) -> np.ndarray:
    """Validate (T,3,3) or shared (3,3) zero-skew pinhole matrices; return (n,3,3) float64."""
    k = np.asarray(intrinsics)
    if k.ndim == 2:
        k = check_array(k, "intrinsics", 2, (3, 3), "(T,3,3) or (3,3)")
        k = np.broadcast_to(k, (n, 3, 3))
    else:
        k = check_array(k, "intrinsics", 3, (3, 3), "(T,3,3) or (3,3)")
        check_len(k, n, "intrinsics", "(T,3,3)")
    k = k.astype(np.float64)
    if not np.all(np.isfinite(k)):
        raise ValueError("intrinsics contains non-finite values")
    if n and (np.any(k[:, 0, 0] <= 0) or np.any(k[:, 1, 1] <= 0)):
        raise ValueError("intrinsics focal lengths fx, fy must be positive")
    if n and np.max(np.abs(k[:, 2, :] - np.array([0.0, 0.0, 1.0]))) > 1e-6:
        raise ValueError("intrinsics last rows must be [0,0,1]")
    if n and np.max(np.abs(k[:, 0, 1]) / k[:, 0, 0]) > 1e-6:
        raise ValueError("intrinsics must have zero skew (K[0,1] == 0) for a pinhole export")
    return k


def check_image_size(image_size) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in image_size)
        ok = (h, w) == tuple(image_size) and h > 0 and w > 0
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"image_size must be (H, W) with two positive integers, got {image_size!r}")
    return h, w


def check_names(names, n: int, arg: str) -> list[str]:
    if isinstance(names, (str, bytes)) or not isinstance(names, Sequence):
        raise ValueError(f"{arg} must be a sequence of {n} strings")
    names = [os.fspath(s) if isinstance(s, os.PathLike) else s for s in names]
    if len(names) != n or not all(isinstance(s, str) and s for s in names):
        raise ValueError(f"{arg} must be a sequence of {n} non-empty strings, got {len(names)} entries")
    return names


def fmt(x: float) -> str:
    """Compact decimal text that round-trips float32 values exactly."""
    return f"{float(x):.9g}"


def colors_to_uint8(colors) -> np.ndarray:
    """uint8 colours from float colours in [0,1] (clipped, rounded); uint8 input is returned unchanged."""
    c = np.asarray(colors)
    if c.dtype == np.uint8:
        return c
    return np.rint(np.clip(np.nan_to_num(c.astype(np.float32), nan=0.0), 0.0, 1.0) * 255.0).astype(np.uint8)
