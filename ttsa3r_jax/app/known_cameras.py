"""Known cameras for ``ttsa3r run --poses`` / ``ttsa3r query``: trajectories in the formats the run exports (TUM,
COLMAP ``images.txt``, nerfstudio ``transforms.json``) and intrinsics (``fx,fy,cx,cy`` or a file), checked and
brought to the model's frames.

Poses are camera-to-world in OpenCV convention (x right, y down, z forward). Every check raises one
:class:`~ttsa3r_jax.errors.UserError` naming the file (and the line or the JSON field) and what is wrong, before
anything is written:

* every file is read as text by :func:`read_text`: UTF-8 (a byte-order mark is accepted), no NUL or other control
  bytes, at most :data:`MAX_FILE_BYTES`; JSON by :func:`read_json`: nesting, number sizes and the type of every
  field are checked;
* numbers are ASCII decimals and finite (:func:`parse_float`); intrinsics, from whichever source, go through
  :func:`check_intrinsics` (focal lengths > 0, pinhole form) and image sizes through :func:`check_image_size`;
* COLMAP text is read the way COLMAP's own reader reads it: blank and ``#`` lines are skipped between records, an
  image record is two lines (the second, POINTS2D, may be empty and is taken whatever follows), tokens are separated
  by ASCII whitespace;
* COLMAP and nerfstudio name their frames: :func:`match_frames` gives each input frame the pose of its name (TUM has
  no names and is matched by order).
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from ..errors import UserError
from ..geometry import quaternion_to_rotation
from ..images import intrinsics_after_crop
from .user_files import (
    FLOAT_RE,
    INT_RE,
    content_lines,
    json_field,
    json_matrix,
    line_tokens,
    parse_float,
    parse_int,
    read_json,
    read_text,
    type_name,
)

__all__ = [
    "KnownCameras",
    "read_trajectory",
    "parse_intrinsics",
    "check_rigid",
    "check_intrinsics",
    "check_image_size",
    "relative_to_first",
    "match_frames",
    "read_text",
    "read_json",
    "model_intrinsics",
    "check_count",
]

ROTATION_TOLERANCE = 1e-3  # |R^T R - I| and |det R - 1|: poses written with 6+ significant digits pass
QUATERNION_TOLERANCE = 1e-2  # | |q| - 1 |: a quaternion further from unit length is a damaged file, not rounding

# COLMAP camera models and their parameter counts (COLMAP's src/colmap/sensor/models.h); the first group is read
# as a pinhole camera (its distortion ignored), the second refused.
_PINHOLE_MODELS = {
    "SIMPLE_PINHOLE": 3,  # f cx cy
    "PINHOLE": 4,  # fx fy cx cy
    "SIMPLE_RADIAL": 4,  # f cx cy k
    "RADIAL": 5,  # f cx cy k1 k2
    "OPENCV": 8,  # fx fy cx cy k1 k2 p1 p2
    "FULL_OPENCV": 12,  # fx fy cx cy k1 k2 p1 p2 k3 k4 k5 k6
}
_OTHER_MODELS = {
    "OPENCV_FISHEYE": 8,
    "FOV": 5,
    "SIMPLE_RADIAL_FISHEYE": 4,
    "RADIAL_FISHEYE": 5,
    "THIN_PRISM_FISHEYE": 12,
    "RAD_TAN_THIN_PRISM_FISHEYE": 16,
    "SIMPLE_DIVISION": 4,
    "DIVISION": 5,
    "SIMPLE_FISHEYE": 3,
    "FISHEYE": 4,
}
# nerfstudio camera_model values read as a pinhole camera (distortion ignored)
_NERFSTUDIO_PERSPECTIVE = ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE", "PERSPECTIVE")

_EXPORT_NAME = re.compile(r"(?:.*/)?frame_([0-9]{5,9})\.png")  # a ttsa3r run's own frames (run_writer.frame_name)


class KnownCameras:
    """A trajectory file read: ``c2w (N, 4, 4)`` float64; ``intrinsics (N, 3, 3)`` or None and the image size
    ``(h, w)`` they belong to (or None) where the file carries them; ``names`` (COLMAP / nerfstudio) or None."""

    def __init__(self, c2w, intrinsics=None, image_size=None, names=None, path=""):
        self.c2w, self.intrinsics, self.image_size, self.names, self.path = c2w, intrinsics, image_size, names, path

    def __len__(self) -> int:
        return int(self.c2w.shape[0])

    def take(self, index) -> KnownCameras:
        """The cameras ``index`` (a list of positions), in that order."""
        index = np.asarray(index, np.int64)
        return KnownCameras(
            self.c2w[index],
            None if self.intrinsics is None else self.intrinsics[index],
            self.image_size,
            None if self.names is None else [self.names[i] for i in index],
            self.path,
        )


# ---------------------------------------------------------------------------------------------------------------------
# the checks every source of cameras goes through
# ---------------------------------------------------------------------------------------------------------------------


def check_intrinsics(k, where: str) -> np.ndarray:
    """``(N, 3, 3)`` pinhole intrinsics ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]``, finite, with ``fx, fy > 0``: the
    one check of intrinsics from ``--intrinsics``, ``cameras.txt``, ``transforms.json`` and a run's ``cameras.json``."""
    k = np.asarray(k, np.float64)
    if k.ndim != 3 or k.shape[1:] != (3, 3) or not len(k):
        raise UserError(f"{where}: expected (N, 3, 3) intrinsics, got shape {k.shape}")
    bad = np.flatnonzero(~np.isfinite(k).all(axis=(1, 2)))
    if len(bad):
        raise UserError(f"{where}: the intrinsics of camera {int(bad[0])} hold non-finite values")
    bad = np.flatnonzero((k[:, 0, 0] <= 0) | (k[:, 1, 1] <= 0))
    if len(bad):
        i = int(bad[0])
        raise UserError(
            f"{where}: focal lengths must be positive (camera {i}: fx {k[i, 0, 0]:.6g}, fy {k[i, 1, 1]:.6g})"
        )
    if np.abs(k[:, 2] - np.array([0, 0, 1.0])).max() > 1e-9 or np.abs(k[:, 1, 0]).max() > 0:
        raise UserError(f"{where}: not a pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
    return k


def check_image_size(h, w, where: str) -> tuple[int, int]:
    """An image size ``(h, w)`` of positive integers below 10^6."""
    for name, v in (("height", h), ("width", w)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 0 < v < 1_000_000:
            raise UserError(f"{where}: the image {name} must be an integer from 1 to 999999, got {v!r}")
    return int(h), int(w)


def check_rigid(c2w, what: str = "poses") -> np.ndarray:
    """Refuse poses that are not finite rigid transforms (rotation part orthonormal with det +1, last row
    0 0 0 1)."""
    c2w = np.asarray(c2w, np.float64)
    if c2w.ndim != 3 or c2w.shape[1:] != (4, 4):
        raise UserError(f"{what}: expected (N, 4, 4) camera-to-world poses, got shape {c2w.shape}")
    if not len(c2w):
        raise UserError(f"{what}: no poses")
    bad = np.flatnonzero(~np.isfinite(c2w).all(axis=(1, 2)))
    if len(bad):
        raise UserError(f"{what}: pose {int(bad[0])} holds non-finite values")
    rot = c2w[:, :3, :3]
    ortho = np.abs(np.einsum("nji,njk->nik", rot, rot) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(rot)
    bad = np.flatnonzero((ortho > ROTATION_TOLERANCE) | (np.abs(det - 1.0) > ROTATION_TOLERANCE))
    if len(bad):
        i = int(bad[0])
        raise UserError(f"{what}: pose {i} is not a rotation (|R^T R - I| = {ortho[i]:.3g}, det {det[i]:.4g})")
    bad = np.flatnonzero(np.abs(c2w[:, 3] - np.array([0, 0, 0, 1.0])).max(axis=1) > 1e-6)
    if len(bad):
        raise UserError(f"{what}: the last row of every pose must be 0 0 0 1 (pose {int(bad[0])})")
    return c2w


def _pinhole(fx, fy, cx, cy) -> np.ndarray:
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float64)


def _rotations(quat_wxyz: np.ndarray, where) -> np.ndarray:
    """Rotation matrices of quaternions (w, x, y, z), each of unit length within :data:`QUATERNION_TOLERANCE`."""
    norms = np.linalg.norm(quat_wxyz, axis=-1)
    bad = np.flatnonzero(~np.isfinite(norms) | (np.abs(norms - 1.0) > QUATERNION_TOLERANCE))
    if len(bad):
        raise UserError(f"{where[int(bad[0])]}: a quaternion of norm {norms[bad[0]]:.4g}, not a rotation")
    return np.asarray(quaternion_to_rotation(quat_wxyz), np.float64)


def _c2w(rot, trans) -> np.ndarray:
    out = np.tile(np.eye(4), (rot.shape[0], 1, 1))
    out[:, :3, :3] = rot
    out[:, :3, 3] = trans
    return out


# ---------------------------------------------------------------------------------------------------------------------
# the formats
# ---------------------------------------------------------------------------------------------------------------------


def _read_tum(path: Path) -> KnownCameras:
    rows, where = [], []
    for i, line in enumerate(content_lines(read_text(path, "a TUM trajectory")), 1):
        if not line or line.startswith("#"):
            continue
        toks = line_tokens(line.replace(",", " "))
        if len(toks) != 8:
            raise UserError(
                f"{path}:{i}: a TUM line holds 8 numbers (timestamp tx ty tz qx qy qz qw), got {len(toks)} values"
            )
        rows.append([parse_float(t, f"{path}:{i}") for t in toks])
        where.append(f"{path}:{i}")
    if not rows:
        raise UserError(f"{path}: no poses in the TUM trajectory")
    data = np.asarray(rows, np.float64)
    quat = np.concatenate([data[:, 7:8], data[:, 4:7]], axis=1)  # w, x, y, z
    return KnownCameras(_c2w(_rotations(quat, where), data[:, 1:4]), path=str(path))


def _read_colmap_images(path: Path) -> KnownCameras:
    """``images.txt`` as COLMAP reads it (``ReadImagesText``): blank and comment lines are skipped before an image
    line; the line after it is its POINTS2D line whatever it holds (empty for a model without points)."""
    lines = content_lines(read_text(path, "a COLMAP images.txt"))
    entries, ids, names = [], {}, {}
    i = 0
    while i < len(lines):
        line, lineno = lines[i], i + 1
        i += 1
        if not line or line.startswith("#"):
            continue
        at = f"{path}:{lineno}"
        toks = line_tokens(line)
        if len(toks) != 10:
            raise UserError(
                f"{at}: an image line holds IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME (10 values, no spaces in "
                f"NAME), got {len(toks)}: {line[:80]!r}"
            )
        image_id = parse_int(toks[0], f"{at}: IMAGE_ID", 0, 2**32 - 2)
        vals = [parse_float(t, f"{at}: {key}") for t, key in zip(toks[1:8], ("QW", "QX", "QY", "QZ", "TX", "TY", "TZ"))]
        cam_id = parse_int(toks[8], f"{at}: CAMERA_ID", 0, 2**32 - 2)
        name = toks[9]
        if image_id in ids:
            raise UserError(f"{at}: IMAGE_ID {image_id} again (first at line {ids[image_id]})")
        if name in names:
            raise UserError(f"{at}: the image name {name!r} again (first at line {names[name]})")
        ids[image_id], names[name] = lineno, lineno
        if i < len(lines):  # the POINTS2D line: X Y POINT3D_ID triples, or empty
            _check_points2d(lines[i], f"{path}:{i + 1}", image_id)
            i += 1
        entries.append((image_id, vals, cam_id, name, at))
    if not entries:
        raise UserError(f"{path}: no images in the COLMAP model")
    entries.sort(key=lambda e: e[0])
    vals = np.asarray([e[1] for e in entries], np.float64)
    rot_w2c = _rotations(vals[:, :4], [e[4] for e in entries])
    rot = np.transpose(rot_w2c, (0, 2, 1))
    c2w = _c2w(rot, -np.einsum("nij,nj->ni", rot, vals[:, 4:7]))
    intrinsics, size = None, None
    cams_file = path.with_name("cameras.txt")
    if cams_file.is_file():
        cams = _read_colmap_cameras(cams_file)
        for e in entries:
            if e[2] not in cams:
                raise UserError(f"{e[4]}: CAMERA_ID {e[2]} is not in {cams_file}")
            if isinstance(cams[e[2]], str):
                raise UserError(cams[e[2]])
        sizes = {cams[e[2]][1] for e in entries}
        if len(sizes) == 1:
            intrinsics = np.stack([cams[e[2]][0] for e in entries])
            size = sizes.pop()
    return KnownCameras(c2w, intrinsics, size, [e[3] for e in entries], str(path))


def _check_points2d(line: str, at: str, image_id: int) -> None:
    if not line or line.startswith("#"):
        return
    toks = line_tokens(line)
    numbers = all(FLOAT_RE.fullmatch(t) for t in toks) and all(INT_RE.fullmatch(t) for t in toks[2::3])
    ok = len(toks) % 3 == 0 and numbers
    if not ok:
        raise UserError(
            f"{at}: the POINTS2D line of image {image_id} holds X Y POINT3D_ID triples (COLMAP's images.txt has two "
            f"lines per image, the second may be empty), got {line[:80]!r}"
        )


def _read_colmap_cameras(path: Path) -> dict:
    """``cameras.txt``: ``{camera_id: (K (3, 3), (h, w))}``, or the error message for a camera whose model is not
    read (raised only where an image uses it)."""
    cams = {}
    for lineno, line in enumerate(content_lines(read_text(path, "a COLMAP cameras.txt")), 1):
        if not line or line.startswith("#"):
            continue
        at = f"{path}:{lineno}"
        toks = line_tokens(line)
        if len(toks) < 4:
            raise UserError(f"{at}: a camera line holds CAMERA_ID MODEL WIDTH HEIGHT PARAMS[], got {line[:80]!r}")
        cam_id = parse_int(toks[0], f"{at}: CAMERA_ID", 0, 2**32 - 2)
        model = toks[1]
        h, w = check_image_size(
            parse_int(toks[3], f"{at}: HEIGHT", 1, 999_999), parse_int(toks[2], f"{at}: WIDTH", 1, 999_999), at
        )
        count = _PINHOLE_MODELS.get(model, _OTHER_MODELS.get(model))
        if count is None:
            raise UserError(f"{at}: {model[:40]!r} is not a COLMAP camera model")
        if len(toks) - 4 != count:
            raise UserError(f"{at}: a {model} camera has {count} parameters, got {len(toks) - 4}")
        p = [parse_float(t, f"{at}: parameter {j + 1}") for j, t in enumerate(toks[4:])]
        if cam_id in cams:
            raise UserError(f"{at}: CAMERA_ID {cam_id} again")
        if model not in _PINHOLE_MODELS:
            cams[cam_id] = (
                f"{at}: the {model} camera model is not supported (PINHOLE, SIMPLE_PINHOLE, SIMPLE_RADIAL, RADIAL, "
                "OPENCV, FULL_OPENCV; their distortion is ignored)"
            )
            continue
        fx, fy, cx, cy = (p[0], p[0], p[1], p[2]) if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL") else p[:4]
        cams[cam_id] = (check_intrinsics(_pinhole(fx, fy, cx, cy)[None], at)[0], (h, w))
    return cams


def _read_transforms(path: Path) -> KnownCameras:
    """nerfstudio's ``transforms.json``: ``frames[i].transform_matrix`` (OpenGL camera axes), the intrinsics
    ``fl_x fl_y cx cy`` and ``w h`` per frame or at the top level (a frame's own value first)."""
    top = f"{path}:"
    meta = read_json(path, "a nerfstudio transforms.json")
    if not isinstance(meta, dict):
        raise UserError(f"{top} expected an object with 'frames', got {type_name(meta)}")
    frames = json_field(meta, "frames", top, list)
    if not frames:
        raise UserError(f"{top} 'frames' is empty")
    model = json_field(meta, "camera_model", top, str, required=False)
    if model is not None and model not in _NERFSTUDIO_PERSPECTIVE:
        raise UserError(f"{top} camera_model {model[:40]!r} is not supported (OPENCV, PINHOLE; distortion is ignored)")
    keys = ("fl_x", "fl_y", "cx", "cy")
    top_k = {k: json_field(meta, k, top, float, required=False) for k in keys}
    top_k.update({k: json_field(meta, k, top, int, required=False) for k in ("w", "h")})
    gl, ks, sizes, names = [], [], [], []
    for i, frame in enumerate(frames):
        where = f"{path}: frames[{i}]"
        if not isinstance(frame, dict):
            raise UserError(f"{where}: expected an object, got {type_name(frame)}")
        gl.append(json_matrix(json_field(frame, "transform_matrix", where, list), f"{where}.transform_matrix", 4, 4))
        own = {k: json_field(frame, k, where, float, required=False) for k in keys}
        own.update({k: json_field(frame, k, where, int, required=False) for k in ("w", "h")})
        vals = {k: own[k] if own[k] is not None else top_k[k] for k in keys + ("w", "h")}
        given = [k for k in keys if vals[k] is not None]
        if given and len(given) != 4:
            missing = next(k for k in keys if vals[k] is None)
            raise UserError(f"{where}: intrinsics {', '.join(given)} without {missing} (in the frame or at the top)")
        ks.append(None if not given else _pinhole(*(vals[k] for k in keys)))
        if (vals["w"] is None) != (vals["h"] is None):
            raise UserError(f"{where}: 'w' and 'h' go together")
        sizes.append(None if vals["w"] is None else check_image_size(vals["h"], vals["w"], where))
        names.append(json_field(frame, "file_path", where, str, required=False))
    if any(k is None for k in ks) and not all(k is None for k in ks):
        i = next(i for i, k in enumerate(ks) if k is None)
        raise UserError(f"{path}: frames[{i}] has no intrinsics, other frames have")
    intrinsics, size = None, None
    if ks[0] is not None:
        intrinsics = check_intrinsics(np.stack(ks), f"{path}: intrinsics")
        if len(set(sizes)) == 1:
            size = sizes[0]
        else:
            intrinsics = None  # frames of several sizes: their intrinsics are not used (as for COLMAP)
    if any(n is None for n in names) and not all(n is None for n in names):
        i = next(i for i, n in enumerate(names) if n is None)
        raise UserError(f"{path}: frames[{i}] has no file_path, other frames have")
    if names[0] is not None:
        seen = {}
        for i, n in enumerate(names):
            if n in seen:
                raise UserError(f"{path}: frames[{i}].file_path {n[:80]!r} again (first frames[{seen[n]}])")
            seen[n] = i
    c2w = np.stack(gl)
    c2w[:, :3, 1:3] *= -1.0  # OpenGL -> OpenCV camera axes
    return KnownCameras(c2w, intrinsics, size, None if names[0] is None else names, str(path))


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


# ---------------------------------------------------------------------------------------------------------------------
# matching to the input's frames
# ---------------------------------------------------------------------------------------------------------------------


def _parts(name: str) -> tuple[str, ...]:
    return tuple(p for p in name.replace("\\", "/").split("/") if p not in ("", "."))


def match_frames(cams: KnownCameras, frame_files, input_path, what: str) -> KnownCameras:
    """The cameras of ``cams`` in the order of the input's frames ``frame_files`` (their paths; None for a video).

    A trajectory without names (TUM) is kept in its order (its count is checked where the frames are counted). A
    named one (COLMAP ``NAME``, nerfstudio ``file_path``) gives each input frame the pose whose name ends its path
    (``img_003.jpg`` or ``images/img_003.jpg`` for ``/data/images/img_003.jpg``), else the one pose of its file
    name (``images/img_003.jpg`` for ``/tmp/copy/img_003.jpg``); poses of other images are left out.
    A ttsa3r run's own export, whose names are its frames ``frame_XXXXX.png``, gives processed frame XXXXX its pose
    when the input's own names match none. Any input frame without a pose is one :class:`UserError`.
    """
    if cams.names is None:
        return cams
    names = cams.names
    order: list[int | None] = []
    if frame_files is not None:
        by_base: dict[str, list[tuple[tuple[str, ...], int]]] = {}
        for j, n in enumerate(names):
            parts = _parts(n)
            if parts:
                by_base.setdefault(parts[-1], []).append((parts, j))
        for f in frame_files:
            fparts = _parts(os.path.abspath(f))
            same_base = by_base.get(fparts[-1], [])
            hits = [j for parts, j in same_base if fparts[-len(parts) :] == parts]
            if not hits:  # folders named otherwise (images copied elsewhere): the file name alone
                hits = [j for _, j in same_base]
            if len(hits) > 1:
                raise UserError(
                    f"{what}: the input frame {f} matches several poses ({', '.join(repr(names[j]) for j in hits)})"
                )
            order.append(hits[0] if hits else None)
        taken = [j for j in order if j is not None]
        if len(set(taken)) != len(taken):
            j = next(j for j in taken if taken.count(j) > 1)
            raise UserError(f"{what}: the pose {names[j]!r} matches several input frames (give unique names)")
    n_frames = len(frame_files) if frame_files is not None else None
    if not any(j is not None for j in order):  # no input name: a ttsa3r run's own frames?
        index = [_EXPORT_NAME.fullmatch(n.replace("\\", "/")) for n in names]
        if all(index):
            by_index = {int(m.group(1)): j for j, m in enumerate(index)}
            count = n_frames if n_frames is not None else len(names)
            order = [by_index.get(i) for i in range(count)]
            if None in order:
                raise UserError(
                    f"{what}: names a ttsa3r run's frames, but not frame_{order.index(None):05d}.png "
                    f"(one pose per processed frame)"
                )
            return cams.take(order)
        if frame_files is None:
            raise UserError(
                f"{what} names its frames ({names[0]!r}, ...) but the input {input_path} is a video, whose frames "
                "have no file names: extract the frames into a folder, or give a TUM trajectory (matched by order)"
            )
    if None in order:
        k = order.index(None)
        matched = sum(j is not None for j in order)
        raise UserError(
            f"{what}: no pose for the input frame {frame_files[k]} ({matched} of {len(order)} input frames are "
            f"named in it, e.g. {names[0]!r}); poses are matched to the input frames by file name"
        )
    return cams.take(order)


# ---------------------------------------------------------------------------------------------------------------------
# intrinsics and the model's frames
# ---------------------------------------------------------------------------------------------------------------------


def relative_to_first(c2w, first: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Poses re-expressed relative to pose ``first`` (``inv(c2w[first]) @ c2w``, that one becomes the identity, as
    the first in CUT3R's training data), and the transform applied (``inv(c2w[first])``: world of the run <- input
    world)."""
    c2w = np.asarray(c2w, np.float64)
    to_run = np.linalg.inv(c2w[first])
    return to_run @ c2w, to_run


def parse_intrinsics(text: str, n: int | None = None) -> np.ndarray:
    """``fx,fy,cx,cy`` or a file (4 numbers, a 3x3 matrix, or one line of 4 or 9 numbers per frame) -> ``(N, 3, 3)``
    float64 (N = 1 for one camera shared by every frame); ``n``: the number of frames (a per-frame file must match).
    """
    if os.path.isfile(text):
        rows = []
        for i, ln in enumerate(content_lines(read_text(text, "an intrinsics file")), 1):
            if ln and not ln.startswith("#"):
                rows.append([parse_float(t, f"{text}:{i}") for t in line_tokens(ln.replace(",", " "))])
        flat = [v for r in rows for v in r]
        if len(flat) == 4 or (len(flat) == 9 and len(rows) in (1, 3)):
            rows = [flat]
        elif not rows or len({len(r) for r in rows}) != 1 or len(rows[0]) not in (4, 9):
            raise UserError(
                f"{text}: intrinsics are 4 numbers (fx fy cx cy), a 3x3 matrix, or one line of 4 or 9 numbers per frame"
            )
        where = text
    else:
        parts = text.split(",")
        if len(parts) != 4:
            if len(parts) == 1 and not FLOAT_RE.fullmatch(text.strip()):
                raise UserError(f"--intrinsics must be fx,fy,cx,cy or a file, got {text[:80]!r} (no such file)")
            raise UserError(f"--intrinsics must be four numbers fx,fy,cx,cy, got {len(parts)}")
        rows = [[parse_float(p.strip(), "--intrinsics fx,fy,cx,cy") for p in parts]]
        where = "--intrinsics"
    k = np.asarray([_pinhole(*r) if len(r) == 4 else np.reshape(r, (3, 3)) for r in rows], np.float64)
    check_intrinsics(k, where)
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
