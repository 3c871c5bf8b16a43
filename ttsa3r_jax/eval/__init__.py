"""Evaluation metrics and dataset protocols matching the official CUT3R/TTT3R/TTSA3R `eval/` code."""

from .depth_metrics import align_depth, average_sequences, depth_metrics
from .pose_metrics import PoseResult, evaluate_poses, mean_over_sequences, umeyama_alignment
from .recon_metrics import accuracy, completion, icp_point_to_point, official_prealign, recon_metrics

__all__ = [
    "align_depth", "average_sequences", "depth_metrics",
    "PoseResult", "evaluate_poses", "mean_over_sequences", "umeyama_alignment",
    "accuracy", "completion", "icp_point_to_point", "official_prealign", "recon_metrics",
]
