"""The CUT3R training objective (stages 1-4 of the official recipe): ``ConfLoss(Regr3DPose(L21, '?avg_dis'),
alpha=0.2) + RGBLoss(MSE)``, written from the paper and the official loss definitions.

For one sequence of T views (own implementation; terms and constants as officially defined):

* Ground truth. ``X_self`` (the pixel's point in its own camera, from depth and intrinsics) and ``X_cross`` (the
  same point in the FIRST view's camera, the model's world frame).
* Scale normalisation (``avg_dis``). ``n = sum w |X| / (sum w + 1e-8)`` over the valid pixels of all self and
  cross point maps together, weighted by the PREDICTED log-confidences ``w = max(log c, 1e-3)`` (no gradient),
  clipped to >= 1e-3. The ground truth is divided by its own ``n_gt``; the prediction by ``n_gt`` too on metric
  data ('?' of '?avg_dis': metric-scale datasets keep their scale), else by its own ``n_pr``.
* Confidence-aware regression: per valid pixel ``l = |X_pr/n_pr - X_gt/n_gt|`` (L21: Euclidean), loss
  ``l c - alpha log c`` with the matching confidence (``conf_self`` for the self view, ``conf`` for the world
  frame); mean over a map's valid pixels; the 2T map losses averaged and doubled.
* Camera pose: the ground truth ``[t, q]`` of ``inv(P_0) P_i`` (q with real part >= 0), translations of both
  divided by their n; ``mean_i |t_pr - t_gt| + mean_i |q_pr - q_gt|``.
* RGB: mean squared error of the predicted colour against the input image in [-1, 1], averaged over views.

Total = confidence loss + pose loss + RGB loss.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..geometry import c2w_to_pose_encoding

ALPHA = 0.2
EPS = 1e-3


def points_in_camera(depth, intrinsics):
    """``(..., H, W)`` depth (camera z) and ``(..., 3, 3)`` K -> ``(..., H, W, 3)`` points in the camera frame."""
    H, W = depth.shape[-2:]
    v, u = jnp.meshgrid(jnp.arange(H, dtype=depth.dtype), jnp.arange(W, dtype=depth.dtype), indexing="ij")
    fx, fy = intrinsics[..., 0, 0, None, None], intrinsics[..., 1, 1, None, None]
    cx, cy = intrinsics[..., 0, 2, None, None], intrinsics[..., 1, 2, None, None]
    return jnp.stack([(u - cx) / fx * depth, (v - cy) / fy * depth, depth], axis=-1)


def _transform(mat, pts):
    """``(T, 4, 4)`` transforms applied to ``(T, H, W, 3)`` points."""
    return jnp.einsum("tij,thwj->thwi", mat[:, :3, :3], pts, precision="highest") + mat[:, None, None, :3, 3]


def relative_poses(cam_to_world):
    """``inv(P_0) P_i`` for ``(T, 4, 4)`` camera-to-world matrices (rigid inverse)."""
    r0, t0 = cam_to_world[0, :3, :3], cam_to_world[0, :3, 3]
    inv0 = jnp.eye(4, dtype=cam_to_world.dtype).at[:3, :3].set(r0.T).at[:3, 3].set(-r0.T @ t0)
    return jnp.einsum("ij,tjk->tik", inv0, cam_to_world, precision="highest")


def ground_truth(depth, intrinsics, cam_to_world):
    """``(X_self, X_cross, relative c2w)`` of one sequence: own-camera points, points in view 0's camera."""
    x_self = points_in_camera(depth, intrinsics)
    rel = relative_poses(cam_to_world)
    return x_self, _transform(rel, x_self), rel


def norm_factor(pts_self, pts_cross, valid, w_self, w_cross):
    """Confidence-weighted mean distance (``avg_dis``) over the valid pixels of both point maps of all views."""
    v = valid.astype(pts_self.dtype)
    num = jnp.sum(w_self * v * jnp.linalg.norm(pts_self, axis=-1)) + jnp.sum(
        w_cross * v * jnp.linalg.norm(pts_cross, axis=-1)
    )
    den = jnp.sum(w_self * v) + jnp.sum(w_cross * v)
    return num / (den + 1e-8)


def _masked_mean(x, mask):
    m = mask.astype(x.dtype)
    return jnp.sum(x * m) / jnp.maximum(jnp.sum(m), 1.0)


def cut3r_loss(pred: dict, gt: dict, metric: bool = True, alpha: float = ALPHA):
    """Loss of one sequence and its parts.

    ``pred``: ``pts3d_in_self_view``, ``conf_self``, ``pts3d_in_other_view``, ``conf`` (T, H, W[, 3]),
    ``camera_pose`` (T, 7) and ``rgb`` (T, H, W, 3) (the RGB term is skipped when ``rgb`` is absent).
    ``gt``: ``depth`` (T, H, W), ``intrinsics`` (T, 3, 3), ``cam_to_world`` (T, 4, 4), ``images`` (T, H, W, 3) in
    [-1, 1], optional ``valid`` (T, H, W) (default: depth > 0). ``metric``: the data has metric scale (the
    prediction is then divided by the ground truth's factor).
    Returns ``(total, parts)`` with parts ``conf_self``, ``conf_cross``, ``conf``, ``pose``, ``rgb``,
    ``regr_self``, ``regr_cross`` (plain mean distances, for monitoring) and the two norm factors.
    """
    depth = gt["depth"]
    valid = gt.get("valid", depth > 0)
    x_self, x_cross, rel = ground_truth(depth, gt["intrinsics"], gt["cam_to_world"])
    c_self, c_cross = pred["conf_self"], pred["conf"]
    w_self = jax.lax.stop_gradient(jnp.maximum(jnp.log(c_self), EPS))
    w_cross = jax.lax.stop_gradient(jnp.maximum(jnp.log(c_cross), EPS))
    n_gt = norm_factor(x_self, x_cross, valid, w_self, w_cross)
    p_self, p_cross = pred["pts3d_in_self_view"], pred["pts3d_in_other_view"]
    n_pr = n_gt if metric else norm_factor(p_self, p_cross, valid, w_self, w_cross)
    n_gt, n_pr = jnp.maximum(n_gt, EPS), jnp.maximum(n_pr, EPS)

    l_self = jnp.linalg.norm(p_self / n_pr - x_self / n_gt, axis=-1)
    l_cross = jnp.linalg.norm(p_cross / n_pr - x_cross / n_gt, axis=-1)
    per_view = jax.vmap(_masked_mean)
    conf_self = per_view(l_self * c_self - alpha * jnp.log(c_self), valid)  # (T,)
    conf_cross = per_view(l_cross * c_cross - alpha * jnp.log(c_cross), valid)
    conf = (jnp.sum(conf_self) + jnp.sum(conf_cross)) / (2 * conf_self.shape[0]) * 2.0

    gt_pose = c2w_to_pose_encoding(rel)
    pose_ok = (n_gt > EPS) & (n_pr > EPS)
    t_err = jnp.linalg.norm(pred["camera_pose"][:, :3] / n_pr - gt_pose[:, :3] / n_gt, axis=-1)
    q_err = jnp.linalg.norm(pred["camera_pose"][:, 3:] - gt_pose[:, 3:], axis=-1)
    pose = jnp.where(pose_ok, jnp.mean(t_err) + jnp.mean(q_err), 0.0)

    total = conf + pose
    parts = dict(
        conf_self=jnp.mean(conf_self),
        conf_cross=jnp.mean(conf_cross),
        conf=conf,
        pose=pose,
        pose_trans=jnp.mean(t_err),
        pose_rot=jnp.mean(q_err),
        regr_self=_masked_mean(l_self, valid),
        regr_cross=_masked_mean(l_cross, valid),
        norm_gt=n_gt,
        norm_pred=n_pr,
    )
    if "rgb" in pred:
        rgb = jnp.mean(jnp.mean((pred["rgb"] - gt["images"]) ** 2, axis=(1, 2, 3)))
        parts["rgb"] = rgb
        total = total + rgb
    parts["total"] = total
    return total, parts
