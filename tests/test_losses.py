"""The CUT3R training objective on cases with known values."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from ttsa3r_jax.geometry import c2w_to_pose_encoding
from ttsa3r_jax.synthetic import render_sequence
from ttsa3r_jax.training.losses import ALPHA, cut3r_loss, ground_truth, norm_factor, points_in_camera


@pytest.fixture(scope="module")
def seq():
    return render_sequence(3, 3, size=(16, 24))


def _perfect(seq, conf=1.0):
    x_self, x_cross, rel = ground_truth(
        jnp.asarray(seq["depth"]), jnp.asarray(seq["intrinsics"]), jnp.asarray(seq["cam_to_world"])
    )
    shape = seq["depth"].shape
    return dict(
        pts3d_in_self_view=x_self,
        pts3d_in_other_view=x_cross,
        conf_self=jnp.full(shape, conf),
        conf=jnp.full(shape, conf),
        camera_pose=c2w_to_pose_encoding(rel),
        rgb=jnp.asarray(seq["images"]),
    )


def _gt(seq):
    return {k: jnp.asarray(seq[k]) for k in ("depth", "intrinsics", "cam_to_world", "images")}


def test_ground_truth_points(seq):
    """Own-camera points re-project to their pixels; world-frame points of view 0 equal its own points; the
    world-frame points of every view, mapped with the view-0 pose, are the renderer's world points."""
    x_self, x_cross, rel = ground_truth(
        jnp.asarray(seq["depth"]), jnp.asarray(seq["intrinsics"]), jnp.asarray(seq["cam_to_world"])
    )
    K = seq["intrinsics"][0]
    x = np.asarray(x_self)
    u = x[..., 0] / x[..., 2] * K[0, 0] + K[0, 2]
    v = x[..., 1] / x[..., 2] * K[1, 1] + K[1, 2]
    np.testing.assert_allclose(u, np.broadcast_to(np.arange(24), u.shape), atol=1e-3)
    np.testing.assert_allclose(v, np.broadcast_to(np.arange(16)[:, None], v.shape), atol=1e-3)
    np.testing.assert_allclose(np.asarray(x_cross[0]), x[0], atol=1e-5)
    c2w = seq["cam_to_world"].astype(np.float64)
    world_from_self = np.einsum("tij,thwj->thwi", c2w[:, :3, :3], x) + c2w[:, None, None, :3, 3]
    world_from_cross = np.einsum("ij,thwj->thwi", c2w[0, :3, :3], np.asarray(x_cross)) + c2w[0, :3, 3]
    np.testing.assert_allclose(world_from_cross, world_from_self, atol=1e-4)
    np.testing.assert_allclose(np.asarray(rel[0]), np.eye(4), atol=1e-6)


def test_perfect_prediction_costs_only_the_confidence_prior(seq):
    total, parts = cut3r_loss(_perfect(seq, conf=1.0), _gt(seq))
    assert abs(float(total)) < 1e-5  # l = 0 and log(1) = 0
    total, parts = cut3r_loss(_perfect(seq, conf=np.e), _gt(seq))
    # every map: 0 * e - alpha * 1; the 2T maps averaged and doubled
    assert float(parts["conf"]) == pytest.approx(-2 * ALPHA, abs=1e-5)
    assert float(parts["pose"]) == pytest.approx(0.0, abs=1e-5)
    assert float(parts["rgb"]) == pytest.approx(0.0, abs=1e-12)


def test_norm_factor_is_confidence_weighted_mean_distance():
    pts_a = jnp.zeros((2, 1, 2, 3)).at[..., 2].set(jnp.array([[[1.0, 3.0]], [[5.0, 7.0]]]))
    w = jnp.array([[[1.0, 3.0]], [[0.0, 0.0]]])
    valid = jnp.array([[[True, True]], [[True, False]]])
    # self: distances 1, 3 (weights 1, 3), 5 (weight 0), 7 invalid; cross identical points, weights 2x
    got = norm_factor(pts_a, pts_a, valid, w, 2 * w)
    assert float(got) == pytest.approx((1 * 1 + 3 * 3 + 2 * (1 * 1 + 3 * 3)) / (4 + 8), rel=1e-6)


def test_scaled_prediction_metric_and_scale_invariant(seq):
    pred = _perfect(seq)
    pred = dict(
        pred, pts3d_in_self_view=2 * pred["pts3d_in_self_view"], pts3d_in_other_view=2 * pred["pts3d_in_other_view"]
    )
    # scale-invariant mode: a uniformly scaled prediction costs nothing
    _, parts = cut3r_loss(pred, _gt(seq), metric=False)
    assert float(parts["conf"]) == pytest.approx(0.0, abs=1e-5)
    # metric mode: the error is |2X - X| / n = |X| / n, n the mean distance over self and cross maps (conf 1:
    # all weights equal to the 1e-3 floor)
    _, parts = cut3r_loss(pred, _gt(seq), metric=True)
    x_self, x_cross, _ = ground_truth(
        jnp.asarray(seq["depth"]), jnp.asarray(seq["intrinsics"]), jnp.asarray(seq["cam_to_world"])
    )
    d_self = np.linalg.norm(np.asarray(x_self, np.float64), axis=-1)
    d_cross = np.linalg.norm(np.asarray(x_cross, np.float64), axis=-1)
    n = (d_self.sum() + d_cross.sum()) / (2 * d_self.size)
    expect = (d_self.mean(axis=(1, 2)).sum() + d_cross.mean(axis=(1, 2)).sum()) / n / (2 * 3) * 2
    assert float(parts["conf"]) == pytest.approx(expect, rel=1e-5)
    assert float(parts["norm_gt"]) == pytest.approx(n, rel=1e-5)


def test_pose_and_rgb_terms(seq):
    pred = _perfect(seq)
    _, parts0 = cut3r_loss(pred, _gt(seq))
    n = float(parts0["norm_gt"])
    theta = 0.4
    q = jnp.array([np.cos(theta / 2), 0.0, 0.0, np.sin(theta / 2)])
    pose = pred["camera_pose"].at[:, :3].add(jnp.array([3.0, 4.0, 0.0]) * n).at[:, 3:].set(q)
    gt_q = np.asarray(pred["camera_pose"][:, 3:])
    q_err = np.linalg.norm(gt_q - np.asarray(q), axis=-1).mean()
    _, parts = cut3r_loss(dict(pred, camera_pose=pose, rgb=pred["rgb"] * 0.5), _gt(seq))
    assert float(parts["pose_trans"]) == pytest.approx(5.0, rel=1e-5)
    assert float(parts["pose"]) == pytest.approx(5.0 + q_err, rel=1e-5)
    rgb_expect = np.mean((0.5 * seq["images"].astype(np.float64)) ** 2)
    assert float(parts["rgb"]) == pytest.approx(rgb_expect, rel=1e-5)
    # the first view's relative pose is the identity: zero rotation error there means q = (1, 0, 0, 0)
    np.testing.assert_allclose(gt_q[0], [1.0, 0.0, 0.0, 0.0], atol=1e-6)


def test_confidence_weighting_and_invalid_pixels(seq):
    pred = _perfect(seq, conf=2.0)
    pred["pts3d_in_self_view"] = pred["pts3d_in_self_view"] + jnp.array([0.0, 0.0, 1.0])
    gt = _gt(seq)
    _, parts = cut3r_loss(pred, gt)
    n = float(parts["norm_gt"])
    # self maps: error 1/n everywhere, times conf 2, minus alpha log 2; cross maps: -alpha log 2
    assert float(parts["conf_self"]) == pytest.approx(2.0 / n - ALPHA * np.log(2.0), rel=1e-5)
    assert float(parts["conf_cross"]) == pytest.approx(-ALPHA * np.log(2.0), abs=1e-5)
    # invalid pixels do not count: garbage there changes nothing
    valid = np.ones(seq["depth"].shape, bool)
    valid[:, :4] = False
    noisy = dict(pred, pts3d_in_self_view=pred["pts3d_in_self_view"].at[:, :4].add(100.0))
    _, a = cut3r_loss(pred, dict(gt, valid=jnp.asarray(valid)))
    _, b = cut3r_loss(noisy, dict(gt, valid=jnp.asarray(valid)))
    assert float(a["conf"]) == pytest.approx(float(b["conf"]), rel=1e-6)


def test_points_in_camera_principal_ray():
    K = jnp.array([[10.0, 0, 2], [0, 10.0, 1], [0, 0, 1]])
    pts = points_in_camera(jnp.full((3, 5), 4.0), K)
    np.testing.assert_allclose(np.asarray(pts[1, 2]), [0.0, 0.0, 4.0])
    np.testing.assert_allclose(np.asarray(pts[0, 4]), [0.8, -0.4, 4.0], rtol=1e-6)
