"""The identities and cross-checks recorded in ``crosscheck_report.json`` hold for our implementation too."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import FIXTURES, golden, rel_err

import ttsa3r_jax
from ttsa3r_jax.core.checks import check_views
from ttsa3r_jax.core.recurrent import encode, initial_carry
from ttsa3r_jax.core.sequence import gather_views, run_views, schedule, start_state
from ttsa3r_jax.core.spec import RunSpec
from ttsa3r_jax.core.stacking import Stacking

REPORT = json.loads((FIXTURES / "crosscheck_report.json").read_text())


@pytest.fixture(scope="module")
def images():
    return golden("tiny_dpt_inputs.npz")["img"].transpose(0, 2, 3, 1)


@pytest.mark.slow  # compiles reconstruct with every state returned (~60 s on a loaded 2-core box)
@pytest.mark.parametrize("mode", ["cut3r", "ttt3r", "ttsa3r"])
def test_recurrence_identities(tiny_dpt, images, mode):
    """Each identity the report records for the official code, measured on ours, has the reported value."""
    p = ttsa3r_jax.reconstruct(tiny_dpt, images, update=mode, return_states=True)
    s_in, s_out = np.asarray(p.state_in), np.asarray(p.state_out)
    mem_in, mem_out = np.asarray(p.mem_in), np.asarray(p.mem_out)
    init = initial_carry(tiny_dpt.params, tiny_dpt.cfg, 1)
    ours = {
        "state_in_t_eq_state_out_t-1": np.array_equal(s_in[1:], s_out[:-1]),
        "mem_out_eq_mem_cand": np.array_equal(mem_out, np.asarray(p.mem_cand)),  # memory never gated
        "state_in0_eq_state_init": np.array_equal(s_in[0], np.asarray(init.state)),
        "pose_in0_eq_pose_token_param": np.array_equal(
            np.asarray(p.pose_in[0]), np.asarray(tiny_dpt.params["pose_token"][0, 0])
        ),
        "mem_in0_eq_mem_param": np.array_equal(mem_in[0], np.asarray(tiny_dpt.params["pose_retriever"]["mem"][0])),
        "all_finite": all(np.isfinite(np.asarray(v)).all() for v in p.values()),
    }
    reported = REPORT["identities"][mode]
    assert {k: reported[k] for k in ours} == ours
    assert (
        np.array_equal(np.asarray(p.depth), np.asarray(p.pts3d_in_self_view)[..., 2])
        == REPORT["demo_depth_equals_pts3d_self_z"]
    )
    # not in the report, implied by the recurrence: memory chains like the state, the first view is ungated
    np.testing.assert_array_equal(mem_in[1:], mem_out[:-1])
    np.testing.assert_array_equal(np.asarray(p.update_rate[0]), 1.0)


@pytest.mark.slow  # three rules, three compiles
def test_frame0_is_identical_across_rules(tiny_dpt, images):
    runs = [ttsa3r_jax.reconstruct(tiny_dpt, images[:2], update=m) for m in ("cut3r", "ttt3r", "ttsa3r")]
    for other in runs[1:]:
        for key in ("pts3d_in_self_view", "camera_pose", "conf", "rgb"):
            np.testing.assert_array_equal(np.asarray(other[key][0]), np.asarray(runs[0][key][0]))


@pytest.mark.slow  # a scan compile per rule
@pytest.mark.parametrize("mode", ["cut3r", "ttt3r", "ttsa3r"])
def test_reset_paths(tiny_dpt, images, mode):
    """After a reset the state is the initial one; whether the view after it takes the ``pose_token`` parameter
    (TTT3R path) or reads the reset memory (TTSA3R path) is our default per rule, compared with what the report
    measured on the official code (``pose_in_after_reset_equals_frame0_pose_in``, ``reset_state_equals_init``)."""
    sched = schedule(images.shape[0], RunSpec(reset_every=3))
    dups = sched.duplicate
    spec = RunSpec(update=mode, return_states=True)  # reset_pose "rule": each rule's official path, our choice
    views = check_views(images, tiny_dpt.cfg.patch_size).with_batch_axis()
    gate = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], spec.gate())
    state = start_state(tiny_dpt.params, tiny_dpt.cfg, images.shape[1:3], (1, 1))
    _, out = run_views(
        tiny_dpt.params,
        tiny_dpt.cfg,
        gate,
        state,
        gather_views(jnp, sched, views),
        spec.step_options(),
        spec.pose_chaining,
        Stacking.MAP,
    )
    out = {k: v[:, 0, 0] for k, v in out.items()}
    token = np.asarray(tiny_dpt.params["pose_token"][0, 0])
    init = np.asarray(out["state_in"][0])
    after = np.flatnonzero(dups)
    assert [np.array_equal(np.asarray(out["pose_in"][v]), token) for v in after] == REPORT[
        "pose_in_after_reset_equals_frame0_pose_in"
    ][f"{mode}_reset3"]
    assert [float(np.max(np.abs(np.asarray(out["state_in"][v]) - init))) for v in after] == REPORT[
        "reset_state_equals_init"
    ][f"{mode}_reset3"]
    for v in after:
        np.testing.assert_array_equal(np.asarray(out["update_rate"][v]), 1.0)


def test_dropping_the_fp16_rounding_costs_what_the_report_says(tiny_dpt, images):
    ours = max(
        rel_err(
            encode(tiny_dpt.params, tiny_dpt.cfg.replace(encoder_fp16_rope=False), images[t])[0],
            golden("tiny_dpt_inputs.npz")["enc_feat"][t],
        )[0]
        for t in range(images.shape[0])
    )
    reported = REPORT["verify_nofp16"]["enc_feat_without_fp16_qk_cast_vs_golden_maxabs"]
    assert 0.8 * reported < ours < 1.25 * reported, (ours, reported)
