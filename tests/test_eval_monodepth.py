"""Single-image depth protocol (`ttsa3r eval monodepth`), the pose options --solve-pose / --pose-eval-stride and
the per-sequence dumps (--dump): golden parity with the official metric code, known answers, and the drivers end to
end on tiny datasets laid out on disk with the tiny DPT checkpoint."""

import csv
import json
import math
from pathlib import Path

import numpy as np
import PIL.Image
import pytest
from helpers import eval_cli, eval_parser
from scipy.spatial.transform import Rotation

from ttsa3r_jax.core.spec import RunSpec
from ttsa3r_jax.eval import depth_metrics as D
from ttsa3r_jax.eval import dumps, monodepth, predict, protocols
from ttsa3r_jax.eval.common import Setup, Timer, expand_settings
from ttsa3r_jax.eval.pose_metrics import solve_pose, weighted_procrustes
from ttsa3r_jax.eval.tasks import pose, video_depth

FIXTURES = Path(__file__).parent / "fixtures"
GOLDEN = FIXTURES / "eval_monodepth" / "monodepth_public.npz"
CKPT = str(FIXTURES / "tiny_dpt.pth")
DATASETS = ("nyu", "sintel", "bonn", "kitti")
BAR = 1e-6  # relative, per frame and for the averages


@pytest.fixture(scope="module")
def golden():
    with np.load(GOLDEN) as f:
        return {k: f[k] for k in f.files}


def _max_rel(ours, ref) -> float:
    ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
    assert ours.shape == ref.shape and np.isfinite(ours).all()
    return float(np.max(np.abs(ours - ref) / np.maximum(np.abs(ref), 1e-12)))


def _frames(golden, ds, metrics=D.monodepth_metrics):
    return [metrics(p, g, ds) for p, g in zip(golden[f"{ds}/pred_low_res"], golden[f"{ds}/gt"])]


# ------------------------------------------------------------------------------------------ golden
@pytest.mark.parametrize("ds", DATASETS)
def test_golden_per_frame_and_average(golden, ds):
    names = [str(n) for n in golden["metric_names"]]
    assert names == list(D.METRIC_KEYS)
    assert golden[f"{ds}/gt"].dtype == (np.float64 if ds in ("bonn", "kitti") else np.float32)
    res = _frames(golden, ds)
    assert [r["valid_pixels"] for r in res] == golden[f"{ds}/valid_pixels"].tolist()
    per_frame = np.array([[r[k] for k in names] for r in res])
    assert _max_rel(per_frame, golden[f"{ds}/per_frame_metrics"]) <= BAR
    avg = D.average_frames(res)
    assert _max_rel([avg[k] for k in names], golden[f"{ds}/average"]) <= BAR
    assert avg["valid_pixels"] == int(golden[f"{ds}/valid_pixels"].sum()) and avg["num_frames"] == 5


@pytest.mark.parametrize("ds", DATASETS)
def test_golden_catches_the_traps(golden, ds, monkeypatch):
    """The bar is tight enough to see each trap: numpy's median (mean of the two middle values) instead of torch's
    lower one, and the dataset caps; so the golden test above can fail."""
    ref = golden[f"{ds}/per_frame_metrics"]
    monkeypatch.setattr(D, "lower_median", lambda x: np.median(np.asarray(x)).astype(np.asarray(x).dtype))
    res = _frames(golden, ds)
    assert _max_rel([[r[k] for k in D.METRIC_KEYS] for r in res], ref) > 1e-4
    monkeypatch.undo()
    if ds in ("sintel", "bonn"):
        monkeypatch.setitem(D.MONODEPTH_CAPS, ds, (None, None))
        res = _frames(golden, ds)
        assert [r["valid_pixels"] for r in res] != golden[f"{ds}/valid_pixels"].tolist() or _max_rel(
            [[r[k] for k in D.METRIC_KEYS] for r in res], ref
        ) > 1e-2


# ------------------------------------------------------------------------------------- known answers
def test_lower_median_scale_even_count():
    # 4 valid pixels (one GT 0): medians are the lower middle values, gt 2, pred 1 -> scale 2 (numpy: 2.5 / 1.5)
    gt = np.array([[1.0, 2.0, 0.0], [3.0, 4.0, 0.0]], np.float32)
    pred = np.array([[0.5, 1.0, 9.0], [1.5, 2.0, 9.0]], np.float32)
    out = D.monodepth_metrics(pred, gt, "nyu")
    assert out["valid_pixels"] == 4 and out["scale"] == 2.0
    assert out["Abs Rel"] == 0.0 and out["δ < 1.25"] == 1.0 and out["δ < 1."] == 0.0


def test_caps_and_clip():
    gt = np.array([[10.0, 20.0, 69.0, 75.0]], np.float32)
    pred = np.array([[10.0, 20.0, 90.0, 75.0]], np.float32)
    s = D.monodepth_metrics(pred, gt, "sintel")  # 75 masked; median 20/20 = 1; 90 clipped to 70
    assert s["valid_pixels"] == 3 and s["scale"] == 1.0
    assert math.isclose(s["Abs Rel"], (1.0 / 69.0) / 3, rel_tol=1e-6)
    b = D.monodepth_metrics(pred, gt.astype(np.float64), "bonn")  # same mask, no clip
    assert b["valid_pixels"] == 3 and math.isclose(b["Abs Rel"], (21.0 / 69.0) / 3, rel_tol=1e-12)
    k = D.monodepth_metrics(pred, gt.astype(np.float64), "kitti")  # no cap: 4 pixels
    assert k["valid_pixels"] == 4
    z = D.monodepth_metrics(pred, np.zeros_like(gt), "nyu")
    assert z["valid_pixels"] == 0 and all(z[key] == 0.0 for key in D.METRIC_KEYS)
    with pytest.raises(ValueError, match="monodepth dataset"):
        D.monodepth_metrics(pred, gt, "scannet")


def test_average_frames_weights():
    a = {**{k: 1.0 for k in D.METRIC_KEYS}, "valid_pixels": 30}
    b = {**{k: 3.0 for k in D.METRIC_KEYS}, "valid_pixels": 10}
    z = {**{k: 99.0 for k in D.METRIC_KEYS}, "valid_pixels": 0}
    avg = D.average_frames([a, b, z])
    assert avg["Abs Rel"] == 1.5 and avg["valid_pixels"] == 40 and avg["num_frames"] == 3
    with pytest.raises(ValueError):
        D.average_frames([z])


def test_preprocess_no_crop_resizes_instead_of_cropping(tmp_path):
    rng = np.random.default_rng(0)
    path = tmp_path / "a.png"
    PIL.Image.fromarray(rng.integers(0, 255, (218, 500, 3), dtype=np.uint8)).save(path)  # -> 512x223 -> 512x208
    ours = monodepth.preprocess_no_crop(path, 512)
    img = (
        PIL.Image.open(path).convert("RGB").resize((512, 223), PIL.Image.BICUBIC).resize((512, 208), PIL.Image.LANCZOS)
    )
    assert ours.shape == (208, 512, 3)
    assert np.array_equal(ours, (np.asarray(img, np.float32) / np.float32(255) - np.float32(0.5)) / np.float32(0.5))
    from ttsa3r_jax.images import preprocess_frame

    assert not np.array_equal(ours, preprocess_frame(path, 512))  # the crop keeps rows 7..215 unscaled
    PIL.Image.fromarray(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)).save(tmp_path / "b.png")
    b = tmp_path / "b.png"
    assert np.array_equal(monodepth.preprocess_no_crop(b, 64), preprocess_frame(b, 64))


# ------------------------------------------------------------------------------------------ solve pose
def test_weighted_procrustes_recovers_a_known_transform():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(500, 3))
    rot = Rotation.from_rotvec([0.3, -1.2, 0.7]).as_matrix()
    t = np.array([0.5, -2.0, 3.0])
    dst = src @ rot.T + t
    w = rng.uniform(0.1, 2.0, 500)
    dst[:50] += rng.normal(0, 5.0, (50, 3))  # outliers with zero weight leave the fit exact
    w[:50] = 0.0
    T = weighted_procrustes(src, dst, w)
    assert np.abs(T[:3, :3] - rot).max() < 1e-12 and np.abs(T[:3, 3] - t).max() < 1e-12
    assert np.allclose(T[3], [0, 0, 0, 1])
    # a reflection in the data is not followed: the fit stays a rotation
    T = weighted_procrustes(src, src * np.array([1, 1, -1]), np.ones(500))
    assert np.isclose(np.linalg.det(T[:3, :3]), 1.0)
    # with outliers weighted in, the fit moves (the weights matter)
    assert np.abs(weighted_procrustes(src, dst, np.ones(500))[:3, 3] - t).max() > 1e-3


def test_solve_pose_per_frame_with_confidence_weights():
    rng = np.random.default_rng(2)
    T_, H, W = 3, 4, 5
    pts_self = rng.normal(size=(T_, H, W, 3)).astype(np.float32) + [0, 0, 3]
    c2w = np.tile(np.eye(4), (T_, 1, 1))
    for i in range(T_):
        c2w[i, :3, :3] = Rotation.from_rotvec([0.1 * i, 0.2, -0.3 * i]).as_matrix()
        c2w[i, :3, 3] = [i, -i, 0.5 * i]
    world = np.einsum("tij,thwj->thwi", c2w[:, :3, :3], pts_self) + c2w[:, None, None, :3, 3]
    conf_self = rng.uniform(1.5, 5.0, (T_, H, W))
    conf = rng.uniform(1.5, 5.0, (T_, H, W))
    world[:, 0, 0] += 10.0
    conf[:, 0, 0] = 1.0  # log(1) = 0: this pixel's weight is zero
    got = solve_pose(pts_self, world, conf_self, conf)
    assert got.shape == (T_, 4, 4) and np.abs(got - c2w).max() < 1e-5


# ------------------------------------------------------------------------------------------ dumps
def test_dump_formats(tmp_path):
    c2w = np.tile(np.eye(4, dtype=np.float32), (2, 1, 1))
    c2w[1, :3, :3] = Rotation.from_rotvec([0, 0, np.pi / 2]).as_matrix()
    c2w[1, :3, 3] = [0.1, 0.2, 0.3]
    dumps.write_pose_sequence(tmp_path / "seq", c2w, np.array([100.0, 200.5], np.float32), 48, 64)
    lines = (tmp_path / "seq" / "pred_traj.txt").read_text().splitlines()
    assert lines[0] == "0.0 0.0 0.0 0.0 1.0 0.0 0.0 0.0"
    row = [float(v) for v in lines[1].split()]
    assert row[0] == 1.0 and row[1:4] == [float(np.float32(v)) for v in (0.1, 0.2, 0.3)]
    assert np.allclose(row[4:], [np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])  # w first
    assert (tmp_path / "seq" / "pred_focal.txt").read_text() == "100.000000\n200.500000\n"
    k = np.loadtxt(tmp_path / "seq" / "pred_intrinsics.txt")
    assert k.shape == (2, 9) and k[1].tolist() == [200.5, 0, 32, 0, 200.5, 24, 0, 0, 1]
    assert dumps.setting_slug("ttsa3r (tau=1.5) + reset@100") == "ttsa3r_tau1.5_reset100"
    assert dumps.monodepth_name("a/b/0001.png") == "0001depth.npy" and dumps.monodepth_name("x.jpg") == "x.jpg.npy"


# ------------------------------------------------------------------------------------ end to end
def _eval(*argv) -> int:
    return eval_cli(*argv)


def _rows(path):
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def _rgb(path, rng, w=72, h=40):
    path.parent.mkdir(parents=True, exist_ok=True)
    PIL.Image.fromarray(rng.integers(0, 255, (h, w, 3), dtype=np.uint8)).save(path)


def _png16(path, arr):
    path.parent.mkdir(parents=True, exist_ok=True)
    PIL.Image.fromarray(arr.astype(np.uint16)).save(path)


def make_nyu(root, n=3):
    rng = np.random.default_rng(3)
    for i in range(n):
        _rgb(root / "val" / "nyu_images" / f"{i:05d}.png", rng)
        depth = (1.0 + rng.random((30, 50))).astype(np.float32)
        depth[:2] = 0.0
        (root / "val" / "nyu_depths").mkdir(parents=True, exist_ok=True)
        np.save(root / "val" / "nyu_depths" / f"{i:05d}.npy", depth)
    return root


def make_kitti(root, drives=("d1", "d2"), n=2):
    rng = np.random.default_rng(4)
    base = root / "depth_selection" / "val_selection_cropped"
    for drive in drives:
        for i in range(n):
            _rgb(base / "image_gathered" / drive / f"{i:010d}.png", rng)
            raw = np.round((5.0 + 20 * rng.random((30, 50))) * 256)
            raw[rng.random((30, 50)) < 0.5] = 0  # sparse LiDAR GT
            _png16(base / "groundtruth_depth_gathered" / drive / f"{i:010d}.png", raw)
    return root


@pytest.mark.slow
def test_monodepth_end_to_end(tmp_path):
    """nyu and kitti on disk -> report, per-frame rows equal to monodepth_metrics on the dumped depth, dumps named
    like the official launch's."""
    nyu = make_nyu(tmp_path / "nyu")
    out = tmp_path / "out_nyu"
    assert (
        _eval("monodepth", "--dataset", "nyu", "--root", nyu, "--out", out, "--update", "cut3r,ttsa3r", "--dump") == 0
    )
    rows = _rows(out / "results.csv")
    assert [r["setting"] for r in rows] == ["cut3r", "ttsa3r (tau=1.5)"]
    # one view is decoded from the initial state: every rule gives the same numbers
    assert rows[0]["Abs Rel"] == rows[1]["Abs Rel"] and math.isfinite(float(rows[0]["Abs Rel"]))
    per = _rows(out / "per_sequence.csv")
    assert len(per) == 6 and {r["frame"] for r in per} == {"00000.png", "00001.png", "00002.png"}
    dumped = sorted((out / "predictions" / "cut3r").glob("*.npy"))
    assert [p.name for p in dumped] == ["00000depth.npy", "00001depth.npy", "00002depth.npy"]
    depth = np.load(dumped[0])
    assert depth.dtype == np.float32 and depth.shape == (32, 64)  # 72x40 -> 64x36 -> resized (not cropped) 64x32
    gt = np.load(nyu / "val" / "nyu_depths" / "00000.npy")
    ref = D.monodepth_metrics(depth, gt, "nyu")
    row = [r for r in per if r["setting"] == "cut3r" and r["frame"] == "00000.png"][0]
    assert int(row["valid_pixels"]) == ref["valid_pixels"] == 28 * 50
    assert all(float(row[k]) == ref[k] for k in D.METRIC_KEYS)
    # the average is the pixel-weighted mean of the frames
    frames = [r for r in per if r["setting"] == "cut3r"]
    w = np.array([float(r["valid_pixels"]) for r in frames])
    assert math.isclose(
        float(rows[0]["RMSE"]), float(np.average([float(r["RMSE"]) for r in frames], weights=w)), rel_tol=1e-12
    )
    info = json.loads((out / "run_info.json").read_text(encoding="utf-8"))
    assert "crop=False" in info["protocol"]["input"] and info["protocol"]["gt_valid_mask"] == "gt > 0"
    md = (out / "results.md").read_text(encoding="utf-8")
    assert md.startswith("# Single-image depth: nyu") and "| cut3r |" in md

    kitti = make_kitti(tmp_path / "kitti")
    out = tmp_path / "out_kitti"
    assert (
        _eval(
            "monodepth",
            "--dataset",
            "kitti",
            "--root",
            kitti,
            "--out",
            out,
            "--update",
            "cut3r",
            "--dump",
            "--batch-sequences",
            2,
        )
        == 0
    )
    assert sorted(
        p.relative_to(out / "predictions" / "cut3r").as_posix() for p in (out / "predictions").rglob("*.npy")
    ) == ["d1/0000000000depth.npy", "d1/0000000001depth.npy", "d2/0000000000depth.npy", "d2/0000000001depth.npy"]
    (row,) = _rows(out / "results.csv")
    assert int(row["num_frames"]) == 4 and 0 < int(row["valid_pixels"]) < 4 * 30 * 50


def _tum_text(c2w):
    rows = []
    for i, p in enumerate(c2w):
        q = Rotation.from_matrix(p[:3, :3]).as_quat()
        rows.append(" ".join(f"{v:.9f}" for v in [1.0 + 0.1 * i, *p[:3, 3], *q]))
    return "\n".join(rows) + "\n"


def make_tum(root, n=6):
    rng = np.random.default_rng(5)
    seq = root / "rgbd_dataset_freiburg3_walking_xyz"
    c2w = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        _rgb(seq / "rgb_90" / f"{1.0 + 0.1 * i:.6f}.png", rng, 64, 32)
        c2w[i, :3, :3] = Rotation.from_rotvec([0.02 * i, 0.1 * i, 0.0]).as_matrix()
        c2w[i, :3, 3] = [np.cos(0.3 * i), 0.2 * np.sin(0.6 * i), np.sin(0.3 * i)]
    (seq / "groundtruth_90.txt").write_text(_tum_text(c2w))
    return root


@pytest.mark.slow
def test_pose_solve_pose_stride_and_dumps(tmp_path, monkeypatch):
    tum = make_tum(tmp_path / "tum")
    seen = []
    plain = predict.predict

    def spy(model, images, spec, settings, keys, timer, sweep=True):
        seen.append((len(images), tuple(keys)))
        return plain(model, images, spec, settings, keys, timer, sweep)

    monkeypatch.setattr(predict, "predict", spy)
    out = tmp_path / "pose"
    assert (
        _eval(
            "pose",
            "--dataset",
            "tum",
            "--root",
            tum,
            "--out",
            out,
            "--update",
            "cut3r",
            "--solve-pose",
            "--pose-eval-stride",
            2,
            "--dump",
        )
        == 0
    )
    assert seen == [(3, ("cam_to_world",) + pose.SOLVE_POSE_KEYS + ("focal",))]  # frames [::2] of 6
    info = json.loads((out / "run_info.json").read_text(encoding="utf-8"))
    assert info["protocol"]["pose_eval_stride"] == 2 and "Procrustes" in info["protocol"]["prediction"]
    seq = out / "predictions" / "cut3r" / "rgbd_dataset_freiburg3_walking_xyz"
    traj = np.loadtxt(seq / "pred_traj.txt")
    assert traj.shape == (3, 8) and traj[:, 0].tolist() == [0.0, 1.0, 2.0]
    assert np.allclose(np.linalg.norm(traj[:, 4:], axis=1), 1.0)
    focal = np.loadtxt(seq / "pred_focal.txt")
    k = np.loadtxt(seq / "pred_intrinsics.txt")
    assert focal.shape == (3,) and k.shape == (3, 9) and np.allclose(k[:, 0], focal, atol=1e-6)
    assert k[0, [2, 5, 8]].tolist() == [32.0, 16.0, 1.0]
    (row,) = _rows(out / "per_sequence.csv")
    assert int(row["num_poses"]) == 3

    # the Procrustes poses are the ones scored: re-derive them from the same run's points
    seen.clear()
    out2 = tmp_path / "pose_head"
    assert (
        _eval("pose", "--dataset", "tum", "--root", tum, "--out", out2, "--update", "cut3r", "--pose-eval-stride", 2)
        == 0
    )
    assert seen == [(3, ("cam_to_world",))]
    assert _rows(out2 / "per_sequence.csv")[0]["ate"] != row["ate"]


def test_new_options_are_validated(tmp_path, capsys):
    root = tmp_path / "none"
    assert _eval("video_depth", "--dataset", "bonn", "--root", root, "--solve-pose") == 2
    assert "apply to 'pose' only" in capsys.readouterr().err
    assert _eval("pose", "--dataset", "tum", "--root", root, "--pose-eval-stride", 0) == 2
    assert "--pose-eval-stride must be >= 1" in capsys.readouterr().err
    assert _eval("pose", "--dataset", "tum", "--root", root, "--freeze") == 2
    assert "--freeze needs --revisit > 1" in capsys.readouterr().err
    assert _eval("monodepth", "--dataset", "tum", "--root", root) == 2
    assert "not a monodepth benchmark" in capsys.readouterr().err
    assert _eval("monodepth", "--dataset", "nyu", "--root", root) == 2
    assert "nyu_images" in capsys.readouterr().err
    text = eval_parser().format_help() + eval_parser()._subparsers._group_actions[0].choices["eval"].format_help()
    for flag in ("--solve-pose", "--pose-eval-stride", "--revisit", "--freeze", "--dump", "monodepth"):
        assert flag in text


# ------------------------------------------------------------------------------------------ revisit
@pytest.mark.slow
def test_revisit_and_freeze_reach_reconstruct(tmp_path, monkeypatch):
    """--revisit R --freeze: every protocol's model call gets reconstruct(revisit=R, freeze=...), and the scored
    pass is reconstruct's last one."""
    from ttsa3r_jax.api import reconstruct
    from ttsa3r_jax.provenance import load_model_cached

    model = load_model_cached(CKPT)
    rng = np.random.default_rng(6)
    images = rng.uniform(-1, 1, (2, 32, 64, 3)).astype(np.float32)
    setup = Setup("tum", str(tmp_path), CKPT, expand_settings(["cut3r"], []))
    (got,) = predict.predict_group(model, [images], setup, RunSpec(revisit=2, freeze=True), ["depth"], Timer())
    ref = reconstruct(model, images, "cut3r", revisit=2, freeze=True, outputs=["depth"])
    plain = reconstruct(model, images, "cut3r", outputs=["depth"])
    assert np.array_equal(got[0]["depth"], np.asarray(ref["depth"]))
    assert not np.array_equal(got[0]["depth"], np.asarray(plain["depth"]))

    seen = []
    spied = predict.predict

    def spy(model, images, spec, *args):
        seen.append({"revisit": spec.revisit, "freeze": spec.freeze})
        return spied(model, images, spec, *args)

    monkeypatch.setattr(predict, "predict", spy)
    nyu = make_nyu(tmp_path / "nyu", n=1)
    out = tmp_path / "out"
    assert (
        _eval(
            "monodepth",
            "--dataset",
            "nyu",
            "--root",
            nyu,
            "--out",
            out,
            "--update",
            "cut3r,ttt3r",
            "--revisit",
            2,
            "--freeze",
        )
        == 0
    )
    assert seen == [{"revisit": 2, "freeze": True}]
    rows = _rows(out / "results.csv")
    # every rule writes its first view whole (rate 1): one image revisited reads the same state under each rule
    assert rows[0]["Abs Rel"] == rows[1]["Abs Rel"]
    info = json.loads((out / "run_info.json").read_text(encoding="utf-8"))
    assert info["protocol"]["revisit"] == (
        "each clip fed 2 times, the last pass scored; state frozen after the first pass"
    )


def make_bonn(root, n=2):
    rng = np.random.default_rng(7)
    d = root / "rgbd_bonn_dataset" / "rgbd_bonn_balloon2"
    for i in range(n):
        _rgb(d / "rgb_110" / f"{1000 + i}.png", rng, 72, 40)
        _png16(d / "depth_110" / f"{1000 + i}.png", np.round((1.0 + rng.random((30, 50))) * 5000))
    (d / "groundtruth_110.txt").write_text(_tum_text(np.tile(np.eye(4), (n, 1, 1))))
    return root


@pytest.mark.slow
def test_video_depth_resizes_inputs_and_dumps_frames(tmp_path, monkeypatch):
    """video_depth loads its frames with crop=False (the official launch's no_crop) and --dump writes
    <seq>/frame_%04d.npy that score to the reported numbers."""
    crops = []
    plain = video_depth.load_frames

    def spy(paths, size, progress=False, desc="frames", crop=True):
        crops.append(crop)
        return plain(paths, size, progress, desc, crop)

    monkeypatch.setattr(video_depth, "load_frames", spy)
    root = make_bonn(tmp_path / "bonn")
    out = tmp_path / "out"
    assert (
        _eval(
            "video_depth",
            "--dataset",
            "bonn",
            "--root",
            root,
            "--out",
            out,
            "--update",
            "cut3r",
            "--sequences",
            "balloon2",
            "--dump",
        )
        == 0
    )
    assert crops == [False]
    frames = sorted((out / "predictions" / "cut3r" / "balloon2").glob("*.npy"))
    assert [f.name for f in frames] == ["frame_0000.npy", "frame_0001.npy"]
    pred = np.stack([np.load(f) for f in frames])
    assert pred.dtype == np.float32 and pred.shape == (2, 32, 64)  # 72x40 -> 64x36 -> resized to 64x32
    from ttsa3r_jax.eval import datasets as DS

    gt = DS.read_depth_sequence(
        "bonn", sorted(str(p) for p in (root / "rgbd_bonn_dataset" / "rgbd_bonn_balloon2" / "depth_110").glob("*.png"))
    )
    ref = D.depth_metrics(pred, gt, "scale", max_depth=70)
    (row,) = _rows(out / "per_sequence.csv")
    assert all(float(row[k]) == ref[k] for k in D.METRIC_KEYS)
    # the summary is the pixel-weighted average of that one sequence (x * w / w: equal to the last bit or two)
    (summary,) = _rows(out / "results.csv")
    assert all(math.isclose(float(summary[k]), ref[k], rel_tol=1e-15, abs_tol=1e-300) for k in D.METRIC_KEYS)
    assert "no_crop=True" in json.loads((out / "run_info.json").read_text(encoding="utf-8"))["protocol"]["input"]


def test_dump_and_revisit_limits(tmp_path, capsys):
    root = tmp_path / "none"
    assert _eval("recon", "--dataset", "7scenes", "--root", root, "--dump") == 2
    assert "--dump applies to video_depth, monodepth and pose" in capsys.readouterr().err
    assert _eval("long", "--dataset", "tum", "--root", root, "--revisit", 2) == 2
    assert "--long-source folders" in capsys.readouterr().err


def test_pred_traj_equals_the_evo_trajectory_the_official_writer_prints():
    """The official save_tum_poses builds an evo PoseTrajectory3D from (xyz of the float32 pose, scipy's quaternion
    w first) with timestamps 0, 1, ... and prints its fields with str(); ours gives the same bytes."""
    evo_traj = pytest.importorskip("evo.core.trajectory")
    rng = np.random.default_rng(8)
    c2w = np.tile(np.eye(4, dtype=np.float32), (5, 1, 1))
    for i in range(5):
        c2w[i, :3, :3] = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
        c2w[i, :3, 3] = rng.normal(size=3)
    quat = Rotation.from_matrix(c2w[:, :3, :3]).as_quat()
    traj = evo_traj.PoseTrajectory3D(
        positions_xyz=c2w[:, :3, 3].astype(np.float64),
        orientations_quat_wxyz=quat[:, [3, 0, 1, 2]],
        timestamps=np.arange(5).astype(float),
    )
    ref = "".join(
        f"{traj.timestamps[i]} {' '.join(map(str, traj.positions_xyz[i]))} "
        f"{' '.join(map(str, traj.orientations_quat_wxyz[i]))}\n"
        for i in range(5)
    )
    assert dumps.tum_lines(c2w) == ref


def _write_dpt(path, depth):
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        np.array([D.SINTEL_TAG], np.float32).tofile(f)
        np.array([depth.shape[1], depth.shape[0]], np.int32).tofile(f)
        depth.astype(np.float32).tofile(f)


def test_monodepth_loaders_and_gt_dtypes(tmp_path):
    """Each benchmark's folders, pairing and GT reader dtype (no model needed)."""
    rng = np.random.default_rng(9)
    sintel = tmp_path / "sintel"
    for seq in ("alley_2", "zzz_extra"):  # every sequence folder, not only the 14 of video depth
        for i in (1, 2):
            _rgb(sintel / "training" / "final" / seq / f"frame_{i:04d}.png", rng)
            _write_dpt(sintel / "training" / "depth" / seq / f"frame_{i:04d}.dpt", rng.uniform(1, 90, (30, 50)))
    seqs = monodepth.load_monodepth("sintel", sintel)
    assert [s.name for s in seqs] == ["alley_2", "zzz_extra"] and all(len(s.image_paths) == 2 for s in seqs)
    assert monodepth.read_gt("sintel", seqs[0].depth_paths[0]).dtype == np.float32
    bonn = tmp_path / "bonn"
    for seq in protocols.BONN_SEQUENCES:
        d = bonn / "rgbd_bonn_dataset" / f"rgbd_bonn_{seq}"
        _rgb(d / "rgb_110" / "1.png", rng)
        _png16(d / "depth_110" / "1.png", np.full((30, 50), 6000))
    seqs = monodepth.load_monodepth("bonn", bonn)
    assert [s.name for s in seqs] == list(protocols.BONN_SEQUENCES)
    gt = monodepth.read_gt("bonn", seqs[0].depth_paths[0])
    assert gt.dtype == np.float64 and gt[0, 0] == 1.2
    nyu = make_nyu(tmp_path / "nyu", n=2)
    (seq,) = monodepth.load_monodepth("nyu", nyu)
    assert seq.name == "nyu" and monodepth.read_gt("nyu", seq.depth_paths[0]).dtype == np.float32
    (nyu / "val" / "nyu_depths" / "00001.npy").unlink()
    with pytest.raises(ValueError, match="2 images but 1 GT depth maps"):
        monodepth.load_monodepth("nyu", nyu)
