"""Loading the evaluated clips: the protocol's sequence lists, the user's selection and caps, and the frames.

The dataset layouts are read by :mod:`ttsa3r_jax.eval.datasets`; this module picks the sequences a run asks for
(``--sequences``, ``--max-sequences``), cuts clips to the protocol length and the user's ``--max-frames``, and
preprocesses the frames as the official launch of each task does.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from ..errors import UserError
from ..images import load_images, preprocess_frame
from . import common
from . import datasets as DS
from . import monodepth as MD
from . import protocols as P
from .common import Setup

DEPTH_DATASETS = ("sintel", "bonn", "kitti")
POSE_DATASETS = ("sintel", "tum", "scannet")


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
    frames = [prep(p, size=size) for p in common.progress(paths, progress, desc=desc, leave=False, unit="frame")]
    shapes = {f.shape for f in frames}
    if len(shapes) != 1:
        raise UserError(f"{desc}: frames preprocess to different sizes {sorted(shapes)}")
    return np.stack(frames)


def select(seqs: list, setup: Setup) -> list:
    """The sequences ``setup`` asks for (``sequences``, then the first ``max_sequences``), in the loader's order."""
    if setup.sequences:
        known = {s.name for s in seqs}
        missing = [n for n in setup.sequences if n not in known]
        if missing:
            raise UserError(f"unknown sequence(s) {', '.join(missing)}; available: {', '.join(sorted(known))}")
        seqs = [s for s in seqs if s.name in setup.sequences]
    if setup.max_sequences is not None:
        seqs = seqs[: setup.max_sequences]
    if not seqs:
        raise UserError(f"no sequences found under {setup.root}")
    return seqs


def named_subset(default: Sequence[str] | None, setup: Setup):
    """Sequence names handed to loaders that take a list, so unneeded sequences need not exist on disk."""
    if default is None:
        return None
    names = list(setup.sequences) if setup.sequences else list(default)
    return names[: setup.max_sequences] if setup.max_sequences is not None else names


def _sliced(seq: DS.EvalSequence, cut: slice) -> DS.EvalSequence:
    def part(x):
        return None if x is None else x[cut]

    return dataclasses.replace(
        seq,
        image_paths=seq.image_paths[cut],
        depth_paths=part(seq.depth_paths),
        c2w=part(seq.c2w),
        timestamps=part(seq.timestamps),
        pose_valid=part(seq.pose_valid),
        intrinsics=seq.intrinsics if seq.intrinsics is None or seq.intrinsics.ndim == 2 else seq.intrinsics[cut],
    )


def clip(seq: DS.EvalSequence, num: int | None, max_frames: int | None) -> DS.EvalSequence:
    """Cap a prepared clip at the protocol length (identity on correctly prepared data) and the user cap."""
    caps = [c for c in (num, max_frames) if c is not None]
    return seq if not caps else _sliced(seq, slice(None, min(caps)))


def stride(seq: DS.EvalSequence, k: int) -> DS.EvalSequence:
    """Every k-th frame and GT pose of a prepared clip (official --pose_eval_stride: filelist[::k], traj[::k])."""
    return seq if k == 1 else _sliced(seq, slice(None, None, k))


def load_depth_sequences(setup: Setup, num_frames: int) -> list[DS.EvalSequence]:
    """The video-depth benchmark's clips (Sintel, Bonn, KITTI) of ``num_frames`` prepared frames."""
    dataset = setup.dataset
    if dataset == "sintel":
        seqs = DS.load_sintel(setup.root, sequences=named_subset(P.SINTEL_SEQUENCES, setup), with_poses=False)
    elif dataset == "bonn":
        seqs = DS.load_bonn(setup.root, num_frames=num_frames, sequences=named_subset(P.BONN_SEQUENCES, setup))
    elif dataset == "kitti":
        seqs = DS.load_kitti(setup.root, num_frames=num_frames)
    else:
        raise UserError(f"no video-depth benchmark {dataset!r}; expected one of {', '.join(DEPTH_DATASETS)}")
    return select(seqs, setup)


def load_pose_sequences(setup: Setup, num_frames: int) -> list[DS.EvalSequence]:
    """The camera-pose benchmark's clips (Sintel, TUM, ScanNet) of ``num_frames`` prepared frames."""
    dataset = setup.dataset
    if dataset == "sintel":
        seqs = DS.load_sintel(setup.root, sequences=named_subset(P.SINTEL_SEQUENCES, setup), with_poses=True)
    elif dataset == "tum":
        seqs = DS.load_tum(setup.root, num_frames=num_frames)
    elif dataset == "scannet":
        seqs = DS.load_scannet(setup.root, num_frames=num_frames)
    else:
        raise UserError(f"no pose benchmark {dataset!r}; expected one of {', '.join(POSE_DATASETS)}")
    return select(seqs, setup)


def check_pose_gt(seq: DS.EvalSequence, n: int):
    """A clip of ``n`` images has ``n`` ground-truth poses."""
    if seq.c2w is None:
        raise UserError(f"{seq.name}: no ground-truth poses")
    if len(seq.c2w) != n:
        raise UserError(f"{seq.name}: {n} images but {len(seq.c2w)} ground-truth poses")


def read_depth_gt(seq: DS.EvalSequence, dataset: str, n: int) -> np.ndarray:
    """The clip's ground-truth depth maps, one per image of its ``n``."""
    gt = DS.read_depth_sequence(dataset, seq.depth_paths)
    if len(gt) != n:
        raise UserError(f"{seq.name}: {n} images but {len(gt)} GT depth maps")
    return gt
