"""Camera trajectories and camera files: TUM trajectories, COLMAP text models and nerfstudio transforms.json."""

from __future__ import annotations

import json
import os

import numpy as np

from ...geometry import rotation_to_quaternion
from . import _text
from .common import (
    atomic_write_bytes,
    atomic_write_text,
    check_array,
    check_image_size,
    check_intrinsics,
    check_len,
    check_names,
    check_points_colors,
    check_poses,
    colors_to_uint8,
    fmt,
)

__all__ = ["write_tum", "write_colmap_text", "write_transforms_json", "opencv_to_nerfstudio_c2w", "points3d_lines"]


def write_tum(path, cam_to_world, timestamps=None) -> None:
    """Write a TUM trajectory: one line `timestamp tx ty tz qx qy qz qw` per frame (camera-to-world, scalar last).

    `timestamps` default to the frame indices 0.0, 1.0, ...; this is the format evo's `read_tum_trajectory_file` reads.
    """
    c2w = check_poses(cam_to_world)
    n = c2w.shape[0]
    if timestamps is None:
        ts = np.arange(n, dtype=np.float64)
    else:
        ts = check_array(timestamps, "timestamps", 1, (), "(T,)").astype(np.float64)
        check_len(ts, n, "timestamps", "(T,)")
        if not np.all(np.isfinite(ts)):
            raise ValueError("timestamps contains non-finite values")
    q = rotation_to_quaternion(c2w[:, :3, :3])
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for i in range(n):
        t = c2w[i, :3, 3]
        vals = [t[0], t[1], t[2], q[i, 1], q[i, 2], q[i, 3], q[i, 0]]
        lines.append(f"{ts[i]:.6f} " + " ".join(fmt(v) for v in vals))
    atomic_write_text(path, "\n".join(lines) + "\n")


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
    points3D.txt lists `points` with `colors` (uint8, or float in [0,1]), error 0 and an empty track, or only its
    header.
    """
    c2w = check_poses(cam_to_world)
    n = c2w.shape[0]
    k = check_intrinsics(intrinsics, n)
    h, w = check_image_size(image_size)
    names = check_names(image_names, n, "image_names")
    if any(any(ch.isspace() for ch in s) for s in names):
        raise ValueError("image_names must not contain whitespace (COLMAP text files are whitespace separated)")
    if len(set(names)) != n:
        raise ValueError("image_names must be unique")
    if (points is None) != (colors is None):
        raise ValueError("points and colors must be given together")
    if points is not None:
        pts = check_array(points, "points", 2, (3,), "(P,3)").astype(np.float32)
        col = check_array(colors, "colors", 2, (3,), "(P,3)")
        check_len(col, pts.shape[0], "colors", "(P,3)")
        col = colors_to_uint8(col) if not np.issubdtype(col.dtype, np.integer) else check_points_colors(pts, col)[1]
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
        cam_lines.append(f"{j + 1} PINHOLE {w} {h} " + " ".join(fmt(v) for v in p))

    rot_w2c = np.transpose(c2w[:, :3, :3], (0, 2, 1))
    t_w2c = -np.einsum("tij,tj->ti", rot_w2c, c2w[:, :3, 3])
    q = rotation_to_quaternion(rot_w2c)
    img_lines = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)",
        f"# Number of images: {n}, mean observations per image: 0",
    ]
    for i in range(n):
        vals = " ".join(fmt(v) for v in (*q[i], *t_w2c[i]))
        img_lines.append(f"{i + 1} {vals} {cam_ids[i]} {names[i]}")
        img_lines.append("")

    pt_header = (
        "# 3D point list with one line of data per point:\n"
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n"
        f"# Number of points: {len(pts)}, mean track length: 0\n"
    )

    if os.path.exists(dir) and not os.path.isdir(dir):
        raise ValueError(f"dir must be a directory, {dir!r} is a file")
    os.makedirs(dir, exist_ok=True)
    atomic_write_text(os.path.join(dir, "cameras.txt"), "\n".join(cam_lines) + "\n")
    atomic_write_text(os.path.join(dir, "images.txt"), "\n".join(img_lines) + "\n")
    atomic_write_bytes(os.path.join(dir, "points3D.txt"), pt_header.encode("ascii") + points3d_lines(pts, col))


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
    c2w = check_poses(cam_to_world)
    n = c2w.shape[0]
    k = check_intrinsics(intrinsics, n)
    h, w = check_image_size(image_size)
    paths = check_names(image_paths, n, "image_paths")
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
    atomic_write_text(path, json.dumps(meta, indent=2) + "\n")


def points3d_lines(points: np.ndarray, colors_u8: np.ndarray) -> bytes:
    """The data lines of a COLMAP points3D.txt, `ID X Y Z R G B 0` with coordinates as f"{x:.9g}" (exact for
    float32) and an empty track; formatted column-wise in numpy (about 10x faster than a loop over points)."""
    n = len(points)
    if n == 0:
        return b""
    pts = np.asarray(points, np.float32).astype(np.float64)
    col = np.asarray(colors_u8, np.uint8)
    parts = [_text.format_int_column(np.arange(1, n + 1)), b" "]
    for i in range(3):
        parts += [_text.format_g9_column(pts[:, i]), b" "]
    for i in range(3):
        parts += [_text.format_int_column(col[:, i]), b" "]
    parts.append(b"0\n")
    return _text.join_columns(parts)
