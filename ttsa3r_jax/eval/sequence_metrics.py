"""Scores of one sequence against exact ground truth (the synthetic sequences of training, its held-out
evaluation and ``ttsa3r demo``): depth Abs Rel and delta < 1.25 after ONE median scale for the whole sequence, and
the trajectory ATE after a Sim(3) Umeyama alignment (:mod:`.pose_metrics`), also in percent of the trajectory's
extent (the largest distance between two ground-truth camera centres)."""

from __future__ import annotations

import numpy as np

from .pose_metrics import evaluate_poses, umeyama_alignment


def depth_errors(pred_depth, gt_depth):
    """``(overall, per_frame)`` Abs Rel and delta<1.25 after one median scale (gt / pred medians)."""
    pred = np.asarray(pred_depth, np.float64)
    gt = np.asarray(gt_depth, np.float64)
    mask = gt > 0
    scale = np.median(gt[mask]) / max(float(np.median(pred[mask])), 1e-12)
    p = np.maximum(pred * scale, 1e-5)

    def metrics(pp, gg):
        return dict(
            abs_rel=float(np.mean(np.abs(pp - gg) / gg)), delta=float(np.mean(np.maximum(pp / gg, gg / pp) < 1.25))
        )

    per_frame = [metrics(p[t][mask[t]], gt[t][mask[t]]) for t in range(len(gt))]
    return dict(metrics(p[mask], gt[mask]), scale=float(scale)), per_frame


def in_first_camera(c2w) -> np.ndarray:
    """Camera-to-world poses re-expressed in the first camera's frame (the model's world frame), float64."""
    c2w = np.asarray(c2w, np.float64)
    return np.linalg.inv(c2w[0]) @ c2w


def trajectory_errors(pred_c2w, gt_c2w):
    """``ate`` (metres, after Sim(3) alignment), ``ate_pct`` (of the ground truth's ``extent``) and ``extent``."""
    gt = in_first_camera(gt_c2w)
    centres = gt[:, :3, 3]
    extent = float(np.max(np.linalg.norm(centres[:, None] - centres[None], axis=-1)))
    res = evaluate_poses(np.asarray(pred_c2w, np.float64), gt)
    pct = 100.0 * res.ate / extent if extent > 0 and np.isfinite(res.ate) else float("nan")
    return dict(ate=float(res.ate), ate_pct=float(pct), extent=extent)


def ate_alignment(pred_c2w, gt_c2w):
    """``(R, t, s)`` of the ATE: the Sim(3) Umeyama alignment of the predicted camera centres onto the ground
    truth's (first camera as world frame), ``gt ~ s R pred + t``, as :func:`trajectory_errors` computes it."""
    gt = in_first_camera(gt_c2w)
    return umeyama_alignment(np.asarray(pred_c2w, np.float64)[:, :3, 3], gt[:, :3, 3], with_scale=True)


def aligned_position_errors(pred_c2w, gt_c2w) -> np.ndarray:
    """Per-frame camera-centre error (metres) after the Sim(3) Umeyama alignment of the predicted centres onto the
    ground truth's (first camera as world frame, as :func:`trajectory_errors`); its RMS is the ATE."""
    gt = in_first_camera(gt_c2w)
    est = np.asarray(pred_c2w, np.float64)[:, :3, 3]
    r, t, s = ate_alignment(pred_c2w, gt_c2w)
    return np.linalg.norm(gt[:, :3, 3] - ((s * est) @ r.T + t), axis=1)


def ground_truth_in_prediction_frame(pred_c2w, gt_c2w) -> np.ndarray:
    """(T, 4, 4) ground-truth poses moved into the prediction's world by the inverse of :func:`ate_alignment`
    (centres ``R^T (c - t) / s``, rotations ``R^T Q``), so both trajectories can be drawn in one frame; the
    distances there are the ATE's errors divided by ``s``."""
    gt = in_first_camera(gt_c2w)
    r, t, s = ate_alignment(pred_c2w, gt_c2w)
    out = gt.copy()
    out[:, :3, :3] = r.T @ gt[:, :3, :3]
    out[:, :3, 3] = ((gt[:, :3, 3] - t) @ r) / s
    return out
