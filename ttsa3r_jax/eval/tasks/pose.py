"""Camera pose (Sintel / TUM / ScanNet, official ``eval/relpose``): ATE, RPE-trans and RPE-rot per sequence, the
plain mean over sequences."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

from ...core.spec import RunSpec, check_count
from ...provenance import load_model_cached
from .. import dumps
from .. import protocols as P
from ..common import EvalResult, Setup, Timer, base_protocol, check_dataset, progress, sequence_batches
from ..pose_metrics import POSE_KEYS, result_row, score_poses, solve_pose, summarize
from ..predict import predict_group
from ..sequences import POSE_DATASETS, check_pose_gt, clip, load_frames, load_pose_sequences, stride

DATASETS = POSE_DATASETS
SOLVE_POSE_KEYS = ("pts3d_in_self_view", "pts3d_in_other_view", "conf_self", "conf")


@dataclasses.dataclass(frozen=True)
class Config:
    """``pose_decimals``: per-sequence metrics rounded before averaging (official 6; None: full precision).
    ``solve_pose``: the official relpose --solve_pose, a weighted Procrustes fit of the self-view points onto the
    world points instead of the pose head. ``pose_eval_stride``: the official --pose_eval_stride, every k-th
    prepared frame and GT pose."""

    task: ClassVar[str] = "pose"
    setup: Setup
    spec: RunSpec = RunSpec()
    pose_decimals: int | None = 6
    solve_pose: bool = False
    pose_eval_stride: int = 1

    def __post_init__(self):
        check_dataset(self.task, self.setup.dataset, DATASETS)
        check_count(self.pose_eval_stride, "--pose-eval-stride")


def predicted_c2w(p: dict, solve: bool):
    """The pose head's camera-to-world, or with ``solve`` the official --solve_pose Procrustes fit."""
    if not solve:
        return p["cam_to_world"]
    return solve_pose(p["pts3d_in_self_view"], p["pts3d_in_other_view"], p["conf_self"], p["conf"])


def load(cfg: Config) -> list:
    """The benchmark's clips (raises the loaders' FileNotFoundError naming the expected layout)."""
    return load_pose_sequences(cfg.setup, P.POSE_PROTOCOLS[cfg.setup.dataset].frames.num_frames or 90)


def run(cfg: Config, model=None) -> EvalResult:
    setup = cfg.setup
    proto = P.POSE_PROTOCOLS[setup.dataset]
    seqs = load(cfg)
    model = model if model is not None else load_model_cached(setup.checkpoint)
    keys = ["cam_to_world"] + (list(SOLVE_POSE_KEYS) if cfg.solve_pose else [])
    keys += ["focal"] if setup.dump_dir is not None else []
    timer = Timer()
    per_seq: list[dict] = []
    by_setting: list[dict] = [{} for _ in setup.settings]
    unit = "seq" if setup.batch_sequences == 1 else "batch"
    for group in progress(sequence_batches(seqs, setup), setup.progress, desc=f"{setup.dataset} sequences", unit=unit):
        group = [stride(clip(seq, proto.frames.num_frames, setup.max_frames), cfg.pose_eval_stride) for seq in group]
        clips = [load_frames(seq.image_paths, setup.size, setup.progress, desc=seq.name) for seq in group]
        for seq, images in zip(group, clips):
            check_pose_gt(seq, len(images))
        for seq, images, preds in zip(group, clips, predict_group(model, clips, setup, cfg.spec, keys, timer)):
            for i, (s, p) in enumerate(zip(setup.settings, preds)):
                c2w = predicted_c2w(p, cfg.solve_pose)
                r = score_poses(c2w, seq.c2w)
                by_setting[i][seq.name] = r
                per_seq.append({**s.columns, "sequence": seq.name, "frames": len(images), **result_row(r)})
                if setup.dump_dir is not None:
                    folder = setup.dump_folder(s) / seq.name
                    dumps.write_pose_sequence(folder, c2w, p["focal"], images.shape[1], images.shape[2])
    rows = [{**s.columns, **summarize(r, cfg.pose_decimals)} for s, r in zip(setup.settings, by_setting)]
    record = {
        **base_protocol(cfg.task, setup, cfg.spec),
        **P.pose_record(proto, cfg.pose_decimals),
        "num_sequences": len(seqs),
        "pose_eval_stride": cfg.pose_eval_stride,
        "prediction": (
            "solve_pose: per frame, the rigid weighted Procrustes fit of pts3d_in_self_view onto "
            "pts3d_in_other_view, weights log(conf_self) * log(conf) (official --solve_pose)"
            if cfg.solve_pose
            else "cam_to_world (pose head)"
        ),
    }
    return EvalResult(cfg.task, setup.dataset, list(POSE_KEYS), rows, per_seq, record, timer.summary())
