"""Camera-pose metrics (ATE, RPE translation, RPE rotation) as the official `eval/relpose` reports them.

The official code calls evo: APE on translations with Sim(3) Umeyama alignment (scale corrected),
which aligns the estimate IN PLACE; then two RPE calls (rotation angle in degrees, then translation;
delta 1 frame, all pairs), each of which re-runs the same alignment on the already aligned estimate.
This module reproduces that sequence in numpy float64 without evo.  Poses pass through unit
quaternions on both sides, as they do officially via the TUM format.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from ..geometry import quaternion_to_rotation, rotation_to_quaternion


class DegenerateAlignmentError(ValueError):
    """Raised by `umeyama_alignment` when the cross-covariance has rank < dim - 1 (evo's test)."""


@dataclass(frozen=True)
class PoseResult:
    """Per-sequence pose metrics; a degenerate alignment gives NaNs and degenerate=True."""

    ate: float
    rpe_trans: float
    rpe_rot: float
    num_poses: int
    scale: float = float("nan")
    degenerate: bool = False
    reason: str = ""


def umeyama_alignment(src: np.ndarray, dst: np.ndarray, with_scale: bool = True):
    """Least-squares Sim(3) (or SE(3)) mapping src (N,3) onto dst (N,3): dst ~ s R src + t.

    Returns (R, t, s). Degeneracy test as evo: fewer than dim-1 singular values of the
    cross-covariance above float64 eps (an absolute threshold) raises DegenerateAlignmentError.
    """
    x = np.asarray(src, dtype=np.float64)
    y = np.asarray(dst, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 2:
        raise ValueError(f"umeyama: need two (N,D) arrays of equal shape, got {x.shape} and {y.shape}")
    n, m = x.shape
    mx, my = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mx, y - my
    var_x = np.sum(xc * xc) / n
    cov = yc.T @ xc / n
    u, d, vt = np.linalg.svd(cov)
    if np.count_nonzero(d > np.finfo(d.dtype).eps) < m - 1:
        raise DegenerateAlignmentError("Degenerate covariance rank, Umeyama alignment is not possible")
    sign = np.ones(m)
    if np.linalg.det(u) * np.linalg.det(vt) < 0.0:
        sign[-1] = -1.0
    r = (u * sign) @ vt
    s = float(np.sum(d * sign) / var_x) if with_scale else 1.0
    t = my - s * (r @ mx)
    return r, t, s


def c2w_to_tum(c2w: np.ndarray) -> np.ndarray:
    """(N,4,4) camera-to-world -> (N,7) [x, y, z, qw, qx, qy, qz] (the official TUM layout)."""
    c2w = np.asarray(c2w, dtype=np.float64)
    return np.concatenate([c2w[:, :3, 3], rotation_to_quaternion(c2w[:, :3, :3])], axis=1)  # q: w first, w >= 0


def tum_to_c2w(tum: np.ndarray) -> np.ndarray:
    """(N,7) [x, y, z, qw, qx, qy, qz] -> (N,4,4); quaternions are normalised (as evo does)."""
    tum = np.asarray(tum, dtype=np.float64)
    if tum.ndim != 2 or tum.shape[1] != 7:
        raise ValueError(f"expected (N,7) TUM poses, got {tum.shape}")
    q = tum[:, 3:]
    out = np.tile(np.eye(4), (len(tum), 1, 1))
    out[:, :3, :3] = quaternion_to_rotation(q)  # scales by 2/|q|^2: the rotation of the normalised q
    out[:, :3, 3] = tum[:, :3]
    return out


def _check_poses(name: str, poses) -> np.ndarray:
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) == 0:
        raise ValueError(f"{name}: expected (N,4,4) camera-to-world poses, got {poses.shape}")
    if not np.all(np.isfinite(poses)):
        raise ValueError(f"{name}: poses contain NaN or inf")
    return poses


def _apply_sim3(pos: np.ndarray, rot: np.ndarray, r, t, s):
    return (s * pos) @ r.T + t, r @ rot  # evo: scale translations, then left-multiply SE(3)


def _rpe(ref_pos, ref_rot, est_pos, est_rot, delta: int = 1):
    """Relative pose errors for pairs (i, i+delta): E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j)."""
    i = np.arange(len(ref_pos) - delta)
    j = i + delta

    def rel(pos, rot):
        ri = rot[i].transpose(0, 2, 1)
        return ri @ rot[j], np.einsum("nab,nb->na", ri, pos[j] - pos[i])

    qr, qt = rel(ref_pos, ref_rot)
    pr, pt = rel(est_pos, est_rot)
    qr_inv = qr.transpose(0, 2, 1)
    e_rot = qr_inv @ pr
    e_trans = np.einsum("nab,nb->na", qr_inv, pt - qt)
    trans_err = np.linalg.norm(e_trans, axis=1)
    q = rotation_to_quaternion(e_rot)  # w >= 0: the angle is 2 atan2(|v|, w), in [0, 180] degrees
    rot_err = np.rad2deg(2.0 * np.arctan2(np.linalg.norm(q[:, 1:], axis=1), q[:, 0]))
    return trans_err, rot_err


def _rmse(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else float("nan")


def evaluate_poses(pred_c2w, gt_c2w, *, delta: int = 1) -> PoseResult:
    """ATE / RPE-trans / RPE-rot (deg) of a predicted trajectory against GT, official settings.

    pred_c2w, gt_c2w: (N,4,4) camera-to-world, frame-aligned (same N, same order).
    """
    pred = _check_poses("pred_c2w", pred_c2w)
    gt = _check_poses("gt_c2w", gt_c2w)
    if len(pred) != len(gt):
        raise ValueError(f"{len(pred)} predicted poses for {len(gt)} GT poses")
    pred, gt = tum_to_c2w(c2w_to_tum(pred)), tum_to_c2w(c2w_to_tum(gt))
    ref_pos, ref_rot = gt[:, :3, 3], gt[:, :3, :3]
    est_pos, est_rot = pred[:, :3, 3], pred[:, :3, :3]
    n = len(gt)
    try:
        r, t, s = umeyama_alignment(est_pos, ref_pos, with_scale=True)
        est_pos, est_rot = _apply_sim3(est_pos, est_rot, r, t, s)
        ate = _rmse(np.linalg.norm(ref_pos - est_pos, axis=1))
        # RPE rotation call: re-aligns (a near-identity Sim(3)) then measures.
        est_pos, est_rot = _apply_sim3(est_pos, est_rot, *umeyama_alignment(est_pos, ref_pos, True))
        rpe_rot = _rmse(_rpe(ref_pos, ref_rot, est_pos, est_rot, delta)[1])
        # RPE translation call: re-aligns again.
        est_pos, est_rot = _apply_sim3(est_pos, est_rot, *umeyama_alignment(est_pos, ref_pos, True))
        rpe_trans = _rmse(_rpe(ref_pos, ref_rot, est_pos, est_rot, delta)[0])
    except DegenerateAlignmentError as e:
        nan = float("nan")
        return PoseResult(nan, nan, nan, n, degenerate=True, reason=str(e))
    return PoseResult(ate, rpe_trans, rpe_rot, n, scale=float(s))


def mean_over_sequences(results: Mapping[str, PoseResult], decimals: int | None = 6) -> dict:
    """Plain mean over sequences, skipping degenerate ones (reported under 'skipped').

    decimals=6 reproduces the official average of values read back from 6-decimal text files;
    None averages the full-precision values.
    """
    used = {k: r for k, r in results.items() if not r.degenerate}
    skipped = sorted(k for k, r in results.items() if r.degenerate)
    out = {"num_sequences": len(used), "skipped": skipped}
    for key in ("ate", "rpe_trans", "rpe_rot"):
        vals = [getattr(r, key) for r in used.values()]
        if decimals is not None:
            vals = [float(f"{v:.{decimals}f}") for v in vals]
        out[key] = float(np.mean(vals)) if vals else float("nan")
    return out


POSE_KEYS = ("ate", "rpe_trans", "rpe_rot")


def score_poses(pred_c2w, gt_c2w) -> PoseResult:
    """:func:`evaluate_poses`, with a non-finite prediction reported as a skipped sequence instead of an abort."""
    if not np.all(np.isfinite(pred_c2w)):
        nan = float("nan")
        return PoseResult(nan, nan, nan, len(gt_c2w), degenerate=True, reason="non-finite predicted poses")
    return evaluate_poses(pred_c2w, gt_c2w)


def result_row(result: PoseResult) -> dict:
    """A sequence's row of a report."""
    return {
        "ate": result.ate,
        "rpe_trans": result.rpe_trans,
        "rpe_rot": result.rpe_rot,
        "num_poses": result.num_poses,
        "sim3_scale": result.scale,
        "degenerate": result.degenerate,
        "note": result.reason,
    }


def summarize(results: Mapping[str, PoseResult], decimals: int | None) -> dict:
    """A report's summary row: :func:`mean_over_sequences`, the skipped sequences counted and named."""
    avg = mean_over_sequences(results, decimals=decimals)
    out = {k: avg[k] for k in POSE_KEYS}
    out["num_sequences"] = avg["num_sequences"]
    out["skipped"] = len(avg["skipped"])
    if avg["skipped"]:
        empty = " (no sequence left: metrics NaN)" if not avg["num_sequences"] else ""
        out["note"] = "degenerate alignment, skipped: " + " ".join(avg["skipped"]) + empty
    return out


def weighted_procrustes(src, dst, weights) -> np.ndarray:
    """Rigid (R, t) minimising sum_i w_i |R src_i + t - dst_i|^2, as a (4,4) matrix (no scale).

    The official relpose ``--solve_pose`` fit (``weighted_procrustes(..., use_weights=True)``): weights
    normalised by sum |w| (+1e-16), weighted centroids, SVD of the weighted cross-covariance, and a sign
    flip of the last axis when the SVD's product is a reflection. Computed in float64.
    """
    a = np.asarray(src, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(dst, dtype=np.float64).reshape(-1, 3)
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    if a.shape != b.shape or w.shape[0] != a.shape[0]:
        raise ValueError(f"procrustes: {a.shape} source, {b.shape} target and {w.shape} weights")
    w = w / (np.abs(w).sum() + 1e-16)
    a_mean, b_mean = w @ a, w @ b
    h = (a - a_mean).T @ (w[:, None] * (b - b_mean))  # sum_i w_i a_i b_i^T
    u, _, vt = np.linalg.svd(h)
    z = np.eye(3)
    z[2, 2] = np.sign(np.linalg.det(u @ vt))
    r = vt.T @ z @ u.T
    out = np.eye(4)
    out[:3, :3] = r
    out[:3, 3] = b_mean - r @ a_mean
    return out


def solve_pose(pts_self, pts_world, conf_self, conf_world) -> np.ndarray:
    """Camera-to-world per frame (T,4,4) from the points: the official relpose ``--solve_pose``.

    Each frame's self-view points (T,H,W,3) are fitted rigidly onto its world points, weighted by
    log(conf_self) * log(conf) (the confidences are >= 1, so the weights are >= 0).
    """
    ps, pw = np.asarray(pts_self), np.asarray(pts_world)
    ws = np.log(np.asarray(conf_self, dtype=np.float64)) * np.log(np.asarray(conf_world, dtype=np.float64))
    if ps.shape != pw.shape or ps.shape[:-1] != ws.shape or ps.shape[-1] != 3:
        raise ValueError(f"solve_pose: points {ps.shape} / {pw.shape} and confidences {ws.shape} disagree")
    return np.stack([weighted_procrustes(ps[i], pw[i], ws[i]) for i in range(len(ps))])
