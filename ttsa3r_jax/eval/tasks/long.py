"""Long sequences (TTT3R): the same clips at increasing lengths, plus a reset baseline; error against length.

Depth benchmarks (Bonn, KITTI) are scored as :mod:`.video_depth` scores them, pose benchmarks (TUM, ScanNet) as
:mod:`.pose` does, at every length.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

from ...core.gates import DEFAULT_TAU, RULES
from ...core.spec import RunSpec
from ...errors import UserError
from ...provenance import load_model_cached
from .. import protocols as P
from ..common import TAU_RULES, EvalResult, Setting, Setup, Timer, base_protocol, check_dataset, progress
from ..depth_metrics import METRIC_KEYS, summarize_sequences
from ..pose_metrics import POSE_KEYS, result_row, score_poses, summarize
from ..predict import predict
from ..sequences import check_pose_gt, clip, load_depth_sequences, load_frames, load_pose_sequences, read_depth_gt
from .video_depth import check_align, score

KINDS = {"bonn": "depth", "kitti": "depth", "tum": "pose", "scannet": "pose"}
DATASETS = tuple(KINDS)
LENGTHS = {
    "bonn": P.BONN_LONG_LENGTHS,
    "kitti": P.KITTI_LONG_LENGTHS,
    "tum": P.TUM_LONG_LENGTHS,
    "scannet": P.SCANNET_LONG_LENGTHS,
}


@dataclasses.dataclass(frozen=True)
class Config:
    """``lengths``: the clip lengths scored (None: the dataset's official list). ``reset_baseline``: an extra row
    that resets every N frames with ``reset_baseline_update`` (None: none; the TTT3R README's baseline is CUT3R
    with --reset_interval 100, the defaults here). ``long_source``: prefix (run the longest clip once, score its
    prefixes) or folders (one run per length's prepared clip, as officially). ``align`` and ``pose_decimals`` as
    the video-depth and pose tasks have them."""

    task: ClassVar[str] = "long"
    setup: Setup
    spec: RunSpec = RunSpec()
    lengths: tuple[int, ...] | None = None
    reset_baseline: int | None = P.RESET_EVERY
    reset_baseline_update: str = "cut3r"  # the TTT3R long-sequence protocol's reset baseline, not a default rule
    long_source: str = "prefix"
    align: str = "scale"
    pose_decimals: int | None = 6

    def __post_init__(self):
        setup = self.setup
        check_dataset(self.task, setup.dataset, DATASETS)
        if self.long_source not in ("prefix", "folders"):
            raise UserError(f"long source must be 'prefix' or 'folders', got {self.long_source!r}")
        if self.spec.revisit > 1 and self.long_source == "prefix":
            # a prefix of the second pass over the longest clip has seen the whole clip in the first pass
            raise UserError("--revisit with 'long' needs --long-source folders (one run per length, as officially)")
        if self.lengths is not None:
            object.__setattr__(self, "lengths", tuple(self.lengths))
        if not self.scored_lengths or self.scored_lengths[0] < 2:
            raise UserError(f"long lengths must be integers >= 2, got {self.scored_lengths}")
        if self.reset_baseline_update not in RULES:
            raise UserError(
                f"unknown --reset-baseline-update {self.reset_baseline_update!r}; valid: {', '.join(RULES)}"
            )
        if self.kind == "depth":
            check_align(self.align)

    @property
    def kind(self) -> str:
        """'depth' or 'pose': how the dataset is scored."""
        return KINDS[self.setup.dataset]

    @property
    def scored_lengths(self) -> list[int]:
        return sorted(set(self.lengths or LENGTHS[self.setup.dataset]))

    @property
    def settings(self) -> list[Setting]:
        """The setup's settings and the reset baseline."""
        settings = list(self.setup.settings)
        if self.reset_baseline:
            rule = self.reset_baseline_update
            base = Setting(rule, DEFAULT_TAU if rule in TAU_RULES else None, self.reset_baseline)
            if base not in settings:
                settings.append(base)
        return settings


def load(cfg: Config) -> dict:
    """Every clip list by source length (one for prefix mode), so a missing folder fails before any model work."""
    lengths = cfg.scored_lengths
    loader = load_depth_sequences if cfg.kind == "depth" else load_pose_sequences
    sources = [lengths[-1]] if cfg.long_source == "prefix" else lengths
    return {length: loader(cfg.setup, length) for length in sources}


def run(cfg: Config, model=None) -> EvalResult:
    setup, kind, lengths, settings = cfg.setup, cfg.kind, cfg.scored_lengths, cfg.settings
    sources = load(cfg)
    model = model if model is not None else load_model_cached(setup.checkpoint)
    timer = Timer()
    per_seq: list[dict] = []
    results: dict = {}  # (setting index, length) -> list/dict of per-sequence results

    def score_length(seq, preds, gt_full, images_n, length):
        n = min(length, images_n)
        for i, (s, p) in enumerate(zip(settings, preds)):
            if kind == "depth":
                m = score(p["depth"][:n], gt_full[:n], P.long_depth_protocol(setup.dataset, length), cfg.align)
                results.setdefault((i, length), []).append(m)
            else:
                r = score_poses(p["cam_to_world"][:n], seq.c2w[:n])
                results.setdefault((i, length), {})[seq.name] = r
                m = result_row(r)
            per_seq.append({**s.columns, "length": length, "sequence": seq.name, "frames": n, **m})

    key = "depth" if kind == "depth" else "cam_to_world"
    for src_len, seqs in sources.items():
        for seq in progress(seqs, setup.progress, desc=f"{setup.dataset} L={src_len} sequences", unit="seq"):
            seq = clip(seq, src_len, setup.max_frames)
            images = load_frames(seq.image_paths, setup.size, setup.progress, desc=seq.name, crop=kind != "depth")
            gt_full = None
            if kind == "pose":
                check_pose_gt(seq, len(images))
            else:
                gt_full = read_depth_gt(seq, setup.dataset, len(images))
            preds = predict(model, images, cfg.spec, settings, [key], timer, setup.sweep)
            for length in lengths if cfg.long_source == "prefix" else [src_len]:
                score_length(seq, preds, gt_full, len(images), length)

    rows = []
    for i, s in enumerate(settings):
        for length in lengths:
            res = results.get((i, length), [] if kind == "depth" else {})
            summary = summarize_sequences(res) if kind == "depth" else summarize(res, cfg.pose_decimals)
            rows.append({**s.columns, "length": length, **summary})
    metric_keys = list(METRIC_KEYS) if kind == "depth" else list(POSE_KEYS)
    primary = ["Abs Rel", "δ < 1.25"] if kind == "depth" else list(POSE_KEYS)
    if kind == "depth":
        detail = P.depth_record(P.long_depth_protocol(setup.dataset, lengths[-1]), cfg.align)
        detail["frames"] = ", ".join(P.frames_text(P.long_depth_protocol(setup.dataset, L).frames) for L in lengths)
    else:
        detail = P.pose_record(P.long_pose_protocol(setup.dataset, lengths[-1]), cfg.pose_decimals)
        detail["frames"] = ", ".join(P.frames_text(P.long_pose_protocol(setup.dataset, L).frames) for L in lengths)
    detail["protocol"] = f"TTT3R long sequences ({setup.dataset}, {kind})"
    official = list(LENGTHS[setup.dataset])
    record = {
        **base_protocol(cfg.task, setup, cfg.spec, settings),
        **detail,
        "lengths": lengths,
        "official_lengths": official,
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
    if cfg.lengths and lengths != sorted(official):
        record["deviation_lengths"] = f"lengths {lengths} instead of the official {official}"
    if cfg.reset_baseline not in (None, 0, P.RESET_EVERY):
        record["deviation_reset"] = f"reset baseline every {cfg.reset_baseline} frames instead of {P.RESET_EVERY}"
    return EvalResult(cfg.task, setup.dataset, metric_keys, rows, per_seq, record, timer.summary(), primary, lengths)
