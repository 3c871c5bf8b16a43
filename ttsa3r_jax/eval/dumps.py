"""Per-sequence prediction files in the layouts the official eval scripts write (``ttsa3r eval ... --dump``).

One folder per setting plays the part of the official ``--output_dir``, so the official metric scripts (and a
file-by-file diff against an official run) read it unchanged:

* pose (``eval/relpose/launch.py``): ``<seq>/pred_traj.txt`` (``timestamp x y z qw qx qy qz``, timestamps
  0.0, 1.0, ..., numbers as Python prints them; note the official writer puts the quaternion w first, unlike
  the TUM standard), ``<seq>/pred_focal.txt`` (one focal per line, ``%.6f``), ``<seq>/pred_intrinsics.txt``
  (one row-major 3x3 per line, ``%.6f``; principal point ``(W//2, H//2)``);
* video depth (``eval/video_depth/launch.py``): ``<seq>/frame_%04d.npy``, the (H, W) float32 depth of each frame
  at the model's resolution;
* single-image depth (``eval/monodepth/launch.py``): ``<seq>/<image name with .png -> depth.npy>``, the
  (H, W) float32 depth; NYU has no sequence folder (the files sit in the setting folder).

The colour-mapped PNG previews, trajectory plots and ``*_eval_metric.txt`` files the official scripts also
write are not reproduced.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np


def setting_slug(label: str) -> str:
    """A folder name for a setting label: 'ttsa3r (tau=1.5) + reset@100' -> 'ttsa3r_tau1.5_reset100'."""
    text = label.replace("tau=", "tau").replace("reset@", "reset").replace(" + ", "_")
    text = re.sub(r"[^A-Za-z0-9._-]+", "_", text)
    text = re.sub(r"_+", "_", text).strip("_")
    return text or "setting"


def tum_lines(c2w) -> str:
    """The official ``save_tum_poses`` text: per pose ``t x y z qw qx qy qz`` with t = 0.0, 1.0, ...

    Translations are the float32 values of the prediction (printed as float64), quaternions come from
    scipy's ``Rotation.from_matrix(...).as_quat()`` reordered w first, as in the official helper.
    """
    from scipy.spatial.transform import Rotation

    c2w = np.asarray(c2w, dtype=np.float32)
    quats = Rotation.from_matrix(c2w[:, :3, :3]).as_quat()  # x y z w, float64
    lines = []
    for i, (pose, q) in enumerate(zip(c2w, quats)):
        values = [float(v) for v in pose[:3, 3]] + [float(q[3]), float(q[0]), float(q[1]), float(q[2])]
        lines.append(f"{float(i)} " + " ".join(map(str, values)))
    return "\n".join(lines) + "\n"


def intrinsics_rows(focal, height: int, width: int) -> np.ndarray:
    """(T, 9) rows of K = [[f, 0, W//2], [0, f, H//2], [0, 0, 1]] in float64 (the official save_intrinsics)."""
    focal = np.asarray(focal, dtype=np.float64).reshape(-1)
    k = np.tile(np.eye(3), (len(focal), 1, 1))
    k[:, 0, 0] = k[:, 1, 1] = focal
    k[:, 0, 2], k[:, 1, 2] = float(width // 2), float(height // 2)
    return k.reshape(-1, 9)


def _savetxt(path: Path, rows) -> None:
    np.savetxt(path, rows, fmt="%.6f")


def write_pose_sequence(folder, c2w, focal, height: int, width: int) -> None:
    """``pred_traj.txt``, ``pred_focal.txt`` and ``pred_intrinsics.txt`` of one sequence into ``folder``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "pred_traj.txt").write_text(tum_lines(c2w), encoding="utf-8")
    _savetxt(folder / "pred_focal.txt", np.asarray(focal, dtype=np.float32).reshape(-1))
    _savetxt(folder / "pred_intrinsics.txt", intrinsics_rows(np.asarray(focal, np.float32), height, width))


def write_video_depth_sequence(folder, depth) -> None:
    """``frame_%04d.npy`` per frame: (H, W) float32 depth (z of the self-view points)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for i, d in enumerate(np.asarray(depth, dtype=np.float32)):
        np.save(folder / f"frame_{i:04d}.npy", d)


def monodepth_name(image_path) -> str:
    """The official single-image file name: the image's name with '.png' replaced by 'depth.npy'
    (np.save adds '.npy' to any other name)."""
    name = Path(image_path).name.replace(".png", "depth.npy")
    return name if name.endswith(".npy") else name + ".npy"


def write_monodepth_frame(folder, image_path, depth) -> Path:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / monodepth_name(image_path)
    np.save(path, np.asarray(depth, dtype=np.float32))
    return path
