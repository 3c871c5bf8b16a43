"""Config string parsing (ast, never eval) and presets."""

from __future__ import annotations

import math

import pytest
from helpers import FIXTURES

from ttsa3r_jax.model.config import ModelConfig, config_to_string, cut3r_224_linear, cut3r_512_dpt, parse_config_string

TINY = (FIXTURES / "OFFICIAL_README.md").read_text()


def _strings():
    import re

    return re.findall(r"^ARCroco3DStereo\(ARCroco3DStereoConfig\(.*\)\)$", TINY, flags=re.M)


def test_parses_the_fixture_strings():
    strings = _strings()
    assert len(strings) == 2
    dpt, lin = (parse_config_string(s) for s in strings)
    assert dpt.head_type == "dpt" and lin.head_type == "linear"
    assert dpt.state_size == 36 and dpt.state_dec_num_heads == 8 and dpt.local_mem_size == 16
    assert dpt.depth_mode == ("exp", -math.inf, math.inf) and dpt.conf_mode == ("exp", 1, math.inf)
    assert dpt.img_size == (128, 128) and dpt.rope_freq == 100.0 and dpt.state_width == 6


def test_round_trip_through_string():
    for cfg in (cut3r_512_dpt(), cut3r_224_linear()):
        assert parse_config_string(config_to_string(cfg)) == cfg


def test_released_defaults():
    cfg = cut3r_512_dpt()
    assert cfg.state_dec_num_heads == 16 and cfg.local_mem_size == 256 and cfg.state_width == 28
    assert cfg.head_hooks == (0, 6, 9, 12)


@pytest.mark.parametrize(
    "text,needle",
    [
        ("ARCroco3DStereo(ARCroco3DStereoConfig(bogus=1))", "unknown model config field"),
        ("__import__('os').system('echo hi')", "must look like"),
        ("ARCroco3DStereo(ARCroco3DStereoConfig(state_size=__import__('os')))", "unsupported expression"),
        ("ARCroco3DStereo(ARCroco3DStereoConfig(state_size=", "not valid syntax"),
        (
            "ARCroco3DStereo(ARCroco3DStereoConfig(pos_embed='cosine', pose_head=True, output_mode='pts3d+pose'))",
            "pos_embed",
        ),
    ],
)
def test_bad_strings(text, needle):
    with pytest.raises(ValueError, match=needle):
        parse_config_string(text)


def test_head_dim_must_suit_rope():
    with pytest.raises(ValueError, match="divisible by 4"):
        cut3r_512_dpt().replace(enc_embed_dim=96, enc_num_heads=4).validate()
    ModelConfig().replace(pos_embed="RoPE100", pose_head=True, output_mode="pts3d+pose").validate()


@pytest.mark.parametrize(
    "field,value",
    [
        ("enc_depth", 1000000),
        ("dec_embed_dim", -64),
        ("state_size", 0),
        ("enc_num_heads", 0),
        ("patch_size", 1000),
        ("dec_depth", 2.5),
        ("img_size", (512, -1)),
        ("mlp_ratio", -4.0),
    ],
)
def test_out_of_range_fields_are_refused_before_tracing(field, value):
    import time

    text = config_to_string(cut3r_512_dpt()).replace("))", f", {field}={value!r}))")
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match=rf"unsupported model configuration: {field}="):
        parse_config_string(text)
    assert time.perf_counter() - t0 < 1.0


def test_hostile_config_in_a_checkpoint_is_one_cli_line(tmp_path, capsys):
    torch = pytest.importorskip("torch")
    import argparse

    from ttsa3r_jax.app.cli import main

    text = config_to_string(cut3r_512_dpt()).replace("enc_depth=24", "enc_depth=1000000")
    path = tmp_path / "bomb.pth"
    torch.save({"model": {"pose_token": torch.zeros(1, 1, 4)}, "args": argparse.Namespace(model=text)}, path)
    for argv in (
        ["convert", str(path), str(tmp_path / "out")],
        [
            "run",
            str(FIXTURES.parent.parent / "ttsa3r_jax" / "examples"),
            "--checkpoint",
            str(path),
            "--out",
            str(tmp_path / "run"),
        ],
    ):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith("ttsa3r: error:") and err.count("\n") == 1 and "enc_depth=1000000" in err
        assert not (tmp_path / "out").exists() and not (tmp_path / "run").exists()


@pytest.mark.parametrize("value", [5, "exp", ("exp", 0.0), None])
def test_malformed_head_modes_are_config_errors(value):
    """A mode that is not an ('exp', vmin, vmax) tuple is a ConfigError naming the field, never a raw TypeError."""
    from ttsa3r_jax.model.config import ConfigError

    with pytest.raises(ConfigError, match="depth_mode="):
        cut3r_512_dpt().replace(depth_mode=value).validate()


def test_config_string_loads_in_every_official_repository():
    """CUT3R's and TTSA3R's ARCroco3DStereoConfig refuse TTT3R's ``model_update_type`` (measured: the official
    TTSA3R code failed on our .pth with "unexpected keyword argument 'model_update_type'"): it is written only when
    it is not the default, and the string still round-trips either way."""
    import dataclasses

    text = config_to_string(cut3r_224_linear())
    assert "model_update_type" not in text and parse_config_string(text) == cut3r_224_linear()
    ttt3r = dataclasses.replace(cut3r_224_linear(), model_update_type="ttt3r")
    assert "model_update_type='ttt3r'" in config_to_string(ttt3r)
    assert parse_config_string(config_to_string(ttt3r)) == ttt3r


def test_bundled_default_pth_has_a_portable_config_string():
    from ttsa3r_convert.pth_reader import read_checkpoint
    from ttsa3r_jax.assets import DEFAULT_MODEL

    ckpt = read_checkpoint(DEFAULT_MODEL)
    assert ckpt.model_config.startswith("ARCroco3DStereo(ARCroco3DStereoConfig(")
    assert "model_update_type" not in ckpt.model_config
