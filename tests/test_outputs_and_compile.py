"""Outputs on request (only the heads they need, bit-identical values), compiling once across sequence lengths
(bucketed view axis, counted with ``jax.monitoring``), the persistent compilation cache of the CLI, and the
host-side checks of image values."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from helpers import EXAMPLES, FIXTURES, chunk_call, golden

import ttsa3r_jax
from ttsa3r_jax import api
from ttsa3r_jax.core.predictions import heads_for
from ttsa3r_jax.core.spec import RunSpec
from ttsa3r_jax.streaming import Reconstructor

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def images():
    return golden("tiny_dpt_inputs.npz")["img"].transpose(0, 2, 3, 1)


@pytest.fixture(scope="module")
def full(tiny_dpt, images):
    return ttsa3r_jax.reconstruct(tiny_dpt, images, update="ttsa3r")


class CompileCounter:
    """Counts XLA backend compilations (``/jax/core/compile/backend_compile_duration`` events)."""

    def __init__(self):
        self.count = 0
        jax.monitoring.register_event_duration_secs_listener(self._listen)

    def _listen(self, event, duration, **kwargs):
        if event == "/jax/core/compile/backend_compile_duration":
            self.count += 1


COUNTER = CompileCounter()


@pytest.mark.parametrize(
    "outputs,absent",
    [
        (("depth", "cam_to_world"), ("rgb", "pts3d_in_other_view", "conf")),
        (("pts3d_in_other_view", "conf", "camera_pose"), ("rgb", "pts3d_in_self_view", "depth")),
        (("rgb", "update_rate"), ("pts3d_in_self_view", "pts3d_in_other_view")),
        (("cam_to_world",), ("pts3d_in_self_view", "rgb", "pts3d_in_other_view")),
    ],
)
def test_requested_outputs_are_bit_identical_to_a_full_run(tiny_dpt, images, full, outputs, absent):
    pred = ttsa3r_jax.reconstruct(tiny_dpt, images, update="ttsa3r", outputs=outputs)
    assert sorted(pred) == sorted(outputs)
    for key in outputs:
        assert pred[key].shape == full[key].shape, key
        assert np.array_equal(pred[key], full[key]), f"{key} differs from the full run"
    assert not set(absent) & set(pred)


@pytest.mark.slow  # 50-180 s on the loaded 2-core box (compiles)
def test_outputs_skip_the_heads_they_do_not_need(tiny_dpt, images):
    """XLA's cost analysis of the program shrinks when heads are left out (they are not computed at all)."""
    flops = {}
    for name, outputs in [("all", None), ("depth+pose", ("depth", "cam_to_world")), ("pose", ("cam_to_world",))]:
        program, gate, state, views = chunk_call(tiny_dpt, RunSpec(outputs=outputs), images[:4])
        cost = program.lower(tiny_dpt.params, gate, state(), views).compile().cost_analysis()
        cost = cost[0] if isinstance(cost, (list, tuple)) else cost
        flops[name] = cost["flops"]
    # three DPT heads dominate the tiny model: one head left is about a third, none is a small fraction
    assert flops["depth+pose"] < 0.45 * flops["all"], flops
    assert flops["pose"] < 0.1 * flops["all"], flops


def test_heads_for_outputs():
    assert heads_for(None) == ("self", "cross", "rgb")
    assert heads_for(("depth", "camera_pose")) == ("self",)
    assert heads_for(("conf",)) == ("cross",)
    assert heads_for(("update_rate", "cam_to_world")) == ()


def test_bad_outputs_fail_before_compiling(tiny_dpt, images, monkeypatch):
    monkeypatch.setattr(api, "chunk_program", lambda *a, **k: pytest.fail("compiled before validating"))
    with pytest.raises(ValueError, match="unknown output.*depthh"):
        ttsa3r_jax.reconstruct(tiny_dpt, images, outputs=("depthh",))
    with pytest.raises(ValueError, match="unknown output.*state_out"):
        ttsa3r_jax.reconstruct(tiny_dpt, images, outputs=("state_out",))  # needs return_states=True
    with pytest.raises(ValueError, match="none requested"):
        ttsa3r_jax.reconstruct(tiny_dpt, images, outputs=())


def test_a_new_length_compiles_nothing(tiny_dpt, images, full):
    """Every length runs through the one chunk program: after a 6-frame call, lengths 9, 4, 13 and 1 compile
    nothing (backend compiles counted with jax.monitoring)."""
    ttsa3r_jax.reconstruct(tiny_dpt, images, update="ttt3r")
    before = COUNTER.count
    pred = {}
    for t in (9, 4, 13, 1):
        pred[t] = ttsa3r_jax.reconstruct(tiny_dpt, np.resize(images, (t,) + images.shape[1:]), update="ttt3r")
        assert pred[t]["depth"].shape[0] == t
    assert COUNTER.count == before, f"{COUNTER.count - before} compilations for new lengths"
    # chunks change nothing: the first frames of a longer run equal a run of those frames alone
    for key in ("depth", "cam_to_world", "update_rate", "conf"):
        assert np.array_equal(pred[9][key][:4], pred[4][key]), key
        assert np.array_equal(pred[13][key][:9], pred[9][key]), key


def test_padding_views_are_skipped(tiny_dpt, images):
    """A chunk's padding views take the lax.cond branch that computes nothing: their outputs are exactly zero
    and the state after them is the state after the last real view."""
    spec = RunSpec(return_states=True)
    program, gate, fresh, views = chunk_call(tiny_dpt, spec, images[:5])
    state, out = program(tiny_dpt.params, gate, fresh(), views)
    assert np.all(np.asarray(out["pts3d_in_self_view"][5:]) == 0)
    assert np.all(np.asarray(out["update_rate"][5:]) == 0)
    assert np.any(np.asarray(out["pts3d_in_self_view"][4]))
    # the three padding views left the carry as the fifth view wrote it: it is what a sixth real view reads
    program6, _, fresh6, views6 = chunk_call(tiny_dpt, spec, images[:6])
    _, out6 = program6(tiny_dpt.params, gate, fresh6(), views6)
    np.testing.assert_array_equal(np.asarray(state.carry.state[0, 0]), np.asarray(out6["state_in"][5, 0, 0]))
    np.testing.assert_array_equal(np.asarray(state.carry.mem[0, 0]), np.asarray(out6["mem_in"][5, 0, 0]))
    assert int(state.carry.index[0, 0]) == 5


def test_padded_run_equals_the_unpadded_frames(tiny_dpt, images, full):
    """T = 6 runs in a chunk of 8 views; a run of the first 4 frames agrees with it."""
    four = ttsa3r_jax.reconstruct(tiny_dpt, images[:4], update="ttsa3r")
    for key in full:
        np.testing.assert_allclose(
            four[key], full[key][:4], rtol=0, atol=2e-6 * max(1.0, np.abs(full[key]).max()), err_msg=key
        )


def test_streaming_chunks_of_other_sizes_compile_once(tiny_dpt, images):
    rec = Reconstructor(tiny_dpt, "ttsa3r", outputs=("depth", "cam_to_world"))
    rec.push_chunk(images[:3])
    before = COUNTER.count
    rec.push_chunk(images[3:4])
    rec.push_chunk(images[4:6])
    assert COUNTER.count == before
    assert rec.frames_seen == 6


def test_streaming_outputs_equal_reconstruct(tiny_dpt, images, full):
    rec = Reconstructor(tiny_dpt, "ttsa3r", outputs=("depth", "cam_to_world"))
    out = [rec.push_chunk(images[:2]), rec.push_chunk(images[2:6])]
    depth = np.concatenate([o["depth"] for o in out])
    assert sorted(out[0]) == ["cam_to_world", "depth"]
    np.testing.assert_allclose(depth, full["depth"], rtol=0, atol=1e-5 * np.abs(full["depth"]).max())


@pytest.mark.parametrize(
    "bad,needle",
    [
        (lambda x: np.where(np.arange(x.size).reshape(x.shape) == 7, np.nan, x), "non-finite"),
        (lambda x: np.where(np.arange(x.size).reshape(x.shape) == 7, np.inf, x), "non-finite"),
        (lambda x: (x + 1) * 127.5, "0..255"),
        (lambda x: x * 1.1, r"\[-1, 1\]"),
    ],
)
def test_image_values_are_checked_before_compiling(tiny_dpt, images, monkeypatch, bad, needle):
    monkeypatch.setattr(api, "chunk_program", lambda *a, **k: pytest.fail("compiled before validating"))
    with pytest.raises(ValueError, match=needle):
        ttsa3r_jax.reconstruct(tiny_dpt, bad(images))
    with pytest.raises(ValueError, match="load_images"):
        ttsa3r_jax.reconstruct_sweep(tiny_dpt, bad(images), tau=[1.0, 2.0])
    with pytest.raises(ValueError, match=needle):
        Reconstructor(tiny_dpt).push(bad(images)[0])


def test_rounding_past_one_is_accepted(tiny_dpt, images):
    x = np.clip(images * 1.0005, -1.0005, 1.0005)
    assert ttsa3r_jax.reconstruct(tiny_dpt, x[:2], outputs=("cam_to_world",))["cam_to_world"].shape == (2, 4, 4)


@pytest.mark.slow  # 50-180 s on the loaded 2-core box (compiles)
def test_cli_outputs_and_compile_cache(tmp_path):
    """``ttsa3r run --outputs camera_pose`` keeps the export outputs plus camera_pose (no world-frame or colour
    head); a second run of the same shapes reads its programs from the persistent cache."""
    cache = tmp_path / "xla-cache"
    env = dict(os.environ, TTSA3R_COMPILE_CACHE=str(cache))
    cmd = [
        sys.executable,
        "-m",
        "ttsa3r_jax",
        "run",
        str(EXAMPLES),
        "--checkpoint",
        str(FIXTURES / "tiny_dpt.pth"),
        "--size",
        "64",
        "--chunk-size",
        "3",
        "--outputs",
        "camera_pose",
        "--quiet",
        "--no-glb",
    ]
    r = subprocess.run(cmd + ["--out", str(tmp_path / "a")], env=env, capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    with np.load(tmp_path / "a" / "predictions.npz") as z:
        keys = set(z.files)
    assert {"camera_pose", "depth", "cam_to_world", "conf_self", "update_rate"} <= keys
    assert not {"rgb", "pts3d_in_other_view", "conf"} & keys
    entries = sorted(p.name for p in cache.rglob("*") if p.is_file())
    assert entries, "nothing written to the compilation cache"
    r = subprocess.run(cmd + ["--out", str(tmp_path / "b")], env=env, capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in cache.rglob("*") if p.is_file()) == entries  # all hits, nothing new
    r = subprocess.run(
        cmd + ["--out", str(tmp_path / "c"), "--outputs", "nope"], env=env, capture_output=True, text=True, cwd=ROOT
    )
    assert r.returncode == 2 and "unknown output" in r.stderr and r.stderr.count("\n") == 1
