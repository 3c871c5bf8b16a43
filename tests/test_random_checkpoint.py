"""benchmarks/random_checkpoint.py: deterministic, complete, official layout, and readable by our loader."""

from __future__ import annotations

import argparse
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from ttsa3r_convert.pth_reader import read_checkpoint

torch = pytest.importorskip("torch")

ROOT = Path(__file__).resolve().parent.parent
MANIFEST = ROOT / "tests" / "fixtures" / "tiny_dpt_weights_manifest.json"


def _load_generator():
    spec = importlib.util.spec_from_file_location("random_checkpoint", ROOT / "benchmarks" / "random_checkpoint.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


rc = _load_generator()


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("random_ckpt")
    paths = [d / "a.pth", d / "b.pth"]
    for p in paths:
        assert rc.main(["--manifest", str(MANIFEST), "--out", str(p), "--seed", "0"]) == 0
    return paths


def test_deterministic_and_complete(two_runs):
    manifest = json.loads(MANIFEST.read_text())
    a, b = (read_checkpoint(p) for p in two_runs)
    assert a.model_config == b.model_config == manifest["config"]
    assert list(a.state_dict) == list(b.state_dict) == list(manifest["keys"])
    for key, spec in manifest["keys"].items():
        x, y = a.state_dict[key], b.state_dict[key]
        assert list(x.shape) == spec["shape"] and x.dtype == np.dtype(spec["dtype"]), key
        assert x.tobytes() == y.tobytes(), f"{key} differs between two runs"
        assert np.isfinite(x).all(), key
        if spec.get("alias_of"):
            assert np.array_equal(x, a.state_dict[spec["alias_of"]]), key


def test_official_layout(two_runs):
    """What the official load_model reads: torch.load (weights_only + Namespace), ckpt['args'].model, ckpt['model']."""
    torch.serialization.add_safe_globals([argparse.Namespace])
    ckpt = torch.load(two_runs[0], map_location="cpu")
    assert isinstance(ckpt["args"], argparse.Namespace) and ckpt["args"].model.startswith("ARCroco3DStereo(")
    sd = ckpt["model"]
    alias = "downstream_head.dpt_self.scratch.layer_rn.0.weight"
    assert sd[alias].data_ptr() == sd["downstream_head.dpt_self.scratch.layer1_rn.weight"].data_ptr()
    assert torch.all(sd["enc_norm.weight"] == 1) and torch.all(sd["enc_norm.bias"] == 0)
    assert 0.5 < float(sd["enc_blocks.0.attn.qkv.weight"].std() * 128**0.5) < 1.5  # N(0, 1/fan_in)


def test_values_independent_of_key_order_and_seeded():
    manifest = rc.load_manifest(MANIFEST)
    keys = list(manifest["keys"])[:40]
    forward = {"config": manifest["config"], "keys": {k: manifest["keys"][k] for k in keys}}
    backward = {"config": manifest["config"], "keys": {k: manifest["keys"][k] for k in reversed(keys)}}
    sd_f, sd_b = rc.build_state_dict(forward, seed=3), rc.build_state_dict(backward, seed=3)
    assert all(torch.equal(sd_f[k], sd_b[k]) for k in keys)
    other = rc.tensor_for_key("pose_token", [1, 1, 64], seed=4)
    assert not np.array_equal(sd_f["pose_token"].numpy(), other)


def test_our_loader_accepts_it(two_runs):
    import ttsa3r_jax

    model = ttsa3r_jax.load_model(two_runs[0])
    assert model.cfg.enc_embed_dim == 128 and model.cfg.dec_depth == 4
