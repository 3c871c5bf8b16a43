"""Pose metrics: known answers, evo parity (evo is a test-only dependency), degenerate handling."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ttsa3r_jax.eval import pose_metrics as PM


def _random_traj(n, seed, step=0.3):
    rng = np.random.default_rng(seed)
    c2w = np.tile(np.eye(4), (n, 1, 1))
    c2w[:, :3, :3] = Rotation.from_rotvec(np.cumsum(rng.normal(0, 0.1, (n, 3)), axis=0)).as_matrix()
    c2w[:, :3, 3] = np.cumsum(rng.normal(0, step, (n, 3)), axis=0)
    return c2w


def _noisy(c2w, seed, rot_sigma=0.02, trans_sigma=0.05):
    rng = np.random.default_rng(seed)
    out = c2w.copy()
    out[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, rot_sigma, (len(c2w), 3))).as_matrix() @ c2w[:, :3, :3]
    out[:, :3, 3] += rng.normal(0, trans_sigma, (len(c2w), 3))
    return out


def _sim3(c2w, s, r, t):
    out = c2w.copy()
    out[:, :3, :3] = r @ c2w[:, :3, :3]
    out[:, :3, 3] = s * c2w[:, :3, 3] @ r.T + t
    return out


def test_known_sim3_gives_zero_errors():
    gt = _random_traj(40, 0)
    r = Rotation.from_rotvec([0.3, -1.2, 0.7]).as_matrix()
    pred = _sim3(gt, 0.37, r, np.array([4.0, -2.0, 1.0]))
    res = PM.evaluate_poses(pred, gt)
    assert not res.degenerate
    assert res.ate < 1e-9 and res.rpe_trans < 1e-9 and res.rpe_rot < 1e-6
    assert res.scale == pytest.approx(1 / 0.37, rel=1e-9)


def test_umeyama_recovers_sim3():
    x = np.random.default_rng(1).normal(size=(30, 3))
    r = Rotation.from_rotvec([0.1, 0.2, -2.5]).as_matrix()
    y = 2.5 * x @ r.T + [1, 2, 3]
    r_est, t_est, s_est = PM.umeyama_alignment(x, y)
    assert np.abs(r_est - r).max() < 1e-12 and abs(s_est - 2.5) < 1e-12
    assert np.abs(t_est - [1, 2, 3]).max() < 1e-12


def test_tum_round_trip():
    c2w = _random_traj(10, 2)
    back = PM.tum_to_c2w(PM.c2w_to_tum(c2w))
    assert np.abs(back - c2w).max() < 1e-12
    assert PM.c2w_to_tum(np.eye(4)[None])[0, 3] == 1.0  # qw first


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_matches_evo(seed):
    pytest.importorskip("evo")
    from evo import main_ape, main_rpe
    from evo.core.metrics import PoseRelation, Unit
    from evo.core.trajectory import PoseTrajectory3D

    n = 25 + 10 * seed
    gt = _random_traj(n, seed)
    r = Rotation.from_rotvec([0.5, 0.1, -0.3]).as_matrix()
    pred = _noisy(_sim3(gt, 3.0, r, np.array([1.0, 0.0, -2.0])), seed + 100)

    def traj(c2w):
        tum = PM.c2w_to_tum(c2w)
        return PoseTrajectory3D(
            positions_xyz=tum[:, :3], orientations_quat_wxyz=tum[:, 3:], timestamps=np.arange(n, dtype=float)
        )

    ref, est = traj(gt), traj(pred)
    # Same calls and order as the official eval_metrics (est is aligned in place by the APE call).
    ate = main_ape.ape(ref, est, pose_relation=PoseRelation.translation_part, align=True, correct_scale=True)
    kw = dict(align=True, correct_scale=True, delta=1, delta_unit=Unit.frames, rel_delta_tol=0.01, all_pairs=True)
    rot = main_rpe.rpe(ref, est, pose_relation=PoseRelation.rotation_angle_deg, **kw)
    trans = main_rpe.rpe(ref, est, pose_relation=PoseRelation.translation_part, **kw)
    ours = PM.evaluate_poses(pred, gt)
    for mine, theirs in ((ours.ate, ate), (ours.rpe_trans, trans), (ours.rpe_rot, rot)):
        ref_val = theirs.stats["rmse"]
        assert abs(mine - ref_val) <= 1e-6 * ref_val, (mine, ref_val)
    assert ours.ate > 1e-3 and ours.rpe_rot > 1e-2  # the comparison is not trivially zero


def test_degenerate_alignment_is_flagged_not_raised():
    gt = _random_traj(10, 4)
    pred = np.tile(np.eye(4), (10, 1, 1))  # all positions identical -> zero covariance
    res = PM.evaluate_poses(pred, gt)
    assert res.degenerate and "Degenerate" in res.reason and math.isnan(res.ate)
    good = PM.evaluate_poses(_noisy(gt, 5), gt)
    summary = PM.mean_over_sequences({"a": good, "b": res})
    assert summary["skipped"] == ["b"] and summary["num_sequences"] == 1
    assert summary["ate"] == float(f"{good.ate:.6f}")
    full = PM.mean_over_sequences({"a": good}, decimals=None)
    assert full["rpe_rot"] == good.rpe_rot


def test_bad_inputs():
    gt = _random_traj(5, 6)
    with pytest.raises(ValueError, match="predicted poses"):
        PM.evaluate_poses(gt[:4], gt)
    with pytest.raises(ValueError, match="4,4"):
        PM.evaluate_poses(gt[:, :3], gt)
    bad = gt.copy()
    bad[0, 0, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        PM.evaluate_poses(bad, gt)
