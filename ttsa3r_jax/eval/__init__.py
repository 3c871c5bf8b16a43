"""Evaluation metrics and dataset protocols matching the official CUT3R/TTT3R/TTSA3R `eval/` code.

Drivers: tasks/ (one module per task, each with its Config), common (settings, Setup, EvalResult), sequences
(selection and frame loading), predict (the model on a clip), cli (``ttsa3r eval``), report (the output files).
Modules: depth_metrics (video and single-image depth), pose_metrics (ATE/RPE, the --solve-pose Procrustes fit),
recon_metrics (acc/comp/NC), protocols (official sequence lists, frame ranges, strides), datasets (loaders for the
data layouts), monodepth (the single-image benchmark's layouts), dumps (the official scripts' per-sequence files).
"""

from .depth_metrics import align_depth, average_frames, average_sequences, monodepth_metrics
from .pose_metrics import (
    PoseResult,
    evaluate_poses,
    mean_over_sequences,
    solve_pose,
    umeyama_alignment,
    weighted_procrustes,
)
from .recon_metrics import accuracy, completion, icp_point_to_point, mean_over_scenes, official_prealign

__all__ = [
    "align_depth",
    "average_sequences",
    "monodepth_metrics",
    "average_frames",
    "PoseResult",
    "evaluate_poses",
    "mean_over_sequences",
    "umeyama_alignment",
    "solve_pose",
    "weighted_procrustes",
    "accuracy",
    "completion",
    "icp_point_to_point",
    "mean_over_scenes",
    "official_prealign",
]
