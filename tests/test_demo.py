"""``ttsa3r demo``: the bundled default model on the bundled held-out synthetic sequence, scored against its ground
truth beside random weights; ``--photos``; and the bundled sequence equals a fresh render.

Nothing here hard-codes the default model's numbers (it gets retrained); the one quality check is that the trained
model's depth beats random weights of the same architecture, which a broken model or pipeline fails.
"""

import json
import math

import numpy as np
import pytest

from ttsa3r_jax.app import summary_plot
from ttsa3r_jax.app.cli import main
from ttsa3r_jax.assets import DEMO_SEQUENCE_DIR as DEMO_SEQUENCE
from ttsa3r_jax.eval.sequence_metrics import (
    ate_alignment,
    depth_errors,
    ground_truth_in_prediction_frame,
    in_first_camera,
    trajectory_errors,
)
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


def _sim3_ate(pred_c2w, gt_drawn, s):
    """The ATE from the trajectories as drawn in the prediction's world: s x the RMS of their centres' distances."""
    d = np.linalg.norm(np.asarray(pred_c2w, np.float64)[:, :3, 3] - gt_drawn[:, :3, 3], axis=1)
    return s * np.sqrt(np.mean(d**2))


def test_ground_truth_in_prediction_frame_is_the_ate_alignment():
    """The ground truth drawn in the prediction's world is the ATE's Sim(3) inverted: mapped back by it, the
    centres are the ground truth's (first camera as world); s x the RMS of the drawn distances is the ATE."""
    gt = clips.load_demo_sequence(DEMO_SEQUENCE)["cam_to_world"].astype(np.float64)
    rng = np.random.default_rng(0)
    pred = in_first_camera(gt)
    pred[:, :3, 3] = 0.37 * pred[:, :3, 3] + rng.normal(0, 0.02, (T, 3))  # scaled, noisy centres
    drawn = ground_truth_in_prediction_frame(pred, gt)
    r, t, s = ate_alignment(pred, gt)
    np.testing.assert_allclose((s * drawn[:, :3, 3]) @ r.T + t, in_first_camera(gt)[:, :3, 3], atol=1e-12)
    np.testing.assert_allclose(r @ drawn[:, :3, :3], in_first_camera(gt)[:, :3, :3], atol=1e-12)
    assert _sim3_ate(pred, drawn, s) == pytest.approx(trajectory_errors(pred, gt)["ate"], rel=1e-9)
    assert 1 / s == pytest.approx(0.37, rel=0.1)


def test_summary_with_ground_truth(tmp_path):
    """plot_summary with the ground truth's depth and trajectory: a taller figure (a third row of tiles); wrong
    shapes are refused."""
    import cv2

    seq = clips.load_demo_sequence(DEMO_SEQUENCE)
    c2w = in_first_camera(seq["cam_to_world"])
    pred_c2w = c2w.copy()
    pred_c2w[:, :3, 3] *= 0.5
    depth = seq["depth"] * 0.5
    plain, truth = tmp_path / "plain.png", tmp_path / "truth.png"
    summary_plot.plot_summary(plain, pred_c2w, seq["frames"], depth)
    summary_plot.plot_summary(
        truth,
        pred_c2w,
        seq["frames"],
        depth,
        truth_depth=seq["depth"] / 2,
        truth_cam_to_world=ground_truth_in_prediction_frame(pred_c2w, seq["cam_to_world"]),
    )
    a, b = cv2.imread(str(plain)), cv2.imread(str(truth))
    assert a.shape[1] == b.shape[1] and b.shape[0] > a.shape[0] + 150 and b.std() > 0
    with pytest.raises(ValueError, match="truth_depth"):
        summary_plot.plot_summary(truth, pred_c2w, seq["frames"], depth, truth_depth=seq["depth"][:3])
    with pytest.raises(ValueError, match="truth_cam_to_world"):
        summary_plot.plot_summary(truth, pred_c2w, seq["frames"], depth, truth_cam_to_world=c2w[:, :3])


@pytest.mark.slow  # converts the default model, two demo runs and the random-weight baseline (compiles)
def test_demo_scores_the_trained_model_against_ground_truth(tmp_path, capsys, monkeypatch):
    out = tmp_path / "demo_output"
    plotted = []
    plot = summary_plot.plot_summary
    monkeypatch.setattr(summary_plot, "plot_summary", lambda *a, **kw: (plotted.append(kw), plot(*a, **kw)))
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
        assert np.sqrt(np.mean(errs**2)) == pytest.approx(res["ate_m"], rel=1e-6)  # ATE = RMS of the column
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

    # summary.png shows the ground truth: its depth in the prediction's units (the metrics' median scale) and its
    # trajectory moved by the ATE's own Sim(3), so that s x the drawn distances' RMS is the reported ATE
    (kw,) = plotted
    with np.load(out / "predictions.npz") as z:
        c2w = z["cam_to_world"]
    np.testing.assert_array_equal(kw["truth_cam_to_world"], ground_truth_in_prediction_frame(c2w, gt["cam_to_world"]))
    _, _, s = ate_alignment(c2w, gt["cam_to_world"])
    assert _sim3_ate(c2w, kw["truth_cam_to_world"], s) == pytest.approx(tr["ate_m"], rel=1e-9)
    np.testing.assert_allclose(kw["truth_depth"], gt["depth"] / tr["median_scale"], rtol=1e-6)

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
