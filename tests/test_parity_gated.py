"""Parity of the gated rules (TTT3R, TTSA3R) and of the reset paths, through the whole model, every frame.

Bars (max abs / max |golden|): 2e-5 (helpers.FREE_STATE_BAR) for what the recurrence carries frame to frame
(state_in, state_cand, state_out, mem_in) and the update rates; 1e-5 for the memory written each frame
(mem_cand), the TTSA3R masks and the attention-logit means; 3e-5 (POSE_FREE_BAR) for pose tokens; 1e-4 for head
outputs, camera poses and the TTSA3R input signals built from encoder tokens (float16 noise floor ~5e-5).

Why 2e-5 and not 1e-5 for the states: the TTSA3R goldens' decoder ran torch SDPA while ours (like TTT3R's) is
an explicit softmax, and the encoder tokens feeding every frame carry the float16-rounding noise above; the two
together measure 1.01e-5 on one frame of the tiny_dpt ttsa3r run, just over 1e-5.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest
from helpers import FREE_STATE_BAR, HEAD_BAR, HEAD_KEYS, POSE_FREE_BAR, assert_rel, golden

import ttsa3r_jax
from ttsa3r_jax.model.network import CUT3RNet

STATE_BAR = FREE_STATE_BAR


@pytest.fixture(scope="module")
def inputs():
    return golden("tiny_dpt_inputs.npz")


@pytest.fixture(scope="module")
def images(inputs):
    return inputs["img"].transpose(0, 2, 3, 1)


def _check_frames(pred, ref, rows, view_rows, what):
    for t, v in zip(rows, view_rows):
        for key in ("state_in", "state_cand", "mem_in", "update_rate"):
            assert_rel(pred[key][t], ref[key][v], STATE_BAR, f"{what} {key} frame {t}")
        if "state_out" in ref:
            assert_rel(pred["state_out"][t], ref["state_out"][v], STATE_BAR, f"{what} state_out frame {t}")
        assert_rel(pred["mem_cand"][t], ref["mem_cand"][v], 1e-5, f"{what} memory written at frame {t}")
        for key in ("pose_in", "pose_out"):
            assert_rel(pred[key][t], ref[key][v], POSE_FREE_BAR, f"{what} {key} frame {t}")
        for key in HEAD_KEYS:
            if key in ref:
                assert_rel(pred[key][t], ref[key][v], HEAD_BAR, f"{what} {key} frame {t}")


@pytest.mark.parametrize("mode", ["ttt3r", "ttsa3r"])
def test_gated_rule_every_frame(tiny_dpt, images, mode):
    ref = golden(f"tiny_dpt_{mode}.npz")
    pred = ttsa3r_jax.reconstruct(tiny_dpt, images, update=mode, return_states=True)
    t = images.shape[0]
    _check_frames(pred, ref, range(t), range(t), mode)
    assert_rel(pred.cam_to_world, ref["demo_c2w"], 1e-4, "cam_to_world")
    if mode == "ttt3r":
        assert_rel(pred.ttt3r_logit_mean[1:], ref["ttt3r_attn_logit_mean"][1:], 1e-4, "ttt3r logit mean")
    else:
        for key in ("temporal_mask", "spatial_mask"):
            assert_rel(pred[key][1:], ref[f"ttsa_{key}"][1:], 1e-5, key)
        for key in ("state_change", "feat_dissimilarity", "spatial_signal"):
            assert_rel(pred[key][1:], ref[f"ttsa_{key}"][1:], 1e-4, key)
    np.testing.assert_array_equal(np.asarray(pred.update_rate[0]), 1.0)


@pytest.mark.parametrize("mode", ["ttt3r", "ttsa3r"])
def test_accumulated_logit_average_equals_explicit_maps(tiny_dpt, inputs, mode):
    """The decoder keeps one (S, 1+N) running average; it equals the mean of the official per-layer, per-head maps."""
    ref = golden(f"tiny_dpt_{mode}.npz")
    net = CUT3RNet(tiny_dpt.cfg)
    fn = jax.jit(lambda s, f, p, q: net.apply({"params": tiny_dpt.params}, s, f, p, q, method=CUT3RNet.decode_tokens))
    for t in range(ref["state_in"].shape[0]):
        _, _, _, logit_mean, abs_mean = fn(
            ref["state_in"][t], inputs["enc_feat"][t], inputs["enc_pos"][t], ref["pose_in"][t]
        )
        maps = ref["cross_attn_state_logits"][t]  # (L, H, S, 1+N)
        assert logit_mean.shape == maps.shape[2:]
        assert_rel(logit_mean, maps.mean(axis=(0, 1)), 1e-5, f"logit mean frame {t}")
        assert_rel(abs_mean, np.abs(maps).mean(axis=(0, 1)), 1e-5, f"mean |logit| frame {t}")


RESET_CASES = [
    ("cut3r", "tiny_dpt_cut3r_reset3.npz"),
    ("ttt3r", "tiny_dpt_ttt3r_reset3.npz"),
    ("ttsa3r", "tiny_dpt_ttsa3r_reset3.npz"),
]


@pytest.mark.parametrize("mode,name", RESET_CASES)
def test_reset_every_3(tiny_dpt, images, mode, name):
    ref = golden(name)
    flags = ref["reset_flag"]
    dup = np.r_[False, flags[:-1]]  # the view after a reset view is its duplicate
    kept = np.flatnonzero(~dup)
    pred = ttsa3r_jax.reconstruct(tiny_dpt, images, update=mode, reset_every=3, return_states=True)
    assert pred.camera_pose.shape[0] == images.shape[0] == len(kept)
    _check_frames(pred, ref, range(len(kept)), kept, f"{mode} reset3")
    if mode == "ttsa3r":
        for key in ("temporal_mask", "spatial_mask"):
            rows = [i for i, v in enumerate(kept) if np.isfinite(ref[f"ttsa_{key}"][v]).all()]
            assert_rel(np.asarray(pred[key])[rows], ref[f"ttsa_{key}"][kept[rows]], 1e-5, key)
    if "demo_c2w" in ref:
        demo = ttsa3r_jax.reconstruct(tiny_dpt, images, update=mode, reset_every=3, pose_chaining="ttt3r_demo")
        assert_rel(demo.cam_to_world, ref["demo_c2w"], 1e-4, "ttt3r_demo chaining vs demo_c2w")
        # anchored chaining: chunk k starts at the last pose of chunk k-1 (the duplicate view's own pose divided out)
        c2w = np.asarray(pred.cam_to_world)
        assert np.abs(c2w - ref["demo_c2w"]).max() > 1e-3  # the two conventions really differ here
        assert_rel(c2w[:3], ref["demo_c2w"][:3], 1e-4, "poses before the first reset")


def test_duplicate_views_after_reset_are_first_views(tiny_dpt, images):
    """TTT3R reset path: the duplicate uses the pose_token parameter and rate 1 (checked on the golden too)."""
    ref = golden("tiny_dpt_ttt3r_reset3.npz")
    dup = np.flatnonzero(np.r_[False, ref["reset_flag"][:-1]])
    np.testing.assert_array_equal(ref["update_rate"][dup], 1.0)
    token = np.asarray(tiny_dpt.params["pose_token"][0, 0])
    for v in dup:
        np.testing.assert_array_equal(ref["pose_in"][v], token)
