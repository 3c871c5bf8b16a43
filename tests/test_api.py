"""Public API behaviour: sweeps, batches of videos, argument checking before compilation, memory in T."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from helpers import golden, max_rel_predictions

import ttsa3r_jax
from ttsa3r_jax import api


@pytest.fixture(scope="module")
def images():
    return golden("tiny_dpt_inputs.npz")["img"].transpose(0, 2, 3, 1)


@pytest.mark.slow  # 50-180 s on the loaded 2-core box (compiles)
def test_sweep_slices_equal_their_own_runs(tiny_dpt, images):
    taus = [0.5, 1.0, 1.5]
    sweep = ttsa3r_jax.reconstruct_sweep(tiny_dpt, images, update="ttsa3r", tau=taus)
    assert sweep.update_rate.shape == (3,) + (images.shape[0], 36)
    assert sweep.pts3d_in_self_view.shape == (3,) + images.shape
    vmapped = ttsa3r_jax.reconstruct_sweep(tiny_dpt, images, update="ttsa3r", tau=taus, stacking="vmap")
    for i, tau in enumerate(taus):
        single = ttsa3r_jax.reconstruct(tiny_dpt, images, update="ttsa3r", tau=tau)
        # CPU default stacking="map": each slice runs its single run's computation (measured: identical)
        assert max_rel_predictions({k: v[i] for k, v in sweep.items()}, single) <= 1e-6, tau
        # stacking="vmap" (the accelerators' default) batches the arithmetic, so other fusions and float32
        # roundings from frame 0 on: measured 1.8e-6 to 2.0e-6 per slice
        assert max_rel_predictions({k: v[i] for k, v in vmapped.items()}, single) < 5e-6, tau
    # the settings really differ
    assert np.abs(np.asarray(sweep.update_rate[0] - sweep.update_rate[2])).max() > 1e-2


@pytest.mark.slow  # 50-180 s on the loaded 2-core box (compiles)
def test_fusion_and_rule_ablation_in_one_sweep(tiny_dpt, images):
    sweep = ttsa3r_jax.reconstruct_sweep(
        tiny_dpt,
        images[:3],
        update=["ttsa3r", "ttsa3r", "taum", "scum", "ttt3r"],
        fusion=["mul", "min", "mul", "mul", "mul"],
    )
    rate = np.asarray(sweep.update_rate)[:, 1:]
    t, s = np.asarray(sweep.temporal_mask)[:, 1:], np.asarray(sweep.spatial_mask)[:, 1:]
    np.testing.assert_allclose(rate[0], t[0] * s[0], rtol=1e-6)
    np.testing.assert_allclose(rate[1], np.minimum(t[1], s[1]), rtol=1e-6)
    np.testing.assert_allclose(rate[2], t[2], rtol=1e-6)
    np.testing.assert_allclose(rate[3], s[3], rtol=1e-6)
    np.testing.assert_allclose(rate[4], 1 / (1 + np.exp(-np.asarray(sweep.ttt3r_logit_mean)[4, 1:])), rtol=1e-5)


@pytest.mark.slow  # 50-180 s on the loaded 2-core box (compiles)
def test_batch_of_videos_with_lengths(tiny_dpt, images):
    batch = np.stack([images, np.concatenate([images[3:], images[:3]]), images])
    lengths = [6, 4, 2]
    pred = ttsa3r_jax.reconstruct(tiny_dpt, batch, update="ttsa3r", lengths=lengths, reset_every=3)
    assert pred.camera_pose.shape == (3, 6, 7)
    for b, n in enumerate(lengths):
        own = ttsa3r_jax.reconstruct(tiny_dpt, batch[b, :n], update="ttsa3r", reset_every=3)
        assert max_rel_predictions({k: v[b, :n] for k, v in pred.items()}, own) <= 1e-6, b  # map: identical
        # padded frames are zeroed and never influence anything
        assert np.all(np.asarray(pred.update_rate[b, n:]) == 0)


@pytest.mark.slow  # 50-180 s on the loaded 2-core box (compiles)
def test_sweep_over_a_batch(tiny_dpt, images):
    batch = np.stack([images[:3], images[3:]])
    pred = ttsa3r_jax.reconstruct_sweep(tiny_dpt, batch, tau=[1.0, 2.0], lengths=[3, 2])
    assert pred.update_rate.shape == (2, 2, 3, 36)
    own = ttsa3r_jax.reconstruct(tiny_dpt, images[3:5], update="ttsa3r", tau=2.0)
    assert max_rel_predictions({k: v[1, 1, :2] for k, v in pred.items()}, own) <= 1e-6


@pytest.mark.slow  # 50-180 s on the loaded 2-core box (compiles)
def test_one_program_serves_every_gate_setting(tiny_dpt, images, monkeypatch):
    """Rule, tau and fusion are traced: changing them reuses the compiled program. (Frames of a width no other test
    uses, so the first call traces without clearing the program cache that the rest of the suite shares.)"""
    traced = []
    from ttsa3r_jax.core import sequence

    real = sequence.scan_views
    monkeypatch.setattr(sequence, "scan_views", lambda *a, **k: traced.append(1) or real(*a, **k))
    for update, tau, fusion in [
        ("cut3r", 1.5, "mul"),
        ("ttt3r", 1.5, "mul"),
        ("ttsa3r", 0.7, "avg"),
        ("taum", 2.0, "max"),
    ]:
        ttsa3r_jax.reconstruct(tiny_dpt, images[:2, :, :80], update=update, tau=tau, fusion=fusion)
    assert len(traced) == 1


@pytest.mark.parametrize(
    "kwargs,needle",
    [
        (dict(update="ttt4r"), "unknown"),
        (dict(update="ttsa3r", fusion="xor"), "fusion"),
        (dict(update="ttsa3r", tau=float("nan")), "tau"),
        (dict(update="ttsa3r", tau=float("inf")), "tau"),
        (dict(reset_every=0), "reset_every"),
        (dict(reset_every=2.5), "reset_every"),
        (dict(pose_chaining="magic"), "pose_chaining"),
        (dict(reset_pose="maybe", reset_every=2), "reset_pose"),
        (dict(stacking="pmap"), "stacking"),
    ],
)
def test_bad_options_fail_before_compiling(tiny_dpt, images, kwargs, needle, monkeypatch):
    monkeypatch.setattr(api, "chunk_program", lambda *a, **k: pytest.fail("compiled before validating"))
    with pytest.raises(ValueError, match=needle):
        ttsa3r_jax.reconstruct(tiny_dpt, images, **kwargs)


def test_bad_images(tiny_dpt, images, monkeypatch):
    monkeypatch.setattr(api, "chunk_program", lambda *a, **k: pytest.fail("compiled before validating"))
    with pytest.raises(ValueError, match=r"\(T, 3, H, W\)"):
        ttsa3r_jax.reconstruct(tiny_dpt, images.transpose(0, 3, 1, 2))
    with pytest.raises(ValueError, match="no frames"):
        ttsa3r_jax.reconstruct(tiny_dpt, images[:0])
    with pytest.raises(ValueError, match="multiple of the patch size"):
        ttsa3r_jax.reconstruct(tiny_dpt, images[:, :40])
    with pytest.raises(ValueError, match="float"):
        ttsa3r_jax.reconstruct(tiny_dpt, (images * 100).astype(np.uint8))
    with pytest.raises(ValueError, match="shape"):
        ttsa3r_jax.reconstruct(tiny_dpt, images[0])
    with pytest.raises(TypeError, match="load_images"):
        ttsa3r_jax.reconstruct(tiny_dpt, ["a.jpg"])
    batch = np.stack([images, images])
    with pytest.raises(ValueError, match="every length"):
        ttsa3r_jax.reconstruct(tiny_dpt, batch, lengths=[6, 7])
    with pytest.raises(ValueError, match="one length per video"):
        ttsa3r_jax.reconstruct(tiny_dpt, batch, lengths=[6])
    with pytest.raises(ValueError, match="lists"):
        ttsa3r_jax.reconstruct_sweep(tiny_dpt, images, tau=[1.0, 2.0], fusion=["mul", "avg", "min"])


@pytest.mark.slow  # 50-180 s on the loaded 2-core box (compiles)
def test_memory_does_not_grow_with_frames(tiny_dpt, images):
    """The compiled scan's temporary buffers are the same for 6 and 24 frames (only the stacked outputs grow)."""
    from ttsa3r_jax.core.sequence import forward
    from ttsa3r_jax.core.spec import RunSpec

    cfg = tiny_dpt.cfg
    fn = jax.jit(lambda p, im: forward(p, cfg, im, RunSpec()))
    temps = []
    for t in (6, 24):
        imgs = np.resize(images, (t,) + images.shape[1:])
        compiled = fn.lower(tiny_dpt.params, imgs).compile()
        stats = compiled.memory_analysis()
        if stats is None:
            pytest.skip("backend gives no memory analysis")
        temps.append(stats.temp_size_in_bytes)
    assert temps[1] <= temps[0] * 1.05 + 65536, temps


@pytest.mark.slow  # 50-180 s on the loaded 2-core box (compiles)
def test_mixed_sweep_with_resets_follows_each_rules_reset_path(tiny_dpt, images):
    """One program for a sweep over ttt3r and ttsa3r with resets; each slice keeps its own official reset path
    (pose_token parameter after a reset for ttt3r, memory read for ttsa3r) and equals its own run."""
    sweep = ttsa3r_jax.reconstruct_sweep(tiny_dpt, images, update=["ttt3r", "ttsa3r"], reset_every=3)
    for i, update in enumerate(["ttt3r", "ttsa3r"]):
        own = ttsa3r_jax.reconstruct(tiny_dpt, images, update=update, reset_every=3)
        assert max_rel_predictions({k: v[i] for k, v in sweep.items()}, own) <= 1e-6, update  # measured 0
    forced = ttsa3r_jax.reconstruct(tiny_dpt, images, update="ttsa3r", reset_every=3, reset_pose="token")
    assert np.abs(np.asarray(forced.camera_pose[3:]) - np.asarray(sweep.camera_pose[1, 3:])).max() > 1e-4


@pytest.mark.slow  # 50-180 s on the loaded 2-core box (compiles)
def test_predictions_are_a_pytree_with_a_shape_contract(tiny_dpt, images):
    """``Predictions`` flattens to one leaf per output (so block_until_ready / tree_map work) and keeps its
    class through tree_map; every output has the documented leading time axis and float32 dtype."""
    import chex

    pred = ttsa3r_jax.reconstruct(tiny_dpt, images[:3], update="ttsa3r", outputs=("depth", "cam_to_world", "conf"))
    assert len(jax.tree_util.tree_leaves(pred)) == 3
    doubled = jax.tree_util.tree_map(lambda x: 2 * x, pred)
    assert isinstance(doubled, ttsa3r_jax.Predictions) and sorted(doubled) == sorted(pred)
    np.testing.assert_array_equal(doubled.depth, 2 * pred.depth)
    jax.block_until_ready(jax.tree_util.tree_map(jax.numpy.asarray, pred))
    t, h, w = images[:3].shape[:3]
    chex.assert_shape(pred.depth, (t, h, w))
    chex.assert_shape(pred.conf, (t, h, w))
    chex.assert_shape(pred.cam_to_world, (t, 4, 4))
    chex.assert_type([pred.depth, pred.conf, pred.cam_to_world], np.float32)
    paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_leaves_with_path(pred)]
    assert paths == ["['cam_to_world']", "['conf']", "['depth']"]
