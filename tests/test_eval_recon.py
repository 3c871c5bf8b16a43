"""Reconstruction metrics: distances, normals, ICP (numpy fallback and open3d parity), pre-alignment."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ttsa3r_jax.eval import recon_metrics as R


def _sparse_cloud(n=400, seed=0):
    """Points on a jittered 3D grid of spacing 0.5: every pair at least 0.4 apart."""
    rng = np.random.default_rng(seed)
    g = np.stack(np.meshgrid(*[np.arange(8)] * 3, indexing="ij"), -1).reshape(-1, 3)[:n].astype(float)
    return g * 0.5 + rng.uniform(-0.05, 0.05, g.shape)


def _surface(n=3000, seed=0):
    """Points on a smooth non-symmetric height field z = f(x, y)."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-1, 1, (n, 2))
    z = 0.3 * np.sin(2 * xy[:, 0]) + 0.2 * xy[:, 1] ** 2 + 0.1 * xy[:, 0] * xy[:, 1]
    return np.column_stack([xy, z])


def test_identical_clouds_are_perfect():
    pts = _surface()
    out = R.recon_metrics(pts, pts, backend="numpy")
    assert max(out["acc"], out["comp"], out["acc_med"], out["comp_med"]) < 1e-12  # ICP: ~identity
    assert out["nc1"] == pytest.approx(1.0, abs=1e-12) and out["nc"] == pytest.approx(1.0, abs=1e-12)


def test_shifted_cloud_distance_equals_shift():
    pts = _sparse_cloud()
    shift = np.array([0.0, 0.03, 0.04])  # |shift| = 0.05, well below half the point spacing
    acc, acc_med = R.accuracy(pts, pts + shift)
    comp, comp_med = R.completion(pts, pts + shift)
    for v in (acc, acc_med, comp, comp_med):
        assert v == pytest.approx(0.05, abs=1e-12)


def test_plane_normals():
    rng = np.random.default_rng(1)
    n = np.array([1.0, 2.0, 2.0]) / 3.0
    basis = np.linalg.svd(n[None])[2][1:]
    pts = rng.uniform(-1, 1, (500, 2)) @ basis + 5.0
    normals = R.estimate_normals(pts, backend="numpy")
    assert np.abs(np.abs(normals @ n) - 1).max() < 1e-10


def _small_motion():
    t = np.eye(4)
    t[:3, :3] = Rotation.from_rotvec(np.deg2rad([1.0, -2.0, 1.5])).as_matrix()
    t[:3, 3] = [0.02, -0.01, 0.015]
    return t


@pytest.mark.parametrize("backend", ["numpy", "open3d"])
def test_icp_recovers_small_rigid_motion(backend):
    if backend == "open3d" and not R.has_open3d():
        pytest.skip("open3d not importable")
    target = _surface(4000, 2)
    motion = _small_motion()
    source = target @ motion[:3, :3].T + motion[:3, 3]
    trans, fitness, rmse = R.icp_point_to_point(source, target, 0.1, backend=backend, max_iteration=100)
    assert fitness == 1.0 and rmse < 1e-6
    assert np.abs(trans @ motion - np.eye(4)).max() < 1e-6


@pytest.mark.skipif(not R.has_open3d(), reason="open3d not importable")
def test_numpy_fallback_matches_open3d():
    rng = np.random.default_rng(3)
    gt = _surface(3000, 4)
    motion = _small_motion()
    pred = gt @ motion[:3, :3].T + motion[:3, 3] + rng.normal(0, 0.005, gt.shape)
    t_np, f_np, r_np = R.icp_point_to_point(pred, gt, 0.1, backend="numpy")
    t_o3, f_o3, r_o3 = R.icp_point_to_point(pred, gt, 0.1, backend="open3d")
    assert np.abs(t_np - t_o3).max() < 1e-9 and abs(f_np - f_o3) < 1e-12 and abs(r_np - r_o3) < 1e-9
    n_np = R.estimate_normals(pred, backend="numpy")
    n_o3 = R.estimate_normals(pred, backend="open3d")
    assert np.abs(np.abs(np.sum(n_np * n_o3, axis=1)) - 1).max() < 1e-6
    m_np = R.recon_metrics(pred, gt, backend="numpy")
    m_o3 = R.recon_metrics(pred, gt, backend="open3d")
    for k in R.RECON_KEYS:
        assert abs(m_np[k] - m_o3[k]) <= 1e-6 * max(1.0, abs(m_o3[k])), k


def _scene(t=3, h=240, w=256, seed=5):
    rng = np.random.default_rng(seed)
    ys, xs = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    depth = 2.0 + 0.5 * np.sin(xs / 40.0)[None] + rng.uniform(0, 0.2, (t, h, w))
    cam = np.stack([(xs - w / 2) / 200.0 * depth, (ys - h / 2) / 200.0 * depth, depth], -1)  # (t,h,w,3)
    c2w = np.eye(4)
    c2w[:3, :3] = Rotation.from_rotvec([0.2, -0.4, 0.1]).as_matrix()
    c2w[:3, 3] = [1.0, -0.5, 2.0]
    world = cam @ c2w[:3, :3].T + c2w[:3, 3]
    valid = rng.uniform(size=(t, h, w)) > 0.1
    return cam.astype(np.float32), world.astype(np.float32), valid, c2w


def test_official_prealign_removes_scale_and_z_shift():
    cam, world, valid, c2w = _scene()
    pred = 0.25 * cam + np.array([0.0, 0.0, 3.0], np.float32)  # wrong scale and depth offset
    p, g = R.official_prealign(pred, world, valid, c2w)
    assert p.shape == g.shape == (int(valid[:, 8:232, 16:240].sum()), 3)
    assert np.abs(p - g).max() < 1e-4
    # An x offset is NOT removed by the official pre-alignment (median z shift only).
    p2, g2 = R.official_prealign(pred + np.array([0.5, 0, 0], np.float32), world, valid, c2w)
    assert np.abs(p2 - g2).max() > 0.1


def test_bad_inputs_and_mean():
    cam, world, valid, c2w = _scene(h=200)
    with pytest.raises(ValueError, match="centre crop"):
        R.official_prealign(cam, world, valid, c2w)
    with pytest.raises(ValueError, match="backend"):
        R.icp_point_to_point(np.zeros((3, 3)), np.zeros((3, 3)), backend="torch")
    with pytest.raises(ValueError, match=r"\(N,3\)"):
        R.accuracy(np.zeros((3, 2)), np.zeros((3, 3)))
    rows = [{k: 1.0 for k in R.RECON_KEYS}, {k: 3.0 for k in R.RECON_KEYS}]
    assert R.mean_over_scenes(rows)["acc"] == 2.0
