"""Video depth (Sintel / Bonn / KITTI, official ``eval/video_depth``): one alignment per sequence, all frames
pooled, and the pixel-weighted average over sequences."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

from ...core.spec import RunSpec
from ...errors import UserError
from ...provenance import load_model_cached
from .. import dumps
from .. import protocols as P
from ..common import EvalResult, Setup, Timer, base_protocol, check_dataset, progress, sequence_batches
from ..depth_metrics import ALIGN_MODES, METRIC_KEYS, depth_metrics, summarize_sequences
from ..predict import predict_group
from ..sequences import DEPTH_DATASETS, clip, load_depth_sequences, load_frames, read_depth_gt

DATASETS = DEPTH_DATASETS


def check_align(align: str) -> None:
    if align not in ALIGN_MODES:
        raise UserError(f"unknown alignment {align!r}; expected one of {', '.join(ALIGN_MODES)}")


@dataclasses.dataclass(frozen=True)
class Config:
    """``align``: scale (the official default), scale&shift or metric."""

    task: ClassVar[str] = "video_depth"
    setup: Setup
    spec: RunSpec = RunSpec()
    align: str = "scale"

    def __post_init__(self):
        check_dataset(self.task, self.setup.dataset, DATASETS)
        check_align(self.align)


def score(pred_depth, gt, proto: P.DepthProtocol, align: str) -> dict:
    """One sequence's depth metrics under the benchmark's caps."""
    return depth_metrics(pred_depth, gt, align, proto.max_depth, proto.clip_pred)


def load(cfg: Config) -> list:
    """The benchmark's clips (raises the loaders' FileNotFoundError naming the expected layout)."""
    proto = P.DEPTH_PROTOCOLS[cfg.setup.dataset]
    return load_depth_sequences(cfg.setup, proto.frames.num_frames or 110)


def run(cfg: Config, model=None) -> EvalResult:
    setup = cfg.setup
    proto = P.DEPTH_PROTOCOLS[setup.dataset]
    seqs = load(cfg)
    model = model if model is not None else load_model_cached(setup.checkpoint)
    timer = Timer()
    per_seq: list[dict] = []
    by_setting: list[list[dict]] = [[] for _ in setup.settings]
    unit = "seq" if setup.batch_sequences == 1 else "batch"
    for group in progress(sequence_batches(seqs, setup), setup.progress, desc=f"{setup.dataset} sequences", unit=unit):
        group = [clip(seq, proto.frames.num_frames, setup.max_frames) for seq in group]
        clips = [load_frames(seq.image_paths, setup.size, setup.progress, desc=seq.name, crop=False) for seq in group]
        gts = [read_depth_gt(seq, setup.dataset, len(images)) for seq, images in zip(group, clips)]
        preds = predict_group(model, clips, setup, cfg.spec, ["depth"], timer)
        for seq, images, gt, per_setting in zip(group, clips, gts, preds):
            for i, (s, p) in enumerate(zip(setup.settings, per_setting)):
                m = score(p["depth"], gt, proto, cfg.align)
                by_setting[i].append(m)
                per_seq.append({**s.columns, "sequence": seq.name, "frames": len(images), **m})
                if setup.dump_dir is not None:
                    dumps.write_video_depth_sequence(setup.dump_folder(s) / seq.name, p["depth"])
    rows = [{**s.columns, **summarize_sequences(ms)} for s, ms in zip(setup.settings, by_setting)]
    record = {
        **base_protocol(cfg.task, setup, cfg.spec),
        **P.depth_record(proto, cfg.align),
        "num_sequences": len(seqs),
    }
    return EvalResult(cfg.task, setup.dataset, list(METRIC_KEYS), rows, per_seq, record, timer.summary())
