"""The bundled synthetic-trained default: both layouts load to the same weights; it beats random weights."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

import ttsa3r_jax
from ttsa3r_jax.training.default_model import DEFAULT_DIR, PTH_NAME


def test_default_model_both_layouts_identical():
    model = ttsa3r_jax.load_default_model()
    assert model.cfg.head_type == "linear" and model.cfg.img_size == (128, 128)
    from_pth = ttsa3r_jax.load_model(DEFAULT_DIR / PTH_NAME)
    la = jax.tree_util.tree_leaves_with_path(model.params)
    lb = dict(jax.tree_util.tree_leaves_with_path(from_pth.params))
    assert len(la) == len(lb)
    for path, leaf in la:
        np.testing.assert_array_equal(np.asarray(leaf), np.asarray(lb[path]), err_msg=str(path))
    meta = json.loads((DEFAULT_DIR / "config.json").read_text())
    assert meta["steps"] > 0 and meta["recipe"]["model"] == "small"
    size = sum(p.stat().st_size for p in DEFAULT_DIR.rglob("*") if p.is_file())
    assert size <= 30 * 2 ** 20, f"default model is {size / 2 ** 20:.1f} MiB"


@pytest.mark.slow
def test_default_model_beats_random_weights_on_held_out_sequence():
    from ttsa3r_jax.model.network import random_params
    from ttsa3r_jax.training.evaluate import TEST_SEED_BASE, evaluate_model

    model = ttsa3r_jax.load_default_model()
    rnd = ttsa3r_jax.Model(model.cfg, random_params(model.cfg, seed=0, hw=(128, 128)))
    seeds = [TEST_SEED_BASE + 1, TEST_SEED_BASE + 3]
    res = evaluate_model(model, seeds, num_frames=8)
    trained, baseline = res["summary"], evaluate_model(rnd, seeds, num_frames=8)["summary"]
    assert trained["abs_rel"] < baseline["abs_rel"], (trained, baseline)
    assert trained["delta"] > baseline["delta"], (trained, baseline)
    # the summary is the mean over the sequences with its standard error
    per_seq = np.array([r["abs_rel"] for r in res["sequences"]])
    assert trained["abs_rel"] == pytest.approx(per_seq.mean(), rel=1e-12)
    assert trained["abs_rel_se"] == pytest.approx(abs(per_seq[0] - per_seq[1]) / 2, rel=1e-9)


def test_export_writes_both_layouts_without_torch(tmp_path):
    """``export`` (how the default is bundled) writes the converted directory and the official-layout .pth through
    the torch-free writer; it checks the round trip itself, and the .pth loads to the same weights."""
    from ttsa3r_jax.training.default_model import export

    model = ttsa3r_jax.load_default_model()
    info = export(model.params, model.cfg, tmp_path / "bundle", meta={"steps": 1})
    assert info["n_parameters"] == sum(np.size(x) for x in jax.tree_util.tree_leaves(model.params))
    back = ttsa3r_jax.load_model(tmp_path / "bundle" / PTH_NAME)
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(model.params), jax.tree_util.tree_leaves(back.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=str(path))


def test_official_key_order_needs_no_test_fixture():
    """The export's keys come from the key table alone (``params_to_state_dict``; the runtime reads nothing under
    tests/); they are exactly the keys of the released linear checkpoint's list that this smaller config has, and
    the bundled .pth was written with them."""
    from pathlib import Path

    from ttsa3r_jax.training.default_model import official_key_order
    from convert.converter import params_to_state_dict, read_official

    model = ttsa3r_jax.load_default_model()
    own = list(params_to_state_dict(jax.tree_util.tree_map(np.asarray, model.params)))
    manifest = Path(__file__).resolve().parent / "fixtures" / "full_224_linear_manifest.json"
    released = official_key_order(model.params, manifest)
    assert len(own) == len(set(own)) == len(jax.tree_util.tree_leaves(model.params))
    assert set(own) == set(released)
    _, sd, _ = read_official(DEFAULT_DIR / PTH_NAME)
    assert set(sd) == set(own)
