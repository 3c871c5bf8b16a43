"""Streaming API: pushing frames one by one or in chunks equals ``reconstruct``; a saved stream resumes exactly."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from helpers import golden, max_rel_predictions

import ttsa3r_jax
from ttsa3r_jax.errors import UserError
from ttsa3r_jax.streaming import Reconstructor


@pytest.fixture(scope="module")
def images():
    return golden("tiny_dpt_inputs.npz")["img"].transpose(0, 2, 3, 1)


def _stack(preds):
    return {k: np.stack([np.asarray(p[k]) for p in preds]) for k in preds[0]}


def _assert_same(stream: dict, ref, bar=1e-5):
    assert max_rel_predictions(stream, ref, check_focal=False) <= bar


@pytest.mark.slow  # 50-180 s on the loaded 2-core box (compiles)
@pytest.mark.parametrize("pose_chaining", ["anchored", "ttt3r_demo"])
def test_push_equals_reconstruct_with_resets(tiny_dpt, images, pose_chaining):
    ref = ttsa3r_jax.reconstruct(tiny_dpt, images, update="ttsa3r", reset_every=3, pose_chaining=pose_chaining)
    rec = Reconstructor(tiny_dpt, "ttsa3r", reset_every=3, pose_chaining=pose_chaining)
    preds = [rec.push(images[0]), rec.push(images[1])]
    chunk = rec.push_chunk(images[2:5])  # a chunk that contains a reset
    preds += [{k: v[i] for k, v in chunk.items()} for i in range(3)]
    preds.append(rec.push(images[5]))
    _assert_same(_stack(preds), ref)
    assert rec.frames_seen == 6


def test_save_and_restore_resume_the_stream(tiny_dpt, images, tmp_path):
    ref = ttsa3r_jax.reconstruct(tiny_dpt, images, update="ttt3r", reset_every=4)
    rec = Reconstructor(tiny_dpt, "ttt3r", reset_every=4)
    first = [rec.push(images[t]) for t in range(3)]
    rec.save(tmp_path / "stream")
    resumed = Reconstructor(tiny_dpt, "ttt3r", reset_every=4).restore(tmp_path / "stream")
    rest = [resumed.push(images[t]) for t in range(3, 6)]
    _assert_same(_stack(first + rest), ref)
    with pytest.raises(FileExistsError):
        rec.save(tmp_path / "stream")
    with pytest.raises(ValueError, match="reset_every=4"):
        Reconstructor(tiny_dpt, "ttt3r", reset_every=2).restore(tmp_path / "stream")
    with pytest.raises(ValueError, match="update='ttt3r'"):
        Reconstructor(tiny_dpt, "ttsa3r", reset_every=4).restore(tmp_path / "stream")
    with pytest.raises(ValueError, match="tau="):
        Reconstructor(tiny_dpt, "ttt3r", reset_every=4, tau=2.0).restore(tmp_path / "stream")
    with pytest.raises(ValueError, match="fusion="):
        Reconstructor(tiny_dpt, "ttt3r", reset_every=4, fusion="max").restore(tmp_path / "stream")
    with pytest.raises(ValueError, match="abs_after_mean="):
        Reconstructor(tiny_dpt, "ttt3r", reset_every=4, abs_after_mean=False).restore(tmp_path / "stream")
    other = ttsa3r_jax.Model(tiny_dpt.cfg, jax.tree_util.tree_map(lambda x: x * 1.0001, tiny_dpt.params))
    with pytest.raises(ValueError, match="other weights"):
        Reconstructor(other, "ttt3r", reset_every=4).restore(tmp_path / "stream")
    with pytest.raises(UserError, match="not a saved stream"):
        Reconstructor(tiny_dpt, "ttt3r").restore(tmp_path / "nothing")


def test_stream_rejects_other_frame_sizes_and_bad_options(tiny_dpt, images):
    rec = Reconstructor(tiny_dpt, "cut3r")
    rec.push(images[0])
    with pytest.raises(ValueError, match="differs from the stream"):
        rec.push(images[0, :32])
    with pytest.raises(ValueError, match=r"\(T, 3, H, W\)"):
        rec.push_chunk(images.transpose(0, 3, 1, 2))
    with pytest.raises(ValueError):
        Reconstructor(tiny_dpt, "nope")
    with pytest.raises(ValueError):
        Reconstructor(tiny_dpt, "ttsa3r", reset_every=0)
    with pytest.raises(ValueError, match="nothing to save"):
        Reconstructor(tiny_dpt, "cut3r").save("/tmp/never")


@pytest.mark.slow  # 50-180 s on the loaded 2-core box (compiles)
def test_pose_chain_stays_on_device_and_matches_geometry(tiny_dpt, images):
    """The chaining carry is a device pytree (no host round trip per push) and one chunk of the whole video gives
    the same world poses as the one-shot reconstruct, which chains with ``geometry.chain_reset_poses``."""
    rec = Reconstructor(tiny_dpt, "cut3r", reset_every=2)
    pred = rec.push_chunk(images)
    assert all(isinstance(x, jax.Array) for x in jax.tree_util.tree_leaves(rec.chain))
    ref = ttsa3r_jax.reconstruct(tiny_dpt, images, update="cut3r", reset_every=2)
    np.testing.assert_allclose(pred["cam_to_world"], ref["cam_to_world"], rtol=0, atol=1e-6)
