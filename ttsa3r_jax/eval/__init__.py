"""Evaluation metrics and dataset protocols matching the official CUT3R/TTT3R/TTSA3R `eval/` code.

Modules: depth_metrics (video depth), pose_metrics (ATE/RPE), recon_metrics (acc/comp/NC),
protocols (official sequence lists, frame ranges, strides), datasets (loaders for the data layouts).
"""

from .depth_metrics import align_depth, average_sequences
from .pose_metrics import PoseResult, evaluate_poses, mean_over_sequences, umeyama_alignment
from .recon_metrics import accuracy, completion, icp_point_to_point, mean_over_scenes, official_prealign

__all__ = [
    "align_depth", "average_sequences",
    "PoseResult", "evaluate_poses", "mean_over_sequences", "umeyama_alignment",
    "accuracy", "completion", "icp_point_to_point", "mean_over_scenes", "official_prealign",
]
