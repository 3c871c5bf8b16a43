"""Loaders for the evaluation datasets in the layouts the official eval code reads (`data/...`).

Each loader lists the sequences of a root folder and returns `EvalSequence`s: image paths, GT depth
paths and/or GT camera-to-world poses, intrinsics when the dataset has them.  Images and depth files
are sorted by name (the official code sorts `os.listdir`); only image files are kept.  A missing
folder raises FileNotFoundError naming the expected layout.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from ..errors import UserError
from . import protocols as P
from .depth_metrics import SINTEL_TAG, read_bonn_depth, read_kitti_depth, read_sintel_depth
from .pose_metrics import tum_to_c2w

IMAGE_EXTS = (".png", ".jpg", ".jpeg")


@dataclass
class EvalSequence:
    """One evaluation clip: inputs and whatever ground truth the benchmark provides."""

    name: str
    image_paths: list[str]
    depth_paths: list[str] | None = None
    c2w: np.ndarray | None = None  # (T,4,4) float64 camera-to-world
    timestamps: np.ndarray | None = None  # (T,) float64
    intrinsics: np.ndarray | None = None  # (3,3) or (T,3,3)
    pose_valid: np.ndarray | None = None  # (T,) bool (NRGBD marks NaN poses invalid)


def need_dir(path: Path, layout: str) -> Path:
    """``path``, a folder, or FileNotFoundError naming the expected ``layout``."""
    if not path.is_dir():
        raise FileNotFoundError(f"missing {path}; expected layout {layout}")
    return path


def _need_file(path: Path, layout: str) -> Path:
    if not path.is_file():
        raise FileNotFoundError(f"missing {path}; expected layout {layout}")
    return path


def list_files(folder: Path, exts=IMAGE_EXTS) -> list[str]:
    """The files of ``folder`` ending in one of ``exts`` (any case), as sorted paths."""
    return sorted(str(folder / n) for n in os.listdir(folder) if n.lower().endswith(exts))


def subdirs(folder: Path) -> list[str]:
    """The names of ``folder``'s sub-folders, sorted."""
    return sorted(n for n in os.listdir(folder) if (folder / n).is_dir())


# -------------------------------------------------------------------------------- pose file readers
def read_tum_trajectory(path) -> tuple[np.ndarray, np.ndarray]:
    """TUM file 'timestamp tx ty tz qx qy qz qw' ('#' comments) -> (timestamps (T,), c2w (T,4,4))."""
    rows = [ln.split() for ln in Path(path).read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    data = np.array(rows, dtype=np.float64)
    if data.ndim != 2 or data.shape[1] != 8:
        raise UserError(f"{path}: expected 8 columns per TUM trajectory line")
    tum = np.concatenate([data[:, 1:4], data[:, 7:8], data[:, 4:7]], axis=1)  # -> xyz, w, xyz
    return data[:, 0], tum_to_c2w(tum)


def read_flat_poses(path) -> np.ndarray:
    """One row-major 3x4 or 4x4 camera-to-world per line (ScanNet pose_N.txt) -> (T,4,4)."""
    data = np.loadtxt(path, dtype=np.float64, ndmin=2)
    if data.shape[1] not in (12, 16):
        raise UserError(f"{path}: expected 12 or 16 values per line, got {data.shape[1]}")
    out = np.tile(np.eye(4), (len(data), 1, 1))
    out[:, :3, :] = data[:, :12].reshape(-1, 3, 4)
    return out


def read_sintel_cam(path) -> tuple[np.ndarray, np.ndarray]:
    """Sintel .cam: float32 tag, then float64 3x3 intrinsics and 3x4 world-to-camera."""
    with open(path, "rb") as f:
        tag = np.fromfile(f, dtype=np.float32, count=1)
        if tag.size != 1 or tag[0] != np.float32(SINTEL_TAG):
            raise UserError(f"{path}: not a Sintel .cam file")
        k = np.fromfile(f, dtype=np.float64, count=9)
        rt = np.fromfile(f, dtype=np.float64, count=12)
    if k.size != 9 or rt.size != 12:
        raise UserError(f"{path}: truncated Sintel .cam file")
    return k.reshape(3, 3), rt.reshape(3, 4)


# ----------------------------------------------------------------------------- depth file readers
def read_7scenes_depth(path) -> np.ndarray:
    """7-Scenes depth.proj PNG: mm -> m, 65535 and values outside [1e-3, 10] -> 0 (invalid)."""
    d = np.asarray(Image.open(path)).astype(np.float32)
    d[d == 65535] = 0
    d = np.nan_to_num(d, nan=0.0) / 1000.0
    d[(d > 10) | (d < 1e-3)] = 0
    return d


def read_nrgbd_depth(path) -> np.ndarray:
    """Neural-RGBD depth PNG: mm -> m, values outside [1e-3, 10] -> 0 (invalid)."""
    d = np.nan_to_num(np.asarray(Image.open(path)).astype(np.float32), nan=0.0) / 1000.0
    d[(d > 10) | (d < 1e-3)] = 0
    return d


DEPTH_READERS = {
    "sintel": read_sintel_depth,
    "bonn": read_bonn_depth,
    "kitti": read_kitti_depth,
    "7scenes": read_7scenes_depth,
    "nrgbd": read_nrgbd_depth,
}


def read_depth_sequence(dataset: str, paths) -> np.ndarray:
    """Stack the GT depth maps of one sequence with the dataset's official reader."""
    if dataset not in DEPTH_READERS:
        raise UserError(f"no depth reader for {dataset!r}; known: {sorted(DEPTH_READERS)}")
    return np.stack([DEPTH_READERS[dataset](p) for p in paths], axis=0)


# --------------------------------------------------------------------------------------- loaders
SINTEL_LAYOUT = "<root>/training/{final,depth,camdata_left}/<seq>/frame_XXXX.{png,dpt,cam}"


def load_sintel(root, sequences=P.SINTEL_SEQUENCES, with_poses: bool = True) -> list[EvalSequence]:
    """Sintel training/final clips with .dpt depth and (optionally) camdata_left poses."""
    root = Path(root)
    out = []
    for seq in sequences:
        img_dir = need_dir(root / "training" / "final" / seq, SINTEL_LAYOUT)
        depth_dir = need_dir(root / "training" / "depth" / seq, SINTEL_LAYOUT)
        images, depths = list_files(img_dir), list_files(depth_dir, (".dpt",))
        s = EvalSequence(seq, images, depths)
        if with_poses:
            cam_dir = need_dir(root / "training" / "camdata_left" / seq, SINTEL_LAYOUT)
            cams = list_files(cam_dir, (".cam",))
            ks, w2c = zip(*(read_sintel_cam(c) for c in cams)) if cams else ((), ())
            c2w = np.tile(np.eye(4), (len(cams), 1, 1))
            for i, e in enumerate(w2c):
                c2w[i] = np.linalg.inv(np.vstack([e, [0, 0, 0, 1]]))
            s.c2w, s.intrinsics = c2w, np.array(ks)
            s.timestamps = np.array([float(Path(c).stem.split("_")[-1]) for c in cams])
        out.append(s)
    return out


BONN_LAYOUT = "<root>/rgbd_bonn_dataset/rgbd_bonn_<seq>/{rgb_<N>,depth_<N>}/*.png + groundtruth_<N>.txt"


def load_bonn(root, num_frames: int = 110, sequences=P.BONN_SEQUENCES) -> list[EvalSequence]:
    """Bonn clips prepared as rgb_<N>/depth_<N>/groundtruth_<N>.txt (raw frames 30..30+N-1)."""
    root = Path(root)
    out = []
    for seq in sequences:
        base = need_dir(root / "rgbd_bonn_dataset" / f"rgbd_bonn_{seq}", BONN_LAYOUT)
        images = list_files(need_dir(base / f"rgb_{num_frames}", BONN_LAYOUT))
        depths = list_files(need_dir(base / f"depth_{num_frames}", BONN_LAYOUT))
        ts, c2w = read_tum_trajectory(_need_file(base / f"groundtruth_{num_frames}.txt", BONN_LAYOUT))
        out.append(EvalSequence(seq, images, depths, c2w=c2w, timestamps=ts))
    return out


KITTI_LAYOUT = (
    "<root>/depth_selection/val_selection_cropped/{image_gathered,groundtruth_depth_gathered}[_<N>]/<drive>/*.png"
)


def load_kitti(root, num_frames: int = 110) -> list[EvalSequence]:
    """KITTI depth-selection val drives; folders '*_gathered_<N>' (long) or '*_gathered' (N=110)."""
    base = need_dir(Path(root) / "depth_selection" / "val_selection_cropped", KITTI_LAYOUT)
    suffix = f"_{num_frames}"
    if not (base / f"groundtruth_depth_gathered{suffix}").is_dir() and num_frames == 110:
        suffix = ""
    img_root = need_dir(base / f"image_gathered{suffix}", KITTI_LAYOUT)
    gt_root = need_dir(base / f"groundtruth_depth_gathered{suffix}", KITTI_LAYOUT)
    out = []
    for drive in subdirs(gt_root):
        images = list_files(need_dir(img_root / drive, KITTI_LAYOUT))
        out.append(EvalSequence(drive, images, list_files(gt_root / drive)))
    return out


TUM_LAYOUT = "<root>/<seq>/rgb_<N>/*.png + <root>/<seq>/groundtruth_<N>.txt"


def load_tum(root, num_frames: int = 90) -> list[EvalSequence]:
    """TUM-dynamics clips prepared as rgb_<N>/ and groundtruth_<N>.txt (every sequence folder)."""
    root = need_dir(Path(root), TUM_LAYOUT)
    out = []
    for seq in subdirs(root):
        images = list_files(need_dir(root / seq / f"rgb_{num_frames}", TUM_LAYOUT))
        ts, c2w = read_tum_trajectory(_need_file(root / seq / f"groundtruth_{num_frames}.txt", TUM_LAYOUT))
        out.append(EvalSequence(seq, images, c2w=c2w, timestamps=ts))
    return out


SCANNET_LAYOUT = "<root>/<scene>/color_<N>/*.jpg + <root>/<scene>/pose_<N>.txt"


def load_scannet(root, num_frames: int = 90) -> list[EvalSequence]:
    """ScanNet clips prepared as color_<N>/ and pose_<N>.txt (flat camera-to-world rows)."""
    root = need_dir(Path(root), SCANNET_LAYOUT)
    out = []
    for seq in subdirs(root):
        images = list_files(need_dir(root / seq / f"color_{num_frames}", SCANNET_LAYOUT))
        c2w = read_flat_poses(_need_file(root / seq / f"pose_{num_frames}.txt", SCANNET_LAYOUT))
        out.append(EvalSequence(seq, images, c2w=c2w, timestamps=np.arange(len(c2w), dtype=np.float64)))
    return out


SEVEN_SCENES_LAYOUT = (
    "<root>/<scene>/TestSplit.txt + <root>/<scene>/seq-XX/frame-XXXXXX.{color.png,depth.proj.png,pose.txt}"
)


def _intrinsics(fx, fy, cx, cy) -> np.ndarray:
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float32)


def load_7scenes(root, kf_every: int = 200, max_frames: int | None = None, split: str = "test") -> list[EvalSequence]:
    """7-Scenes split sequences, frames range(n)[::kf_every][:max_frames] (scenes sorted by name)."""
    root = need_dir(Path(root), SEVEN_SCENES_LAYOUT)
    split_file = {"train": "TrainSplit.txt", "test": "TestSplit.txt"}.get(split)
    if split_file is None:
        raise UserError(f"split must be 'train' or 'test', got {split!r}")
    k = _intrinsics(*P.SEVEN_SCENES_INTRINSICS)
    out = []
    for scene in subdirs(root):
        lines = _need_file(root / scene / split_file, SEVEN_SCENES_LAYOUT).read_text().splitlines()
        for line in filter(str.strip, lines):
            seq_dir = need_dir(root / scene / f"seq-{''.join(filter(str.isdigit, line)).zfill(2)}", SEVEN_SCENES_LAYOUT)
            n = sum("color" in name for name in os.listdir(seq_dir))
            ids = [f"{i:06d}" for i in range(n)][::kf_every][:max_frames]
            c2w = np.stack([np.loadtxt(seq_dir / f"frame-{i}.pose.txt") for i in ids]) if ids else np.zeros((0, 4, 4))
            out.append(
                EvalSequence(
                    f"{scene}/{seq_dir.name}",
                    [str(seq_dir / f"frame-{i}.color.png") for i in ids],
                    [str(seq_dir / f"frame-{i}.depth.proj.png") for i in ids],
                    c2w=c2w.astype(np.float32).astype(np.float64),
                    intrinsics=k,
                )
            )
    return out


NRGBD_LAYOUT = "<root>/<scene>/{images/img<i>.png,depth/depth<i>.png,poses.txt}"


def read_nrgbd_poses(path) -> tuple[np.ndarray, np.ndarray]:
    """poses.txt as 4-line blocks (OpenGL camera-to-world); NaN blocks -> identity, invalid."""
    lines = Path(path).read_text().splitlines()
    poses, valid = [], []
    for i in range(0, len(lines) - len(lines) % 4, 4):
        block = lines[i : i + 4]
        ok = "nan" not in block[0]
        valid.append(ok)
        poses.append(np.array([[float(v) for v in ln.split()] for ln in block]) if ok else np.eye(4))
    return np.array(poses, dtype=np.float32), np.array(valid, dtype=bool)


def load_nrgbd(root, kf_every: int = 500, max_frames: int | None = None) -> list[EvalSequence]:
    """NRGBD scenes, frames range(n)[::min(kf_every, n // 2)][:max_frames]; poses converted GL -> CV."""
    root = need_dir(Path(root), NRGBD_LAYOUT)
    k = _intrinsics(*P.NRGBD_INTRINSICS)
    out = []
    for scene in subdirs(root):
        img_dir = need_dir(root / scene / "images", NRGBD_LAYOUT)
        n = len(os.listdir(img_dir))
        step = min(kf_every, n // 2)
        if step < 1:
            raise UserError(f"{img_dir}: need at least 2 images, found {n}")
        ids = [str(i) for i in range(n)][::step][:max_frames]
        poses, valid = read_nrgbd_poses(_need_file(root / scene / "poses.txt", NRGBD_LAYOUT))
        sel = [int(i) for i in ids]
        c2w = poses[sel].copy()
        c2w[:, :, 1:3] *= -1.0  # OpenGL -> OpenCV camera axes
        out.append(
            EvalSequence(
                scene,
                [str(img_dir / f"img{i}.png") for i in ids],
                [str(root / scene / "depth" / f"depth{i}.png") for i in ids],
                c2w=c2w.astype(np.float64),
                intrinsics=k,
                pose_valid=valid[sel],
            )
        )
    return out


LOADERS = {
    "sintel": load_sintel,
    "bonn": load_bonn,
    "kitti": load_kitti,
    "tum": load_tum,
    "scannet": load_scannet,
    "7scenes": load_7scenes,
    "nrgbd": load_nrgbd,
}
