"""Single-image depth (NYU / Sintel / Bonn / KITTI, CUT3R ``eval/monodepth``; layouts and preprocessing in
:mod:`ttsa3r_jax.eval.monodepth`): every image a clip of one, per-frame median scaling, the pixel-weighted average
over every frame of the benchmark."""

from __future__ import annotations

import dataclasses
import os
from typing import ClassVar

import numpy as np

from ...core.spec import RunSpec
from ...provenance import load_model_cached
from .. import dumps
from .. import monodepth as MD
from ..common import EvalResult, Setup, Timer, base_protocol, check_dataset, progress
from ..depth_metrics import METRIC_KEYS, MONODEPTH_CAPS, average_frames, monodepth_metrics
from ..predict import predict_group
from ..sequences import select

DATASETS = ("nyu", "sintel", "bonn", "kitti")


@dataclasses.dataclass(frozen=True)
class Config:
    """The single-image benchmark has no options of its own; ``batch_sequences`` images share one call."""

    task: ClassVar[str] = "monodepth"
    setup: Setup
    spec: RunSpec = RunSpec()

    def __post_init__(self):
        check_dataset(self.task, self.setup.dataset, DATASETS)


def protocol_record(dataset: str, size: int, num_frames: int) -> dict:
    """The single-image entries of a report's protocol record."""
    max_depth, clip = MONODEPTH_CAPS[dataset]
    record = {
        "protocol": f"CUT3R eval/monodepth ({dataset})",
        "input": "each image alone (a sequence of one); long side resized to the input size, then resized "
        "(LANCZOS) to multiples of 16 instead of cropped (official load_images_for_eval, crop=False)",
        "alignment": "per frame: median(gt) / median(pred) over valid pixels (torch's lower median)",
        "gt_valid_mask": "gt > 0" + (f" and gt < {max_depth:g}" if max_depth is not None else ""),
        "pred_clip_after_alignment": clip,
        "pred_resize_to_gt": "OpenCV INTER_CUBIC, always",
        "gt_dtype": {
            "nyu": "as stored in the .npy (float32)",
            "sintel": "float32 (.dpt)",
            "bonn": "float64 (PNG / 5000)",
            "kitti": "float64 (PNG / 256)",
        }[dataset],
        "frame_average": "every metric weighted by the frame's valid pixel count (np.average), over all frames",
        "prediction": "depth = z of pts3d_in_self_view",
        "update_rules": "a single view is decoded from the initial state and every rule writes a first view "
        "whole (rate 1), so every update rule gives the same depth, with --revisit too",
        "num_frames": num_frames,
    }
    if dataset == "sintel":
        record["sequences"] = (
            "every folder under training/final (the official launch sets full_seq for Sintel; "
            "eval_metrics.py then scores every .dpt)"
        )
    if size != MD.OFFICIAL_SIZE:
        record["deviation_size"] = f"input size {size} instead of the official {MD.OFFICIAL_SIZE}"
    return record


def load(cfg: Config) -> list:
    """The benchmark's folders of (image, GT depth) pairs, each cut to the setup's ``max_frames``."""
    setup = cfg.setup
    seqs = select(MD.load_monodepth(setup.dataset, setup.root, setup.sequences), setup)
    if setup.max_frames is None:
        return seqs
    n = setup.max_frames
    return [dataclasses.replace(s, image_paths=s.image_paths[:n], depth_paths=s.depth_paths[:n]) for s in seqs]


def run(cfg: Config, model=None) -> EvalResult:
    setup = cfg.setup
    seqs = load(cfg)
    model = model if model is not None else load_model_cached(setup.checkpoint)
    timer = Timer()
    per_frame: list[dict] = []
    by_setting: list[list[dict]] = [[] for _ in setup.settings]
    n_batch = setup.batch_sequences
    for seq in progress(seqs, setup.progress, desc=f"{setup.dataset} folders", unit="folder"):
        for start in range(0, len(seq.image_paths), n_batch):
            paths = seq.image_paths[start : start + n_batch]
            clips = [MD.load_frames_no_crop([p], setup.size) for p in paths]
            gts = [MD.read_gt(setup.dataset, d) for d in seq.depth_paths[start : start + n_batch]]
            for path, gt, per_setting in zip(
                paths, gts, predict_group(model, clips, setup, cfg.spec, ["depth"], timer)
            ):
                for i, (s, p) in enumerate(zip(setup.settings, per_setting)):
                    depth = np.asarray(p["depth"])[0]
                    m = monodepth_metrics(depth, gt, setup.dataset)
                    by_setting[i].append(m)
                    per_frame.append({**s.columns, "sequence": seq.name, "frame": os.path.basename(path), **m})
                    if setup.dump_dir is not None:
                        folder = setup.dump_folder(s)
                        folder = folder if setup.dataset == "nyu" else folder / seq.name
                        dumps.write_monodepth_frame(folder, path, depth)
    rows = []
    for s, ms in zip(setup.settings, by_setting):
        try:
            avg = average_frames(ms)
        except ValueError as e:  # every frame without valid pixels
            avg = {**{k: float("nan") for k in METRIC_KEYS}, "num_frames": len(ms), "note": str(e)}
        rows.append({**s.columns, **avg})
    n_frames = sum(len(s.image_paths) for s in seqs)
    record = {
        **base_protocol(cfg.task, setup, cfg.spec),
        **protocol_record(setup.dataset, setup.size, n_frames),
        "num_sequences": len(seqs),
    }
    return EvalResult(cfg.task, setup.dataset, list(METRIC_KEYS), rows, per_frame, record, timer.summary())
