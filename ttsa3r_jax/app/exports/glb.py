"""GLB (binary glTF 2.0) scenes: the point cloud plus one frustum per camera."""

from __future__ import annotations

import json
import struct

import numpy as np

from .common import atomic_write_bytes, check_image_size, check_intrinsics, check_points_colors, check_poses

__all__ = ["write_glb", "frustum_corners_world", "OPENCV_TO_GLTF"]

# Rotation by 180 degrees about x: maps OpenCV axes (x right, y down, z forward) to glTF / OpenGL axes
# (x right, y up, z backward). It is a proper rotation (det +1), so handedness is preserved.
OPENCV_TO_GLTF = np.diag([1.0, -1.0, -1.0]).astype(np.float32)


_GL_FLOAT, _GL_UNSIGNED_BYTE = 5126, 5121
_GL_ARRAY_BUFFER = 34962
_GLB_MAGIC, _GLB_JSON, _GLB_BIN = 0x46546C67, 0x4E4F534A, 0x004E4942


def frustum_corners_world(cam_to_world, intrinsics, image_size, depth: float) -> np.ndarray:
    """(T,4,3) world positions of the image corners (0,0),(W,0),(W,H),(0,H) unprojected to camera depth `depth`."""
    c2w = check_poses(cam_to_world)
    k = check_intrinsics(intrinsics, c2w.shape[0])
    h, w = check_image_size(image_size)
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
    pts, col = check_points_colors(points, colors_u8)
    c2w = check_poses(cam_to_world)
    k = check_intrinsics(intrinsics, c2w.shape[0])
    hw = check_image_size(image_size)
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
        acc = {
            "bufferView": len(buffer_views) - 1,
            "componentType": component,
            "count": int(len(data)),
            "type": acc_type,
        }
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
        meshes.append(
            {"name": "points", "primitives": [{"attributes": {"POSITION": a_pos, "COLOR_0": a_col}, "mode": 0}]}
        )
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
            {
                "name": f"camera_{i:05d}",
                "primitives": [{"attributes": {"POSITION": a_pos, "COLOR_0": a_col}, "mode": 1}],
            }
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
