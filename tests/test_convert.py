"""Converter: strict key table, lossless round trip, full released configs accounted for, safe failure modes."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import chex
import jax
import numpy as np
import pytest
from flax.traverse_util import flatten_dict
from helpers import FIXTURES

import ttsa3r_jax
from ttsa3r_convert import (
    CheckpointError,
    ConversionError,
    convert_checkpoint,
    load_converted,
    params_to_state_dict,
    read_checkpoint,
    read_official,
    state_dict_to_params,
)
from ttsa3r_convert.key_table import alias_target, classify, flax_shape
from ttsa3r_jax.model.config import config_to_string, cut3r_224_linear, cut3r_512_dpt, parse_config_string
from ttsa3r_jax.model.network import abstract_params

ROOT = Path(__file__).resolve().parent.parent

CHECKPOINTS = ["tiny_dpt.pth", "tiny_linear.pth"]


@pytest.mark.parametrize("name", CHECKPOINTS)
def test_round_trip_is_bit_exact(name):
    cfg, sd, _ = read_official(FIXTURES / name)
    params, unused = state_dict_to_params(sd, cfg)
    back = params_to_state_dict(params, key_order=list(sd))
    for key, value in sd.items():
        target = alias_target(key)
        ours = back[target] if target else back[key]
        assert ours.dtype == value.dtype and ours.shape == value.shape, key
        np.testing.assert_array_equal(ours, value, err_msg=key)
    assert set(unused) == {k for k in sd if alias_target(k)}
    assert all("alias" in why for why in unused.values())


@pytest.mark.parametrize(
    "manifest,preset",
    [("full_512_dpt_manifest.json", cut3r_512_dpt), ("full_224_linear_manifest.json", cut3r_224_linear)],
)
def test_full_released_config_accounts_for_every_key(manifest, preset):
    info = json.loads((FIXTURES / manifest).read_text())
    cfg = parse_config_string(info["model"])
    # load_model forces landscape_only=False; it has no effect on parameters
    assert cfg.replace(landscape_only=False) == preset()
    target = flatten_dict(abstract_params(cfg))  # jax.eval_shape: no weights allocated
    filled = {}
    for key, meta in info["keys"].items():
        assert meta["dtype"].endswith("float32"), key
        if alias_target(key):
            assert meta.get("alias_of") == alias_target(key), key
            continue
        path, kind = classify(key)
        assert path in target, f"{key} -> {'/'.join(path)} not in the Flax tree"
        assert flax_shape(kind, meta["shape"]) == tuple(target[path].shape), key
        assert path not in filled, f"{key} and {filled.get(path)} map to the same leaf"
        filled[path] = key
    assert set(filled) == set(target), sorted("/".join(p) for p in set(target) - set(filled))
    n = sum(int(np.prod(v.shape)) for v in target.values())
    assert n == info["n_params_unique"]


def test_tiny_key_set_equals_full_key_set_at_tiny_depth():
    full = json.loads((FIXTURES / "full_224_linear_manifest.json").read_text())["keys"]
    _, sd, _ = read_official(FIXTURES / "tiny_linear.pth")
    import re

    def restrict(k):
        m = re.match(r"^(enc_blocks|enc_blocks_ray_map|dec_blocks|dec_blocks_state)\.(\d+)\.", k)
        return m is None or int(m.group(2)) < {"enc_blocks": 2, "enc_blocks_ray_map": 2}.get(m.group(1), 4)

    assert {k for k in full if restrict(k)} == set(sd)


def test_a_folder_holding_a_pth_names_it(tmp_path):
    """A folder given where a converted model is expected: the error says what it lacks, and which .pth to pass."""
    (tmp_path / "cut3r_small.pth").write_bytes(b"")
    with pytest.raises(FileNotFoundError, match=r"expected config.json and params/\); it holds cut3r_small.pth"):
        load_converted(tmp_path)
    with pytest.raises(FileNotFoundError, match=r"expected config.json and params/\)$"):
        load_converted(tmp_path / "missing")


def test_converted_directory_loads_and_reconstructs_identically(tmp_path):
    summary = convert_checkpoint(FIXTURES / "tiny_dpt.pth", tmp_path / "model")
    assert summary["n_parameters"] > 0 and summary["unused_keys"]
    cfg, params = load_converted(tmp_path / "model")
    cfg0, sd, _ = read_official(FIXTURES / "tiny_dpt.pth")
    assert cfg == cfg0
    ref, _ = state_dict_to_params(sd, cfg0)
    chex.assert_trees_all_equal(jax.tree_util.tree_map(np.asarray, params), ref, strict=True)  # tree, dtypes, bits
    images = np.load(FIXTURES / "tiny_dpt_inputs.npz")["img"][:2].transpose(0, 2, 3, 1)
    p1 = ttsa3r_jax.reconstruct(ttsa3r_jax.load_model(tmp_path / "model"), images)
    p2 = ttsa3r_jax.reconstruct(ttsa3r_jax.load_model(FIXTURES / "tiny_dpt.pth"), images)
    for k in p1:
        np.testing.assert_array_equal(np.asarray(p1[k]), np.asarray(p2[k]), err_msg=k)


def test_command_line_converter(tmp_path):
    dst = tmp_path / "out"
    res = subprocess.run(
        [sys.executable, "-m", "ttsa3r_convert", str(FIXTURES / "tiny_linear.pth"), str(dst)],
        capture_output=True,
        text=True,
        check=False,
    )
    assert res.returncode == 0, res.stderr
    assert (dst / "config.json").is_file() and (dst / "params").is_dir()
    assert "parameters" in res.stdout
    res = subprocess.run(
        [sys.executable, "-m", "ttsa3r_convert", str(FIXTURES / "tiny_linear.pth"), str(dst)],
        capture_output=True,
        text=True,
        check=False,
    )
    assert res.returncode == 2 and "not empty" in res.stderr and len(res.stderr.strip().splitlines()) == 1


def test_the_converter_never_imports_torch(tmp_path):
    code = (
        "import sys, ttsa3r_convert, ttsa3r_jax; "
        f"ttsa3r_convert.convert_checkpoint({str(FIXTURES / 'tiny_dpt.pth')!r}, {str(tmp_path / 'm')!r}); "
        "m = ttsa3r_jax.load_model(" + repr(str(tmp_path / "m")) + "); "
        "assert 'torch' not in sys.modules, 'torch imported'"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr


# --- bad input ---------------------------------------------------------------------------------------------------


def _sd_and_cfg():
    cfg, sd, _ = read_official(FIXTURES / "tiny_dpt.pth")
    return cfg, dict(sd)


def test_missing_extra_and_misshaped_keys_are_all_listed():
    cfg, sd = _sd_and_cfg()
    del sd["enc_norm.weight"]
    del sd["dec_blocks.1.mlp.fc1.bias"]
    sd["surprise.weight"] = np.zeros(3, np.float32)
    sd["decoder_embed.weight"] = np.zeros((3, 3), np.float32)
    sd["pose_token"] = sd["pose_token"].astype(np.float64)
    with pytest.raises(ConversionError) as err:
        state_dict_to_params(sd, cfg)
    msg = str(err.value)
    for needle in (
        "enc_norm/scale",
        "dec_blocks_1/mlp/fc1/bias",
        "surprise.weight",
        "decoder_embed.weight",
        "pose_token is float64",
    ):
        assert needle in msg, needle


def test_alias_that_differs_from_its_target_is_refused():
    cfg, sd = _sd_and_cfg()
    key = "downstream_head.dpt_self.scratch.layer_rn.0.weight"
    sd[key] = sd[key] + 1
    with pytest.raises(ConversionError, match="aliases that differ"):
        state_dict_to_params(sd, cfg)


def test_module_prefix_is_stripped():
    cfg, sd = _sd_and_cfg()
    params, _ = state_dict_to_params({f"module.{k}": v for k, v in sd.items()}, cfg)
    assert "enc_norm" in params


def test_truncated_or_foreign_checkpoints(tmp_path):
    data = (FIXTURES / "tiny_dpt.pth").read_bytes()
    (tmp_path / "trunc.pth").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError):
        convert_checkpoint(tmp_path / "trunc.pth", tmp_path / "out")
    assert not (tmp_path / "out").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["trunc.pth"]  # no partial directory left behind
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError):
        ttsa3r_jax.load_model(tmp_path / "junk.pth")
    with pytest.raises(FileNotFoundError):
        ttsa3r_jax.load_model(tmp_path / "nothing_here.pth")


def test_unknown_config_field_is_named(tmp_path):
    ckpt = read_checkpoint(FIXTURES / "tiny_dpt.pth")
    bad = ckpt.model_config.replace("landscape_only=False", "landscape_only=False, wormhole=3, flux=1")
    with pytest.raises(ValueError, match="unknown model config field.*flux, wormhole"):
        parse_config_string(bad)


def test_conversion_failure_leaves_nothing(tmp_path, monkeypatch):

    def boom(*a, **k):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(__import__("orbax.checkpoint").checkpoint, "Checkpointer", boom)  # what save_converted uses
    with pytest.raises(RuntimeError):
        convert_checkpoint(FIXTURES / "tiny_dpt.pth", tmp_path / "model")
    assert list(tmp_path.iterdir()) == []


def test_not_a_cut3r_checkpoint(tmp_path):
    torch = pytest.importorskip("torch")
    torch.save({"model": {"w": torch.zeros(2)}}, tmp_path / "other.pth")
    with pytest.raises(CheckpointError, match="args.model"):
        ttsa3r_jax.load_model(tmp_path / "other.pth")
    torch.save({"model": {"w": torch.zeros(2)}, "args": {"model": "ResNet50()"}}, tmp_path / "other2.pth")
    with pytest.raises(ValueError, match="ARCroco3DStereo"):
        ttsa3r_jax.load_model(tmp_path / "other2.pth")


def test_params_to_state_dict_default_key_order():
    """Without a key list, every parameter comes back under its official key, in the params tree's order."""
    from ttsa3r_convert.converter import official_key

    cfg, sd, _ = read_official(FIXTURES / "tiny_dpt.pth")
    params, _ = state_dict_to_params(sd, cfg)
    back = params_to_state_dict(params)
    assert list(back) == [official_key(p) for p in flatten_dict(params)]
    assert set(back) == {k for k in sd if not alias_target(k)}
    for key, value in back.items():
        assert value.dtype == sd[key].dtype and value.shape == sd[key].shape, key
        np.testing.assert_array_equal(value, sd[key], err_msg=key)
    assert params_to_state_dict(params, key_order=list(back)).keys() == back.keys()


@pytest.mark.parametrize("manifest", ["full_512_dpt_manifest.json", "full_224_linear_manifest.json"])
def test_official_key_inverts_the_table_for_released_models(manifest):
    from ttsa3r_convert.converter import official_key

    info = json.loads((FIXTURES / manifest).read_text())
    target = flatten_dict(abstract_params(parse_config_string(info["model"])))
    keys = [official_key(p) for p in target]
    assert set(keys) == {k for k in info["keys"] if not alias_target(k)}
    with pytest.raises(KeyError, match="no official key"):
        official_key(("enc_norm", "kernel"))  # a LayerNorm has a scale, no kernel


def test_a_hostile_view_is_a_shape_mismatch_not_a_copy():
    """A 1-element-stride view of a huge declared size (stride amplification) is refused before it is copied."""
    import resource

    cfg, sd = _sd_and_cfg()
    base = np.zeros(32768 * 2, np.float32)
    sd["decoder_embed.weight"] = np.lib.stride_tricks.as_strided(base, (32768, 32768), (4, 4), writeable=False)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(ConversionError, match=r"decoder_embed.weight \(32768, 32768\)"):
        state_dict_to_params(sd, cfg)
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 256 * 1024  # KiB: 4 GiB if materialised


def test_pth_writer_round_trips_through_our_reader_and_torch_load(tmp_path):
    """``ttsa3r_convert.pth_writer`` writes the torch.save zip layout without torch: our reader and the official
    ``torch.load(weights_only=True)`` both give back every tensor bit for bit, the config string and the epoch."""
    import argparse

    torch = pytest.importorskip("torch")

    from ttsa3r_convert.pth_writer import write_checkpoint

    cfg, sd, _ = read_official(FIXTURES / "tiny_dpt.pth")
    sd = {k: np.array(v) for k, v in sd.items()}
    sd["extra.int64"] = np.arange(-3, 3, dtype=np.int64).reshape(2, 3)
    sd["extra.empty"] = np.zeros((0, 4), np.float32)
    out = tmp_path / "written.pth"
    write_checkpoint(out, sd, config_to_string(cfg), epoch=7)
    ckpt = read_checkpoint(out)
    assert ckpt.model_config == config_to_string(cfg) and list(ckpt.state_dict) == list(sd)
    for k, v in sd.items():
        got = np.asarray(ckpt.state_dict[k])
        assert got.dtype == v.dtype and got.shape == v.shape and np.array_equal(got, v), k
    torch.serialization.add_safe_globals([argparse.Namespace])
    obj = torch.load(out, weights_only=True)
    assert obj["epoch"] == 7 and obj["args"].model == config_to_string(cfg)
    for k, v in sd.items():
        assert np.array_equal(obj["model"][k].numpy(), v), k
    assert not list(tmp_path.glob(".*.tmp"))


def test_runtime_and_converter_never_import_torch():
    """Every module of ttsa3r_jax and convert imports without torch (torch belongs to the tests only)."""
    code = textwrap.dedent("""
        import importlib, pkgutil, sys
        import ttsa3r_convert, ttsa3r_jax
        for pkg in (ttsa3r_jax, ttsa3r_convert):
            for info in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
                if not info.name.endswith("__main__"):  # running them would start the CLI
                    importlib.import_module(info.name)
        assert "torch" not in sys.modules, "torch imported"
    """)
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert res.returncode == 0, res.stderr[-3000:]
    for path in [*(ROOT / "ttsa3r_jax").rglob("*.py"), *(ROOT / "convert").rglob("*.py")]:
        for line in path.read_text().splitlines():
            assert not line.strip().startswith(("import torch", "from torch")), f"{path}: {line.strip()}"
