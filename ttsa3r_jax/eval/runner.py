"""Benchmark drivers: run the model over an evaluation dataset with the official protocol and score it.

One driver per task (video_depth, pose, recon, long).  Each loads the prepared clips with the loaders of
`datasets.py`, runs every (update, tau) setting through one `reconstruct_sweep` call per sequence (the
encoder is shared by the K settings), scores each setting with the metric modules and returns an
`EvalResult`: one summary row per setting (per length for `long`), per-sequence rows, and a `protocol`
dict that records every choice made (written into the report header by `report.py`).
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from .. import api, sharding  # api.reconstruct looked up at call time (tests spy on it)
from ..core.gates import DEFAULT_TAU, RULES, check_tau
from ..errors import UserError
from ..images import load_images, preprocess_frame
from ..provenance import load_model_cached  # shared with ttsa3r run
from . import datasets as DS
from . import dumps
from . import monodepth as MD
from . import protocols as P
from .depth_metrics import ALIGN_MODES, METRIC_KEYS, average_frames, average_sequences, depth_metrics, monodepth_metrics
from .pose_metrics import PoseResult, evaluate_poses, mean_over_sequences, solve_pose
from .recon_metrics import RECON_KEYS, has_open3d, mean_over_scenes, official_prealign, recon_metrics, resolve_backend

TASKS = ("video_depth", "monodepth", "pose", "recon", "long")
DEPTH_DATASETS = ("sintel", "bonn", "kitti")
POSE_DATASETS = ("sintel", "tum", "scannet")
RECON_DATASETS = ("7scenes", "nrgbd")
LONG_DATASETS = {"bonn": "depth", "kitti": "depth", "tum": "pose", "scannet": "pose"}
MONODEPTH_DATASETS = ("nyu", "sintel", "bonn", "kitti")
TASK_DATASETS = {
    "video_depth": DEPTH_DATASETS,
    "monodepth": MONODEPTH_DATASETS,
    "pose": POSE_DATASETS,
    "recon": RECON_DATASETS,
    "long": tuple(LONG_DATASETS),
}
LONG_LENGTHS = {
    "bonn": P.BONN_LONG_LENGTHS,
    "kitti": P.KITTI_LONG_LENGTHS,
    "tum": P.TUM_LONG_LENGTHS,
    "scannet": P.SCANNET_LONG_LENGTHS,
}
TAU_RULES = ("ttsa3r", "taum")  # rules whose rate depends on tau; the others get one row whatever --tau is
POSE_KEYS = ("ate", "rpe_trans", "rpe_rot")
DEPTH_KEYS = tuple(METRIC_KEYS)
DUMP_FOLDER = "predictions"  # report sub-folder of the per-sequence dumps (--dump)


# ----------------------------------------------------------------------------------------------- settings
@dataclasses.dataclass(frozen=True)
class Setting:
    """One model configuration of a sweep: update rule, tau (None when the rule ignores it), reset interval."""

    update: str
    tau: float | None = None
    reset_every: int | None = None

    @property
    def label(self) -> str:
        text = self.update if self.tau is None else f"{self.update} (tau={self.tau:g})"
        return text if self.reset_every is None else f"{text} + reset@{self.reset_every}"


def expand_settings(updates: Sequence[str], taus: Sequence[float], reset_every: int | None = None) -> list[Setting]:
    """Every update rule x every tau for rules that use tau (ttsa3r, taum); one setting for the others."""

    if not updates:
        raise UserError("at least one --update rule is needed")
    taus = list(taus) or [DEFAULT_TAU]
    out: list[Setting] = []
    for u in updates:
        if u not in RULES:
            raise UserError(f"unknown update rule {u!r}; valid names: {', '.join(RULES)}")
        for tau in taus if u in TAU_RULES else [None]:
            if tau is not None:
                check_tau(tau)
            s = Setting(u, None if tau is None else float(tau), reset_every)
            if s not in out:
                out.append(s)
    return out


# ------------------------------------------------------------------------------------------ configuration
@dataclasses.dataclass
class EvalConfig:
    """Everything one evaluation run needs; `protocol` entries of the report are derived from it."""

    task: str
    dataset: str
    root: str
    checkpoint: str
    settings: list[Setting]
    size: int = 512
    align: str = "scale"
    max_sequences: int | None = None
    sequences: list[str] | None = None
    max_frames: int | None = None  # user cap on frames per clip (a deviation from the protocol when set)
    sweep: bool = True  # False: one plain `reconstruct` per setting (same numbers, K times the encoder work)
    # > 1: video_depth / pose run that many clips per reconstruct call, the batch split over this process's
    # devices (ttsa3r_jax.sharding; what `ttsa3r batch` does); metrics equal to float32 rounding
    batch_sequences: int = 1
    # recon
    recon_protocol: str = "cut3r"  # cut3r (kf_every 200 / NRGBD 500) or ttt3r (kf_every 2, max_frames 200)
    kf_every: int | None = None
    recon_crop: int | None = None
    icp_threshold: float | None = None
    icp_backend: str = "auto"
    # pose
    pose_decimals: int | None = 6
    solve_pose: bool = False  # official relpose --solve_pose: weighted Procrustes of self-view onto world points
    pose_eval_stride: int = 1  # official relpose --pose_eval_stride: every k-th prepared frame and GT pose
    # every protocol: each clip is fed `revisit` times, only the last pass scored; freeze: no state update after
    # the first pass (official --revisit / --freeze_state); needs reconstruct(revisit=, freeze=)
    revisit: int = 1
    freeze: bool = False
    # per-sequence prediction files in the official scripts' layout (eval/dumps.py), one folder per setting
    dump_dir: str | None = None
    # long
    lengths: list[int] | None = None
    reset_baseline: int | None = P.RESET_EVERY
    reset_baseline_update: str = "cut3r"
    long_source: str = "prefix"  # prefix: run the longest clip once, score its prefixes; folders: one run per length
    progress: bool = True


@dataclasses.dataclass
class EvalResult:
    """Summary rows (one per setting, or per setting and length), per-sequence rows and the protocol record."""

    task: str
    dataset: str
    metric_keys: list[str]
    rows: list[dict]
    per_sequence: list[dict]
    protocol: dict
    timing: dict
    primary: list[str] = dataclasses.field(default_factory=list)  # metrics plotted/tabulated for `long`
    lengths: list[int] = dataclasses.field(default_factory=list)


class Timer:
    """Accumulates model wall time and frame counts; the first call (it includes compilation) is kept apart."""

    def __init__(self):
        self.calls: list[tuple[float, int, int]] = []  # (seconds, frames, settings)

    def add(self, seconds: float, frames: int, settings: int):
        self.calls.append((seconds, frames, settings))

    def summary(self) -> dict:
        secs = sum(c[0] for c in self.calls)
        frames = sum(c[1] for c in self.calls)
        setting_frames = sum(c[1] * c[2] for c in self.calls)
        out = {
            "model_calls": len(self.calls),
            "model_seconds": secs,
            "frames": frames,
            "setting_frames": setting_frames,
            "fps": frames / secs if secs > 0 else float("nan"),
            "setting_fps": setting_frames / secs if secs > 0 else float("nan"),
            "first_call_seconds": self.calls[0][0] if self.calls else float("nan"),
        }
        warm = self.calls[1:]
        wsecs = sum(c[0] for c in warm)
        out["fps_after_first_call"] = sum(c[1] for c in warm) / wsecs if warm and wsecs > 0 else float("nan")
        return out


def _progress(iterable, enabled: bool, **kw):
    if not enabled:
        return iterable
    from tqdm.auto import tqdm

    return tqdm(iterable, **kw)


def load_frames(
    paths: Sequence[str], size: int, progress: bool = False, desc: str = "frames", crop: bool = True
) -> np.ndarray:
    """Preprocess a clip frame by frame (same result as `load_images`), with an optional frame progress bar.

    ``crop=False``: resized to the crop box's size instead of cropped, as the official ``load_images_for_eval(...,
    crop=False)`` that the video-depth and single-image launches use (``monodepth.preprocess_no_crop``)."""

    if not crop:
        prep = MD.preprocess_no_crop
    elif not progress:
        return load_images(list(paths), size=size)
    else:
        prep = preprocess_frame
    frames = [prep(p, size=size) for p in _progress(paths, progress, desc=desc, leave=False, unit="frame")]
    shapes = {f.shape for f in frames}
    if len(shapes) != 1:
        raise UserError(f"{desc}: frames preprocess to different sizes {sorted(shapes)}")
    return np.stack(frames)


def predict(
    model,
    images: np.ndarray,
    settings: Sequence[Setting],
    keys: Sequence[str],
    timer: Timer,
    sweep: bool = True,
    **extra,
) -> list[dict]:
    """Run every setting on one clip; returns one {key: numpy array} per setting, in `settings` order.

    Settings sharing a reset interval go through one `reconstruct_sweep` (encoder once, recurrence vmapped);
    with sweep=False, and for a group of one, each setting is a plain `reconstruct` call. Only the head branches
    that ``keys`` need are computed (poses alone skip every DPT head).
    """
    from ..core.gates import DEFAULT_TAU

    out: list[dict | None] = [None] * len(settings)
    groups: dict = {}
    for i, s in enumerate(settings):
        groups.setdefault(s.reset_every, []).append(i)
    t = int(images.shape[0])
    for reset_every, idx in groups.items():
        chunks = [idx] if sweep else [[i] for i in idx]
        for chunk in chunks:
            rules = [settings[i].update for i in chunk]
            taus = [DEFAULT_TAU if settings[i].tau is None else settings[i].tau for i in chunk]
            start = time.perf_counter()
            if len(chunk) > 1:
                pred = api.reconstruct_sweep(
                    model, images, update=rules, tau=taus, reset_every=reset_every, outputs=keys, **extra
                )
                arrays = {k: np.asarray(pred[k]) for k in keys}
                per = [{k: v[j] for k, v in arrays.items()} for j in range(len(chunk))]
            else:
                pred = api.reconstruct(
                    model, images, update=rules[0], tau=taus[0], reset_every=reset_every, outputs=keys, **extra
                )
                per = [{k: np.asarray(pred[k]) for k in keys}]
            timer.add(time.perf_counter() - start, t, len(chunk))
            del pred
            for i, p in zip(chunk, per):
                out[i] = p
    return out  # type: ignore[return-value]


def predict_many(
    model,
    clips: Sequence[np.ndarray],
    settings: Sequence[Setting],
    keys: Sequence[str],
    timer: Timer,
    sweep: bool = True,
    mesh=None,
    **extra,
) -> list[list[dict]]:
    """`predict` for several clips at once: clips of one frame size go through one batched call per setting
    group (padded to the longest, ``lengths`` per clip), the batch split over ``mesh`` (default: every device of
    this process). Returns, per clip, one {key: array} per setting."""
    from ..core.gates import DEFAULT_TAU

    mesh = sharding.make_mesh() if mesh is None else mesh
    out: list = [None] * len(clips)
    by_shape: dict = {}
    for c, images in enumerate(clips):
        by_shape.setdefault(tuple(images.shape[1:]), []).append(c)
    for members in by_shape.values():
        lengths = [int(clips[c].shape[0]) for c in members]
        batch = np.zeros((len(members), max(lengths)) + clips[members[0]].shape[1:], np.float32)
        for b, c in enumerate(members):
            batch[b, : lengths[b]] = clips[c]
        per_clip: list[list] = [[None] * len(settings) for _ in members]
        groups: dict = {}
        for i, s in enumerate(settings):
            groups.setdefault(s.reset_every, []).append(i)
        for reset_every, idx in groups.items():
            for chunk in [idx] if sweep else [[i] for i in idx]:
                rules = [settings[i].update for i in chunk]
                taus = [DEFAULT_TAU if settings[i].tau is None else settings[i].tau for i in chunk]
                start = time.perf_counter()
                if len(chunk) > 1:
                    pred = api.reconstruct_sweep(
                        model,
                        batch,
                        update=rules,
                        tau=taus,
                        reset_every=reset_every,
                        outputs=keys,
                        lengths=lengths,
                        mesh=mesh,
                        **extra,
                    )
                    arrays = {k: np.asarray(pred[k]) for k in keys}  # (K, B, T, ...)
                else:
                    pred = api.reconstruct(
                        model,
                        batch,
                        update=rules[0],
                        tau=taus[0],
                        reset_every=reset_every,
                        outputs=keys,
                        lengths=lengths,
                        mesh=mesh,
                        **extra,
                    )
                    arrays = {k: np.asarray(pred[k])[None] for k in keys}
                timer.add(time.perf_counter() - start, sum(lengths), len(chunk))
                del pred
                for j, i in enumerate(chunk):
                    for b in range(len(members)):
                        per_clip[b][i] = {k: v[j, b, : lengths[b]] for k, v in arrays.items()}
        for b, c in enumerate(members):
            out[c] = per_clip[b]
    return out


def _sequence_batches(seqs: list, cfg: EvalConfig) -> list:
    """The sequences in consecutive groups of ``cfg.batch_sequences`` (one per group by default)."""
    n = cfg.batch_sequences
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise UserError(f"batch_sequences must be an integer >= 1, got {n!r}")
    return [seqs[i : i + n] for i in range(0, len(seqs), n)]


def _revisit_kw(cfg: EvalConfig) -> dict:
    """The ``reconstruct`` arguments of --revisit/--freeze (none at their defaults, so any API version works)."""
    revisit, freeze = int(cfg.revisit), bool(cfg.freeze)
    if revisit < 1:
        raise UserError(f"--revisit must be >= 1, got {cfg.revisit}")
    if freeze and revisit == 1:
        raise UserError("--freeze needs --revisit > 1 (it stops state updates after the first pass)")
    if revisit == 1:
        return {}
    import inspect

    from ..api import reconstruct

    if "revisit" not in inspect.signature(reconstruct).parameters:
        raise UserError(
            "--revisit/--freeze need ttsa3r_jax.api.reconstruct(revisit=, freeze=), which this "
            "version does not have yet"
        )
    return {"revisit": revisit, "freeze": freeze}


def _predict_group(model, images: list, cfg: EvalConfig, keys, timer, **extra) -> list:
    extra = extra or _revisit_kw(cfg)
    if cfg.batch_sequences == 1:
        return [predict(model, im, cfg.settings, keys, timer, cfg.sweep, **extra) for im in images]
    return predict_many(model, images, cfg.settings, keys, timer, cfg.sweep, **extra)


def _dump_folder(cfg: EvalConfig, s: Setting):
    """The official ``--output_dir`` of one setting inside the dump folder."""
    from pathlib import Path

    return Path(cfg.dump_dir) / dumps.setting_slug(s.label)


def _setting_cols(s: Setting) -> dict:
    return {
        "setting": s.label,
        "update": s.update,
        "tau": "" if s.tau is None else s.tau,
        "reset_every": "" if s.reset_every is None else s.reset_every,
    }


def _cap(seqs: list, cfg: EvalConfig) -> list:
    if cfg.sequences:
        known = {s.name for s in seqs}
        missing = [n for n in cfg.sequences if n not in known]
        if missing:
            raise UserError(f"unknown sequence(s) {', '.join(missing)}; available: {', '.join(sorted(known))}")
        seqs = [s for s in seqs if s.name in cfg.sequences]
    if cfg.max_sequences is not None:
        seqs = seqs[: cfg.max_sequences]
    if not seqs:
        raise UserError(f"no sequences found under {cfg.root}")
    return seqs


def _named_subset(default: Sequence[str] | None, cfg: EvalConfig):
    """Sequence names handed to loaders that take a list, so unneeded sequences need not exist on disk."""
    if default is None:
        return None
    names = list(cfg.sequences) if cfg.sequences else list(default)
    return names[: cfg.max_sequences] if cfg.max_sequences is not None else names


def _clip(seq: DS.EvalSequence, num: int | None, cfg: EvalConfig) -> DS.EvalSequence:
    """Cap a prepared clip at the protocol length (identity on correctly prepared data) and the user cap."""
    caps = [c for c in (num, cfg.max_frames) if c is not None]
    if not caps:
        return seq
    n = min(caps)

    def cut(x):
        return None if x is None else x[:n]

    return dataclasses.replace(
        seq,
        image_paths=seq.image_paths[:n],
        depth_paths=cut(seq.depth_paths),
        c2w=cut(seq.c2w),
        timestamps=cut(seq.timestamps),
        pose_valid=cut(seq.pose_valid),
        intrinsics=seq.intrinsics if seq.intrinsics is None or seq.intrinsics.ndim == 2 else seq.intrinsics[:n],
    )


def _frames_text(sel: P.FrameSelection) -> str:
    stop = "" if sel.num_frames is None else f"[:{sel.num_frames}]"
    return f"raw[{sel.start}::{sel.stride}]{stop}" + (" (whole strides only)" if sel.whole_strides else "")


def _base_protocol(cfg: EvalConfig) -> dict:
    resets = sorted({s.reset_every for s in cfg.settings if s.reset_every is not None})
    return {
        "task": cfg.task,
        "dataset": cfg.dataset,
        "root": str(cfg.root),
        "image_size": cfg.size,
        "settings": [s.label for s in cfg.settings],
        "execution": (
            "reconstruct_sweep (encoder shared by all settings)" if cfg.sweep else "one reconstruct call per setting"
        )
        + (
            f"; {cfg.batch_sequences} sequences per call (video_depth/pose), batch split over the devices"
            if cfg.batch_sequences > 1
            else ""
        ),
        "reset_every": resets[0] if len(resets) == 1 else (resets or None),
        "reset_pose_after_reset": (
            "each rule's official path (cut3r/ttt3r: pose_token parameter; "
            "ttsa3r/taum/scum: read from the reset memory)"
        )
        if resets
        else "n/a (no resets)",
        "max_sequences": cfg.max_sequences,
        "sequences_requested": cfg.sequences,
        "max_frames_cap": cfg.max_frames,
        "revisit": (
            f"each clip fed {cfg.revisit} times, the last pass scored"
            + ("; state frozen after the first pass" if cfg.freeze else "")
        )
        if cfg.revisit > 1
        else 1,
        "prediction_dumps": (
            f"{DUMP_FOLDER}/<setting>/ in the official scripts' layout (eval/README.md)"
            if cfg.dump_dir is not None
            else None
        ),
    }


# ---------------------------------------------------------------------------------------------- depth
def _depth_protocol(dataset: str, length: int | None = None) -> P.DepthProtocol:
    return P.DEPTH_PROTOCOLS[dataset] if length is None else P.long_depth_protocol(dataset, length)


def _load_depth_sequences(cfg: EvalConfig, dataset: str, num_frames: int) -> list[DS.EvalSequence]:
    if dataset == "sintel":
        seqs = DS.load_sintel(cfg.root, sequences=_named_subset(P.SINTEL_SEQUENCES, cfg), with_poses=False)
    elif dataset == "bonn":
        seqs = DS.load_bonn(cfg.root, num_frames=num_frames, sequences=_named_subset(P.BONN_SEQUENCES, cfg))
    elif dataset == "kitti":
        seqs = DS.load_kitti(cfg.root, num_frames=num_frames)
    else:
        raise UserError(f"no video-depth benchmark {dataset!r}; expected one of {', '.join(DEPTH_DATASETS)}")
    return _cap(seqs, cfg)


def _depth_protocol_record(cfg: EvalConfig, proto: P.DepthProtocol) -> dict:
    return {
        "protocol": proto.name,
        "alignment": cfg.align,
        "alignment_details": {
            "scale": "per sequence, all frames pooled: mean-ratio start + 10 IRLS steps, s >= 1e-3",
            "scale&shift": "per sequence: Adam lr 1e-4, <= 1000 steps, L1, median-ratio start, t = 0",
            "metric": "none",
        }[cfg.align],
        "gt_valid_mask": "gt > 0" + (f" and gt < {proto.max_depth:g}" if proto.max_depth is not None else ""),
        "pred_clip_after_alignment": proto.clip_pred,
        "pred_resize_to_gt": "OpenCV INTER_CUBIC, always; negative undershoot not masked",
        "frames": f"{_frames_text(proto.frames)} of the raw sequence, as prepared by the official script "
        "(the runner caps the prepared clip at that length)",
        "sequence_average": "weighted by valid pixel count",
        "prediction": "depth = z of pts3d_in_self_view",
        "input": "long side resized to the input size, then resized (LANCZOS) to multiples of 16 instead of "
        "cropped (official video_depth launch: no_crop=True, load_images_for_eval(crop=False))",
    }


def _score_depth(pred_depth: np.ndarray, gt: np.ndarray, proto: P.DepthProtocol, align: str) -> dict:
    return depth_metrics(pred_depth, gt, align, proto.max_depth, proto.clip_pred)


def run_video_depth(cfg: EvalConfig, model=None, sequences=None) -> EvalResult:
    """Video depth (Sintel / Bonn / KITTI): one alignment per sequence, pixel-weighted average over sequences."""
    if cfg.align not in ALIGN_MODES:
        raise UserError(f"unknown alignment {cfg.align!r}; expected one of {', '.join(ALIGN_MODES)}")
    proto = _depth_protocol(cfg.dataset)
    seqs = (
        sequences if sequences is not None else _load_depth_sequences(cfg, cfg.dataset, proto.frames.num_frames or 110)
    )
    model = model if model is not None else load_model_cached(cfg.checkpoint)
    timer = Timer()
    per_seq: list[dict] = []
    by_setting: list[list[dict]] = [[] for _ in cfg.settings]
    for group in _progress(
        _sequence_batches(seqs, cfg),
        cfg.progress,
        desc=f"{cfg.dataset} sequences",
        unit="seq" if cfg.batch_sequences == 1 else "batch",
    ):
        group = [_clip(seq, proto.frames.num_frames, cfg) for seq in group]
        clips = [load_frames(seq.image_paths, cfg.size, cfg.progress, desc=seq.name, crop=False) for seq in group]
        gts = [DS.read_depth_sequence(cfg.dataset, seq.depth_paths) for seq in group]
        for seq, images, gt in zip(group, clips, gts):
            if len(gt) != len(images):
                raise UserError(f"{seq.name}: {len(images)} images but {len(gt)} GT depth maps")
        for seq, images, gt, preds in zip(group, clips, gts, _predict_group(model, clips, cfg, ["depth"], timer)):
            for i, (s, p) in enumerate(zip(cfg.settings, preds)):
                m = _score_depth(p["depth"], gt, proto, cfg.align)
                by_setting[i].append(m)
                per_seq.append({**_setting_cols(s), "sequence": seq.name, "frames": len(images), **m})
                if cfg.dump_dir is not None:
                    dumps.write_video_depth_sequence(_dump_folder(cfg, s) / seq.name, p["depth"])
    rows = [{**_setting_cols(s), **_depth_summary(ms)} for s, ms in zip(cfg.settings, by_setting)]
    record = {**_base_protocol(cfg), **_depth_protocol_record(cfg, proto), "num_sequences": len(seqs)}
    return EvalResult("video_depth", cfg.dataset, list(DEPTH_KEYS), rows, per_seq, record, timer.summary())


def _depth_summary(results: list[dict]) -> dict:
    if not results:
        return {k: float("nan") for k in DEPTH_KEYS}
    try:
        avg = average_sequences(results)
    except ValueError as e:  # every sequence without valid pixels
        return {**{k: float("nan") for k in DEPTH_KEYS}, "num_sequences": len(results), "note": str(e)}
    return avg


# ----------------------------------------------------------------------------------------------- pose
def _load_pose_sequences(cfg: EvalConfig, dataset: str, num_frames: int) -> list[DS.EvalSequence]:
    if dataset == "sintel":
        seqs = DS.load_sintel(cfg.root, sequences=_named_subset(P.SINTEL_SEQUENCES, cfg), with_poses=True)
    elif dataset == "tum":
        seqs = DS.load_tum(cfg.root, num_frames=num_frames)
    elif dataset == "scannet":
        seqs = DS.load_scannet(cfg.root, num_frames=num_frames)
    else:
        raise UserError(f"no pose benchmark {dataset!r}; expected one of {', '.join(POSE_DATASETS)}")
    return _cap(seqs, cfg)


def _pose_protocol_record(cfg: EvalConfig, proto: P.PoseProtocol) -> dict:
    return {
        "protocol": proto.name,
        "frames": f"{_frames_text(proto.frames)} of the raw sequence, as prepared by the official script "
        "(the runner caps the prepared clip at that length)",
        "trajectory_format": proto.traj_format,
        "ate": "translation APE RMSE after Sim(3) Umeyama alignment with scale",
        "rpe": "delta 1 frame, all pairs, RMSE, on the aligned estimate (official order); rotation in degrees",
        "degenerate_alignment": "sequence skipped (evo's absolute rank test), listed in 'skipped'",
        "sequence_average": "plain mean"
        + (
            f" of values rounded to {cfg.pose_decimals} decimals (official)"
            if cfg.pose_decimals is not None
            else " at full precision"
        ),
        "pose_backend": "numpy re-implementation of evo's APE/RPE (evo not called)",
        "prediction": "cam_to_world",
    }


def _check_pose_gt(seq: DS.EvalSequence, n: int):
    if seq.c2w is None:
        raise UserError(f"{seq.name}: no ground-truth poses")
    if len(seq.c2w) != n:
        raise UserError(f"{seq.name}: {n} images but {len(seq.c2w)} ground-truth poses")


def _score_pose(pred_c2w: np.ndarray, gt_c2w: np.ndarray):
    """`evaluate_poses`, with a non-finite prediction reported as a skipped sequence instead of an abort."""

    if not np.all(np.isfinite(pred_c2w)):
        nan = float("nan")
        return PoseResult(nan, nan, nan, len(gt_c2w), degenerate=True, reason="non-finite predicted poses")
    return evaluate_poses(pred_c2w, gt_c2w)


def _pose_row(result) -> dict:
    return {
        "ate": result.ate,
        "rpe_trans": result.rpe_trans,
        "rpe_rot": result.rpe_rot,
        "num_poses": result.num_poses,
        "sim3_scale": result.scale,
        "degenerate": result.degenerate,
        "note": result.reason,
    }


def _pose_summary(results: dict, decimals) -> dict:
    avg = mean_over_sequences(results, decimals=decimals)
    out = {k: avg[k] for k in POSE_KEYS}
    out["num_sequences"] = avg["num_sequences"]
    out["skipped"] = len(avg["skipped"])
    if avg["skipped"]:
        out["note"] = (
            "degenerate alignment, skipped: "
            + " ".join(avg["skipped"])
            + (" (no sequence left: metrics NaN)" if not avg["num_sequences"] else "")
        )
    return out


SOLVE_POSE_KEYS = ("pts3d_in_self_view", "pts3d_in_other_view", "conf_self", "conf")


def _stride(seq: DS.EvalSequence, k: int) -> DS.EvalSequence:
    """Every k-th frame and GT pose of a prepared clip (official --pose_eval_stride: filelist[::k], traj[::k])."""
    if k == 1:
        return seq

    def cut(x):
        return None if x is None else x[::k]

    return dataclasses.replace(
        seq,
        image_paths=seq.image_paths[::k],
        depth_paths=cut(seq.depth_paths),
        c2w=cut(seq.c2w),
        timestamps=cut(seq.timestamps),
        pose_valid=cut(seq.pose_valid),
        intrinsics=seq.intrinsics if seq.intrinsics is None or seq.intrinsics.ndim == 2 else seq.intrinsics[::k],
    )


def _predicted_c2w(p: dict, solve: bool) -> np.ndarray:
    """The pose head's camera-to-world, or with ``solve`` the official --solve_pose Procrustes fit."""
    if not solve:
        return p["cam_to_world"]

    return solve_pose(p["pts3d_in_self_view"], p["pts3d_in_other_view"], p["conf_self"], p["conf"])


def run_pose(cfg: EvalConfig, model=None, sequences=None) -> EvalResult:
    """Camera pose (Sintel / TUM / ScanNet): ATE, RPE-trans, RPE-rot per sequence, plain mean over sequences."""
    proto = P.POSE_PROTOCOLS[cfg.dataset]
    stride = cfg.pose_eval_stride
    if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
        raise UserError(f"--pose-eval-stride must be an integer >= 1, got {stride!r}")
    seqs = sequences if sequences is not None else _load_pose_sequences(cfg, cfg.dataset, proto.frames.num_frames or 90)
    model = model if model is not None else load_model_cached(cfg.checkpoint)
    keys = (
        ["cam_to_world"]
        + (list(SOLVE_POSE_KEYS) if cfg.solve_pose else [])
        + (["focal"] if cfg.dump_dir is not None else [])
    )
    timer = Timer()
    per_seq: list[dict] = []
    by_setting: list[dict] = [{} for _ in cfg.settings]
    for group in _progress(
        _sequence_batches(seqs, cfg),
        cfg.progress,
        desc=f"{cfg.dataset} sequences",
        unit="seq" if cfg.batch_sequences == 1 else "batch",
    ):
        group = [_stride(_clip(seq, proto.frames.num_frames, cfg), stride) for seq in group]
        clips = [load_frames(seq.image_paths, cfg.size, cfg.progress, desc=seq.name) for seq in group]
        for seq, images in zip(group, clips):
            _check_pose_gt(seq, len(images))
        for seq, images, preds in zip(group, clips, _predict_group(model, clips, cfg, keys, timer)):
            for i, (s, p) in enumerate(zip(cfg.settings, preds)):
                c2w = _predicted_c2w(p, cfg.solve_pose)
                r = _score_pose(c2w, seq.c2w)
                by_setting[i][seq.name] = r
                per_seq.append({**_setting_cols(s), "sequence": seq.name, "frames": len(images), **_pose_row(r)})
                if cfg.dump_dir is not None:
                    dumps.write_pose_sequence(
                        _dump_folder(cfg, s) / seq.name, c2w, p["focal"], images.shape[1], images.shape[2]
                    )
    rows = [{**_setting_cols(s), **_pose_summary(r, cfg.pose_decimals)} for s, r in zip(cfg.settings, by_setting)]
    record = {**_base_protocol(cfg), **_pose_protocol_record(cfg, proto), "num_sequences": len(seqs)}
    record["pose_eval_stride"] = stride
    record["prediction"] = (
        "solve_pose: per frame, the rigid weighted Procrustes fit of pts3d_in_self_view onto "
        "pts3d_in_other_view, weights log(conf_self) * log(conf) (official --solve_pose)"
        if cfg.solve_pose
        else "cam_to_world (pose head)"
    )
    return EvalResult("pose", cfg.dataset, list(POSE_KEYS), rows, per_seq, record, timer.summary())


# ---------------------------------------------------------------------------------------------- recon
def _recon_protocol(cfg: EvalConfig) -> P.ReconProtocol:
    if cfg.dataset == "7scenes":
        base = P.SEVEN_SCENES_RECON if cfg.recon_protocol == "cut3r" else P.SEVEN_SCENES_RECON_TTT3R
    elif cfg.dataset == "nrgbd":
        base = P.NRGBD_RECON
        if cfg.recon_protocol == "ttt3r":
            base = dataclasses.replace(base, kf_every=2, max_frames=200)
    else:
        raise UserError(f"no reconstruction benchmark {cfg.dataset!r}; expected one of {', '.join(RECON_DATASETS)}")
    if cfg.recon_protocol not in ("cut3r", "ttt3r"):
        raise UserError(f"recon protocol must be 'cut3r' or 'ttt3r', got {cfg.recon_protocol!r}")
    changes: dict[str, Any] = {}
    if cfg.kf_every is not None:
        changes["kf_every"] = cfg.kf_every
    if cfg.max_frames is not None:
        changes["max_frames"] = cfg.max_frames
    if cfg.recon_crop is not None:
        changes["crop"] = cfg.recon_crop
    if cfg.icp_threshold is not None:
        changes["icp_threshold"] = cfg.icp_threshold
    return dataclasses.replace(base, **changes)


def _load_recon_sequences(cfg: EvalConfig, proto: P.ReconProtocol) -> list[DS.EvalSequence]:
    if cfg.dataset == "7scenes":
        seqs = DS.load_7scenes(cfg.root, kf_every=proto.kf_every, max_frames=proto.max_frames)
    else:
        seqs = DS.load_nrgbd(cfg.root, kf_every=proto.kf_every, max_frames=proto.max_frames)
    return _cap(seqs, cfg)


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
    (w, h), (l, t, r, b) = input_geometry(w0, h0, size)
    d = cv2.resize(depth.astype(np.float32), (w, h), interpolation=cv2.INTER_NEAREST)[t:b, l:r]
    k = np.asarray(intrinsics, dtype=np.float64)
    sx, sy = w / w0, h / h0
    fx, fy = k[0, 0] * sx, k[1, 1] * sy
    cx, cy = (k[0, 2] + 0.5) * sx - 0.5 - l, (k[1, 2] + 0.5) * sy - 0.5 - t
    v, u = np.mgrid[0 : d.shape[0], 0 : d.shape[1]].astype(np.float64)
    cam = np.stack([(u - cx) / fx * d, (v - cy) / fy * d, d.astype(np.float64)], axis=-1)
    world = cam @ np.asarray(c2w, np.float64)[:3, :3].T + np.asarray(c2w, np.float64)[:3, 3]
    return world.astype(np.float32), d > 0


def run_recon(cfg: EvalConfig, model=None, sequences=None) -> EvalResult:
    """Multi-view reconstruction (7-Scenes / NRGBD): official pre-alignment, crop, ICP, Acc / Comp / NC."""

    proto = _recon_protocol(cfg)
    backend = resolve_backend(cfg.icp_backend)
    seqs = sequences if sequences is not None else _load_recon_sequences(cfg, proto)
    model = model if model is not None else load_model_cached(cfg.checkpoint)
    timer = Timer()
    per_seq: list[dict] = []
    by_setting: list[list[dict]] = [[] for _ in cfg.settings]
    for seq in _progress(seqs, cfg.progress, desc=f"{cfg.dataset} scenes", unit="scene"):
        images = load_frames(seq.image_paths, cfg.size, cfg.progress, desc=seq.name)
        depth = DS.read_depth_sequence(cfg.dataset, seq.depth_paths)
        _check_pose_gt(seq, len(images))
        k = seq.intrinsics if seq.intrinsics.ndim == 2 else None
        gts = [
            gt_points_at_input(depth[i], k if k is not None else seq.intrinsics[i], seq.c2w[i], cfg.size)
            for i in range(len(images))
        ]
        gt_pts = np.stack([g[0] for g in gts])
        valid = np.stack([g[1] for g in gts])
        if seq.pose_valid is not None:
            valid &= np.asarray(seq.pose_valid, bool)[:, None, None]
        if gt_pts.shape[1:3] != images.shape[1:3]:
            raise ValueError(
                f"{seq.name}: GT resampled to {gt_pts.shape[1:3]} but the model input is {images.shape[1:3]}"
            )
        preds = predict(model, images, cfg.settings, ["pts3d_in_other_view"], timer, cfg.sweep, **_revisit_kw(cfg))
        for i, (s, p) in enumerate(zip(cfg.settings, preds)):
            try:
                pred, gt = official_prealign(p["pts3d_in_other_view"], gt_pts, valid, seq.c2w[0], crop=proto.crop)
            except ValueError as e:
                raise type(e)(f"{seq.name}: {e}") from None
            m = recon_metrics(pred, gt, icp_threshold=proto.icp_threshold, backend=backend)
            m = {key: m[key] for key in RECON_KEYS}
            by_setting[i].append(m)
            per_seq.append({**_setting_cols(s), "sequence": seq.name, "frames": len(images), "points": len(pred), **m})
    rows = [
        {**_setting_cols(s), **mean_over_scenes(ms), "num_sequences": len(ms)}
        for s, ms in zip(cfg.settings, by_setting)
    ]
    record = {
        **_base_protocol(cfg),
        "protocol": f"{proto.name} ({cfg.recon_protocol} launch settings)",
        "frames": f"range(n)[::{proto.kf_every}]"
        + (f"[:{proto.max_frames}]" if proto.max_frames else "")
        + (" (NRGBD stride min(kf_every, n // 2))" if cfg.dataset == "nrgbd" else ""),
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
    return EvalResult("recon", cfg.dataset, list(RECON_KEYS), rows, per_seq, record, timer.summary())


# ----------------------------------------------------------------------------------------------- long
def _long_settings(cfg: EvalConfig) -> list[Setting]:
    settings = list(cfg.settings)
    if cfg.reset_baseline:
        from ..core.gates import DEFAULT_TAU

        rule = cfg.reset_baseline_update
        base = Setting(rule, DEFAULT_TAU if rule in TAU_RULES else None, cfg.reset_baseline)
        if base not in settings:
            settings.append(base)
    return settings


def run_long(cfg: EvalConfig, model=None) -> EvalResult:
    """Long sequences (TTT3R): the same clips at increasing lengths, plus a reset baseline; error vs length."""
    if cfg.dataset not in LONG_DATASETS:
        raise UserError(f"no long-sequence benchmark {cfg.dataset!r}; expected one of {', '.join(LONG_DATASETS)}")
    if cfg.long_source not in ("prefix", "folders"):
        raise UserError(f"long source must be 'prefix' or 'folders', got {cfg.long_source!r}")
    if cfg.revisit > 1 and cfg.long_source == "prefix":
        # a prefix of the second pass over the longest clip has seen the whole clip in the first pass
        raise UserError("--revisit with 'long' needs --long-source folders (one run per length, as officially)")
    kind = LONG_DATASETS[cfg.dataset]
    lengths = sorted(set(cfg.lengths or LONG_LENGTHS[cfg.dataset]))
    if not lengths or lengths[0] < 2:
        raise UserError(f"long lengths must be integers >= 2, got {lengths}")
    settings = _long_settings(cfg)
    if kind == "depth" and cfg.align not in ALIGN_MODES:
        raise UserError(f"unknown alignment {cfg.align!r}; expected one of {', '.join(ALIGN_MODES)}")

    def load(length):
        if kind == "depth":
            return _load_depth_sequences(cfg, cfg.dataset, length)
        return _load_pose_sequences(cfg, cfg.dataset, length)

    # Load every clip list first, so a missing folder fails before any model work.
    sources = {lengths[-1]: load(lengths[-1])} if cfg.long_source == "prefix" else {L: load(L) for L in lengths}
    model = model if model is not None else load_model_cached(cfg.checkpoint)
    timer = Timer()
    per_seq: list[dict] = []
    results: dict = {}  # (setting index, length) -> list/dict of per-sequence results

    def score(seq, preds, gt_full, images_n, length):
        n = min(length, images_n)
        for i, (s, p) in enumerate(zip(settings, preds)):
            if kind == "depth":
                proto = _depth_protocol(cfg.dataset, length)
                m = _score_depth(p["depth"][:n], gt_full[:n], proto, cfg.align)
                results.setdefault((i, length), []).append(m)
            else:
                r = _score_pose(p["cam_to_world"][:n], seq.c2w[:n])
                results.setdefault((i, length), {})[seq.name] = r
                m = _pose_row(r)
            per_seq.append({**_setting_cols(s), "length": length, "sequence": seq.name, "frames": n, **m})

    key = "depth" if kind == "depth" else "cam_to_world"
    for src_len, seqs in sources.items():
        for seq in _progress(seqs, cfg.progress, desc=f"{cfg.dataset} L={src_len} sequences", unit="seq"):
            seq = _clip(seq, src_len, cfg)
            images = load_frames(seq.image_paths, cfg.size, cfg.progress, desc=seq.name, crop=kind != "depth")
            gt_full = None
            if kind == "pose":
                _check_pose_gt(seq, len(images))
            else:
                gt_full = DS.read_depth_sequence(cfg.dataset, seq.depth_paths)
                if len(gt_full) != len(images):
                    raise UserError(f"{seq.name}: {len(images)} images but {len(gt_full)} GT depth maps")
            preds = predict(model, images, settings, [key], timer, cfg.sweep, **_revisit_kw(cfg))
            for length in lengths if cfg.long_source == "prefix" else [src_len]:
                score(seq, preds, gt_full, len(images), length)

    rows = []
    for i, s in enumerate(settings):
        for length in lengths:
            res = results.get((i, length), [] if kind == "depth" else {})
            summary = _depth_summary(res) if kind == "depth" else _pose_summary(res, cfg.pose_decimals)
            rows.append({**_setting_cols(s), "length": length, **summary})
    metric_keys = list(DEPTH_KEYS) if kind == "depth" else list(POSE_KEYS)
    primary = ["Abs Rel", "δ < 1.25"] if kind == "depth" else list(POSE_KEYS)
    base = dataclasses.replace(cfg, settings=settings)
    if kind == "depth":
        detail = _depth_protocol_record(cfg, _depth_protocol(cfg.dataset, lengths[-1]))
        detail["frames"] = ", ".join(_frames_text(_depth_protocol(cfg.dataset, L).frames) for L in lengths)
    else:
        detail = _pose_protocol_record(cfg, P.long_pose_protocol(cfg.dataset, lengths[-1]))
        detail["frames"] = ", ".join(_frames_text(P.long_pose_protocol(cfg.dataset, L).frames) for L in lengths)
    detail["protocol"] = f"TTT3R long sequences ({cfg.dataset}, {kind})"
    record = {
        **_base_protocol(base),
        **detail,
        "lengths": lengths,
        "official_lengths": list(LONG_LENGTHS[cfg.dataset]),
        "reset_baseline": (
            f"{cfg.reset_baseline_update} with reset_every={cfg.reset_baseline}" if cfg.reset_baseline else None
        ),
        "long_source": (
            "prefix: the longest prepared clip is run once and its first L frames are scored for "
            "each L (the official clips of length L are these prefixes and the model is causal)"
            if cfg.long_source == "prefix"
            else "folders: every length's prepared clip is read and run separately (official)"
        ),
        "num_sequences": len(next(iter(sources.values()))),
    }
    if cfg.lengths and sorted(set(cfg.lengths)) != sorted(LONG_LENGTHS[cfg.dataset]):
        record["deviation_lengths"] = f"lengths {lengths} instead of the official {list(LONG_LENGTHS[cfg.dataset])}"
    if cfg.reset_baseline not in (None, 0, P.RESET_EVERY):
        record["deviation_reset"] = f"reset baseline every {cfg.reset_baseline} frames instead of {P.RESET_EVERY}"
    return EvalResult("long", cfg.dataset, metric_keys, rows, per_seq, record, timer.summary(), primary, lengths)


def run_monodepth(cfg: EvalConfig, model=None, sequences=None) -> EvalResult:
    """Single-image depth (NYU / Sintel / Bonn / KITTI, `monodepth.py`): every image a clip of one, per-frame
    median scaling, pixel-weighted average over every frame of the benchmark."""
    seqs = sequences if sequences is not None else _cap(MD.load_monodepth(cfg.dataset, cfg.root, cfg.sequences), cfg)
    if cfg.max_frames is not None:
        seqs = [
            dataclasses.replace(
                s, image_paths=s.image_paths[: cfg.max_frames], depth_paths=s.depth_paths[: cfg.max_frames]
            )
            for s in seqs
        ]
    model = model if model is not None else load_model_cached(cfg.checkpoint)
    timer = Timer()
    per_frame: list[dict] = []
    by_setting: list[list[dict]] = [[] for _ in cfg.settings]
    n_batch = max(1, cfg.batch_sequences)
    for seq in _progress(seqs, cfg.progress, desc=f"{cfg.dataset} folders", unit="folder"):
        for start in range(0, len(seq.image_paths), n_batch):
            paths = seq.image_paths[start : start + n_batch]
            clips = [MD.load_frames_no_crop([p], cfg.size) for p in paths]
            gts = [MD.read_gt(cfg.dataset, d) for d in seq.depth_paths[start : start + n_batch]]
            for path, gt, per_setting in zip(paths, gts, _predict_group(model, clips, cfg, ["depth"], timer)):
                for i, (s, p) in enumerate(zip(cfg.settings, per_setting)):
                    depth = np.asarray(p["depth"])[0]
                    m = monodepth_metrics(depth, gt, cfg.dataset)
                    by_setting[i].append(m)
                    per_frame.append({**_setting_cols(s), "sequence": seq.name, "frame": os.path.basename(path), **m})
                    if cfg.dump_dir is not None:
                        folder = _dump_folder(cfg, s)
                        dumps.write_monodepth_frame(folder if cfg.dataset == "nyu" else folder / seq.name, path, depth)
    rows = []
    for s, ms in zip(cfg.settings, by_setting):
        try:
            avg = average_frames(ms)
        except ValueError as e:  # every frame without valid pixels
            avg = {**{k: float("nan") for k in DEPTH_KEYS}, "num_frames": len(ms), "note": str(e)}
        rows.append({**_setting_cols(s), **avg})
    n_frames = sum(len(s.image_paths) for s in seqs)
    record = {**_base_protocol(cfg), **MD.protocol_record(cfg, n_frames), "num_sequences": len(seqs)}
    return EvalResult("monodepth", cfg.dataset, list(DEPTH_KEYS), rows, per_frame, record, timer.summary())


RUNNERS: dict[str, Callable[..., EvalResult]] = {
    "video_depth": run_video_depth,
    "monodepth": run_monodepth,
    "pose": run_pose,
    "recon": run_recon,
    "long": run_long,
}


def preload(cfg: EvalConfig):
    """Load the sequence lists of a run (raises the loaders' FileNotFoundError naming the expected layout)."""
    if cfg.task == "video_depth":
        proto = _depth_protocol(cfg.dataset)
        return _load_depth_sequences(cfg, cfg.dataset, proto.frames.num_frames or 110)
    if cfg.task == "pose":
        return _load_pose_sequences(cfg, cfg.dataset, P.POSE_PROTOCOLS[cfg.dataset].frames.num_frames or 90)
    if cfg.task == "recon":
        return _load_recon_sequences(cfg, _recon_protocol(cfg))
    if cfg.task == "monodepth":
        return _cap(MD.load_monodepth(cfg.dataset, cfg.root, cfg.sequences), cfg)
    return None  # long loads per length inside run_long, before any model work


def run(cfg: EvalConfig, model=None) -> EvalResult:
    """Dispatch to the task's driver after validating the task/dataset pair and loading the data lists."""
    if cfg.task not in TASKS:
        raise UserError(f"unknown task {cfg.task!r}; expected one of {', '.join(TASKS)}")
    if cfg.dataset not in TASK_DATASETS[cfg.task]:
        raise UserError(
            f"dataset {cfg.dataset!r} is not a {cfg.task} benchmark; "
            f"expected one of {', '.join(TASK_DATASETS[cfg.task])}"
        )
    if cfg.task == "long":
        return run_long(cfg, model)
    seqs = preload(cfg)
    return RUNNERS[cfg.task](cfg, model, seqs)
