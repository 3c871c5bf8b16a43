"""Known cameras for ``ttsa3r run --poses`` / ``ttsa3r query``: trajectories in the formats the run exports (TUM,
COLMAP ``images.txt``, nerfstudio ``transforms.json``) and intrinsics (``fx,fy,cx,cy`` or a file), checked and
brought to the model's frames.

Poses are camera-to-world in OpenCV convention (x right, y down, z forward). Every check raises one
:class:`~ttsa3r_jax.errors.UserError` naming the file and what is wrong, before anything is written.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from ..errors import UserError
from ..geometry import quaternion_to_rotation
from ..images import intrinsics_after_crop

__all__ = ["KnownCameras", "read_trajectory", "parse_intrinsics", "check_rigid", "relative_to_first"]

ROTATION_TOLERANCE = 1e-3  # |R^T R - I| and |det R - 1|: poses written with 6+ significant digits pass


class KnownCameras:
    """A trajectory file read: ``c2w (N, 4, 4)`` float64; ``intrinsics (N, 3, 3)`` or None and the image size
    ``(h, w)`` they belong to (or None) where the file carries them; ``names`` (COLMAP / nerfstudio) or None."""

    def __init__(self, c2w, intrinsics=None, image_size=None, names=None, path=""):
        self.c2w, self.intrinsics, self.image_size, self.names, self.path = c2w, intrinsics, image_size, names, path

    def __len__(self) -> int:
        return int(self.c2w.shape[0])


def _numbers(line: str, path, lineno: int) -> list[float]:
    try:
        return [float(v) for v in line.replace(",", " ").split()]
    except ValueError:
        raise UserError(f"{path}:{lineno}: not a line of numbers: {line.strip()[:80]!r}") from None


def _read_tum(path: Path) -> KnownCameras:
    rows = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        vals = _numbers(line, path, i)
        if len(vals) != 8:
            raise UserError(f"{path}:{i}: a TUM line holds 8 numbers (timestamp tx ty tz qx qy qz qw), got {len(vals)}")
        rows.append(vals)
    if not rows:
        raise UserError(f"{path}: no poses in the TUM trajectory")
    data = np.asarray(rows, np.float64)
    quat = np.concatenate([data[:, 7:8], data[:, 4:7]], axis=1)  # w, x, y, z
    return KnownCameras(
        _c2w(np.asarray(quaternion_to_rotation(quat), np.float64), data[:, 1:4], path, quat), path=str(path)
    )


def _c2w(rot, trans, path, quat=None) -> np.ndarray:
    if quat is not None:
        norms = np.linalg.norm(quat, axis=-1)
        bad = np.flatnonzero(~np.isfinite(norms) | (np.abs(norms - 1.0) > 1e-2))
        if len(bad):
            raise UserError(f"{path}: pose {int(bad[0])} has a quaternion of norm {norms[bad[0]]:.4g}, not a rotation")
    out = np.tile(np.eye(4), (rot.shape[0], 1, 1))
    out[:, :3, :3] = rot
    out[:, :3, 3] = trans
    return out


def _read_colmap_images(path: Path) -> KnownCameras:
    lines = [ln for ln in path.read_text().splitlines() if not ln.lstrip().startswith("#")]
    entries = []
    for i in range(0, len(lines), 2):
        head = lines[i].split()
        if not head:
            continue
        if len(head) < 10:
            raise UserError(
                f"{path}: an image line holds IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, got "
                f"{lines[i].strip()[:80]!r}"
            )
        try:
            entries.append((int(head[0]), [float(v) for v in head[1:8]], int(head[8]), " ".join(head[9:])))
        except ValueError:
            raise UserError(f"{path}: cannot read the image line {lines[i].strip()[:80]!r}") from None
    if not entries:
        raise UserError(f"{path}: no images in the COLMAP model")
    entries.sort(key=lambda e: e[0])
    vals = np.asarray([e[1] for e in entries], np.float64)
    quat, t = vals[:, :4], vals[:, 4:7]
    rot_w2c = np.asarray(quaternion_to_rotation(quat), np.float64)
    rot = np.transpose(rot_w2c, (0, 2, 1))
    c2w = _c2w(rot, -np.einsum("nij,nj->ni", rot, t), path, quat)
    intrinsics, size = None, None
    cams_file = path.with_name("cameras.txt")
    if cams_file.is_file():
        cams = _read_colmap_cameras(cams_file)
        missing = sorted({e[2] for e in entries} - set(cams))
        if missing:
            raise UserError(f"{cams_file}: no camera {missing[0]} (named in {path.name})")
        sizes = {cams[e[2]][1] for e in entries}
        if len(sizes) == 1:
            intrinsics = np.stack([cams[e[2]][0] for e in entries])
            size = sizes.pop()
    return KnownCameras(c2w, intrinsics, size, [e[3] for e in entries], str(path))


def _read_colmap_cameras(path: Path) -> dict:
    cams = {}
    for ln in path.read_text().splitlines():
        parts = ln.split()
        if not parts or ln.lstrip().startswith("#"):
            continue
        try:
            cam_id, model, w, h = int(parts[0]), parts[1], int(parts[2]), int(parts[3])
            p = [float(v) for v in parts[4:]]
        except (ValueError, IndexError):
            raise UserError(f"{path}: cannot read the camera line {ln.strip()[:80]!r}") from None
        if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL") and len(p) >= 3:
            fx = fy = p[0]
            cx, cy = p[1], p[2]
        elif model in ("PINHOLE", "OPENCV", "FULL_OPENCV") and len(p) >= 4:
            fx, fy, cx, cy = p[:4]
        else:
            raise UserError(
                f"{path}: camera model {model} is not supported (PINHOLE, SIMPLE_PINHOLE, OPENCV; "
                "distortion is ignored)"
            )
        cams[cam_id] = (np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float64), (h, w))
    return cams


def _read_transforms(path: Path) -> KnownCameras:
    try:
        meta = json.loads(path.read_text())
        frames = meta["frames"]
        gl = np.asarray([f["transform_matrix"] for f in frames], np.float64)
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
        raise UserError(f"{path}: not a nerfstudio transforms.json ({err})") from None
    if gl.ndim != 3 or gl.shape[1:] != (4, 4) or not len(gl):
        raise UserError(f"{path}: every frame needs a 4x4 transform_matrix")
    c2w = gl.copy()
    c2w[:, :3, 1:3] *= -1.0  # OpenGL -> OpenCV camera axes
    intrinsics, size = None, None
    keys = ("fl_x", "fl_y", "cx", "cy")
    try:
        if all(k in meta for k in keys) or all(all(k in f for k in keys) for f in frames):
            ks = []
            for f in frames:
                fx, fy, cx, cy = (float(f.get(k, meta.get(k))) for k in keys)
                ks.append([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
            intrinsics = np.asarray(ks, np.float64)
            if "w" in meta and "h" in meta:
                size = (int(meta["h"]), int(meta["w"]))
    except (TypeError, ValueError) as err:
        raise UserError(f"{path}: cannot read the intrinsics ({err})") from None
    return KnownCameras(c2w, intrinsics, size, [str(f.get("file_path", "")) for f in frames], str(path))


def read_trajectory(path) -> KnownCameras:
    """A TUM trajectory (``.txt`` / ``.tum`` lines ``t tx ty tz qx qy qz qw``), a COLMAP ``images.txt`` (with its
    ``cameras.txt`` beside it, if any) or a nerfstudio ``transforms.json``; the poses checked (:func:`check_rigid`)."""
    p = Path(path)
    if not p.is_file():
        raise UserError(f"no trajectory file at {p}")
    if p.suffix.lower() == ".json":
        cams = _read_transforms(p)
    elif p.name == "images.txt":
        cams = _read_colmap_images(p)
    else:
        cams = _read_tum(p)
    check_rigid(cams.c2w, str(p))
    return cams


def check_rigid(c2w, what: str = "poses") -> np.ndarray:
    """Refuse poses that are not finite rigid transforms (rotation part orthonormal with det +1, last row
    0 0 0 1)."""
    c2w = np.asarray(c2w, np.float64)
    if c2w.ndim != 3 or c2w.shape[1:] != (4, 4):
        raise UserError(f"{what}: expected (N, 4, 4) camera-to-world poses, got shape {c2w.shape}")
    if not np.isfinite(c2w).all():
        raise UserError(f"{what}: poses hold non-finite values")
    rot = c2w[:, :3, :3]
    ortho = np.abs(np.einsum("nji,njk->nik", rot, rot) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(rot)
    bad = np.flatnonzero((ortho > ROTATION_TOLERANCE) | (np.abs(det - 1.0) > ROTATION_TOLERANCE))
    if len(bad):
        i = int(bad[0])
        raise UserError(f"{what}: pose {i} is not a rotation (|R^T R - I| = {ortho[i]:.3g}, det {det[i]:.4g})")
    if np.abs(c2w[:, 3] - np.array([0, 0, 0, 1.0])).max() > 1e-6:
        raise UserError(f"{what}: the last row of every pose must be 0 0 0 1")
    return c2w


def relative_to_first(c2w) -> tuple[np.ndarray, np.ndarray]:
    """Poses re-expressed relative to the first (``inv(c2w[0]) @ c2w``, the first becomes the identity, as in
    CUT3R's training data), and the transform applied (``inv(c2w[0])``: world of the run <- input world)."""
    c2w = np.asarray(c2w, np.float64)
    to_run = np.linalg.inv(c2w[0])
    return to_run @ c2w, to_run


def parse_intrinsics(text: str, n: int | None = None) -> np.ndarray:
    """``fx,fy,cx,cy`` or a file (4 numbers, a 3x3 matrix, or one line of 4 or 9 numbers per frame) -> ``(N, 3, 3)``
    float64 (N = 1 for one camera shared by every frame); ``n``: the number of frames (a per-frame file must match).
    """
    if os.path.isfile(text):
        rows = [
            _numbers(ln, text, i)
            for i, ln in enumerate(Path(text).read_text().splitlines(), 1)
            if ln.strip() and not ln.lstrip().startswith("#")
        ]
        flat = [v for r in rows for v in r]
        if len(flat) == 4 or (len(flat) == 9 and len(rows) in (1, 3)):
            rows = [flat]
        elif not rows or len({len(r) for r in rows}) != 1 or len(rows[0]) not in (4, 9):
            raise UserError(
                f"{text}: intrinsics are 4 numbers (fx fy cx cy), a 3x3 matrix, or one line of 4 or 9 numbers per frame"
            )
        where = text
    else:
        try:
            rows = [[float(v) for v in text.split(",")]]
        except ValueError:
            raise UserError(f"--intrinsics must be fx,fy,cx,cy or a file, got {text!r}") from None
        if len(rows[0]) != 4:
            raise UserError(f"--intrinsics must be four numbers fx,fy,cx,cy, got {len(rows[0])}")
        where = "--intrinsics"
    ks = []
    for r in rows:
        if len(r) == 4:
            fx, fy, cx, cy = r
            ks.append([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
        else:
            ks.append(np.reshape(r, (3, 3)))
    k = np.asarray(ks, np.float64)
    if not np.isfinite(k).all():
        raise UserError(f"{where}: intrinsics hold non-finite values")
    if (k[:, 0, 0] <= 0).any() or (k[:, 1, 1] <= 0).any():
        raise UserError(f"{where}: focal lengths must be positive")
    if np.abs(k[:, 2] - np.array([0, 0, 1.0])).max() > 1e-9 or np.abs(k[:, 1, 0]).max() > 0:
        raise UserError(f"{where}: not a pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
    if n is not None and len(k) not in (1, n):
        raise UserError(f"{where}: {len(k)} intrinsics for {n} frames (give one, or one per frame)")
    return k


def model_intrinsics(
    k: np.ndarray,
    source_size: tuple[int, int],
    given_size: tuple[int, int] | None,
    frame_size: tuple[int, int],
    size: int,
    square_ok: bool,
    what: str,
) -> np.ndarray:
    """Intrinsics ``k (N, 3, 3)`` of images of ``given_size (h, w)`` (None: the source frames' ``source_size``)
    at the model's frames of ``frame_size (h, w)``: through the loader's resize and crop when they belong to the
    source frames; as they are when they already belong to the model's frames."""
    given = tuple(given_size) if given_size is not None else tuple(source_size)
    if given == tuple(frame_size) and given != tuple(source_size):
        return k
    if given != tuple(source_size):
        raise UserError(
            f"{what}: its intrinsics are for {given[1]}x{given[0]} images, the input frames are "
            f"{source_size[1]}x{source_size[0]} and the model's {frame_size[1]}x{frame_size[0]}"
        )
    h0, w0 = source_size
    return intrinsics_after_crop(k, w0, h0, size, square_ok)


def check_count(n_poses: int, n: int, what: str) -> None:
    """One pose per processed frame."""
    if n_poses != n:
        raise UserError(f"{what}: {n_poses} poses for {n} frames (one pose per processed frame)")
