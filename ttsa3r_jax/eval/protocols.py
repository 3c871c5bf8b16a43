"""Official evaluation protocols as data: sequence lists, frame ranges, strides and metric settings.

Read from the official `eval/*/metadata.py`, `eval/*/eval_depth.py`, `eval/mv_recon/{launch,data}.py`,
the `run*.sh` scripts and TTT3R's `datasets_preprocess/long_prepare_*.py`.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..errors import UserError

SINTEL_SEQUENCES = (
    "alley_2",
    "ambush_4",
    "ambush_5",
    "ambush_6",
    "cave_2",
    "cave_4",
    "market_2",
    "market_5",
    "market_6",
    "shaman_3",
    "sleeping_1",
    "sleeping_2",
    "temple_2",
    "temple_3",
)
BONN_SEQUENCES = ("balloon2", "crowd2", "crowd3", "person_tracking2", "synchronous")

# Long-sequence lengths built by TTT3R's long_prepare_*.py (the metadata accepts a few more: 110 for
# Bonn/KITTI, 250/350/... for ScanNet).
BONN_LONG_LENGTHS = (50, 100, 150, 200, 250, 300, 350, 400, 450, 500)
KITTI_LONG_LENGTHS = (50, 100, 150, 200, 250, 300, 350, 400, 450, 500)
TUM_LONG_LENGTHS = (50, 100, 150, 200, 300, 400, 500, 600, 700, 800, 900, 1000)
SCANNET_LONG_LENGTHS = (50, 90, 100, 150, 200, 300, 400, 500, 600, 700, 800, 900, 1000)

# Reset baseline of the long-sequence experiments (TTT3R README: --reset_interval 100).
RESET_EVERY = 100


@dataclass(frozen=True)
class FrameSelection:
    """Which raw frames of a sequence form the evaluated clip: raw[start::stride][:num_frames]."""

    start: int = 0
    stride: int = 1
    num_frames: int | None = None
    # ScanNet long preparation keeps only whole strides: raw[:min(L, n // s) * s:s].
    whole_strides: bool = False

    def indices(self, n_raw: int) -> list[int]:
        if self.stride < 1 or self.start < 0:
            raise ValueError(f"bad frame selection start={self.start} stride={self.stride}")
        idx = list(range(n_raw))[self.start :: self.stride]
        num = self.num_frames
        if num is not None and self.whole_strides:
            num = min(num, max(n_raw - self.start, 0) // self.stride)
        return idx if num is None else idx[:num]

    def apply(self, items):
        """Slice a list (paths, pose rows) the way the official preparation scripts do."""
        return [items[i] for i in self.indices(len(items))]


@dataclass(frozen=True)
class DepthProtocol:
    """Video-depth evaluation settings of one benchmark (eval/video_depth/eval_depth.py)."""

    name: str
    max_depth: float | None  # valid GT: 0 < gt < max_depth
    clip_pred: float | None  # aligned prediction clipped from above
    frames: FrameSelection
    sequences: tuple[str, ...] | None  # None: every sequence folder, sorted


@dataclass(frozen=True)
class PoseProtocol:
    """Camera-pose evaluation settings of one benchmark (eval/relpose)."""

    name: str
    frames: FrameSelection
    sequences: tuple[str, ...] | None
    traj_format: str  # "sintel" (.cam folder), "tum" (timestamp xyz qxyzw), "replica" (flat 4x4 rows)


@dataclass(frozen=True)
class ReconProtocol:
    """Multi-view reconstruction settings (eval/mv_recon): kf_every stride, max_frames cap."""

    name: str
    kf_every: int
    max_frames: int | None
    icp_threshold: float = 0.1
    crop: int = 224


# Sintel: all frames of the 14 sequences (training/final), GT valid < 70 m, prediction clipped at 70.
SINTEL_DEPTH = DepthProtocol("sintel", 70.0, 70.0, FrameSelection(), SINTEL_SEQUENCES)
# Bonn: raw frames 30..139 (rgb_110 / depth_110 folders), GT valid < 70 m.
BONN_DEPTH = DepthProtocol("bonn", 70.0, None, FrameSelection(start=30, num_frames=110), BONN_SEQUENCES)
# KITTI depth-selection val: first 110 GT frames of each drive (image_02), no depth cap.
KITTI_DEPTH = DepthProtocol("kitti", None, None, FrameSelection(num_frames=110), None)

SINTEL_POSE = PoseProtocol("sintel", FrameSelection(), SINTEL_SEQUENCES, "sintel")
# TUM-dynamics: RGB/GT associated (max dt 0.02 s), then [::3][:90] (rgb_90, groundtruth_90.txt).
TUM_POSE = PoseProtocol("tum", FrameSelection(stride=3, num_frames=90), None, "tum")
# ScanNet test scans: [:270:3] = 90 frames (color_90, pose_90.txt).
SCANNET_POSE = PoseProtocol("scannet", FrameSelection(stride=3, num_frames=90), None, "replica")

# 7-Scenes test split. CUT3R/TTSA3R launch.py: kf_every=200 (NRGBD 500); TTT3R: kf_every=2 with
# --max_frames (run.sh: 200).
SEVEN_SCENES_RECON = ReconProtocol("7scenes", kf_every=200, max_frames=None)
SEVEN_SCENES_RECON_TTT3R = ReconProtocol("7scenes", kf_every=2, max_frames=200)
NRGBD_RECON = ReconProtocol("nrgbd", kf_every=500, max_frames=None)  # stride min(kf_every, n // 2)

SEVEN_SCENES_INTRINSICS = (525.0, 525.0, 320.0, 240.0)  # fx, fy, cx, cy (SimpleRecon values)
NRGBD_INTRINSICS = (554.2562584220408, 554.2562584220408, 320.0, 240.0)


def long_depth_protocol(name: str, length: int) -> DepthProtocol:
    """Long-sequence video depth (TTT3R): Bonn frames [30:30+L], KITTI first L frames, stride 1."""
    if name == "bonn":
        return DepthProtocol(
            f"bonn_s1_{length}", 70.0, None, FrameSelection(start=30, num_frames=length), BONN_SEQUENCES
        )
    if name == "kitti":
        return DepthProtocol(f"kitti_s1_{length}", None, None, FrameSelection(num_frames=length), None)
    raise UserError(f"no long depth protocol for {name!r}; expected 'bonn' or 'kitti'")


def long_pose_protocol(name: str, length: int) -> PoseProtocol:
    """Long-sequence pose (TTT3R): TUM stride 1, ScanNet stride 3, first `length` frames."""
    if name == "tum":
        return PoseProtocol(f"tum_s1_{length}", FrameSelection(num_frames=length), None, "tum")
    if name == "scannet":
        frames = FrameSelection(stride=3, num_frames=length, whole_strides=True)
        return PoseProtocol(f"scannet_s3_{length}", frames, None, "replica")
    raise UserError(f"no long pose protocol for {name!r}; expected 'tum' or 'scannet'")


DEPTH_PROTOCOLS = {p.name: p for p in (SINTEL_DEPTH, BONN_DEPTH, KITTI_DEPTH)}
POSE_PROTOCOLS = {p.name: p for p in (SINTEL_POSE, TUM_POSE, SCANNET_POSE)}


# ------------------------------------------------------------------------------------- report records
def frames_text(sel: FrameSelection) -> str:
    """The frame selection as the report writes it: raw[start::stride][:num_frames]."""
    stop = "" if sel.num_frames is None else f"[:{sel.num_frames}]"
    return f"raw[{sel.start}::{sel.stride}]{stop}" + (" (whole strides only)" if sel.whole_strides else "")


def depth_record(proto: DepthProtocol, align: str) -> dict:
    """The video-depth entries of a report's protocol record."""
    return {
        "protocol": proto.name,
        "alignment": align,
        "alignment_details": {
            "scale": "per sequence, all frames pooled: mean-ratio start + 10 IRLS steps, s >= 1e-3",
            "scale&shift": "per sequence: Adam lr 1e-4, <= 1000 steps, L1, median-ratio start, t = 0",
            "metric": "none",
        }[align],
        "gt_valid_mask": "gt > 0" + (f" and gt < {proto.max_depth:g}" if proto.max_depth is not None else ""),
        "pred_clip_after_alignment": proto.clip_pred,
        "pred_resize_to_gt": "OpenCV INTER_CUBIC, always; negative undershoot not masked",
        "frames": f"{frames_text(proto.frames)} of the raw sequence, as prepared by the official script "
        "(the runner caps the prepared clip at that length)",
        "sequence_average": "weighted by valid pixel count",
        "prediction": "depth = z of pts3d_in_self_view",
        "input": "long side resized to the input size, then resized (LANCZOS) to multiples of 16 instead of "
        "cropped (official video_depth launch: no_crop=True, load_images_for_eval(crop=False))",
    }


def pose_record(proto: PoseProtocol, decimals: int | None) -> dict:
    """The camera-pose entries of a report's protocol record."""
    average = f" of values rounded to {decimals} decimals (official)" if decimals is not None else " at full precision"
    return {
        "protocol": proto.name,
        "frames": f"{frames_text(proto.frames)} of the raw sequence, as prepared by the official script "
        "(the runner caps the prepared clip at that length)",
        "trajectory_format": proto.traj_format,
        "ate": "translation APE RMSE after Sim(3) Umeyama alignment with scale",
        "rpe": "delta 1 frame, all pairs, RMSE, on the aligned estimate (official order); rotation in degrees",
        "degenerate_alignment": "sequence skipped (evo's absolute rank test), listed in 'skipped'",
        "sequence_average": "plain mean" + average,
        "pose_backend": "numpy re-implementation of evo's APE/RPE (evo not called)",
        "prediction": "cam_to_world",
    }
