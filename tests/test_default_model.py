"""The bundled synthetic-trained default: one layout in the package (the official .pth, with its model card); the
converter writes the other (a converted directory) on demand with the same weights; it beats random weights."""

from __future__ import annotations

import json

import chex
import jax
import numpy as np
import pytest

import ttsa3r_jax
from ttsa3r_jax.assets import DEFAULT_MODEL, DEFAULT_MODEL_CARD, DEFAULT_MODEL_DIR


def _numpy(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


def test_one_layout_bundled_and_the_other_written_on_demand(tmp_path):
    from ttsa3r_convert import convert_checkpoint

    assert sorted(p.name for p in DEFAULT_MODEL_DIR.iterdir()) == sorted([DEFAULT_MODEL.name, DEFAULT_MODEL_CARD.name])
    model = ttsa3r_jax.load_default_model()
    assert model.cfg.head_type == "linear" and model.cfg.img_size == (128, 128)
    card = json.loads(DEFAULT_MODEL_CARD.read_text())
    assert card["steps"] > 0 and card["recipe"]["model"] == "small" and card["checkpoint"] == DEFAULT_MODEL.name
    assert model.cfg.encoder_fp16_rope is card["encoder_fp16_rope"] is False  # as trained (the .pth cannot say)
    convert_checkpoint(DEFAULT_MODEL, tmp_path / "converted")
    converted = ttsa3r_jax.load_model(tmp_path / "converted", encoder_fp16_rope=False)
    assert converted.cfg == model.cfg
    chex.assert_trees_all_equal(_numpy(converted.params), _numpy(model.params))
    size = DEFAULT_MODEL.stat().st_size
    assert size <= 16 * 2**20, f"default model is {size / 2**20:.1f} MiB"


@pytest.mark.slow
def test_default_model_beats_random_weights_on_held_out_sequence():
    from ttsa3r_jax.model.network import random_params
    from ttsa3r_jax.synthetic.clips import TEST_SEED_BASE
    from ttsa3r_jax.training.evaluate import evaluate_model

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


def test_export_writes_the_pth_and_its_card_without_torch(tmp_path):
    """``export`` (how the default is bundled) writes the official-layout .pth through the torch-free writer and the
    model card; it checks the round trip itself, and the .pth loads to the same weights."""
    from ttsa3r_jax.training.default_model import export

    model = ttsa3r_jax.load_default_model()
    info = export(model.params, model.cfg, tmp_path / "bundle", meta={"steps": 1})
    assert info["n_parameters"] == sum(np.size(x) for x in jax.tree_util.tree_leaves(model.params))
    assert sorted(p.name for p in (tmp_path / "bundle").iterdir()) == sorted(
        [DEFAULT_MODEL.name, DEFAULT_MODEL_CARD.name]
    )
    assert json.loads((tmp_path / "bundle" / DEFAULT_MODEL_CARD.name).read_text())["steps"] == 1
    back = ttsa3r_jax.load_model(tmp_path / "bundle" / DEFAULT_MODEL.name, encoder_fp16_rope=False)
    assert back.cfg == model.cfg
    chex.assert_trees_all_equal(_numpy(back.params), _numpy(model.params))
    with pytest.raises(FileExistsError):
        export(model.params, model.cfg, tmp_path / "bundle", overwrite=False)


def test_official_key_order_needs_no_test_fixture():
    """The export's keys come from the key table alone (``params_to_state_dict``; the runtime reads nothing under
    tests/); they are exactly the keys of the released linear checkpoint's list that this smaller config has, and
    the bundled .pth was written with them."""
    from pathlib import Path

    from ttsa3r_convert.converter import params_to_state_dict, read_official
    from ttsa3r_jax.training.default_model import official_key_order

    model = ttsa3r_jax.load_default_model()
    own = list(params_to_state_dict(jax.tree_util.tree_map(np.asarray, model.params)))
    manifest = Path(__file__).resolve().parent / "fixtures" / "full_224_linear_manifest.json"
    released = official_key_order(model.params, manifest)
    assert len(own) == len(set(own)) == len(jax.tree_util.tree_leaves(model.params))
    assert set(own) == set(released)
    _, sd, _ = read_official(DEFAULT_MODEL)
    assert set(sd) == set(own)
