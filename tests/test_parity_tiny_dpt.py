"""Parity with the official PyTorch code on ``tiny_dpt`` (DPT heads), plain CUT3R update, frame by frame.

Two layers of checks: teacher-forced (each module fed the official inputs of that frame: isolates the module) and
free-running (our own recurrence from the images: every output and the recurrent state at every frame).
Bars: max abs error / max |golden| <= 1e-5 for states, memory, pose tokens and decoder layers, <= 1e-4 for head
outputs. Encoder tokens: <= 1e-4 (see ``test_encoder_tokens``: the official float16 rounding of q and k makes
float32 reordering noise flip roundings; even a float64 evaluation lands at ~5e-5 of the golden).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import ENCODER_BAR, EXAMPLES, HEAD_BAR, HEAD_KEYS, POSE_FREE_BAR, STATE_BAR, assert_rel, golden, rel_err

import ttsa3r_jax
from ttsa3r_jax.core.recurrent import encode
from ttsa3r_jax.model.network import CUT3RNet


@pytest.fixture(scope="module")
def inputs():
    return golden("tiny_dpt_inputs.npz")


@pytest.fixture(scope="module")
def ref():
    return golden("tiny_dpt_cut3r.npz")


@pytest.fixture(scope="module")
def images(inputs):
    return inputs["img"].transpose(0, 2, 3, 1)


def _apply(model, method, *args):
    return CUT3RNet(model.cfg).apply({"params": model.params}, *args, method=method)


def test_preprocessing_matches_official_loader(inputs):
    paths = [EXAMPLES / str(f) for f in inputs["frames"]]
    imgs = ttsa3r_jax.load_images(paths, size=int(inputs["size"]))
    np.testing.assert_array_equal(imgs, inputs["img"].transpose(0, 2, 3, 1))


def test_encoder_tokens(tiny_dpt, inputs, images):
    fn = jax.jit(lambda im: encode(tiny_dpt.params, tiny_dpt.cfg, im))
    worst = 0.0
    for t in range(images.shape[0]):
        feat, pos = fn(images[t])
        np.testing.assert_array_equal(np.asarray(pos), inputs["enc_pos"][t])
        worst = max(worst, assert_rel(feat, inputs["enc_feat"][t], ENCODER_BAR, f"F_t frame {t}"))
        assert_rel(jnp.mean(feat, axis=0), inputs["global_img_feat"][t], ENCODER_BAR, f"mean F_t frame {t}")
    assert worst > 0  # a real comparison happened


def test_encoder_fp16_rounding_is_what_the_official_code_does(tiny_dpt, inputs, images):
    """Without the float16 rounding of q/k around RoPE, F_t moves several times further from the golden."""
    cfg32 = tiny_dpt.cfg.replace(encoder_fp16_rope=False)
    with_fp16 = max(
        rel_err(encode(tiny_dpt.params, tiny_dpt.cfg, images[t])[0], inputs["enc_feat"][t])[1] for t in range(6)
    )
    without = max(rel_err(encode(tiny_dpt.params, cfg32, images[t])[0], inputs["enc_feat"][t])[1] for t in range(6))
    assert without > 4 * with_fp16, (with_fp16, without)


def test_initial_state_memory_and_positions(tiny_dpt, inputs):
    state, mem = _apply(tiny_dpt, CUT3RNet.initial_state)
    assert_rel(state, inputs["state_init"], STATE_BAR, "state_init")
    np.testing.assert_array_equal(np.asarray(mem), inputs["mem_init"])
    from ttsa3r_jax.model.decoder import POSE_POSITION, state_positions

    np.testing.assert_array_equal(
        np.asarray(state_positions(tiny_dpt.cfg.state_size, tiny_dpt.cfg.state_width)), inputs["state_pos"]
    )
    np.testing.assert_array_equal(np.array(POSE_POSITION), inputs["pose_pos"])


def test_pose_memory_read_and_write_teacher_forced(tiny_dpt, inputs, ref):
    np.testing.assert_array_equal(np.asarray(tiny_dpt.params["pose_token"][0, 0]), ref["pose_in"][0])
    for t in range(1, ref["pose_in"].shape[0]):
        pose = _apply(tiny_dpt, CUT3RNet.inquire, jnp.asarray(inputs["global_img_feat"][t]), ref["mem_in"][t])
        assert_rel(pose, ref["pose_in"][t], STATE_BAR, f"pose_in (inquire) frame {t}")
    for t in range(ref["mem_in"].shape[0]):
        mem = _apply(
            tiny_dpt,
            CUT3RNet.update_memory,
            ref["mem_in"][t],
            jnp.asarray(inputs["global_img_feat"][t]),
            jnp.asarray(ref["pose_out"][t]),
        )
        assert_rel(mem, ref["mem_cand"][t], STATE_BAR, f"mem_cand (update_mem) frame {t}")


def test_every_decoder_layer_teacher_forced(tiny_dpt, inputs, ref):
    fn = jax.jit(lambda s, f, p, q: _apply(tiny_dpt, CUT3RNet.decode_tokens, s, f, p, q))
    for t in range(ref["state_in"].shape[0]):
        cand, dec, dec_state, _, _ = fn(
            ref["state_in"][t], inputs["enc_feat"][t], inputs["enc_pos"][t], ref["pose_in"][t]
        )
        for layer in range(tiny_dpt.cfg.dec_depth):
            assert_rel(dec[layer + 1], ref["dec_img"][t, layer], STATE_BAR, f"dec_img frame {t} layer {layer + 1}")
            assert_rel(
                dec_state[layer], ref["dec_state"][t, layer], STATE_BAR, f"dec_state frame {t} layer {layer + 1}"
            )
        assert_rel(cand, ref["state_cand"][t], STATE_BAR, f"state_cand frame {t}")
        assert_rel(dec[-1][0], ref["pose_out"][t], STATE_BAR, f"pose_out frame {t}")


@pytest.mark.slow  # every head, every frame, teacher forced
def test_heads_teacher_forced(tiny_dpt, inputs, ref):
    hw = tuple(int(v) for v in inputs["true_shape"][0])
    hooks = tiny_dpt.cfg.head_hooks
    fn = jax.jit(lambda hi, pos: _apply(tiny_dpt, CUT3RNet.head, hi, pos, hw))
    for t in range(ref["dec_img"].shape[0]):
        dec = [inputs["enc_feat"][t]] + [ref["dec_img"][t, layer] for layer in range(tiny_dpt.cfg.dec_depth)]
        head_in = [dec[0], dec[hooks[1]][1:], dec[hooks[2]][1:], dec[hooks[3]]]
        out = fn(head_in, inputs["enc_pos"][t])
        for key in HEAD_KEYS:
            # fed the official decoder outputs, the heads meet the state bar too (measured <= 2.7e-6)
            assert_rel(out[key], ref[key][t], STATE_BAR, f"{key} frame {t} (teacher-forced head)")


@pytest.fixture(scope="module")
def free_run(tiny_dpt, images):
    return ttsa3r_jax.reconstruct(tiny_dpt, images, update="cut3r", return_states=True)


@pytest.mark.slow  # uses the module's free-running reconstruct with every state returned
@pytest.mark.parametrize(
    "key,bar",
    [
        ("state_in", STATE_BAR),
        ("state_cand", STATE_BAR),
        ("state_out", STATE_BAR),
        ("mem_in", STATE_BAR),
        ("mem_out", STATE_BAR),
        ("pose_in", POSE_FREE_BAR),
        ("pose_out", POSE_FREE_BAR),
        ("update_rate", 0.0),
    ]
    + [(k, HEAD_BAR) for k in HEAD_KEYS],
)
def test_free_running_every_frame(free_run, ref, key, bar):
    for t in range(ref[key].shape[0]):
        assert_rel(free_run[key][t], ref[key][t], bar, f"{key} frame {t}")


@pytest.mark.slow  # uses the module's free-running reconstruct with every state returned
def test_free_running_derived_geometry(free_run, ref, inputs):
    assert_rel(free_run.cam_to_world, ref["demo_c2w"], HEAD_BAR, "cam_to_world vs demo_c2w")
    np.testing.assert_array_equal(np.asarray(free_run.depth), np.asarray(free_run.pts3d_in_self_view)[..., 2])
    world = ttsa3r_jax.geometry.transform_points(free_run.cam_to_world, free_run.pts3d_in_self_view)
    assert_rel(world, ref["demo_world_pts"], HEAD_BAR, "world points vs demo_world_pts")
    h, w = inputs["true_shape"][0]
    k = np.asarray(free_run.intrinsics)
    np.testing.assert_array_equal(k[:, 0, 2], w // 2)
    np.testing.assert_array_equal(k[:, 1, 2], h // 2)
    # Random weights: the demo's focal is clipped to 0 on most frames; where it is not, it is tiny and
    # ill-conditioned (the Weiszfeld estimate of a non-pinhole cloud). geometry tests cover meaningful input.
    focal = np.asarray(free_run.focal)
    assert ((ref["demo_focal"] == 0) <= (focal <= 1e-3)).all()


@pytest.mark.slow  # uses the module's free-running reconstruct with every state returned
def test_output_shapes_and_layout(free_run, images):
    t, h, w, _ = images.shape
    s = 36
    expect = {
        "pts3d_in_self_view": (t, h, w, 3),
        "conf_self": (t, h, w),
        "pts3d_in_other_view": (t, h, w, 3),
        "conf": (t, h, w),
        "rgb": (t, h, w, 3),
        "camera_pose": (t, 7),
        "update_rate": (t, s),
        "state_cand": (t, s, 64),
        "state_out": (t, s, 64),
        "cam_to_world": (t, 4, 4),
        "depth": (t, h, w),
        "focal": (t,),
        "intrinsics": (t, 3, 3),
    }
    for key, shape in expect.items():
        assert free_run[key].shape == shape, key
        assert getattr(free_run, key).shape == shape
