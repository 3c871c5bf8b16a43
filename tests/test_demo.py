"""``ttsa3r demo``: the bundled default model on the bundled held-out synthetic sequence, scored against its ground
truth beside random weights; ``--photos``; and the bundled sequence equals a fresh render.

Nothing here hard-codes the default model's numbers (it gets retrained); the one quality check is that the trained
model's depth beats random weights of the same architecture, which a broken model or pipeline fails.
"""

import json
import math

import numpy as np
import pytest

from ttsa3r_jax.app.cli import main
from ttsa3r_jax.assets import DEMO_SEQUENCE_DIR as DEMO_SEQUENCE
from ttsa3r_jax.eval.sequence_metrics import depth_errors
from ttsa3r_jax.synthetic import clips

T, H, W = 16, 128, 128


def run_cli(*argv):
    return main([str(a) for a in argv])


def test_bundled_sequence_equals_a_fresh_render():
    bundled = clips.load_demo_sequence(DEMO_SEQUENCE)
    fresh = clips.render_demo_sequence()
    assert fresh["seed"] >= clips.TEST_SEED_BASE  # held out: never a training or validation seed
    assert bundled["seed"] == fresh["seed"] == clips.DEMO_SEQUENCE["seed"]
    assert bundled["trajectory"] == fresh["trajectory"] == fresh["kind"] and bundled["stride"] == fresh["stride"]
    assert [f.name for f in bundled["frame_files"]] == [f"frame_{i:03d}.png" for i in range(T)]
    assert bundled["frames"].shape == (T, H, W, 3) and bundled["frames"].dtype == np.uint8
    np.testing.assert_array_equal(bundled["frames"], fresh["frames"])  # PNG: the 8-bit quantisation, exactly
    assert np.abs(bundled["images"] - fresh["images"]).max() <= 0.5 / 127.5 + 1e-6
    for key, shape in (("depth", (T, H, W)), ("cam_to_world", (T, 4, 4)), ("intrinsics", (T, 3, 3))):
        assert bundled[key].dtype == np.float32 and bundled[key].shape == shape, key
        np.testing.assert_array_equal(bundled[key], fresh[key], err_msg=key)
    assert (bundled["depth"] > 0).all() and np.isfinite(bundled["depth"]).all()
    size = sum(f.stat().st_size for f in DEMO_SEQUENCE.iterdir() if f.is_file())
    assert size < 2_000_000, size


def test_write_demo_sequence_is_deterministic(tmp_path):
    clips.write_demo_sequence(tmp_path)
    a = clips.load_demo_sequence(tmp_path)
    b = clips.load_demo_sequence(DEMO_SEQUENCE)
    for key in ("frames", "depth", "cam_to_world", "intrinsics"):
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def _finite_numbers(obj):
    if isinstance(obj, dict):
        for v in obj.values():
            yield from _finite_numbers(v)
    elif isinstance(obj, list):
        for v in obj:
            yield from _finite_numbers(v)
    elif isinstance(obj, float):
        yield obj


@pytest.mark.slow  # converts the default model, two demo runs and the random-weight baseline (compiles)
def test_demo_scores_the_trained_model_against_ground_truth(tmp_path, capsys):
    out = tmp_path / "demo_output"
    assert run_cli("demo", "--out", out) == 0
    text = capsys.readouterr().out
    lines = text.splitlines()
    assert any("trained default model" in ln and "random weights" in ln for ln in lines), text
    rows = [ln.split() for ln in lines if ln.split() and ln.split()[0].isdigit()]
    assert [int(r[0]) for r in rows] == list(range(T)), text
    assert any(ln.split()[:1] == ["all"] for ln in lines) and "ATE (Sim(3))" in text and str(out) in text

    m = json.loads((out / "metrics.json").read_text())
    assert m["sequence"]["frames"] == T and m["model_input_hw"] == [H, W] and not m["depth_resized_to_ground_truth"]
    numbers = list(_finite_numbers(m))
    assert len(numbers) > 6 * T and all(math.isfinite(v) for v in numbers)
    tr, rn = m["trained"], m["random"]
    for res in (tr, rn):
        assert len(res["per_frame"]) == T
        assert 0 <= res["delta"] <= 1 and res["abs_rel"] > 0 and res["ate_m"] >= 0
        errs = np.array([f["camera_error_m"] for f in res["per_frame"]])
        assert np.sqrt(np.mean(errs ** 2)) == pytest.approx(res["ate_m"], rel=1e-6)  # ATE = RMS of the column
        assert res["ate_pct"] == pytest.approx(100 * res["ate_m"] / m["extent_m"], rel=1e-9)
    assert tr["abs_rel"] < rn["abs_rel"], (tr["abs_rel"], rn["abs_rel"])  # the trained model sees the room
    assert tr["delta"] > rn["delta"], (tr["delta"], rn["delta"])
    # the table shows the metrics.json numbers
    all_row = next(ln.split() for ln in lines if ln.split()[:1] == ["all"])
    assert float(all_row[1]) == pytest.approx(tr["abs_rel"], abs=6e-4)
    assert float(all_row[5]) == pytest.approx(rn["abs_rel"], abs=6e-4)

    # the metrics come from the run's own predictions, at the ground truth's resolution (no crop, no resize)
    with np.load(out / "predictions.npz") as z:
        depth = z["depth"]
        assert depth.shape == (T, H, W) and z["cam_to_world"].shape == (T, 4, 4)
    gt = clips.load_demo_sequence(DEMO_SEQUENCE)
    overall, per_frame = depth_errors(depth, gt["depth"])
    assert overall["abs_rel"] == pytest.approx(tr["abs_rel"], rel=1e-12)
    assert [f["abs_rel"] for f in per_frame] == pytest.approx([f["abs_rel"] for f in tr["per_frame"]], rel=1e-12)
    info = json.loads((out / "run_info.json").read_text())
    assert info["options"]["square_ok"] is True and info["frame_size_hw"] == [H, W]
    assert (out / "summary.png").is_file() and (out / "pointcloud.ply").stat().st_size > 1000

    # rerunning over its own output replaces it; another rule works; someone else's folder is refused
    assert run_cli("demo", "--out", out, "--update", "cut3r", "--quiet") == 0
    assert capsys.readouterr().out == ""
    assert json.loads((out / "metrics.json").read_text())["update"] == "cut3r"
    other = tmp_path / "someone_elses"
    other.mkdir()
    (other / "keep.txt").write_text("x")
    assert run_cli("demo", "--out", other, "--quiet") == 2
    assert [p.name for p in other.iterdir()] == ["keep.txt"]


@pytest.mark.slow  # one demo run on the 6 photos (compiles the default model at 128x64)
def test_demo_photos(tmp_path, capsys):
    out = tmp_path / "photos"
    assert run_cli("demo", "--photos", "--out", out, "--chunk-size", "3") == 0
    text = capsys.readouterr().out
    assert "trained only on synthetic rooms; real photos are out of its domain" in text
    assert "mean conf" in text and str(out) in text
    assert not (out / "metrics.json").exists()
    with np.load(out / "predictions.npz") as z:
        assert z["depth"].shape[0] == 6 and np.isfinite(z["depth"]).all()
    info = json.loads((out / "run_info.json").read_text())
    assert info["frames"] == 6 and info["options"]["square_ok"] is False
