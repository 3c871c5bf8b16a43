"""Point clouds: fusing per-frame world points into one coloured cloud (confidence cut, stride, voxel
averaging) and writing binary PLY."""

from __future__ import annotations

import numpy as np

from .common import atomic_write_bytes, check_array, check_points_colors, colors_to_uint8, shape_str

__all__ = ["fuse_point_cloud", "write_ply"]


def fuse_point_cloud(
    pts3d_world,
    colors,
    conf,
    conf_threshold: float = 1.5,
    conf_percentile: float | None = None,
    stride: int = 1,
    voxel_size: float | None = None,
    return_conf: bool = False,
) -> tuple[np.ndarray, ...]:
    """Merge per-frame world points into one coloured cloud: (points (N,3) float32, colours (N,3) uint8), and with
    `return_conf` the points' confidences (N,) float32 as a third element (the mean of a voxel's members).

    Pixel selection: a pixel is kept when its confidence is >= `conf_threshold` (an ABSOLUTE value on the model's
    confidence, which is >= 1; 1.5 matches the official demo's default viewer threshold) AND, when `conf_percentile`
    (0..100) is given, >= that percentile of all finite confidences (a RELATIVE cut: 50 keeps about the best half).
    Pixels with non-finite points or confidence are dropped. `stride` keeps every stride-th row and column.
    With `voxel_size`, points are bucketed on a grid of that cell size and each occupied cell becomes one point whose
    position and colour are the means of its members (output ordered by cell index).
    `colors` may be float in [0,1] or uint8.
    """
    pts = check_array(pts3d_world, "pts3d_world", 4, (3,), "(T,H,W,3)")
    col = check_array(colors, "colors", 4, (3,), "(T,H,W,3)")
    cf = check_array(conf, "conf", 3, (), "(T,H,W)")
    if col.shape != pts.shape:
        raise ValueError(f"colors must have shape {shape_str(pts.shape)} like pts3d_world, got {shape_str(col.shape)}")
    if cf.shape != pts.shape[:3]:
        raise ValueError(f"conf must have shape {shape_str(pts.shape[:3])}, got {shape_str(cf.shape)}")
    if not (isinstance(stride, (int, np.integer)) and stride >= 1):
        raise ValueError(f"stride must be a positive integer, got {stride!r}")
    if conf_percentile is not None and not (0.0 <= float(conf_percentile) <= 100.0):
        raise ValueError(f"conf_percentile must lie in [0, 100], got {conf_percentile!r}")
    if voxel_size is not None and not (np.isfinite(voxel_size) and voxel_size > 0):
        raise ValueError(f"voxel_size must be a positive number, got {voxel_size!r}")

    pts = pts[:, ::stride, ::stride].reshape(-1, 3).astype(np.float32)
    col = colors_to_uint8(col[:, ::stride, ::stride]).reshape(-1, 3)
    cf = cf[:, ::stride, ::stride].reshape(-1).astype(np.float64)

    finite_conf = np.isfinite(cf)
    thr = float(conf_threshold)
    if conf_percentile is not None and np.any(finite_conf):
        thr = max(thr, float(np.percentile(cf[finite_conf], float(conf_percentile))))
    keep = finite_conf & (np.where(finite_conf, cf, -np.inf) >= thr) & np.all(np.isfinite(pts), axis=1)
    pts, col, cf = pts[keep], col[keep], cf[keep]

    if voxel_size is not None and len(pts):
        pts, col, cf = _voxel_average(pts, col, float(voxel_size), cf)
    out = np.ascontiguousarray(pts, dtype=np.float32), np.ascontiguousarray(col, dtype=np.uint8)
    return out + (np.ascontiguousarray(cf, dtype=np.float32),) if return_conf else out


def _voxel_average(pts: np.ndarray, col: np.ndarray, voxel: float, conf: np.ndarray):
    """Average points, colours and confidences per occupied voxel of size `voxel` (pure numpy, sorted by cell)."""
    cells = np.floor(pts.astype(np.float64) / voxel).astype(np.int64)
    cells -= cells.min(axis=0)
    extent = cells.max(axis=0) + 1
    if np.prod(extent.astype(np.float64)) < 2.0**62:
        key = (cells[:, 0] * extent[1] + cells[:, 1]) * extent[2] + cells[:, 2]
        _, inverse = np.unique(key, return_inverse=True)
    else:  # astronomically large grid: fall back to row-wise uniqueness
        _, inverse = np.unique(cells, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    n = int(inverse.max()) + 1
    count = np.bincount(inverse, minlength=n).astype(np.float64)
    mean_p = (
        np.stack([np.bincount(inverse, pts[:, i].astype(np.float64), n) for i in range(3)], axis=1) / count[:, None]
    )
    mean_c = (
        np.stack([np.bincount(inverse, col[:, i].astype(np.float64), n) for i in range(3)], axis=1) / count[:, None]
    )
    mean_f = np.bincount(inverse, conf.astype(np.float64), n) / count
    return mean_p.astype(np.float32), np.clip(np.rint(mean_c), 0, 255).astype(np.uint8), mean_f


def write_ply(path, points, colors_uint8, confidence=None) -> None:
    """Write a binary little-endian PLY with float32 x,y,z and uchar red,green,blue per vertex, and with
    `confidence` (N,) a float32 `confidence` property after them."""
    pts, col = check_points_colors(points, colors_uint8)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if confidence is not None:
        conf = check_array(confidence, "confidence", 1, (), "(N,)")
        if len(conf) != len(pts):
            raise ValueError(f"confidence must have {len(pts)} values like points, got {len(conf)}")
        fields.append(("confidence", "<f4"))
    rec = np.empty(len(pts), dtype=fields)
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    rec["red"], rec["green"], rec["blue"] = col[:, 0], col[:, 1], col[:, 2]
    if confidence is not None:
        rec["confidence"] = conf
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment written by ttsa3r_jax\n"
        f"element vertex {len(pts)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\n"
        + ("property float confidence\n" if confidence is not None else "")
        + "end_header\n"
    )
    atomic_write_bytes(path, header.encode("ascii") + rec.tobytes())
