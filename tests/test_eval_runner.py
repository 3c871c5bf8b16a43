"""`ttsa3r eval` end to end on tiny synthetic datasets (official on-disk layouts) with the tiny DPT model.

Every run uses 3 frames of 64x32 input and the same 3 settings, so one compiled sweep serves all of them
(the tiny model still costs ~1 s per call on CPU, so clips are as short as the checks allow).
"""

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from helpers import eval_cli, eval_parser
from PIL import Image
from scipy.spatial.transform import Rotation

from ttsa3r_jax.eval import cli, common, predict, report, sequences
from ttsa3r_jax.eval.tasks import recon

FIXTURES = Path(__file__).parent / "fixtures"
CKPT = str(FIXTURES / "tiny_dpt.pth")
T = 3
SETTINGS = ["--update", "cut3r", "--update", "ttsa3r", "--tau", "1.0,2.0"]
LABELS = ["cut3r", "ttsa3r (tau=1)", "ttsa3r (tau=2)"]


_parser = eval_parser


def _eval(*argv) -> int:
    return eval_cli(*argv)


def _rgb(path, rng, w=64, h=32):
    path.parent.mkdir(parents=True, exist_ok=True)
    yy, xx = np.mgrid[0:h, 0:w]
    base = np.stack([xx * 255 / w, yy * 255 / h, (xx + yy) * 127 / (w + h)], axis=-1)
    img = np.clip(base + rng.normal(0, 20, base.shape), 0, 255).astype(np.uint8)
    Image.fromarray(img).save(path)


def _png16(path, arr):
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(arr.astype(np.uint16)).save(path)


def _trajectory(n, phase=0.0):
    """Camera-to-world poses on a small arc (non-collinear, so Umeyama is well posed)."""
    out = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        a = phase + 0.3 * i
        out[i, :3, :3] = Rotation.from_rotvec([0.02 * i, 0.1 * i, 0.0]).as_matrix()
        out[i, :3, 3] = [np.cos(a), 0.2 * np.sin(2 * a), np.sin(a)]
    return out


def _tum_text(c2w, t0=10.0):
    rows = ["# timestamp tx ty tz qx qy qz qw"]
    for i, p in enumerate(c2w):
        q = Rotation.from_matrix(p[:3, :3]).as_quat()
        rows.append(" ".join(f"{v:.9f}" for v in [t0 + 0.1 * i, *p[:3, 3], *q]))
    return "\n".join(rows) + "\n"


def make_bonn(root, seqs=("balloon2", "crowd2"), n=T):
    rng = np.random.default_rng(0)
    for k, seq in enumerate(seqs):
        d = root / "rgbd_bonn_dataset" / f"rgbd_bonn_{seq}"
        for i in range(n):
            _rgb(d / "rgb_110" / f"{1000 + i}.png", rng)
            depth = 1.0 + 0.5 * k + 0.02 * np.arange(64)[None, :] + 0.1 * i + np.zeros((32, 1))
            raw = np.round(depth * 5000)
            raw[:3, :3] = 0  # a few invalid pixels
            _png16(d / "depth_110" / f"{1000 + i}.png", raw)
        (d / "groundtruth_110.txt").write_text(_tum_text(_trajectory(n, k)))
    return root


def make_tum(
    root, lengths=(90,), n=T, seqs=("rgbd_dataset_freiburg3_walking_xyz", "rgbd_dataset_freiburg3_sitting_static")
):
    rng = np.random.default_rng(1)
    for k, seq in enumerate(seqs):
        for length in lengths:
            for i in range(n):
                _rgb(root / seq / f"rgb_{length}" / f"{1.0 + 0.1 * i:.6f}.png", rng)
            (root / seq / f"groundtruth_{length}.txt").write_text(_tum_text(_trajectory(n, k)))
    return root


def make_7scenes(root, n=T):
    rng = np.random.default_rng(2)
    scene = root / "chess"
    scene.mkdir(parents=True)
    (scene / "TestSplit.txt").write_text("sequence1\n")
    poses = _trajectory(n)
    poses[:, :3, 3] *= 0.1
    for i in range(n):
        _rgb(scene / "seq-01" / f"frame-{i:06d}.color.png", rng, 640, 320)
        yy, xx = np.mgrid[0:320, 0:640]
        depth_mm = 1500 + 2 * xx + yy + 50 * i
        depth_mm[:20] = 65535  # invalid rows
        _png16(scene / "seq-01" / f"frame-{i:06d}.depth.proj.png", depth_mm)
        np.savetxt(scene / "seq-01" / f"frame-{i:06d}.pose.txt", poses[i])
    return root


def _rows(path):
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def _num(v):
    return float(v) if v not in ("", None) else math.nan


def _check_report(out, labels, metric_keys):
    assert out.is_dir() and not list(out.parent.glob(f".{out.name}.tmp-*"))
    rows = _rows(out / "results.csv")
    assert [r["setting"] for r in rows] == labels
    for r in rows:
        for k in metric_keys:
            assert math.isfinite(_num(r[k])) or r.get("note"), (r["setting"], k, r[k])
    md = (out / "results.md").read_text(encoding="utf-8")
    table = [ln for ln in md.splitlines() if ln.startswith("| ") and not ln.startswith("| Method")]
    assert [ln.split(" | ")[0][2:] for ln in table] == labels
    info = json.loads((out / "run_info.json").read_text(encoding="utf-8"))
    assert len(info["checkpoint_sha256"]) == 64 and info["devices"] and info["software"]["jax"]
    assert info["software"]["flax"] and info["software"]["numpy"] and "evo" in info["software"]
    assert info["timing"]["fps"] > 0 and info["timing"]["frames"] > 0
    assert "sha256" in md and "frames/s" in md and info["devices"][0] in md
    assert (out / "per_sequence.csv").is_file()
    return rows, md, info


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    base = tmp_path_factory.mktemp("evaldata")
    return {
        "bonn": make_bonn(base / "bonn"),
        "tum": make_tum(base / "tum"),
        "long_tum": make_tum(base / "long_tum", lengths=(T,), seqs=("rgbd_dataset_freiburg3_walking_xyz",)),
        "7scenes": make_7scenes(base / "7scenes"),
        "out": base / "out",
    }


def test_settings_expansion_and_parsing():
    s = common.expand_settings(["cut3r", "ttsa3r", "cut3r"], [1.0, 2.0])
    assert [x.label for x in s] == LABELS
    assert cli._split(["cut3r,ttt3r", "ttsa3r"], str, "--update") == ["cut3r", "ttt3r", "ttsa3r"]
    with pytest.raises(ValueError, match="unknown update rule 'foo'"):
        common.expand_settings(["foo"], [])
    with pytest.raises(ValueError, match="bad --tau value"):
        cli._split(["1.0,x"], float, "--tau")
    assert recon.input_geometry(640, 480, 512) == ((512, 384), (0, 0, 512, 384))


@pytest.mark.parametrize("w,h", [(640, 480), (1920, 1080), (500, 500), (333, 250), (250, 333)])
@pytest.mark.parametrize("size", [512, 224, 64])
def test_input_geometry_matches_image_preprocessing(w, h, size):
    """The GT resampling geometry of recon is the image pipeline's resize + crop, pixel for pixel."""
    from ttsa3r_jax.images import resize_and_crop

    rng = np.random.default_rng(w + h)
    img = Image.fromarray(rng.integers(0, 255, (h, w, 3), dtype=np.uint8))
    (rw, rh), box = recon.input_geometry(w, h, size)
    ours = np.asarray(img.resize((rw, rh), Image.LANCZOS if max(w, h) > max(rw, rh) else Image.BICUBIC).crop(box))
    assert np.array_equal(ours, np.asarray(resize_and_crop(img, size)))


def test_video_depth_bonn(data):
    out = data["out"] / "depth"
    assert (
        _eval("video_depth", "--dataset", "bonn", "--root", data["bonn"], "--out", out, "--max-sequences", 2, *SETTINGS)
        == 0
    )
    rows, md, info = _check_report(out, LABELS, ["Abs Rel", "δ < 1.25", "RMSE"])
    p = info["protocol"]
    assert p["alignment"] == "scale" and "gt < 70" in p["gt_valid_mask"] and "raw[30::1][:110]" in p["frames"]
    assert "INTER_CUBIC" in p["pred_resize_to_gt"] and "alignment: scale" in md
    per = _rows(out / "per_sequence.csv")
    assert len(per) == 2 * len(LABELS) and {r["sequence"] for r in per} == {"balloon2", "crowd2"}
    # settings differ (the rules really are applied per row)
    assert len({r["Abs Rel"] for r in rows}) > 1


def test_pose_tum_and_sweep_equals_plain_reconstruct(data):
    out = data["out"] / "pose"
    assert _eval("pose", "--dataset", "tum", "--root", data["tum"], "--out", out, "--max-sequences", 1, *SETTINGS) == 0
    rows, md, info = _check_report(out, LABELS, ["ate", "rpe_trans", "rpe_rot"])
    assert "Umeyama" in info["protocol"]["ate"] and "6 decimals" in info["protocol"]["sequence_average"]
    assert "reconstruct_sweep" in info["protocol"]["execution"]

    single = data["out"] / "pose_single"
    assert (
        _eval(
            "pose",
            "--dataset",
            "tum",
            "--root",
            data["tum"],
            "--out",
            single,
            "--update",
            "ttsa3r",
            "--tau",
            "2.0",
            "--no-sweep",
            "--max-sequences",
            1,
        )
        == 0
    )
    info1 = json.loads((single / "run_info.json").read_text(encoding="utf-8"))
    assert "one reconstruct call per setting" in info1["protocol"]["execution"]
    (plain,) = _rows(single / "per_sequence.csv")
    (swept,) = [
        r
        for r in _rows(out / "per_sequence.csv")
        if r["setting"] == "ttsa3r (tau=2)" and r["sequence"] == plain["sequence"]
    ]
    for k in ("ate", "rpe_trans", "rpe_rot", "sim3_scale"):
        a, b = _num(plain[k]), _num(swept[k])
        assert math.isfinite(a) and abs(a - b) <= 1e-5 * max(1.0, abs(b)), (k, a, b)


def test_recon_7scenes(data):
    out = data["out"] / "recon"
    assert (
        _eval(
            "recon",
            "--dataset",
            "7scenes",
            "--root",
            data["7scenes"],
            "--out",
            out,
            "--kf-every",
            "1",
            "--max-frames",
            T,
            "--crop",
            32,
            "--icp-backend",
            "numpy",
            *SETTINGS,
        )
        == 0
    )
    rows, md, info = _check_report(out, LABELS, ["acc", "comp", "nc", "acc_med"])
    p = info["protocol"]
    assert p["icp_threshold"] == 0.1 and "numpy" in p["icp"] and p["kdtree"] == "scipy cKDTree"
    assert p["kf_every"] == 1 and p["max_frames"] == T and "224" in p["deviation_crop"]
    assert all(0 <= _num(r["nc"]) <= 1 for r in rows)


def test_long_tum(data, monkeypatch):
    calls = []
    plain = predict.reconstruct

    def spy(model, images, spec, **kw):
        calls.append((spec.update, spec.reset_every, len(images)))
        return plain(model, images, spec, **kw)

    monkeypatch.setattr(predict, "reconstruct", spy)
    out = data["out"] / "long"
    # the default reset baseline (every 100 frames) never fires on 3 frames, which keeps the test to the
    # programs compiled by the other tests; the spy checks that the baseline really asks for the resets
    assert (
        _eval("long", "--dataset", "tum", "--root", data["long_tum"], "--out", out, "--lengths", "2,3", *SETTINGS) == 0
    )
    # prefix mode: one run of the longest clip, the three settings swept in one call, the baseline in another
    assert calls == [(("cut3r", "ttsa3r", "ttsa3r"), None, T), ("cut3r", 100, T)]
    rows = _rows(out / "results.csv")
    labels = LABELS + ["cut3r + reset@100"]
    assert [(r["setting"], int(r["length"])) for r in rows] == [(s, L) for s in labels for L in (2, 3)]
    for r in rows:  # two poses cannot fix a Sim(3): L=2 is reported degenerate, L=3 is scored
        if r["length"] == "2":
            assert math.isnan(_num(r["ate"])) and "degenerate" in r["note"] and r["skipped"] == "1"
        else:
            assert math.isfinite(_num(r["ate"])) and r["skipped"] == "0" and not r["note"]
    png = (out / "long.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 2000
    info = json.loads((out / "run_info.json").read_text(encoding="utf-8"))
    p = info["protocol"]
    assert p["lengths"] == [2, 3] and "deviation_lengths" in p and "deviation_reset" not in p
    assert p["reset_baseline"] == "cut3r with reset_every=100" and p["long_source"].startswith("prefix")
    assert p["official_lengths"][-1] == 1000
    md = (out / "results.md").read_text(encoding="utf-8")
    assert "L=2 | L=3" in md and "cut3r + reset@100" in md and "degenerate alignment, skipped" in md
    # with no reset inside the clip, the plain baseline run equals the swept cut3r row
    by = {(r["setting"], r["length"]): _num(r["ate"]) for r in rows}
    assert abs(by[("cut3r", "3")] - by[("cut3r + reset@100", "3")]) <= 1e-5 * max(1.0, by[("cut3r", "3")])


def test_long_folders_mode_matches_prefix_mode(data):
    """Official per-length folders (one run per length) give the prefix-mode numbers (causal model)."""
    out = data["out"] / "long_folders"
    assert (
        _eval(
            "long",
            "--dataset",
            "tum",
            "--root",
            data["long_tum"],
            "--out",
            out,
            "--lengths",
            T,
            "--long-source",
            "folders",
            "--reset-baseline",
            0,
            *SETTINGS,
        )
        == 0
    )
    rows = _rows(out / "results.csv")
    assert [r["setting"] for r in rows] == LABELS
    ref = data["out"] / "long_prefix"
    assert (
        _eval(
            "long",
            "--dataset",
            "tum",
            "--root",
            data["long_tum"],
            "--out",
            ref,
            "--lengths",
            f"2,{T}",
            "--reset-baseline",
            0,
            *SETTINGS,
        )
        == 0
    )
    prefix = {r["setting"]: r for r in _rows(ref / "results.csv") if r["length"] == str(T)}
    for r in rows:
        a, b = _num(r["ate"]), _num(prefix[r["setting"]]["ate"])
        assert abs(a - b) <= 1e-5 * max(1.0, abs(b)), (r["setting"], a, b)
    assert json.loads((out / "run_info.json").read_text())["protocol"]["long_source"].startswith("folders")


def test_missing_dataset_folder(data, capsys):
    out = data["out"] / "missing"
    assert _eval("video_depth", "--dataset", "bonn", "--root", data["out"] / "nothing", "--out", out) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("ttsa3r: error: missing ") and "expected layout" in err and "rgb_<N>" in err
    assert "\n" not in err and not out.exists()
    assert not list(data["out"].glob(".missing*"))


def test_bad_arguments(data, capsys):
    assert _eval("pose", "--dataset", "bonn", "--root", data["tum"]) == 2
    assert "not a pose benchmark" in capsys.readouterr().err
    assert _eval("pose", "--dataset", "tum", "--root", data["tum"], "--update", "nope") == 2
    assert "unknown update rule" in capsys.readouterr().err
    busy = data["out"] / "busy"
    busy.mkdir(parents=True)
    (busy / "keep.txt").write_text("x")
    assert _eval("pose", "--dataset", "tum", "--root", data["tum"], "--out", busy) == 2
    assert "not empty" in capsys.readouterr().err and (busy / "keep.txt").exists()


def test_frame_progress_path_matches_load_images(data):
    from ttsa3r_jax import load_images

    paths = sorted(str(p) for p in (data["tum"] / "rgbd_dataset_freiburg3_walking_xyz" / "rgb_90").iterdir())
    assert np.array_equal(sequences.load_frames(paths, 64, progress=True), load_images(paths, size=64))


def test_task_specific_options_rejected(data, capsys):
    assert _eval("pose", "--dataset", "tum", "--root", data["tum"], "--kf-every", 2) == 2
    assert "--kf-every applies to 'recon' only" in capsys.readouterr().err


def test_atomic_write_replaces_earlier_report(tmp_path):
    res = common.EvalResult(
        "pose", "tum", ["ate"], [{"setting": "a", "ate": 1.0}], [], {"x": 1}, {"fps": 1.0, "frames": 1}
    )
    info = {
        "timing": res.timing,
        "checkpoint": "c",
        "checkpoint_sha256": "0" * 64,
        "devices": ["cpu"],
        "software": {"jax": "1"},
        "created_utc": "now",
    }
    out = tmp_path / "r"
    report.write_report(res, out, info)
    res.rows[0]["ate"] = 2.0
    report.write_report(res, out, info)
    assert _rows(out / "results.csv")[0]["ate"] == "2.0"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r"]


def test_batch_sequences_flag_reaches_the_config(tmp_path):
    """``ttsa3r eval --batch-sequences N`` runs N sequences per batched (device-sharded) call; 1 by default."""
    base = ["eval", "pose", "--dataset", "tum", "--root", str(tmp_path), "--checkpoint", CKPT]
    assert cli.config_from_args(_parser().parse_args(base)).setup.batch_sequences == 1
    assert cli.config_from_args(_parser().parse_args(base + ["--batch-sequences", "3"])).setup.batch_sequences == 3
