"""Global alignment (``ttsa3r_jax.global_alignment``) against the official ``demo_ga.py`` + ``cloud_opt.dust3r_opt``.

Goldens: ``fixtures/ga/`` (copied unchanged from the official runs; its README documents every fact and
``sensitivity_report.json`` how far the official code moves under 1 ulp-level perturbations). Cases: ``synpnp``
(ga_synthetic_pnp.npz, the main test: synthetic scene, PnP branch), ``syn`` (ga_synthetic.npz: same scene,
confidences <= 3, PnP skipped, identity fallback) and ``tiny`` (ga_tiny_model.npz: the official model on
tiny_dpt.pth and 4 frames, degenerate geometry).

Bars (all max-abs or max-rel, never means), and why:
* bookkeeping (sequences, edge order, tree, which array each focal came from, PnP pattern): exact.
* MST initialisation: tight (README "Suggested tolerances": the init is well conditioned, the official code's own
  variants move it by <= 1.3e-5): scores rel 1e-6, focals rel 1e-5, depth rel 1e-5, 4x4 poses abs 1e-5, loss at the
  init state rel 1e-5. Case ``tiny`` init depths: rel 1e-2 (ill-conditioned: 1e-7 input perturbations of the
  official code itself move them by 1.6e-3..3.2e-3, 1e-5 ones by 7.3e-3; sensitivity_report tiny p7a/p7b/p5).
* the first two optimiser steps from the stored states: gradients abs 1e-3 of each array's max (except the tiny
  case's quaternion gradients, float32 noise in the golden, see GRAD_NOISE), raw parameters after the step abs 1e-5
  except where the golden gradient is below 1e-4 of its array's max or below 1e-6 = 100 eps (there Adam's first
  steps lr * g / (|g| + eps) amplify rounding of g, or turn noise into a full step of either sign).
* after 300 iterations the official trajectory is not reproducible even by itself (2 threads instead of 1 moves the
  final focals by 2.2e-3, depths 4.3e-3, camera centres 2.0e-2 of their spread, see README "Sensitivity"), so the
  README's bars: synpnp focals rel 5e-3, depths rel 1e-2, centres 5e-2 of the spread, rotations 0.1 deg, loss
  history rel 1e-2; syn (two cameras pinned at the root) only focal and loss rel 1e-1 plus the exactly frozen
  translations; tiny focals and loss history rel 1e-4 with the stored aligner inputs, rel 5e-2 with our own model
  outputs (see test_global_align_on_own_model_outputs).
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from helpers import EXAMPLES, FIXTURES, HEAD_BAR, assert_rel

from ttsa3r_jax import global_alignment as ga
from ttsa3r_jax.global_alignment import clean as ga_clean
from ttsa3r_jax.global_alignment import init as ga_init
from ttsa3r_jax.global_alignment import optimize as ga_opt
from ttsa3r_jax.global_alignment import pairs as ga_pairs

GA = FIXTURES / "ga"
CASES = {"synpnp": "ga_synthetic_pnp.npz", "syn": "ga_synthetic.npz", "tiny": "ga_tiny_model.npz"}
RAW = ("pw_poses", "im_depthmaps", "im_poses", "im_focals")
# Gradient noise floors (abs) where the official float32 gradient is itself rounding noise: in case tiny (loss
# ~7e4, world points up to ~6) the quaternion gradients of cameras 0 and 3 are held as multiples of 2^-8..2^-7
# (float32 cancellation; entries of 0 and 0.0078 next to each other; all multiples of 2^-11,
# i.e. at most ~8 significant bits): test_two_adam_steps checks that quantisation.
# There (only) the bar is abs 0.1 (the golden's own noise: its iteration-1 entries differ from ours by up to 0.06).
# After step 0 every camera's quaternion gradient is quantised like that, so the bar covers the q block of all.
GRAD_NOISE = {("tiny", "im_poses"): (np.s_[:, :4], np.s_[[0, 3], :4], 0.1)}


def load_case(case: str) -> dict:
    with np.load(GA / CASES[case], allow_pickle=False) as f:
        g = {k: f[k] for k in f.files}
    if "pred1_row" in g:  # the model case stores the aligner inputs once, as rows of the per-view outputs
        g["pred1_pts3d_in_self_view"] = g["seq_pts3d_in_self_view"][g["pred1_row"]]
        g["pred1_conf_self"] = g["seq_conf_self"][g["pred1_row"]]
        g["pred2_pts3d_in_other_view"] = g["seq_pts3d_in_other_view"][g["pred2_row"]]
        g["pred2_conf"] = g["seq_conf"][g["pred2_row"]]
    g["log"] = json.loads(str(g["log_json"]))
    return g


def aligner_inputs(g: dict) -> tuple:
    return (
        g["edges"],
        g["pred1_pts3d_in_self_view"],
        g["pred1_conf_self"],
        g["pred2_pts3d_in_other_view"],
        g["pred2_conf"],
    )


def max_rel(ours, ref) -> float:
    """Elementwise max |ours - ref| / |ref| (ref entries that are exactly 0 must be matched exactly)."""
    ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
    assert ours.shape == ref.shape, (ours.shape, ref.shape)
    assert np.isfinite(ours).all()
    zero = ref == 0
    assert np.array_equal(ours[zero], ref[zero]), "golden zeros not matched exactly"
    return float(np.max(np.abs(ours[~zero] - ref[~zero]) / np.abs(ref[~zero]), initial=0.0))


def max_abs(ours, ref) -> float:
    ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
    assert ours.shape == ref.shape, (ours.shape, ref.shape)
    assert np.isfinite(ours).all()
    return float(np.max(np.abs(ours - ref)))


def rotation_deg(ra, rb) -> float:
    """Largest angle (degrees) between corresponding rotations (..., 3, 3), from |Ra - Rb|_F = 2 sqrt(2) sin(a/2)
    (accurate for small angles, unlike arccos of the trace of float32 matrices)."""
    d = np.linalg.norm(np.asarray(ra, np.float64) - np.asarray(rb, np.float64), axis=(-2, -1))
    return float(np.degrees(2 * np.arcsin(np.clip(d / (2 * np.sqrt(2)), 0, 1))).max())


@pytest.fixture(scope="module")
def goldens():
    return {c: load_case(c) for c in CASES}


@pytest.fixture(scope="module")
def aligned(goldens):
    """global_align with the official settings (300 iterations, lr 0.01, linear, mst) on each case, once."""
    cache = {}

    def get(case):
        if case not in cache:
            cache[case] = ga.global_align(*aligner_inputs(goldens[case]))
        return cache[case]

    return get


# ----------------------------------------------------------------------------------------------------------------
# Bookkeeping


def test_sequences_and_edge_order(goldens):
    for case in ("synpnp", "syn"):
        g = goldens[case]
        seqs = ga_pairs.view_sequences(5)
        np.testing.assert_array_equal(np.concatenate(seqs), g["permutations_flat"])
        np.testing.assert_array_equal([len(s) for s in seqs], g["permutations_len"])
        created, _, order = ga_pairs.sequence_edges(seqs)
        np.testing.assert_array_equal(created, g["edges_unsorted"])
        np.testing.assert_array_equal(order, g["sorted_indices"])
        np.testing.assert_array_equal(ga.pair_edges(5), g["edges"])
    g = goldens["tiny"]
    seqs = ga_pairs.view_sequences(4)
    np.testing.assert_array_equal(np.concatenate(seqs), g["seq_idx_flat"])
    np.testing.assert_array_equal([len(s) for s in seqs], g["seq_len"])
    created, source, order = ga_pairs.sequence_edges(seqs)
    np.testing.assert_array_equal(created[order], g["edges"])
    np.testing.assert_array_equal(source[order], g["edge_source"])
    # README's literal lists
    assert ga_pairs.view_sequences(4) == [[0, 1, 2, 3], [1, 3], [1], [2], [2, 0], [3], [3, 1]]
    assert ga.pair_edges(5).tolist() == [[0, 1], [0, 2], [0, 3], [0, 4], [1, 3], [2, 4], [2, 0], [4, 0], [3, 1], [4, 2]]
    assert ga.num_pairs(5) == 10 and ga.num_pairs(4) == 6


# ----------------------------------------------------------------------------------------------------------------
# Parametrisation and loss, from the stored raw states (independent of the initialisation)


@pytest.mark.parametrize("case", list(CASES))
def test_scene_getters_and_loss_from_stored_state(goldens, case):
    """Our getters on the official raw parameters give the official depth/poses/focals/points/pairwise poses and
    the official loss (float32 rounding; README: its own numpy re-derivation matched to 2e-7)."""
    g = goldens[case]
    n, h, w = g["init_depthmaps"].shape
    for stage in ("init", "final"):
        params = {k: g[f"{stage}_raw_{k}"] for k in RAW}
        params["im_focals"] = params["im_focals"].reshape(-1)
        st = ga.scene_state(params, h, w, g["im_conf_init"])
        assert max_rel(st["depth"], g[f"{stage}_depthmaps"]) <= 1e-6
        assert max_rel(st["focals"], g[f"{stage}_focals"]) <= 1e-6
        np.testing.assert_array_equal(st["pp"], g[f"{stage}_pps"])
        assert max_abs(st["c2w"], g[f"{stage}_im_poses"]) <= 1e-6 * max(1.0, np.abs(g[f"{stage}_im_poses"]).max())
        assert_rel(st["pts3d"], g[f"{stage}_pts3d"], 1e-6, f"{case} {stage} pts3d")
        assert max_abs(st["pw_poses"], g[f"{stage}_pw_poses"]) <= 1e-6 * np.abs(g[f"{stage}_pw_poses"]).max()
        assert max_rel(st["pw_scale"], g[f"{stage}_pw_scale"]) <= 1e-6
    data = ga_opt.loss_data(*aligner_inputs(g))
    for stage in ("init", "final"):
        loss = float(ga_opt.loss_jit(_raw(g, f"{stage}_raw"), data, h=h, w=w))
        assert abs(loss - g[f"{stage}_loss"]) <= 2e-6 * g[f"{stage}_loss"], stage


def test_zero_focal_gives_nan_loss_like_the_official(goldens):
    """A Weiszfeld focal of exactly 0 (phi = -inf; README: the official model case at size 96) makes the official
    loss NaN from iteration 0; ours too (no NaN silently turned into 0 by the distance's safe gradient), while a
    pixel whose residual is exactly 0 contributes 0 with gradient 0."""
    g = goldens["synpnp"]
    n, h, w = g["init_depthmaps"].shape
    data = ga_opt.loss_data(*aligner_inputs(g))
    params = _raw(g, "init_raw")
    params["im_focals"] = params["im_focals"].at[2].set(-jnp.inf)
    assert np.isnan(float(ga_opt.loss_jit(params, data, h=h, w=w)))
    x = jnp.array([[0.0, 0.0, 0.0], [3.0, 4.0, 0.0], [jnp.nan, 0.0, 0.0]])
    np.testing.assert_array_equal(np.asarray(ga_opt._norm(x))[:2], [0.0, 5.0])
    assert np.isnan(np.asarray(ga_opt._norm(x))[2])
    np.testing.assert_array_equal(
        np.asarray(jax.grad(lambda v: ga_opt._norm(v).sum())(x[:2])), np.float32([[0, 0, 0], [0.6, 0.8, 0]])
    )


def test_learning_rate_schedule(goldens):
    lrs = ga_opt.learning_rates(300, 0.01, "linear")
    np.testing.assert_allclose(lrs, goldens["synpnp"]["lr_history"], rtol=1e-12, atol=0)
    cos = ga_opt.learning_rates(4, 1.0, "cosine", lr_min=0.0)
    np.testing.assert_allclose(cos, [1.0, (1 + np.cos(np.pi / 4)) / 2, 0.5, (1 + np.cos(3 * np.pi / 4)) / 2])
    with pytest.raises(ValueError, match="schedule"):
        ga_opt.learning_rates(3, 0.01, "step")


def _raw(g, prefix):
    p = {k: jnp.asarray(g[f"{prefix}_{k}"]) for k in RAW}
    p["im_focals"] = p["im_focals"].reshape(-1)
    return p


@pytest.mark.parametrize("case", list(CASES))
def test_two_adam_steps_from_stored_state(goldens, case):
    """Gradients at the state entering iterations 0 and 1, and the raw parameters after those Adam steps.

    Each step starts from the official state: step 0 from the init state, step 1 from the parameters after step 0
    and the Adam moments the official optimizer held then (replayed from the golden step-0 gradients; that our Adam
    turns golden gradients into the golden parameters is checked at every step, at the same bar). Step 1 once
    carried our own step-0 moments instead: it then measured our step-0 gradient rounding as well, which reaches 5 %
    (within the gradient bar of 1e-3 of the largest) on depth pixels whose gradient is 1e-6..1e-5, and Adam's
    normalisation passes such a relative error on to the step: 1.15e-5 on jax 0.11.2, 8.6e-6 on 0.10.2 and 8.1e-6
    on 0.12.1, against the bar of 1e-5 (from the official state: 1.7e-6, 1.7e-6 and 3.2e-6).
    Where the golden gradient is exactly 0 (frozen zero translations: d/dtau of sign(tau)(e^|tau| - 1) is 0
    at tau = 0) ours must be exactly 0 and the parameter must not move."""
    g = goldens[case]
    n, h, w = g["init_depthmaps"].shape
    data = ga_opt.loss_data(*aligner_inputs(g))
    grad_fn = jax.jit(jax.grad(lambda p: ga_opt.loss_fn(p, data, h, w)))
    opt = ga_opt.make_optimizer()
    params = _raw(g, "init_raw")
    state = opt.init(params)  # the official optimizer's state entering each step
    for it, lr in enumerate(g["lr_history"][:2]):
        if it == 1:
            params = _raw(g, "iter0_after_step_raw")
        grads = grad_fn(params)
        golden = {k: jnp.asarray(g[f"iter{it}_grad_{k}"].reshape(np.shape(grads[k]))) for k in RAW}
        state.hyperparams["learning_rate"] = jnp.float32(lr)
        updates, _ = opt.update(grads, state, params)
        after = optax.apply_updates(params, updates)
        golden_updates, state = opt.update(golden, state, params)
        after_golden = optax.apply_updates(params, golden_updates)
        for k in RAW:
            gold_g = g[f"iter{it}_grad_{k}"].reshape(np.shape(grads[k]))
            ours_g = np.asarray(grads[k])
            scale = np.abs(gold_g).max()
            gbar = np.full(gold_g.shape, 1e-3 * scale)
            noisy = np.zeros(gold_g.shape, bool)
            if (case, k) in GRAD_NOISE:
                where, quantised, floor = GRAD_NOISE[case, k]
                q = gold_g[quantised]
                np.testing.assert_array_equal(q * 2048, np.round(q * 2048))  # the quantisation named above
                gbar[where] = floor
                noisy[where] = True
            err_g = np.abs(ours_g.astype(np.float64) - gold_g)
            assert (err_g <= gbar).all(), f"{case} iter{it} grad {k}: max err {err_g.max():.3g}"
            if k in ("pw_poses", "im_poses"):  # frozen zero translations: exactly zero gradient
                tau_g = gold_g[:, 4:7]
                np.testing.assert_array_equal(ours_g[:, 4:7][tau_g == 0], 0.0)
            gold_p = g[f"iter{it}_after_step_raw_{k}"].reshape(np.shape(after[k]))
            ours_p = np.asarray(after[k])
            # Adam's first steps are lr * g / (|g| + 1e-8)-like: where |g| is not >> 1e-8 (the per-pixel depth
            # gradients are 1e-8..1e-7) the step amplifies gradient rounding by up to lr / (4 * 1e-8)
            # (and not where the golden gradient is noise: Adam's moments then carry that noise)
            informative = (np.abs(gold_g) > max(1e-4 * scale, 1e-6)) & ~noisy
            # 1e-5 abs, or 2 float32 ulps of large parameters (the focal parameter phi is 80..150)
            bar = np.maximum(1e-5, 2.5e-7 * np.abs(gold_p[informative]))
            err = np.abs(ours_p - gold_p)[informative]
            assert (err <= bar).all(), f"{case} iter{it} after step {k}: max err {err.max():.3g}"
            err = np.abs(np.asarray(after_golden[k]) - gold_p)[informative]
            assert (err <= bar).all(), f"{case} iter{it} step from the golden gradient {k}: max err {err.max():.3g}"
            if k in ("pw_poses", "im_poses"):
                frozen = gold_g[:, 4:7] == 0
                np.testing.assert_array_equal(ours_p[:, 4:7][frozen], np.asarray(params[k])[:, 4:7][frozen])


# ----------------------------------------------------------------------------------------------------------------
# MST initialisation


@pytest.mark.parametrize("case", list(CASES))
def test_mst_initialisation(goldens, case):
    g = goldens[case]
    inputs = aligner_inputs(g)
    n = g["init_depthmaps"].shape[0]
    st = ga_init.mst_init(*inputs, n)
    np.testing.assert_array_equal(st["im_conf"], g["im_conf_init"])
    assert max_rel(st["edge_score"], g["edge_score"]) <= 1e-6
    np.testing.assert_array_equal(st["msp_edges"], g["msp_edges"])
    # which array each Weiszfeld call used (incl. the stale-variable ones), in call order
    assert [c[0] for c in st["log"]["focal_calls"]] == [c[0] for c in g["log"]["focal_calls"]]
    assert [c["ok"] for c in st["log"]["pnp_calls"]] == [c["ok"] for c in g["log"]["pnp_calls"]]
    assert [c["n_mask"] for c in st["log"]["pnp_calls"]] == [c["n_mask"] for c in g["log"]["pnp_calls"]]
    assert max_rel(st["mst_im_focals_raw"], g["mst_im_focals_raw"]) <= 1e-5
    assert max_abs(st["mst_im_poses_raw"], g["mst_im_poses_raw"]) <= 2e-5  # PnP output enters here (RANSAC on
    # float32 world points that differ by rounding); the derived init poses below meet 1e-5
    assert_rel(st["mst_pts3d_world"], g["mst_pts3d_world"], 1e-5, f"{case} mst world points")

    h, w = g["init_depthmaps"].shape[1:]
    init = ga.scene_state(st["raw"], h, w, st["im_conf"])
    assert max_rel(init["focals"], g["init_focals"]) <= 1e-5
    depth_bar = 1e-2 if case == "tiny" else 1e-5  # module docstring: tiny is ill-conditioned
    assert max_rel(init["depth"], g["init_depthmaps"]) <= depth_bar
    assert max_abs(init["c2w"], g["init_im_poses"]) <= 1e-5
    assert max_abs(init["pw_poses"], g["init_pw_poses"]) <= 1e-5
    assert rotation_deg(init["c2w"][:, :3, :3], g["init_im_poses"][:, :3, :3]) <= 1e-3
    assert (
        rotation_deg(
            init["pw_poses"][:, :3, :3] / init["pw_scale"][:, None, None],
            g["init_pw_poses"][:, :3, :3] / g["init_pw_scale"][:, None, None],
        )
        <= 1e-3
    )
    assert max_rel(init["pw_scale"], g["init_pw_scale"]) <= 1e-5
    assert_rel(init["pts3d"], g["init_pts3d"], 1e-2 if case == "tiny" else 1e-5, f"{case} init pts3d")
    # the root camera's translation is exactly 0 (it never moves), as are identity-fallback cameras'
    np.testing.assert_array_equal(init["c2w"][g["init_im_poses"][:, :3, 3].any(-1) == 0][:, :3, 3], 0.0)
    data = ga_opt.loss_data(*inputs)
    loss0 = float(ga_opt.loss_jit({k: jnp.asarray(v) for k, v in st["raw"].items()}, data, h=h, w=w))
    assert abs(loss0 - g["init_loss"]) <= 1e-5 * g["init_loss"]


def test_three_images_focal_from_pnp(goldens):
    """n = 3: the official pair set is (0,1) (0,2) (2,0), so image 1 is never the first of an edge: it has no
    Weiszfeld focal and PnP tries 21 focals from max(H,W)/2 to 3 max(H,W), keeping the one with most inliers
    (official fast_pnp with focal None). On the synthetic scene (f = 60) that is the candidate next to 60."""
    g = goldens["synpnp"]
    rows = [0, 1, 6]
    assert g["edges"][rows].tolist() == ga.pair_edges(3).tolist() == [[0, 1], [0, 2], [2, 0]]
    e, pi, ci, pj, cj = aligner_inputs(g)
    st = ga_init.mst_init(e[rows], pi[rows], ci[rows], pj[rows], cj[rows], 3)
    calls = {c["image"]: c for c in st["log"]["pnp_calls"]}
    assert calls[1]["ok"] and calls[1]["focal_in"] is None
    candidates = np.geomspace(32, 192, 21)
    assert calls[1]["focal_out"] in candidates.tolist()
    # the kept focal has the most RANSAC inliers (the first such candidate); with 5 px tolerance and 1 % point
    # noise that is near, not necessarily nearest to, 60
    import cv2

    mask = st["im_conf"][1] > 3
    pix = np.stack(np.meshgrid(np.arange(64, dtype=np.float32), np.arange(48, dtype=np.float32)), -1)[mask]
    counts = []
    for f in candidates:
        k = np.array([(f, 0, 32), (0, f, 24), (0, 0, 1)], np.float32)
        ok, _, _, inl = cv2.solvePnPRansac(
            st["mst_pts3d_world"][1][mask],
            pix,
            k,
            None,
            iterationsCount=10,
            reprojectionError=5,
            flags=cv2.SOLVEPNP_SQPNP,
        )
        counts.append(len(inl) if ok and inl is not None else 0)
    assert calls[1]["focal_out"] == candidates[int(np.argmax(counts))]
    assert abs(np.log(calls[1]["focal_out"] / 60)) <= 2 * np.log(6) / 20  # within two steps of the grid
    assert st["log"]["default_focal_images"] == []
    assert st["mst_im_focals_raw"][1] == calls[1]["focal_out"]
    r = ga.global_align(e[rows], pi[rows], ci[rows], pj[rows], cj[rows], niter=0)
    np.testing.assert_allclose(r["init"]["focals"][1], calls[1]["focal_out"], rtol=1e-6)
    # without PnP pixels (all confidences <= 3) image 1 keeps the aligner's initial focal max(H, W) = 64
    low = [np.minimum(c, 2.9).astype(np.float32) for c in (ci[rows], cj[rows])]
    st = ga_init.mst_init(e[rows], pi[rows], low[0], pj[rows], low[1], 3)
    assert st["log"]["default_focal_images"] == [1]
    np.testing.assert_allclose(np.exp(st["raw"]["im_focals"][1] / 20), 64, rtol=1e-6)
    np.testing.assert_array_equal(st["mst_im_poses_raw"][1], np.eye(4))


# ----------------------------------------------------------------------------------------------------------------
# clean_pointcloud on the official final state


@pytest.mark.parametrize("case", list(CASES))
def test_clean_pointcloud_on_stored_state(goldens, case):
    """Fed the official final state, our clean_pointcloud removes the official pixels; projections of points that
    land within float32 rounding of a pixel boundary (x.5) or of the 0.999 depth band may flip: at most 2 pixels
    per image (observed: 0-1)."""
    g = goldens[case]
    ours = ga_clean.clean_pointcloud(
        g["im_conf_init"],
        g["final_im_poses"],
        g["final_focals"],
        g["final_pps"],
        g["final_depthmaps"],
        g["final_pts3d"],
    )
    diff = (ours != g["final_conf"]).sum(axis=(1, 2))
    assert diff.max() <= 2, diff
    kept = ours == g["im_conf_init"]
    np.testing.assert_array_equal(ours[~kept], 0.0)  # removed points get conf 0, the others are untouched


# ----------------------------------------------------------------------------------------------------------------
# The whole aligner (300 iterations)


@pytest.mark.slow
def test_final_synthetic_pnp(goldens, aligned):
    g, r = goldens["synpnp"], aligned("synpnp")
    f = r["final"]
    assert r["loss_history"].shape == (300,) and r["loss_history"].dtype == np.float64
    assert abs(r["loss_history"][0] - g["init_loss"]) <= 1e-5 * g["init_loss"]
    assert max_rel(r["loss_history"], g["loss_history"]) <= 1e-2
    assert abs(r["final_loss"] - g["final_loss"]) <= 1e-2 * g["final_loss"]
    assert max_rel(f["focals"], g["final_focals"]) <= 5e-3
    assert max_rel(f["depth"], g["final_depthmaps"]) <= 1e-2
    centres = g["final_im_poses"][:, :3, 3]
    spread = np.linalg.norm(centres - centres.mean(0), axis=1).max()
    assert max_abs(f["c2w"][:, :3, 3], centres) <= 5e-2 * spread
    assert rotation_deg(f["c2w"][:, :3, :3], g["final_im_poses"][:, :3, :3]) <= 0.1
    np.testing.assert_array_equal(f["pp"], g["final_pps"])
    np.testing.assert_array_equal(f["c2w"][:, 3], np.tile([0, 0, 0, 1], (5, 1)))
    # quality against the ground truth (README: official focals within 0.2 % of 60)
    assert np.abs(f["focals"] / g["gt_focal"] - 1).max() <= 5e-3
    # the root camera (image 1) stays at the origin
    np.testing.assert_array_equal(f["c2w"][1, :3, 3], 0.0)
    # clean_pointcloud: the removed-pixel counts follow the official ones up to points near the 0.999 band
    ours_z, gold_z = (f["conf"] == 0).sum((1, 2)), (g["final_conf"] == 0).sum((1, 2))
    assert np.abs(ours_z - gold_z).max() <= 0.005 * f["conf"][0].size, (ours_z, gold_z)
    # world points follow from the depths, poses and focals: 1e-2 of their extent
    assert_rel(f["pts3d"], g["final_pts3d"], 1e-2, "synpnp final pts3d")
    # init entry = the MST state
    assert max_rel(r["init"]["depth"], g["init_depthmaps"]) <= 1e-5
    np.testing.assert_array_equal(r["init"]["conf"], g["im_conf_init"])


@pytest.mark.slow
def test_final_synthetic_identity_fallback(goldens, aligned):
    g, r = goldens["syn"], aligned("syn")
    f = r["final"]
    assert max_rel(r["loss_history"], g["loss_history"]) <= 1e-1
    assert max_rel(f["focals"], g["final_focals"]) <= 1e-1
    # cameras 3 and 4 fell back to the identity and, like the root 1, never leave the origin
    np.testing.assert_array_equal(f["c2w"][[1, 3, 4], :3, 3], 0.0)
    assert f["c2w"][[0, 2], :3, 3].any(-1).all()


@pytest.mark.slow
def test_final_tiny_model_stored_inputs(goldens, aligned):
    g, r = goldens["tiny"], aligned("tiny")
    assert max_rel(r["loss_history"], g["loss_history"]) <= 1e-4
    assert max_rel(r["final"]["focals"], g["final_focals"]) <= 1e-4
    assert abs(r["final_loss"] - g["final_loss"]) <= 1e-4 * g["final_loss"]
    np.testing.assert_array_equal(r["final"]["c2w"][[1, 2], :3, 3], 0.0)  # identity fallback and root


# ----------------------------------------------------------------------------------------------------------------
# Model -> aligner


@pytest.fixture(scope="module")
def tiny_pairs(tiny_dpt, goldens):
    from ttsa3r_jax import load_images

    frames = sorted(EXAMPLES.glob("frame_*.jpg"))[:4]
    images = load_images(frames, size=128)
    np.testing.assert_array_equal(images, goldens["tiny"]["img"].transpose(0, 2, 3, 1))
    return ga.pair_predictions(tiny_dpt, images)


@pytest.mark.slow
def test_pair_predictions_tiny_model(goldens, tiny_pairs):
    """The four per-edge arrays from our batched run of the 7 sequences equal the official model outputs (head
    bar of the model parity tests)."""
    g = goldens["tiny"]
    np.testing.assert_array_equal(tiny_pairs["edges"], g["edges"])
    np.testing.assert_array_equal(tiny_pairs["edge_source"], g["edge_source"])
    for k in ("pred1_pts3d_in_self_view", "pred1_conf_self", "pred2_pts3d_in_other_view", "pred2_conf"):
        assert_rel(tiny_pairs[k], g[k], HEAD_BAR, f"pair predictions {k}")


@pytest.mark.slow
def test_global_align_on_own_model_outputs(goldens, tiny_pairs):
    """Our own model outputs (up to ~1e-4 abs from the stored ones) through the aligner. The official code moves
    its loss by 2.8e-3 (t2: model outputs 1e-5 apart) and by 0.52, its focals by 0.35 (cbwr: 7.7e-5 apart) under
    such changes (README "Sensitivity", case 2), so the bars are 5e-2 (observed: loss 9.1e-3, focals 9.4e-3): a
    plumbing check of the model -> aligner interface; test_pair_predictions_tiny_model checks the inputs tightly."""
    g = goldens["tiny"]
    keys = ("edges", "pred1_pts3d_in_self_view", "pred1_conf_self", "pred2_pts3d_in_other_view", "pred2_conf")
    r = ga.global_align(*(tiny_pairs[k] for k in keys))
    assert max_rel(r["loss_history"], g["loss_history"]) <= 5e-2
    assert max_rel(r["final"]["focals"], g["final_focals"]) <= 5e-2
    np.testing.assert_array_equal(r["final"]["c2w"][[1, 2], :3, 3], 0.0)  # same tree, same identity fallback


# ----------------------------------------------------------------------------------------------------------------
# Argument checks and small behaviours


def test_argument_errors(goldens):
    g = goldens["synpnp"]
    e, pi, ci, pj, cj = aligner_inputs(g)
    with pytest.raises(ValueError, match="init"):
        ga.global_align(e, pi, ci, pj, cj, init="known_poses")
    with pytest.raises(ValueError, match="schedule"):
        ga.global_align(e, pi, ci, pj, cj, schedule="step")
    with pytest.raises(ValueError, match="niter"):
        ga.global_align(e, pi, ci, pj, cj, niter=-1)
    with pytest.raises(ValueError, match="lr"):
        ga.global_align(e, pi, ci, pj, cj, lr=0.0)
    with pytest.raises(ValueError, match="0..n-1"):
        ga.global_align(e + 1, pi, ci, pj, cj)
    with pytest.raises(ValueError, match="conf_j"):
        ga.global_align(e, pi, ci, pj, cj[:, :-1])
    with pytest.raises(ValueError, match="non-finite"):
        bad = pi.copy()
        bad[0, 0, 0, 0] = np.nan
        ga.global_align(e, bad, ci, pj, cj)
    with pytest.raises(ValueError, match="at least 2"):
        ga.pair_predictions(None, np.zeros((1, 16, 16, 3), np.float32))
    two = [0, 5]  # (0, 1) and (2, 4) renumbered (0, 1), (2, 3): two components, no spanning tree
    with pytest.raises(ValueError, match="do not connect all 4 images"):
        ga.global_align(np.array([[0, 1], [2, 3]]), pi[two], ci[two], pj[two], cj[two], niter=0)


def test_progress_bar_loop_equals_scan(goldens, capsys):
    """The tqdm loop (jitted scans of ``chunk`` steps) gives the same trajectory as the single scan; niter=0 returns the
    initial state as final."""
    g = goldens["synpnp"]
    a = ga.global_align(*aligner_inputs(g), niter=10)
    b = ga.global_align(*aligner_inputs(g), niter=10, progress=True)
    np.testing.assert_array_equal(a["loss_history"], b["loss_history"])
    np.testing.assert_array_equal(a["final"]["depth"], b["final"]["depth"])
    assert "global alignment" in capsys.readouterr().err
    # losses 0 and 1 only: later ones follow a 10-iteration schedule (README: loss 0-1 moves 9.7e-4 between the
    # official code's own variants)
    np.testing.assert_allclose(a["loss_history"][:2], g["loss_history"][:2], rtol=2e-3)
    # chunks of 5 steps: the same trajectory as one scan of 10
    n, h, w = g["init_depthmaps"].shape
    data = ga_opt.loss_data(*aligner_inputs(g))
    pc, lc = ga_opt.optimize(a["raw"]["init"], data, h, w, a["lr_history"], progress=True, chunk=5)
    np.testing.assert_allclose(lc, a["loss_history"], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(pc["im_depthmaps"]), a["raw"]["final"]["im_depthmaps"], atol=1e-6)
    z = ga.global_align(*aligner_inputs(g), niter=0, clean=False)
    assert z["loss_history"].shape == (0,)
    np.testing.assert_array_equal(z["final"]["depth"], z["init"]["depth"])
    assert abs(z["final_loss"] - g["init_loss"]) <= 1e-5 * g["init_loss"]


# ----------------------------------------------------------------------------------------------------------------
# CLI: ttsa3r run INPUT --global-align


TINY = FIXTURES / "tiny_dpt.pth"


def _frames_dir(tmp_path, count: int) -> Path:
    import shutil

    src = sorted(EXAMPLES.glob("frame_*.jpg"))
    folder = tmp_path / f"frames{count}"
    folder.mkdir()
    for i in range(count):
        shutil.copy(src[i % len(src)], folder / f"frame_{i:04d}.jpg")
    return folder


def _one_line_error(capsys, out: Path, needle: str):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ttsa3r: error: ") and needle in err[0], err
    assert not out.exists() and not list(out.parent.glob(f".{out.name}.*"))


def test_cli_global_align_refuses_too_many_frames(tmp_path, capsys):
    from ttsa3r_jax.app.cli import main
    from ttsa3r_jax.app.ga_job import GA_MAX_FRAMES

    many = _frames_dir(tmp_path, GA_MAX_FRAMES + 1)
    out = tmp_path / "out"
    argv = ["run", str(many), "--checkpoint", str(TINY), "--out", str(out), "--size", "64", "--global-align", "--quiet"]
    assert main(argv) == 2
    _one_line_error(capsys, out, f"at most {GA_MAX_FRAMES} frames")
    assert main(argv[:-2] + ["--global-align", "--reset-every", "2", "--quiet"]) == 2
    _one_line_error(capsys, out, "--reset-every does not apply")
    one = _frames_dir(tmp_path, 1)
    assert (
        main(
            ["run", str(one), "--checkpoint", str(TINY), "--out", str(out), "--size", "64", "--global-align", "--quiet"]
        )
        == 2
    )
    _one_line_error(capsys, out, "at least 2 frames")


@pytest.mark.slow
def test_cli_global_align_exports(tmp_path, tiny_pairs, goldens):
    """The 4 official frames at size 128 (the shapes of the model golden): the exports hold the aligned result,
    equal to global_align on pair_predictions, and the loss curve."""
    from ttsa3r_jax.app.cli import main

    frames = _frames_dir(tmp_path, 4)
    out = tmp_path / "ga_out"
    rc = main(
        [
            "run",
            str(frames),
            "--checkpoint",
            str(TINY),
            "--out",
            str(out),
            "--size",
            "128",
            "--global-align",
            "--save-cameras",
            "--quiet",
        ]
    )
    assert rc == 0
    for name in (
        "predictions.npz",
        "global_alignment.npz",
        "ga_loss.png",
        "pointcloud.ply",
        "scene.glb",
        "trajectory_tum.txt",
        "transforms.json",
        "summary.png",
        "run_info.json",
        "colmap/images.txt",
        "depth/frame_00003.png",
        "images/frame_00003.png",
        "cameras/frame_00003.npz",
    ):
        assert (out / name).is_file(), name
    keys = ("edges", "pred1_pts3d_in_self_view", "pred1_conf_self", "pred2_pts3d_in_other_view", "pred2_conf")
    ref = ga.global_align(*(tiny_pairs[k] for k in keys))
    with np.load(out / "predictions.npz") as z:
        pred = {k: z[k] for k in z.files}
    with np.load(out / "global_alignment.npz") as z:
        gal = {k: z[k] for k in z.files}
    np.testing.assert_allclose(pred["cam_to_world"], ref["final"]["c2w"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(pred["focal"], ref["final"]["focals"], rtol=1e-6)
    np.testing.assert_allclose(pred["depth"], ref["final"]["depth"], rtol=1e-6)
    np.testing.assert_allclose(pred["pts3d_in_other_view"], ref["final"]["pts3d"], rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(pred["conf"], ref["final"]["conf"])
    np.testing.assert_allclose(gal["loss_history"], ref["loss_history"], rtol=1e-6)
    assert gal["loss_history"].shape == (300,)
    # self-view points = the aligned depth unprojected; moved by the pose they are the world points
    world = (
        np.einsum("nij,nhwj->nhwi", pred["cam_to_world"][:, :3, :3].astype(np.float64), pred["pts3d_in_self_view"])
        + pred["cam_to_world"][:, None, None, :3, 3]
    )
    assert_rel(world, pred["pts3d_in_other_view"], 1e-6, "self-view points moved to the world")  # float32 of
    # points up to 3e4 (the random model's focal is ~1e-3 px)
    info = json.loads((out / "run_info.json").read_text())
    assert info["global_align"]["pairs"] == 6 and info["frames"] == 4
    # own model outputs: the bar of test_global_align_on_own_model_outputs
    assert (
        abs(info["global_align"]["final_loss"] - goldens["tiny"]["final_loss"]) <= 5e-2 * goldens["tiny"]["final_loss"]
    )
    import cv2

    img = cv2.imread(str(out / "ga_loss.png"))
    assert img is not None and img.shape[0] > 100 and img.std() > 0
    # the viewer / Rerun reader accepts the output like a plain run's
    from ttsa3r_jax.app.viewer.run_output import RunOutput

    run = RunOutput.open(out)
    assert run.num_frames == 4 and (run.height, run.width) == (64, 128)
    np.testing.assert_allclose(
        run.world_points(3),
        pred["pts3d_in_other_view"][3],
        rtol=1e-4,
        atol=1e-3 * np.abs(pred["pts3d_in_other_view"][3]).max(),
    )
