"""Multi-view reconstruction (7-Scenes / NRGBD, official ``eval/mv_recon``): the official pre-alignment, centre
crop, ICP, then accuracy, completion and normal consistency per scene, the plain mean over scenes."""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import numpy as np

from ...core.spec import RunSpec
from ...errors import UserError
from ...provenance import load_model_cached
from .. import datasets as DS
from .. import protocols as P
from ..common import EvalResult, Setup, Timer, base_protocol, check_dataset, progress
from ..predict import predict
from ..recon_metrics import RECON_KEYS, has_open3d, mean_over_scenes, official_prealign, recon_metrics, resolve_backend
from ..sequences import check_pose_gt, load_frames, select

DATASETS = ("7scenes", "nrgbd")


@dataclasses.dataclass(frozen=True)
class Config:
    """``protocol``: the cut3r/ttsa3r launch (kf_every 200, NRGBD 500) or ttt3r's (kf_every 2, max_frames 200);
    ``kf_every``, ``crop`` (the 224 centre crop) and ``icp_threshold`` (0.1) override it (recorded deviations);
    the setup's ``max_frames`` is the protocol's max_frames. ``icp_backend``: auto (open3d when importable), open3d
    or numpy."""

    task: ClassVar[str] = "recon"
    setup: Setup
    spec: RunSpec = RunSpec()
    protocol: str = "cut3r"
    kf_every: int | None = None
    crop: int | None = None
    icp_threshold: float | None = None
    icp_backend: str = "auto"

    def __post_init__(self):
        check_dataset(self.task, self.setup.dataset, DATASETS)
        if self.protocol not in ("cut3r", "ttt3r"):
            raise UserError(f"recon protocol must be 'cut3r' or 'ttt3r', got {self.protocol!r}")


def recon_protocol(cfg: Config) -> P.ReconProtocol:
    """The protocol of the dataset and launch, with the config's overrides."""
    if cfg.setup.dataset == "7scenes":
        base = P.SEVEN_SCENES_RECON if cfg.protocol == "cut3r" else P.SEVEN_SCENES_RECON_TTT3R
    else:
        base = P.NRGBD_RECON
        if cfg.protocol == "ttt3r":
            base = dataclasses.replace(base, kf_every=2, max_frames=200)
    changes: dict[str, Any] = {}
    if cfg.kf_every is not None:
        changes["kf_every"] = cfg.kf_every
    if cfg.setup.max_frames is not None:
        changes["max_frames"] = cfg.setup.max_frames
    if cfg.crop is not None:
        changes["crop"] = cfg.crop
    if cfg.icp_threshold is not None:
        changes["icp_threshold"] = cfg.icp_threshold
    return dataclasses.replace(base, **changes)


def load(cfg: Config) -> list:
    """The benchmark's scenes (raises the loaders' FileNotFoundError naming the expected layout)."""
    proto = recon_protocol(cfg)
    loader = DS.load_7scenes if cfg.setup.dataset == "7scenes" else DS.load_nrgbd
    return select(loader(cfg.setup.root, kf_every=proto.kf_every, max_frames=proto.max_frames), cfg.setup)


def input_geometry(width: int, height: int, size: int, square_ok: bool = False):
    """Where `load_images(size)` maps a (width x height) frame: resized (w, h) and crop box (l, t, r, b)."""
    longest = max(width, height)
    long_side = round(size * max(width / height, height / width)) if size == 224 else size
    w, h = (int(round(side * long_side / longest)) for side in (width, height))
    cx, cy = w // 2, h // 2
    if size == 224:
        half_w = half_h = min(cx, cy)
    else:
        half_w, half_h = ((2 * cx) // 16) * 8, ((2 * cy) // 16) * 8
        if not square_ok and w == h:
            half_h = 3 * half_w / 4
    box = tuple(int(round(v)) for v in (cx - half_w, cy - half_h, cx + half_w, cy + half_h))
    return (w, h), box


def gt_points_at_input(depth: np.ndarray, intrinsics: np.ndarray, c2w: np.ndarray, size: int):
    """GT depth resampled (nearest) to the model input geometry, back-projected to GT world.

    Returns (points (H,W,3) float32, valid (H,W) bool); intrinsics follow the same resize (pixel-centre
    convention) and crop as the image.
    """
    import cv2

    h0, w0 = depth.shape
    (w, h), (x0, y0, x1, y1) = input_geometry(w0, h0, size)
    d = cv2.resize(depth.astype(np.float32), (w, h), interpolation=cv2.INTER_NEAREST)[y0:y1, x0:x1]
    k = np.asarray(intrinsics, dtype=np.float64)
    sx, sy = w / w0, h / h0
    fx, fy = k[0, 0] * sx, k[1, 1] * sy
    cx, cy = (k[0, 2] + 0.5) * sx - 0.5 - x0, (k[1, 2] + 0.5) * sy - 0.5 - y0
    v, u = np.mgrid[0 : d.shape[0], 0 : d.shape[1]].astype(np.float64)
    cam = np.stack([(u - cx) / fx * d, (v - cy) / fy * d, d.astype(np.float64)], axis=-1)
    world = cam @ np.asarray(c2w, np.float64)[:3, :3].T + np.asarray(c2w, np.float64)[:3, 3]
    return world.astype(np.float32), d > 0


def scene_gt(seq: DS.EvalSequence, dataset: str, images: np.ndarray, size: int):
    """The scene's GT points at the model input and their valid mask, (T, H, W, 3) and (T, H, W)."""
    depth = DS.read_depth_sequence(dataset, seq.depth_paths)
    check_pose_gt(seq, len(images))
    k = seq.intrinsics if seq.intrinsics.ndim == 2 else None
    gts = [
        gt_points_at_input(depth[i], k if k is not None else seq.intrinsics[i], seq.c2w[i], size)
        for i in range(len(images))
    ]
    gt_pts = np.stack([g[0] for g in gts])
    valid = np.stack([g[1] for g in gts])
    if seq.pose_valid is not None:
        valid &= np.asarray(seq.pose_valid, bool)[:, None, None]
    if gt_pts.shape[1:3] != images.shape[1:3]:
        raise ValueError(f"{seq.name}: GT resampled to {gt_pts.shape[1:3]} but the model input is {images.shape[1:3]}")
    return gt_pts, valid


def run(cfg: Config, model=None) -> EvalResult:
    setup = cfg.setup
    proto = recon_protocol(cfg)
    backend = resolve_backend(cfg.icp_backend)
    seqs = load(cfg)
    model = model if model is not None else load_model_cached(setup.checkpoint)
    timer = Timer()
    per_seq: list[dict] = []
    by_setting: list[list[dict]] = [[] for _ in setup.settings]
    for seq in progress(seqs, setup.progress, desc=f"{setup.dataset} scenes", unit="scene"):
        images = load_frames(seq.image_paths, setup.size, setup.progress, desc=seq.name)
        gt_pts, valid = scene_gt(seq, setup.dataset, images, setup.size)
        preds = predict(model, images, cfg.spec, setup.settings, ["pts3d_in_other_view"], timer, setup.sweep)
        for i, (s, p) in enumerate(zip(setup.settings, preds)):
            try:
                pred, gt = official_prealign(p["pts3d_in_other_view"], gt_pts, valid, seq.c2w[0], crop=proto.crop)
            except ValueError as e:
                raise type(e)(f"{seq.name}: {e}") from None
            m = recon_metrics(pred, gt, icp_threshold=proto.icp_threshold, backend=backend)
            m = {key: m[key] for key in RECON_KEYS}
            by_setting[i].append(m)
            per_seq.append({**s.columns, "sequence": seq.name, "frames": len(images), "points": len(pred), **m})
    rows = [
        {**s.columns, **mean_over_scenes(ms), "num_sequences": len(ms)} for s, ms in zip(setup.settings, by_setting)
    ]
    record = {
        **base_protocol(cfg.task, setup, cfg.spec),
        "protocol": f"{proto.name} ({cfg.protocol} launch settings)",
        "frames": f"range(n)[::{proto.kf_every}]"
        + (f"[:{proto.max_frames}]" if proto.max_frames else "")
        + (" (NRGBD stride min(kf_every, n // 2))" if setup.dataset == "nrgbd" else ""),
        "kf_every": proto.kf_every,
        "max_frames": proto.max_frames,
        "centre_crop": proto.crop,
        "icp_threshold": proto.icp_threshold,
        "prealign": "median-z shift, median-radius scale (prediction to GT), back to world with view 0's GT pose",
        "icp": f"point-to-point, {backend} backend (open3d default criteria: 30 iterations, 1e-6)",
        "normals": f"PCA of 30 nearest neighbours ({backend} backend)",
        "kdtree": "scipy cKDTree",
        "gt_points": "GT depth resampled to the model input (nearest, same resize and centre crop as the image), "
        "intrinsics adjusted, back-projected with the GT camera-to-world",
        "prediction": "pts3d_in_other_view",
        "scene_average": "plain mean",
        "open3d_available": has_open3d(),
        "num_sequences": len(seqs),
        "max_frames_cap": None,  # recon: --max-frames is the protocol's max_frames above
    }
    if proto.crop != 224:
        record["deviation_crop"] = f"centre crop {proto.crop} instead of the official 224"
    return EvalResult(cfg.task, setup.dataset, list(RECON_KEYS), rows, per_seq, record, timer.summary())
