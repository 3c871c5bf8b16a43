"""The identities and cross-checks recorded in ``crosscheck_report.json`` hold for our implementation too."""

from __future__ import annotations

import json

import jax.numpy as jnp
import numpy as np
import pytest

import ttsa3r_jax
from ttsa3r_jax import gates
from ttsa3r_jax.recurrent import StepOptions, encode, scan_views, view_schedule

from conftest import FIXTURES, golden, rel_err

REPORT = json.loads((FIXTURES / "crosscheck_report.json").read_text())


@pytest.fixture(scope="module")
def images():
    return golden("tiny_dpt_inputs.npz")["img"].transpose(0, 2, 3, 1)


@pytest.mark.parametrize("mode", ["cut3r", "ttt3r", "ttsa3r"])
def test_recurrence_identities(tiny_dpt, images, mode):
    assert all(v is True or v == 0.0 for v in REPORT["identities"][mode].values())
    p = ttsa3r_jax.reconstruct(tiny_dpt, images, update=mode, return_states=True)
    s_in, s_out = np.asarray(p.state_in), np.asarray(p.state_out)
    np.testing.assert_array_equal(s_in[1:], s_out[:-1])                       # state_in_t == state_out_{t-1}
    np.testing.assert_array_equal(np.asarray(p.mem_in)[1:], np.asarray(p.mem_out)[:-1])
    np.testing.assert_array_equal(np.asarray(p.mem_out), np.asarray(p.mem_cand))  # memory never gated
    np.testing.assert_array_equal(np.asarray(p.pose_in[0]), np.asarray(tiny_dpt.params["pose_token"][0, 0]))
    np.testing.assert_array_equal(np.asarray(p.mem_in[0]), np.asarray(tiny_dpt.params["pose_retriever"]["mem"][0]))
    np.testing.assert_array_equal(np.asarray(p.update_rate[0]), 1.0)
    np.testing.assert_array_equal(np.asarray(p.depth), np.asarray(p.pts3d_in_self_view)[..., 2])
    assert all(np.isfinite(np.asarray(v)).all() for v in p.values())


def test_frame0_is_identical_across_rules(tiny_dpt, images):
    runs = [ttsa3r_jax.reconstruct(tiny_dpt, images[:2], update=m) for m in ("cut3r", "ttt3r", "ttsa3r")]
    for other in runs[1:]:
        for key in ("pts3d_in_self_view", "camera_pose", "conf", "rgb"):
            np.testing.assert_array_equal(np.asarray(other[key][0]), np.asarray(runs[0][key][0]))


@pytest.mark.parametrize("mode,param_after_reset", [("cut3r", True), ("ttt3r", True), ("ttsa3r", False)])
def test_reset_paths(tiny_dpt, images, mode, param_after_reset):
    """After a reset the state is the initial one; the duplicate view's pose token is the pose_token parameter on
    the TTT3R path and is read from the reset memory on the TTSA3R path (``pose_in_after_reset_equals_frame0``)."""
    expected = REPORT["pose_in_after_reset_equals_frame0_pose_in"][f"{mode}_reset3"]
    assert all(v == param_after_reset for v in expected)
    assert REPORT["reset_state_equals_init"][f"{mode}_reset3"] == [0.0, 0.0]
    frames, resets, dups = view_schedule(images.shape[0], 3)
    opts = StepOptions(pose_param_after_reset=param_after_reset, return_states=True)
    _, out = scan_views(tiny_dpt.params, tiny_dpt.cfg, gates.gate_config(mode), jnp.asarray(images), frames, resets,
                        np.ones(frames.shape, bool), opts)
    token = np.asarray(tiny_dpt.params["pose_token"][0, 0])
    init = np.asarray(out["state_in"][0])
    for v in np.flatnonzero(dups):
        np.testing.assert_array_equal(np.asarray(out["state_in"][v]), init)
        assert np.array_equal(np.asarray(out["pose_in"][v]), token) == param_after_reset
        np.testing.assert_array_equal(np.asarray(out["update_rate"][v]), 1.0)


def test_dropping_the_fp16_rounding_costs_what_the_report_says(tiny_dpt, images):
    ours = max(rel_err(encode(tiny_dpt.params, tiny_dpt.cfg.replace(encoder_fp16_rope=False), images[t])[0],
                       golden("tiny_dpt_inputs.npz")["enc_feat"][t])[0] for t in range(images.shape[0]))
    reported = REPORT["verify_nofp16"]["enc_feat_without_fp16_qk_cast_vs_golden_maxabs"]
    assert 0.8 * reported < ours < 1.25 * reported, (ours, reported)
