"""Parity on ``tiny_linear`` (the linear head of the 224 checkpoint), 224x224 inputs, cut3r and ttsa3r modes."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from helpers import ENCODER_BAR, EXAMPLES, HEAD_BAR, HEAD_KEYS, POSE_FREE_BAR, STATE_BAR, assert_rel, golden

import ttsa3r_jax
from ttsa3r_jax.core.recurrent import encode
from ttsa3r_jax.model.network import CUT3RNet


@pytest.fixture(scope="module")
def inputs():
    return golden("tiny_linear_inputs.npz")


@pytest.fixture(scope="module")
def images(inputs):
    return inputs["img"].transpose(0, 2, 3, 1)


def test_size_224_preprocessing(inputs):
    paths = [EXAMPLES / str(f) for f in inputs["frames"]]
    np.testing.assert_array_equal(ttsa3r_jax.load_images(paths, size=224), inputs["img"].transpose(0, 2, 3, 1))


def test_encoder_tokens(tiny_linear, inputs, images):
    for t in range(images.shape[0]):
        feat, pos = encode(tiny_linear.params, tiny_linear.cfg, images[t])
        np.testing.assert_array_equal(np.asarray(pos), inputs["enc_pos"][t])
        assert_rel(feat, inputs["enc_feat"][t], ENCODER_BAR, f"F_t frame {t}")


def test_linear_head_teacher_forced(tiny_linear, inputs):
    ref = golden("tiny_linear_cut3r.npz")
    hooks = tiny_linear.cfg.head_hooks
    net = CUT3RNet(tiny_linear.cfg)
    fn = jax.jit(lambda hi, pos: net.apply({"params": tiny_linear.params}, hi, pos, (224, 224), method=CUT3RNet.head))
    for t in range(ref["dec_img"].shape[0]):
        dec = [inputs["enc_feat"][t]] + list(ref["dec_img"][t])
        out = fn([dec[0], dec[hooks[1]][1:], dec[hooks[2]][1:], dec[hooks[3]]], inputs["enc_pos"][t])
        for key in HEAD_KEYS:
            assert_rel(out[key], ref[key][t], STATE_BAR, f"{key} frame {t} (teacher-forced)")
        assert (np.asarray(out["pts3d_in_self_view"])[..., 2] >= 0).all()  # pos_z on the self view


@pytest.mark.slow  # free-running reconstruct per rule
@pytest.mark.parametrize("mode", ["cut3r", "ttsa3r"])
def test_free_running(tiny_linear, images, mode):
    ref = golden(f"tiny_linear_{mode}.npz")
    pred = ttsa3r_jax.reconstruct(tiny_linear, images, update=mode, return_states=True)
    for t in range(images.shape[0]):
        for key in ("state_in", "state_cand", "state_out", "mem_in", "mem_cand", "mem_out", "update_rate"):
            assert_rel(pred[key][t], ref[key][t], STATE_BAR, f"{mode} {key} frame {t}")
        for key in ("pose_in", "pose_out"):
            assert_rel(pred[key][t], ref[key][t], POSE_FREE_BAR, f"{mode} {key} frame {t}")
        for key in HEAD_KEYS:
            assert_rel(pred[key][t], ref[key][t], HEAD_BAR, f"{mode} {key} frame {t}")
    assert_rel(pred.cam_to_world, ref["demo_c2w"], 1e-4, "cam_to_world vs demo_c2w")
    np.testing.assert_array_equal(np.asarray(pred.intrinsics)[:, :2, 2], ref["demo_pp"])
    if mode == "ttsa3r":
        for key in ("temporal_mask", "spatial_mask"):
            assert_rel(pred[key][1:], ref[f"ttsa_{key}"][1:], 1e-5, f"{key}")
        for key in ("state_change", "feat_dissimilarity", "spatial_signal"):
            assert_rel(pred[key][1:], ref[f"ttsa_{key}"][1:], 1e-4, f"{key}")
