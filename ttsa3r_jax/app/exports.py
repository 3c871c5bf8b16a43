"""Writers for reconstruction results: point clouds, GLB scenes, trajectories, COLMAP/nerfstudio files, depth PNGs.

Only numpy, the standard library, OpenCV (PNG encoding) and matplotlib (colormaps, lazily) are used at runtime.

Conventions shared by every function here:
  * camera poses are camera-to-world 4x4 matrices in the OpenCV camera convention (x right, y down, z forward);
  * intrinsics are 3x3 pinhole matrices in pixels, zero skew, given as (T,3,3) or one shared (3,3);
  * image_size is (H, W);
  * every file is written to a temporary file in the target directory and renamed over the target only once it is
    complete, so a failure never leaves a half-written or stale-named file behind; all input checking happens before
    anything touches the filesystem.
"""

from __future__ import annotations

import json
import os
import struct
import uuid
from collections.abc import Sequence

import numpy as np

__all__ = [
    "atomic_write_bytes",
    "colors_to_uint8",
    "fuse_point_cloud",
    "write_ply",
    "write_glb",
    "write_tum",
    "write_colmap_text",
    "write_transforms_json",
    "write_depth_png16",
    "read_depth_png16",
    "colorize",
    "write_preview_png",
    "rotation_to_quaternion_wxyz",
    "quaternion_wxyz_to_rotation",
    "frustum_corners_world",
    "opencv_to_nerfstudio_c2w",
    "OPENCV_TO_GLTF",
]

# Rotation by 180 degrees about x: maps OpenCV axes (x right, y down, z forward) to glTF / OpenGL axes
# (x right, y up, z backward). It is a proper rotation (det +1), so handedness is preserved.
OPENCV_TO_GLTF = np.diag([1.0, -1.0, -1.0]).astype(np.float32)


# --------------------------------------------------------------------------------------------------------------------
# atomic file writing
# --------------------------------------------------------------------------------------------------------------------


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


def _atomic_write_text(path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


# --------------------------------------------------------------------------------------------------------------------
# input validation
# --------------------------------------------------------------------------------------------------------------------


def _shape_str(shape) -> str:
    return "(" + ",".join(str(s) for s in shape) + ")"


def _check_array(x, name: str, ndim: int, tail: tuple = (), expected: str = "") -> np.ndarray:
    """Return `x` as an ndarray with `ndim` dims whose trailing dims equal `tail`; ValueError naming `name` otherwise."""
    a = np.asarray(x)
    if a.ndim != ndim or (tail and tuple(a.shape[ndim - len(tail):]) != tuple(tail)):
        raise ValueError(f"{name} must have shape {expected}, got {_shape_str(a.shape)}")
    if a.dtype == object or not (np.issubdtype(a.dtype, np.number) or a.dtype == bool):
        raise ValueError(f"{name} must be a numeric array, got dtype {a.dtype}")
    return a


def _check_len(a: np.ndarray, n: int, name: str, expected: str) -> None:
    if a.shape[0] != n:
        raise ValueError(f"{name} must have shape {expected} with the same first dimension {n}, got {_shape_str(a.shape)}")


def _check_points_colors(points, colors_u8) -> tuple[np.ndarray, np.ndarray]:
    pts = _check_array(points, "points", 2, (3,), "(P,3)")
    col = _check_array(colors_u8, "colors_u8", 2, (3,), "(P,3)")
    _check_len(col, pts.shape[0], "colors_u8", "(P,3)")
    if col.dtype != np.uint8:
        if not np.issubdtype(col.dtype, np.integer):
            raise ValueError(
                f"colors_u8 must be an integer array with values in [0,255], got dtype {col.dtype} "
                "(use colors_to_uint8 for float colours in [0,1])"
            )
        if col.size and (col.min() < 0 or col.max() > 255):
            raise ValueError("colors_u8 values must lie in [0,255]")
    return pts.astype(np.float32), col.astype(np.uint8)


def _check_poses(cam_to_world, name: str = "cam_to_world") -> np.ndarray:
    """Validate (T,4,4) rigid camera-to-world matrices and return them as float64."""
    c2w = _check_array(cam_to_world, name, 3, (4, 4), "(T,4,4)").astype(np.float64)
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


def _check_intrinsics(intrinsics, n: int) -> np.ndarray:
    """Validate (T,3,3) or shared (3,3) zero-skew pinhole matrices; return (n,3,3) float64."""
    k = np.asarray(intrinsics)
    if k.ndim == 2:
        k = _check_array(k, "intrinsics", 2, (3, 3), "(T,3,3) or (3,3)")
        k = np.broadcast_to(k, (n, 3, 3))
    else:
        k = _check_array(k, "intrinsics", 3, (3, 3), "(T,3,3) or (3,3)")
        _check_len(k, n, "intrinsics", "(T,3,3)")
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


def _check_image_size(image_size) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in image_size)
        ok = (h, w) == tuple(image_size) and h > 0 and w > 0
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"image_size must be (H, W) with two positive integers, got {image_size!r}")
    return h, w


def _check_names(names, n: int, arg: str) -> list[str]:
    if isinstance(names, (str, bytes)) or not isinstance(names, Sequence):
        raise ValueError(f"{arg} must be a sequence of {n} strings")
    names = [os.fspath(s) if isinstance(s, os.PathLike) else s for s in names]
    if len(names) != n or not all(isinstance(s, str) and s for s in names):
        raise ValueError(f"{arg} must be a sequence of {n} non-empty strings, got {len(names)} entries")
    return names


# --------------------------------------------------------------------------------------------------------------------
# rotations
# --------------------------------------------------------------------------------------------------------------------


def rotation_to_quaternion_wxyz(rot) -> np.ndarray:
    """Unit quaternions (...,4) as (w,x,y,z) with w >= 0 from rotation matrices (...,3,3) (Shepperd's branch choice)."""
    r = np.asarray(rot, dtype=np.float64)
    lead = r.shape[:-2]
    r = r.reshape(-1, 3, 3)
    tr = r[:, 0, 0] + r[:, 1, 1] + r[:, 2, 2]
    # 4*q_i^2 for i = w, x, y, z; pick the largest to avoid dividing by a small number.
    cand = np.stack([1 + tr, 1 + 2 * r[:, 0, 0] - tr, 1 + 2 * r[:, 1, 1] - tr, 1 + 2 * r[:, 2, 2] - tr], axis=1)
    best = np.argmax(cand, axis=1)
    q = np.empty((r.shape[0], 4))
    for b in range(4):
        sel = best == b
        if not np.any(sel):
            continue
        m = r[sel]
        s = 2.0 * np.sqrt(np.maximum(cand[sel, b], 1e-300))  # = 4 |q_b|
        d_zy, d_xz, d_yx = m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]
        s_xy, s_xz, s_yz = m[:, 0, 1] + m[:, 1, 0], m[:, 0, 2] + m[:, 2, 0], m[:, 1, 2] + m[:, 2, 1]
        if b == 0:
            q[sel] = np.stack([s / 4, d_zy / s, d_xz / s, d_yx / s], axis=1)
        elif b == 1:
            q[sel] = np.stack([d_zy / s, s / 4, s_xy / s, s_xz / s], axis=1)
        elif b == 2:
            q[sel] = np.stack([d_xz / s, s_xy / s, s / 4, s_yz / s], axis=1)
        else:
            q[sel] = np.stack([d_yx / s, s_xz / s, s_yz / s, s / 4], axis=1)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1.0
    return q.reshape(*lead, 4)


def quaternion_wxyz_to_rotation(quat) -> np.ndarray:
    """Rotation matrices (...,3,3) from (w,x,y,z) quaternions (...,4); the quaternions are normalised first."""
    q = np.asarray(quat, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def _fmt(x: float) -> str:
    """Compact decimal text that round-trips float32 values exactly."""
    return f"{float(x):.9g}"


# --------------------------------------------------------------------------------------------------------------------
# point clouds
# --------------------------------------------------------------------------------------------------------------------


def colors_to_uint8(colors) -> np.ndarray:
    """uint8 colours from float colours in [0,1] (clipped, rounded); uint8 input is returned unchanged."""
    c = np.asarray(colors)
    if c.dtype == np.uint8:
        return c
    return np.rint(np.clip(np.nan_to_num(c.astype(np.float32), nan=0.0), 0.0, 1.0) * 255.0).astype(np.uint8)


def fuse_point_cloud(
    pts3d_world,
    colors,
    conf,
    conf_threshold: float = 1.5,
    conf_percentile: float | None = None,
    stride: int = 1,
    voxel_size: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Merge per-frame world points into one coloured cloud: (points (N,3) float32, colours (N,3) uint8).

    Pixel selection: a pixel is kept when its confidence is >= `conf_threshold` (an ABSOLUTE value on the model's
    confidence, which is >= 1; 1.5 matches the official demo's default viewer threshold) AND, when `conf_percentile`
    (0..100) is given, >= that percentile of all finite confidences (a RELATIVE cut: 50 keeps about the best half).
    Pixels with non-finite points or confidence are dropped. `stride` keeps every stride-th row and column.
    With `voxel_size`, points are bucketed on a grid of that cell size and each occupied cell becomes one point whose
    position and colour are the means of its members (output ordered by cell index).
    `colors` may be float in [0,1] or uint8.
    """
    pts = _check_array(pts3d_world, "pts3d_world", 4, (3,), "(T,H,W,3)")
    col = _check_array(colors, "colors", 4, (3,), "(T,H,W,3)")
    cf = _check_array(conf, "conf", 3, (), "(T,H,W)")
    if col.shape != pts.shape:
        raise ValueError(f"colors must have shape {_shape_str(pts.shape)} like pts3d_world, got {_shape_str(col.shape)}")
    if cf.shape != pts.shape[:3]:
        raise ValueError(f"conf must have shape {_shape_str(pts.shape[:3])}, got {_shape_str(cf.shape)}")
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
    pts, col = pts[keep], col[keep]

    if voxel_size is not None and len(pts):
        pts, col = _voxel_average(pts, col, float(voxel_size))
    return np.ascontiguousarray(pts, dtype=np.float32), np.ascontiguousarray(col, dtype=np.uint8)


def _voxel_average(pts: np.ndarray, col: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """Average points and colours per occupied voxel of size `voxel` (pure numpy, sorted by cell)."""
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
    mean_p = np.stack([np.bincount(inverse, pts[:, i].astype(np.float64), n) for i in range(3)], axis=1) / count[:, None]
    mean_c = np.stack([np.bincount(inverse, col[:, i].astype(np.float64), n) for i in range(3)], axis=1) / count[:, None]
    return mean_p.astype(np.float32), np.clip(np.rint(mean_c), 0, 255).astype(np.uint8)


def write_ply(path, points, colors_uint8) -> None:
    """Write a binary little-endian PLY with float32 x,y,z and uchar red,green,blue per vertex."""
    pts, col = _check_points_colors(points, colors_uint8)
    rec = np.empty(
        len(pts), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    )
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    rec["red"], rec["green"], rec["blue"] = col[:, 0], col[:, 1], col[:, 2]
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment written by ttsa3r_jax\n"
        f"element vertex {len(pts)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    atomic_write_bytes(path, header.encode("ascii") + rec.tobytes())


# --------------------------------------------------------------------------------------------------------------------
# GLB (binary glTF 2.0)
# --------------------------------------------------------------------------------------------------------------------

_GL_FLOAT, _GL_UNSIGNED_BYTE = 5126, 5121
_GL_ARRAY_BUFFER = 34962
_GLB_MAGIC, _GLB_JSON, _GLB_BIN = 0x46546C67, 0x4E4F534A, 0x004E4942


def frustum_corners_world(cam_to_world, intrinsics, image_size, depth: float) -> np.ndarray:
    """(T,4,3) world positions of the image corners (0,0),(W,0),(W,H),(0,H) unprojected to camera depth `depth`."""
    c2w = _check_poses(cam_to_world)
    k = _check_intrinsics(intrinsics, c2w.shape[0])
    h, w = _check_image_size(image_size)
    uv1 = np.array([[0.0, 0.0, 1.0], [w, 0.0, 1.0], [w, h, 1.0], [0.0, h, 1.0]])
    rays = np.einsum("tij,cj->tci", np.linalg.inv(k), uv1)  # z component is exactly 1
    cam_pts = rays * float(depth)
    return np.einsum("tij,tcj->tci", c2w[:, :3, :3], cam_pts) + c2w[:, None, :3, 3]


def _default_frustum_scale(points: np.ndarray, centres: np.ndarray) -> float:
    """5% of the robust (2..98 percentile) diagonal of points plus camera centres; 1.0 if that is degenerate."""
    pts = points[np.all(np.isfinite(points), axis=1)]
    if len(pts) > 200_000:
        pts = pts[:: len(pts) // 200_000]
    allp = np.concatenate([pts.astype(np.float64), centres], axis=0)
    if len(allp) < 2:
        return 1.0
    lo, hi = np.percentile(allp, 2, axis=0), np.percentile(allp, 98, axis=0)
    diag = float(np.linalg.norm(hi - lo))
    return 0.05 * diag if np.isfinite(diag) and diag > 1e-9 else 1.0


def write_glb(
    path,
    points,
    colors_u8,
    cam_to_world,
    intrinsics,
    image_size,
    frustum_scale: float | None = None,
) -> None:
    """Write a GLB scene: one POINTS primitive (COLOR_0 RGBA normalized ubyte) plus one LINES frustum per camera.

    Coordinates: the input is in the OpenCV world frame (the first camera's axes: x right, y down, z forward);
    every position is multiplied by OPENCV_TO_GLTF = diag(1,-1,-1) (180 degrees about x) so that viewers using
    glTF's y-up convention show the scene upright with the first camera looking along -z.
    Each frustum is a pyramid: 4 segments from the camera centre to the image corners at camera depth
    `frustum_scale` plus the 4 segments of that rectangle, stored as 16 non-indexed vertices (8 segments);
    its vertex colour goes from blue (first frame) to red (last frame). Default `frustum_scale`: 5% of the scene's
    robust diagonal.
    """
    pts, col = _check_points_colors(points, colors_u8)
    c2w = _check_poses(cam_to_world)
    k = _check_intrinsics(intrinsics, c2w.shape[0])
    hw = _check_image_size(image_size)
    if frustum_scale is None:
        frustum_scale = _default_frustum_scale(pts, c2w[:, :3, 3])
    elif not (np.isfinite(frustum_scale) and frustum_scale > 0):
        raise ValueError(f"frustum_scale must be a positive number, got {frustum_scale!r}")
    if len(pts) == 0 and c2w.shape[0] == 0:
        raise ValueError("write_glb needs at least one point or one camera")
    if len(pts) and not np.all(np.isfinite(pts)):
        raise ValueError("points contains non-finite values (glTF accessors need finite bounds)")

    corners = frustum_corners_world(c2w, k, hw, float(frustum_scale))  # (T,4,3)
    centres = c2w[:, :3, 3]

    bin_parts: list[bytes] = []
    buffer_views: list[dict] = []
    accessors: list[dict] = []
    offset = 0

    def add_accessor(data: np.ndarray, component: int, acc_type: str, normalized=False, bounds=False) -> int:
        nonlocal offset
        raw = np.ascontiguousarray(data).tobytes()
        buffer_views.append({"buffer": 0, "byteOffset": offset, "byteLength": len(raw), "target": _GL_ARRAY_BUFFER})
        pad = (-len(raw)) % 4
        bin_parts.append(raw + b"\x00" * pad)
        offset += len(raw) + pad
        acc = {"bufferView": len(buffer_views) - 1, "componentType": component, "count": int(len(data)), "type": acc_type}
        if normalized:
            acc["normalized"] = True
        if bounds:
            acc["min"] = [float(v) for v in data.min(axis=0)]
            acc["max"] = [float(v) for v in data.max(axis=0)]
        accessors.append(acc)
        return len(accessors) - 1

    meshes: list[dict] = []
    nodes: list[dict] = []
    if len(pts):
        pos = (pts @ OPENCV_TO_GLTF).astype(np.float32)
        rgba = np.concatenate([col, np.full((len(col), 1), 255, np.uint8)], axis=1)
        a_pos = add_accessor(pos, _GL_FLOAT, "VEC3", bounds=True)
        a_col = add_accessor(rgba, _GL_UNSIGNED_BYTE, "VEC4", normalized=True)
        meshes.append({"name": "points", "primitives": [{"attributes": {"POSITION": a_pos, "COLOR_0": a_col}, "mode": 0}]})
        nodes.append({"name": "points", "mesh": len(meshes) - 1})

    seg = np.array([[4, 0], [4, 1], [4, 2], [4, 3], [0, 1], [1, 2], [2, 3], [3, 0]])  # 4 = centre
    n_cam = c2w.shape[0]
    for i in range(n_cam):
        verts5 = np.concatenate([corners[i], centres[i][None]], axis=0)
        lines = (verts5[seg.reshape(-1)] @ OPENCV_TO_GLTF.astype(np.float64)).astype(np.float32)
        t = i / max(n_cam - 1, 1)
        rgba = np.tile(np.array([round(255 * t), 64, round(255 * (1 - t)), 255], np.uint8), (len(lines), 1))
        a_pos = add_accessor(lines, _GL_FLOAT, "VEC3", bounds=True)
        a_col = add_accessor(rgba, _GL_UNSIGNED_BYTE, "VEC4", normalized=True)
        meshes.append(
            {"name": f"camera_{i:05d}", "primitives": [{"attributes": {"POSITION": a_pos, "COLOR_0": a_col}, "mode": 1}]}
        )
        nodes.append({"name": f"camera_{i:05d}", "mesh": len(meshes) - 1})

    binary = b"".join(bin_parts)
    gltf = {
        "asset": {"version": "2.0", "generator": "ttsa3r_jax.app.exports"},
        "scene": 0,
        "scenes": [{"nodes": list(range(len(nodes)))}],
        "nodes": nodes,
        "meshes": meshes,
        "accessors": accessors,
        "bufferViews": buffer_views,
        "buffers": [{"byteLength": len(binary)}],
    }
    js = json.dumps(gltf, separators=(",", ":")).encode("utf-8")
    js += b" " * ((-len(js)) % 4)
    total = 12 + 8 + len(js) + 8 + len(binary)
    blob = b"".join(
        [
            struct.pack("<III", _GLB_MAGIC, 2, total),
            struct.pack("<II", len(js), _GLB_JSON),
            js,
            struct.pack("<II", len(binary), _GLB_BIN),
            binary,
        ]
    )
    atomic_write_bytes(path, blob)


# --------------------------------------------------------------------------------------------------------------------
# trajectories and camera files
# --------------------------------------------------------------------------------------------------------------------


def write_tum(path, cam_to_world, timestamps=None) -> None:
    """Write a TUM trajectory: one line `timestamp tx ty tz qx qy qz qw` per frame (camera-to-world, scalar last).

    `timestamps` default to the frame indices 0.0, 1.0, ...; this is the format evo's `read_tum_trajectory_file` reads.
    """
    c2w = _check_poses(cam_to_world)
    n = c2w.shape[0]
    if timestamps is None:
        ts = np.arange(n, dtype=np.float64)
    else:
        ts = _check_array(timestamps, "timestamps", 1, (), "(T,)").astype(np.float64)
        _check_len(ts, n, "timestamps", "(T,)")
        if not np.all(np.isfinite(ts)):
            raise ValueError("timestamps contains non-finite values")
    q = rotation_to_quaternion_wxyz(c2w[:, :3, :3])
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for i in range(n):
        t = c2w[i, :3, 3]
        vals = [t[0], t[1], t[2], q[i, 1], q[i, 2], q[i, 3], q[i, 0]]
        lines.append(f"{ts[i]:.6f} " + " ".join(_fmt(v) for v in vals))
    _atomic_write_text(path, "\n".join(lines) + "\n")


def write_colmap_text(
    dir,
    cam_to_world,
    intrinsics,
    image_size,
    image_names,
    points=None,
    colors=None,
    shared_camera: bool | None = None,
) -> None:
    """Write a COLMAP text model (cameras.txt, images.txt, points3D.txt) into directory `dir`.

    Cameras use the PINHOLE model (fx fy cx cy), taken as given: no half-pixel shift is applied between the
    intrinsics' convention and COLMAP's (pixel centres at +0.5). `shared_camera`: None shares one camera when all
    intrinsics are equal, True always shares one (the mean of the per-frame fx, fy, cx, cy), False writes one per image.
    images.txt holds the WORLD-TO-CAMERA pose (qw qx qy qz tx ty tz) and an empty POINTS2D line per image.
    points3D.txt lists `points` with `colors` (uint8, or float in [0,1]), error 0 and an empty track, or only its header.
    """
    c2w = _check_poses(cam_to_world)
    n = c2w.shape[0]
    k = _check_intrinsics(intrinsics, n)
    h, w = _check_image_size(image_size)
    names = _check_names(image_names, n, "image_names")
    if any(any(ch.isspace() for ch in s) for s in names):
        raise ValueError("image_names must not contain whitespace (COLMAP text files are whitespace separated)")
    if len(set(names)) != n:
        raise ValueError("image_names must be unique")
    if (points is None) != (colors is None):
        raise ValueError("points and colors must be given together")
    if points is not None:
        pts = _check_array(points, "points", 2, (3,), "(P,3)").astype(np.float32)
        col = _check_array(colors, "colors", 2, (3,), "(P,3)")
        _check_len(col, pts.shape[0], "colors", "(P,3)")
        col = colors_to_uint8(col) if not np.issubdtype(col.dtype, np.integer) else _check_points_colors(pts, col)[1]
    else:
        pts, col = np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8)

    params = np.stack([k[:, 0, 0], k[:, 1, 1], k[:, 0, 2], k[:, 1, 2]], axis=1)  # fx fy cx cy
    if shared_camera is None:
        shared_camera = bool(n) and bool(np.allclose(params, params[:1], rtol=1e-7, atol=0.0))
    if shared_camera and n:
        cam_params, cam_ids = params.mean(axis=0, keepdims=True), np.ones(n, dtype=int)
    else:
        cam_params, cam_ids = params, np.arange(1, n + 1)

    cam_lines = [
        "# Camera list with one line of data per camera:",
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
        f"# Number of cameras: {len(cam_params)}",
    ]
    for j, p in enumerate(cam_params):
        cam_lines.append(f"{j + 1} PINHOLE {w} {h} " + " ".join(_fmt(v) for v in p))

    rot_w2c = np.transpose(c2w[:, :3, :3], (0, 2, 1))
    t_w2c = -np.einsum("tij,tj->ti", rot_w2c, c2w[:, :3, 3])
    q = rotation_to_quaternion_wxyz(rot_w2c)
    img_lines = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)",
        f"# Number of images: {n}, mean observations per image: 0",
    ]
    for i in range(n):
        vals = " ".join(_fmt(v) for v in (*q[i], *t_w2c[i]))
        img_lines.append(f"{i + 1} {vals} {cam_ids[i]} {names[i]}")
        img_lines.append("")

    pt_lines = [
        "# 3D point list with one line of data per point:",
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
        f"# Number of points: {len(pts)}, mean track length: 0",
    ]
    for i in range(len(pts)):
        x, y, z = pts[i]
        r, g, b = col[i]
        pt_lines.append(f"{i + 1} {_fmt(x)} {_fmt(y)} {_fmt(z)} {r} {g} {b} 0")

    if os.path.exists(dir) and not os.path.isdir(dir):
        raise ValueError(f"dir must be a directory, {dir!r} is a file")
    os.makedirs(dir, exist_ok=True)
    _atomic_write_text(os.path.join(dir, "cameras.txt"), "\n".join(cam_lines) + "\n")
    _atomic_write_text(os.path.join(dir, "images.txt"), "\n".join(img_lines) + "\n")
    _atomic_write_text(os.path.join(dir, "points3D.txt"), "\n".join(pt_lines) + "\n")


def opencv_to_nerfstudio_c2w(cam_to_world) -> np.ndarray:
    """OpenCV camera-to-world -> nerfstudio/OpenGL camera-to-world: negate the camera y and z axes (columns 1, 2)."""
    c2w = np.array(cam_to_world, dtype=np.float64, copy=True)
    c2w[..., :3, 1:3] *= -1.0
    return c2w


def write_transforms_json(path, cam_to_world, intrinsics, image_size, image_paths) -> None:
    """Write a nerfstudio `transforms.json` (camera_model OPENCV, zero distortion).

    Each frame's transform_matrix is the camera-to-world pose in nerfstudio's OpenGL camera convention
    (x right, y up, z backward), i.e. the OpenCV c2w with its y and z columns negated; the world frame is unchanged.
    Intrinsics fl_x, fl_y, cx, cy, w, h are written at top level (first frame's values); when they differ between
    frames every frame also carries its own fl_x, fl_y, cx, cy, which nerfstudio prefers over the top-level ones.
    """
    c2w = _check_poses(cam_to_world)
    n = c2w.shape[0]
    k = _check_intrinsics(intrinsics, n)
    h, w = _check_image_size(image_size)
    paths = _check_names(image_paths, n, "image_paths")
    if n == 0:
        raise ValueError("cam_to_world must hold at least one camera, got shape (0,4,4)")
    gl = opencv_to_nerfstudio_c2w(c2w)
    params = np.stack([k[:, 0, 0], k[:, 1, 1], k[:, 0, 2], k[:, 1, 2]], axis=1)
    per_frame = not np.allclose(params, params[:1], rtol=1e-7, atol=0.0)
    keys = ("fl_x", "fl_y", "cx", "cy")
    meta: dict = {"camera_model": "OPENCV"}
    meta.update({key: float(v) for key, v in zip(keys, params[0])})
    meta.update({"w": w, "h": h, "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0})
    frames = []
    for i in range(n):
        fr: dict = {"file_path": paths[i], "transform_matrix": [[float(v) for v in row] for row in gl[i]]}
        if per_frame:
            fr.update({key: float(v) for key, v in zip(keys, params[i])})
        frames.append(fr)
    meta["frames"] = frames
    _atomic_write_text(path, json.dumps(meta, indent=2) + "\n")


# --------------------------------------------------------------------------------------------------------------------
# images: 16-bit depth and colour-mapped previews
# --------------------------------------------------------------------------------------------------------------------


def write_depth_png16(path, depth, scale: float = 1000.0) -> None:
    """Write depth (H,W) as a 16-bit PNG storing round(depth*scale) clipped to [0,65535].

    With depth in metres and scale 1000 the stored unit is millimetres (max 65.535 m). 0 marks invalid pixels:
    non-finite or non-positive depth, and anything that rounds to 0.
    """
    import cv2

    d = _check_array(depth, "depth", 2, (), "(H,W)").astype(np.float64)
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be a positive number, got {scale!r}")
    valid = np.isfinite(d) & (d > 0)
    q = np.where(valid, np.rint(np.where(valid, d, 0.0) * scale), 0.0)
    q = np.clip(q, 0, 65535).astype(np.uint16)
    ok, buf = cv2.imencode(".png", q)
    if not ok:
        raise ValueError(f"OpenCV could not encode a 16-bit PNG of shape {_shape_str(q.shape)}")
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
        desc = "undecodable" if img is None else f"dtype {img.dtype}, shape {_shape_str(img.shape)}"
        raise ValueError(f"{path} is not a single-channel 16-bit PNG ({desc})")
    return (img.astype(np.float64) / scale).astype(np.float32)


def colorize(values, vmin: float | None = None, vmax: float | None = None, cmap: str = "turbo") -> np.ndarray:
    """Map a (H,W) array to uint8 RGB (H,W,3) with a matplotlib colormap; non-finite values become black.

    vmin/vmax default to the 2nd and 98th percentiles of the finite values (robust to outliers).
    """
    import matplotlib

    v = _check_array(values, "values", 2, (), "(H,W)").astype(np.float64)
    try:
        cm = matplotlib.colormaps[cmap]
    except KeyError:
        raise ValueError(f"unknown matplotlib colormap {cmap!r}") from None
    finite = np.isfinite(v)
    if np.any(finite):
        lo = float(np.percentile(v[finite], 2)) if vmin is None else float(vmin)
        hi = float(np.percentile(v[finite], 98)) if vmax is None else float(vmax)
    else:
        lo, hi = 0.0, 1.0
    span = hi - lo if hi > lo else 1.0
    t = np.clip((np.where(finite, v, lo) - lo) / span, 0.0, 1.0)
    rgb = np.rint(cm(t)[..., :3] * 255.0).astype(np.uint8)
    rgb[~finite] = 0
    return rgb


def write_preview_png(path, values, vmin: float | None = None, vmax: float | None = None, cmap: str = "turbo") -> None:
    """Write a colour-mapped 8-bit RGB PNG preview of a (H,W) map (depth, confidence) using `colorize`."""
    import cv2

    rgb = colorize(values, vmin=vmin, vmax=vmax, cmap=cmap)
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:
        raise ValueError(f"OpenCV could not encode a PNG of shape {_shape_str(rgb.shape)}")
    atomic_write_bytes(path, buf.tobytes())
