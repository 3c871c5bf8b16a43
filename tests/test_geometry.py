"""Geometry helpers vs. the official demo post-processing goldens, plus round trips and pose chaining."""

from pathlib import Path

import jax
import numpy as np
import pytest

from ttsa3r_jax import geometry as geo

jax.config.update("jax_enable_x64", False)
jax.config.update("jax_default_matmul_precision", "highest")

FIXTURES = Path(__file__).resolve().parent / "fixtures"
MODE_FILES = ["tiny_dpt_cut3r", "tiny_dpt_ttt3r", "tiny_dpt_ttsa3r", "tiny_linear_cut3r", "tiny_linear_ttsa3r"]
RESET_FILES = ["tiny_dpt_cut3r_reset3", "tiny_dpt_ttt3r_reset3"]


def _load(name):
    return dict(np.load(FIXTURES / f"{name}.npz"))


def _errs(got, want):
    """(max abs, max rel) error. rel divides by |want| floored at 1e-3 * max|want| (and 1e-12), so entries that are
    float32 rounding noise around zero (e.g. 1e-7 off-diagonal terms) do not dominate the relative error."""
    got = np.asarray(got, np.float64)
    want = np.asarray(want, np.float64)
    assert got.shape == want.shape, (got.shape, want.shape)
    diff = np.abs(got - want)
    floor = max(1e-3 * float(np.abs(want).max()), 1e-12)
    return float(diff.max()), float((diff / np.maximum(np.abs(want), floor)).max())


def _random_quats(n, seed):
    q = np.random.default_rng(seed).normal(size=(n, 4)).astype(np.float32)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[:, :1] < 0, -q, q)


def _random_c2w(n, seed, scale=1.0):
    rng = np.random.default_rng(seed + 1)
    t = (scale * rng.normal(size=(n, 3))).astype(np.float32)
    return np.array(geo.pose_encoding_to_c2w(np.concatenate([t, _random_quats(n, seed)], -1)))


# ------------------------------------------------------------------ demo goldens


@pytest.mark.parametrize("name", MODE_FILES)
def test_demo_c2w(name):
    d = _load(name)
    abs_e, rel_e = _errs(geo.pose_encoding_to_c2w(d["camera_pose"]), d["demo_c2w"])
    print(f"{name} demo_c2w max abs {abs_e:.3g} max rel {rel_e:.3g}")
    # XLA fuses 1 - s*(y*y + z*z) (possibly with FMA), torch rounds every op: 1-2 ulp of 1.0 on cancelling entries
    assert abs_e <= 3e-7 and rel_e <= 3e-4, (abs_e, rel_e)


def test_demo_world_points():
    d = _load("tiny_dpt_cut3r")
    c2w = geo.pose_encoding_to_c2w(d["camera_pose"])
    abs_e, rel_e = _errs(geo.transform_points(c2w, d["pts3d_in_self_view"]), d["demo_world_pts"])
    print(f"demo_world_pts max abs {abs_e:.3g} max rel {rel_e:.3g}")
    assert abs_e <= 2e-6 and rel_e <= 1e-4, (abs_e, rel_e)


@pytest.mark.parametrize("name", MODE_FILES + RESET_FILES)
def test_demo_focal_and_intrinsics(name):
    d = _load(name)
    pts = d["pts3d_in_self_view"]
    if "kept_after_demo" in d:
        pts = pts[d["kept_after_demo"]]
    H, W = pts.shape[1:3]
    focal = np.asarray(jax.jit(geo.estimate_focal_weiszfeld)(pts))
    want = d["demo_focal"]
    clipped = want == 0
    assert np.all(focal[clipped] == 0)
    assert (~clipped).any()
    abs_e, rel_e = _errs(focal[~clipped], want[~clipped])
    assert rel_e <= 1e-5, (abs_e, rel_e)
    K = geo.intrinsics_from_focal(focal, H, W)
    abs_e, _ = _errs(K, d["demo_intrinsics"])
    assert abs_e <= 1e-8 + 1e-4 * want.max()
    assert np.array_equal(np.asarray(geo.intrinsics_from_focal(want, H, W)), d["demo_intrinsics"])
    assert np.array_equal(d["demo_pp"][0], [W // 2, H // 2])


def test_focal_synthetic_both_modes():
    d = _load("focal_synthetic_golden")
    pts, pp = d["pts3d"], d["pp"]
    for fn, key in ((geo.estimate_focal_weiszfeld, "focal_weiszfeld"), (geo.estimate_focal_median, "focal_median")):
        got = fn(pts, pp)
        abs_e, rel_e = _errs(got, d[key])
        assert rel_e <= 2e-6, (key, abs_e, rel_e)
        # pp given here equals the default (W//2, H//2)
        assert _errs(fn(pts), d[key])[1] <= 2e-6
    assert np.allclose(d["focal_weiszfeld"], d["focal_used_to_make_pts"], rtol=1e-3)
    assert np.array_equal(
        np.asarray(geo.estimate_focal(pts, pp, mode="median")), np.asarray(geo.estimate_focal_median(pts, pp))
    )
    # fewer Weiszfeld iterations move the estimate (the iteration count is honoured)
    assert not np.array_equal(np.asarray(geo.estimate_focal(pts, pp, iters=0)), np.asarray(geo.estimate_focal(pts, pp)))
    with pytest.raises(ValueError, match="focal mode"):
        geo.estimate_focal(pts, pp, mode="mean")


def test_focal_clipping_and_batching():
    d = _load("focal_synthetic_golden")
    pts = d["pts3d"]
    base = 96 / (2 * np.tan(np.deg2rad(30)))
    got = np.asarray(geo.estimate_focal_weiszfeld(pts, min_focal=0.6, max_focal=1.0))
    want = np.clip(d["focal_weiszfeld"], 0.6 * base, 1.0 * base)
    assert _errs(got, want)[1] <= 2e-6 and got.min() == np.float32(0.6 * base)
    batched = np.asarray(geo.estimate_focal_weiszfeld(np.stack([pts, pts[::-1]])))
    assert batched.shape == (2, 3)
    assert _errs(batched[1], batched[0][::-1])[0] == 0.0


def test_focal_median_ignores_nan_votes_lower_middle():
    torch = pytest.importorskip("torch")
    d = _load("focal_synthetic_golden")
    pts = d["pts3d"][:1].copy()
    pts[0, 24, 48] = 0.0  # at the principal point with x=y=z=0: both votes are 0/0 = NaN
    pts[0, 3, 48, 0] = 0.0  # u = 0, x = 0: NaN vote
    pts[0, 5, 7, 1] = 0.0  # v != 0, y = 0: inf vote (kept, like torch.nanmedian)
    H, W = pts.shape[1:3]
    u = np.arange(W, dtype=np.float32)[None, :] - np.float32(48)
    v = np.arange(H, dtype=np.float32)[:, None] - np.float32(24)
    with np.errstate(divide="ignore", invalid="ignore"):
        votes = np.concatenate(
            [((u * pts[0, ..., 2]) / pts[0, ..., 0]).ravel(), ((v * pts[0, ..., 2]) / pts[0, ..., 1]).ravel()]
        )
    assert np.isnan(votes).sum() == 3 and np.isinf(votes).sum() == 1
    want = torch.nanmedian(torch.from_numpy(votes)).item()
    assert float(geo.estimate_focal_median(pts, np.array([[48.0, 24.0]], np.float32))[0]) == want


def test_depth_from_pts3d():
    d = _load("tiny_dpt_cut3r")
    assert np.array_equal(np.asarray(geo.depth_from_pts3d(d["pts3d_in_self_view"])), d["pts3d_in_self_view"][..., 2])


# ------------------------------------------------------------------ pose encodings and transforms


def test_pose_encoding_round_trip():
    q = _random_quats(256, 0)
    # include awkward rotations: identity, 180 deg about each axis (w = 0), near-180 deg
    q[:4] = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
    q[4] = np.array([1e-4, 0.6, 0.8, 0.0], np.float32) / np.linalg.norm([1e-4, 0.6, 0.8, 0.0])
    t = np.random.default_rng(1).normal(size=(256, 3)).astype(np.float32)
    enc = np.concatenate([t, q], -1)
    c2w = geo.pose_encoding_to_c2w(enc)
    back = np.asarray(jax.jit(geo.c2w_to_pose_encoding)(c2w))
    assert np.all(back[:, 3] >= 0)
    # w = 0 quaternions are only defined up to sign
    sign = np.where(np.sum(back[:, 3:] * q, -1, keepdims=True) < 0, -1.0, 1.0)
    assert _errs(back[:, 3:] * sign, q)[0] <= 2e-6
    assert _errs(back[:, :3], t)[0] == 0.0
    assert _errs(geo.pose_encoding_to_c2w(back), c2w)[0] <= 2e-6
    # golden encodings are standardised (w >= 0, unit): decoding then encoding returns them
    for name in MODE_FILES + RESET_FILES:
        d = _load(name)
        assert _errs(geo.c2w_to_pose_encoding(geo.pose_encoding_to_c2w(d["camera_pose"])), d["camera_pose"])[0] <= 2e-6
    # batched leading dims and the (3, 4) form
    assert geo.pose_encoding_to_c2w(enc.reshape(16, 16, 7)).shape == (16, 16, 4, 4)
    assert np.array_equal(np.asarray(geo.c2w_to_pose_encoding(c2w[:, :3])), np.asarray(geo.c2w_to_pose_encoding(c2w)))
    with pytest.raises(ValueError, match="7 values"):
        geo.pose_encoding_to_c2w(np.zeros((3, 6), np.float32))


def test_unnormalised_quaternion_is_scaled_out():
    q = _random_quats(8, 3)
    t = np.zeros((8, 3), np.float32)
    a = geo.pose_encoding_to_c2w(np.concatenate([t, q], -1))
    b = geo.pose_encoding_to_c2w(np.concatenate([t, 3.0 * q], -1))
    assert _errs(a, b)[0] <= 1e-6


def test_transform_points_batched():
    c2w = _random_c2w(4, 5)
    pts = np.random.default_rng(2).normal(size=(4, 5, 6, 3)).astype(np.float32)
    want = np.einsum("bij,bhwj->bhwi", c2w[:, :3, :3].astype(np.float64), pts) + c2w[:, None, None, :3, 3]
    assert _errs(geo.transform_points(c2w, pts), want)[0] <= 2e-6
    assert _errs(geo.transform_points(c2w[0], pts[0]), want[0])[0] <= 2e-6
    assert _errs(geo.transform_points(c2w[:, :3], pts), want)[0] <= 2e-6
    assert _errs(geo.transform_points(c2w, pts[:, 0, 0]), want[:, 0, 0])[0] <= 2e-6
    inv = geo.invert_rigid(c2w)
    assert _errs(geo.transform_points(inv, geo.transform_points(c2w, pts)), pts)[0] <= 2e-5
    with pytest.raises(ValueError):
        geo.transform_points(c2w, pts[:3])


# ------------------------------------------------------------------ chaining across resets


@pytest.mark.parametrize("name", RESET_FILES)
def test_chain_ttt3r_demo_matches_golden(name):
    d = _load(name)
    kept = geo.ttt3r_demo_kept_views(d["reset_flag"])
    assert np.array_equal(kept, d["kept_after_demo"])
    c2w = geo.pose_encoding_to_c2w(d["camera_pose"])[kept]
    got = jax.jit(geo.chain_reset_poses_ttt3r_demo)(c2w, d["reset_flag"][kept])
    abs_e, rel_e = _errs(got, d["demo_c2w"])
    assert abs_e <= 1e-6 and rel_e <= 1e-4, (abs_e, rel_e)
    # and the chaining is not a no-op on these files
    assert _errs(c2w, d["demo_c2w"])[0] > 1e-2


def _local_chunks(global_c2w, reset_after, anchors):
    """Re-express a global trajectory per chunk: L(t) = anchor_k @ inv(G(t_k)) @ G(t) (anchor_k = L(t_k))."""
    T = len(global_c2w)
    starts = [0] + [t + 1 for t in range(T - 1) if reset_after[t]]
    local = np.empty(global_c2w.shape, np.float64)
    for k, s in enumerate(starts):
        e = starts[k + 1] if k + 1 < len(starts) else T
        rel = np.linalg.inv(global_c2w[s].astype(np.float64))
        for t in range(s, e):
            local[t] = anchors[k] @ rel @ global_c2w[t] if k > 0 else global_c2w[t]
    return local.astype(np.float32), starts


def test_chain_anchored_recovers_global_trajectory():
    T = 9
    reset_after = np.zeros(T, bool)
    reset_after[[2, 5]] = True
    glob = _random_c2w(T, 11, scale=2.0)
    # new chunks: first frame same camera as the previous one (as with the duplicated reset view)
    for s in (3, 6):
        glob[s] = glob[s - 1]
    anchors = _random_c2w(3, 12)  # arbitrary local pose of each chunk's first frame
    local, _ = _local_chunks(glob, reset_after, anchors)
    assert _errs(local, glob)[0] > 0.1
    got = jax.jit(geo.chain_reset_poses)(local, reset_after)
    assert _errs(got, glob)[0] <= 2e-5
    # identity when there are no resets; a reset flag on the last frame changes nothing either
    assert np.array_equal(np.asarray(geo.chain_reset_poses(local, np.zeros(T, bool))), local)
    last_only = np.zeros(T, bool)
    last_only[-1] = True
    assert np.array_equal(np.asarray(geo.chain_reset_poses(local, last_only)), local)
    # leading batch dims
    batched = geo.chain_reset_poses(np.stack([local, local]), np.stack([reset_after, np.zeros(T, bool)]))
    assert _errs(batched[0], glob)[0] <= 2e-5 and np.array_equal(np.asarray(batched[1]), local)


def test_chain_variants_agree_when_duplicate_pose_is_identity():
    # views with duplicates: reset at view 2 and 6, duplicates at 3 and 7 have identity local pose
    V = 10
    reset_flag = np.zeros(V, bool)
    reset_flag[[2, 6]] = True
    c2w = _random_c2w(V, 21)
    c2w[[3, 7]] = np.eye(4, dtype=np.float32)
    kept = geo.ttt3r_demo_kept_views(reset_flag)
    demo = geo.chain_reset_poses_ttt3r_demo(c2w[kept], reset_flag[kept])
    anchored = geo.chain_reset_poses(c2w, reset_flag)[kept]
    assert _errs(anchored, demo)[0] <= 2e-5
    # with a non-identity duplicate pose they differ: the anchored variant divides it out
    c2w[3] = _random_c2w(1, 22)[0]
    demo2 = geo.chain_reset_poses_ttt3r_demo(c2w[kept], reset_flag[kept])
    anchored2 = geo.chain_reset_poses(c2w, reset_flag)[kept]
    assert _errs(anchored2, demo2)[0] > 1e-2
    assert _errs(anchored2[:3], demo2[:3])[0] == 0.0  # before the first reset nothing changes


def test_chain_input_errors():
    with pytest.raises(ValueError):
        geo.chain_reset_poses(np.zeros((4, 4, 4), np.float32), np.zeros(3, bool))
    with pytest.raises(ValueError):
        geo.chain_reset_poses_ttt3r_demo(np.zeros((4, 3, 4), np.float32), np.zeros(4, bool))
    with pytest.raises(ValueError):
        geo.ttt3r_demo_kept_views(np.zeros((2, 2), bool))


def test_chain_single_frame():
    c2w = _random_c2w(1, 30)
    assert np.array_equal(np.asarray(geo.chain_reset_poses(c2w, np.ones(1, bool))), c2w)
    assert np.array_equal(np.asarray(geo.chain_reset_poses_ttt3r_demo(c2w, np.ones(1, bool))), c2w)
