"""End-to-end tests of the ``ttsa3r`` command line (convert, run) with the tiny random-weight model (demo:
``tests/test_demo.py``).

Runs use --size 64 (frames 64x32) and chunks of 3 frames everywhere, so that only two programs are compiled for
the whole file (the 3-view streaming chunk and the 6-view reconstruct reference); compiling dominates the run time.
"""

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from ttsa3r_jax import load_images, load_model, reconstruct
from ttsa3r_jax.app.cli import main
from ttsa3r_jax.app.exports import opencv_to_nerfstudio_c2w, read_depth_png16
from ttsa3r_jax.app.run_job import DEPTH_PNG_SCALE
from ttsa3r_jax.app.video import to_uint8
from ttsa3r_jax.geometry import quaternion_to_rotation as quaternion_wxyz_to_rotation
from ttsa3r_jax.images import preprocess_frame

HERE = Path(__file__).resolve().parent
TINY = HERE / "fixtures" / "tiny_dpt.pth"
EXAMPLES = HERE.parent / "ttsa3r_jax" / "examples"
OFFICIAL_KEYS = ("camera_pose", "conf", "conf_self", "pts3d_in_other_view", "pts3d_in_self_view", "rgb", "update_rate")
SIZE = "64"
T = 6
H, W = 32, 64


def run_cli(*argv):
    return main([str(a) for a in argv])


@pytest.fixture(scope="module")
def model():
    return load_model(TINY)


@pytest.fixture(scope="module")
def reference(model):
    """One reconstruct call on the same 6 frames: what the chunked CLI run must equal."""
    return {k: np.asarray(v) for k, v in reconstruct(model, load_images(EXAMPLES, size=int(SIZE)), "ttsa3r").items()}


@pytest.fixture(scope="module")
def example_run(tmp_path_factory):
    """One chunked run (two chunks of 3 frames) on the 6 example frames."""
    out = tmp_path_factory.mktemp("run") / "out"
    rc = run_cli(
        "run",
        EXAMPLES,
        "--checkpoint",
        TINY,
        "--out",
        out,
        "--size",
        SIZE,
        "--chunk-size",
        "3",
        "--stride",
        "1",
        "--save-cameras",
        "--quiet",
    )
    assert rc == 0
    return out


@pytest.fixture(scope="module")
def predictions(example_run):
    with np.load(example_run / "predictions.npz") as z:
        return {k: z[k] for k in z.files}


# ---------------------------------------------------------------------------------------------------------------------
# the main run: every output exists and parses
# ---------------------------------------------------------------------------------------------------------------------


@pytest.mark.slow  # uses the module's CLI run / reference reconstruction (compiles the tiny model)
def test_predictions_npz_keys_and_shapes(predictions):
    p = predictions
    for key in OFFICIAL_KEYS:
        assert key in p, key
    assert p["pts3d_in_self_view"].shape == (T, H, W, 3) and p["pts3d_in_other_view"].shape == (T, H, W, 3)
    assert p["conf"].shape == (T, H, W) and p["depth"].shape == (T, H, W)
    assert p["cam_to_world"].shape == (T, 4, 4) and p["intrinsics"].shape == (T, 3, 3)
    assert p["camera_pose"].shape == (T, 7) and p["focal"].shape == (T,)
    np.testing.assert_array_equal(p["source_index"], np.arange(T))
    np.testing.assert_array_equal(p["depth"], p["pts3d_in_self_view"][..., 2])
    assert all(v.shape[0] == T for v in p.values())


@pytest.mark.slow  # uses the module's CLI run / reference reconstruction (compiles the tiny model)
def test_chunked_run_equals_one_reconstruct_call(predictions, reference):
    worst = {}
    for key, value in reference.items():
        r = np.asarray(value, np.float64)
        got = predictions[key].astype(np.float64)
        assert got.shape == r.shape, key
        worst[key] = np.max(np.abs(got - r)) / max(1.0, np.max(np.abs(r)))
    assert max(worst.values()) <= 1e-4, worst


@pytest.mark.slow  # uses the module's CLI run / reference reconstruction (compiles the tiny model)
def test_depth_png16_round_trip(example_run, predictions):
    for i in range(T):
        png = read_depth_png16(example_run / "depth" / f"frame_{i:05d}.png", scale=DEPTH_PNG_SCALE)
        d = predictions["depth"][i].astype(np.float64)
        assert png.shape == (H, W)
        valid = (d > 0) & (d * DEPTH_PNG_SCALE < 65535)
        assert valid.any()
        assert np.max(np.abs(png[valid] - d[valid])) <= 0.5 / DEPTH_PNG_SCALE + 1e-6
        assert np.all(png[d <= 0] == 0)


@pytest.mark.slow  # uses the module's CLI run / reference reconstruction (compiles the tiny model)
def test_frames_previews_and_cameras(example_run, predictions):
    for i, src in enumerate(sorted(EXAMPLES.glob("frame_*.jpg"))):
        img = cv2.imread(str(example_run / "images" / f"frame_{i:05d}.png"), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(img[..., ::-1], to_uint8(preprocess_frame(src, int(SIZE))))
        for folder in ("depth_preview", "conf_preview"):
            prev = cv2.imread(str(example_run / folder / f"frame_{i:05d}.png"), cv2.IMREAD_UNCHANGED)
            assert prev.shape == (H, W, 3) and prev.dtype == np.uint8
        with np.load(example_run / "cameras" / f"frame_{i:05d}.npz") as cam:
            np.testing.assert_allclose(cam["cam_to_world"], predictions["cam_to_world"][i], atol=1e-6)
            assert cam["intrinsics"].shape == (3, 3) and cam["intrinsics"][0, 0] > 0
    assert (example_run / "summary.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow  # uses the module's CLI run / reference reconstruction (compiles the tiny model)
def test_run_info(example_run):
    info = json.loads((example_run / "run_info.json").read_text())
    assert info["generator"] == "ttsa3r_jax run" and info["frames"] == T
    assert info["checkpoint_sha256"] == hashlib.sha256(TINY.read_bytes()).hexdigest()
    assert info["options"]["update"] == "ttsa3r" and info["options"]["chunk_size"] == 3
    assert info["options"]["tau"] == 1.5 and info["frame_size_hw"] == [H, W]
    assert {"jax", "numpy", "python"} <= set(info["versions"]) and info["device"]["platform"]
    assert info["device"]["platform"] != "cpu" or info["device"]["attention"]  # which attention made the numbers
    assert info["depth_png_scale"] == DEPTH_PNG_SCALE and info["timing"]["model_fps"] > 0
    assert len(info["source_frames"]) == T
    assert not list(example_run.parent.glob(".out.*")), "temporary directories left behind"


def _ply_points(path):
    from plyfile import PlyData

    v = PlyData.read(str(path))["vertex"]
    assert [p.name for p in v.properties] == ["x", "y", "z", "red", "green", "blue"]
    return np.stack([v["x"], v["y"], v["z"]], 1), np.stack([v["red"], v["green"], v["blue"]], 1)


@pytest.mark.slow  # uses the module's CLI run / reference reconstruction (compiles the tiny model)
def test_point_cloud_ply_and_glb(example_run, predictions):
    trimesh = pytest.importorskip("trimesh")
    pts, col = _ply_points(example_run / "pointcloud.ply")
    info = json.loads((example_run / "run_info.json").read_text())
    assert len(pts) == info["pointcloud"]["points"] > 0
    # every point is a confident self-view pixel moved to the world by its frame's pose
    c2w = predictions["cam_to_world"].astype(np.float64)
    world = np.einsum("tij,thwj->thwi", c2w[:, :3, :3], predictions["pts3d_in_self_view"]) + c2w[:, None, None, :3, 3]
    keep = predictions["conf_self"] >= 1.5
    cand = world[keep]
    d = np.min(np.linalg.norm(pts[:50, None, :] - cand[None, :, :], axis=-1), axis=1)
    assert np.max(d) < 1e-5
    assert len(pts) == keep.sum()  # stride 1, no voxel grid, under max_points: every kept pixel
    cloud = trimesh.load(example_run / "pointcloud.ply")
    assert len(cloud.vertices) == len(pts)
    scene = trimesh.load(example_run / "scene.glb")
    assert isinstance(scene, trimesh.Scene)
    names = set(scene.geometry)
    assert sum(n.startswith("camera_") for n in names) == T and "points" in names


def _strict_tum(path):
    rows = []
    for line in Path(path).read_text().splitlines():
        if line.startswith("#"):
            continue
        parts = line.split(" ")
        assert len(parts) == 8, line
        rows.append([float(x) for x in parts])
    rows = np.array(rows)
    assert np.all(np.diff(rows[:, 0]) > 0)
    np.testing.assert_allclose(np.linalg.norm(rows[:, 4:], axis=1), 1.0, atol=1e-6)
    return rows


@pytest.mark.slow  # uses the module's CLI run / reference reconstruction (compiles the tiny model)
def test_tum_trajectory(example_run, predictions):
    rows = _strict_tum(example_run / "trajectory_tum.txt")
    c2w = predictions["cam_to_world"].astype(np.float64)
    assert rows.shape == (T, 8)
    np.testing.assert_allclose(rows[:, 1:4], c2w[:, :3, 3], atol=1e-6)
    rot = quaternion_wxyz_to_rotation(rows[:, [7, 4, 5, 6]])
    np.testing.assert_allclose(rot, c2w[:, :3, :3], atol=1e-5)
    file_interface = pytest.importorskip("evo.tools.file_interface")
    traj = file_interface.read_tum_trajectory_file(str(example_run / "trajectory_tum.txt"))
    np.testing.assert_allclose(traj.positions_xyz, c2w[:, :3, 3], atol=1e-6)


@pytest.mark.slow  # uses the module's CLI run / reference reconstruction (compiles the tiny model)
def test_colmap_text(example_run, predictions):
    colmap = example_run / "colmap"
    cams = [ln.split() for ln in (colmap / "cameras.txt").read_text().splitlines() if not ln.startswith("#")]
    assert len(cams) >= 1
    for c in cams:
        assert len(c) == 8 and c[1] == "PINHOLE" and (int(c[2]), int(c[3])) == (W, H)
        assert all(float(v) > 0 for v in c[4:])
    cam_ids = {int(c[0]) for c in cams}
    lines = [ln for ln in (colmap / "images.txt").read_text().split("\n")[:-1] if not ln.startswith("#")]
    assert len(lines) == 2 * T
    c2w = predictions["cam_to_world"].astype(np.float64)
    for i in range(T):
        head, points2d = lines[2 * i].split(), lines[2 * i + 1]
        assert len(head) == 10 and int(head[0]) == i + 1 and int(head[8]) in cam_ids and points2d == ""
        q, t = np.array(head[1:5], float), np.array(head[5:8], float)
        assert abs(np.linalg.norm(q) - 1) < 1e-6
        w2c_rot = quaternion_wxyz_to_rotation(q)
        np.testing.assert_allclose(w2c_rot, c2w[i, :3, :3].T, atol=1e-5)
        np.testing.assert_allclose(t, -c2w[i, :3, :3].T @ c2w[i, :3, 3], atol=1e-5)
        assert (example_run / "images" / head[9]).is_file()
    pts_lines = [ln.split() for ln in (colmap / "points3D.txt").read_text().splitlines() if not ln.startswith("#")]
    ply_pts, ply_col = _ply_points(example_run / "pointcloud.ply")
    assert len(pts_lines) == len(ply_pts)
    for row in pts_lines[:100]:
        assert len(row) == 8 and all(0 <= int(v) <= 255 for v in row[4:7])
    xyz = np.array([[float(v) for v in r[1:4]] for r in pts_lines])
    np.testing.assert_allclose(xyz, ply_pts, atol=1e-6)


@pytest.mark.slow  # uses the module's CLI run / reference reconstruction (compiles the tiny model)
def test_transforms_json(example_run, predictions):
    meta = json.loads((example_run / "transforms.json").read_text())
    assert meta["camera_model"] == "OPENCV" and (meta["w"], meta["h"]) == (W, H)
    for key in ("fl_x", "fl_y", "cx", "cy"):
        assert isinstance(meta[key], float) and meta[key] > 0
    assert len(meta["frames"]) == T
    gl = opencv_to_nerfstudio_c2w(predictions["cam_to_world"].astype(np.float64))
    for i, fr in enumerate(meta["frames"]):
        assert (example_run / fr["file_path"]).is_file()
        np.testing.assert_allclose(np.array(fr["transform_matrix"]), gl[i], atol=1e-6)


# ---------------------------------------------------------------------------------------------------------------------
# inputs: video, frame selection, convert
# ---------------------------------------------------------------------------------------------------------------------


def _write_video(path, n=10):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (192, 108))
    rng = np.random.default_rng(0)
    for k in range(n):
        writer.write(np.clip(rng.normal(100 + 10 * k, 40, (108, 192, 3)), 0, 255).astype(np.uint8))
    writer.release()
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        frames.append(bgr[..., ::-1].copy())
    assert len(frames) == n
    return frames


def test_video_with_frame_interval_and_max_frames(tmp_path):
    video = tmp_path / "clip.avi"
    decoded = _write_video(video)  # 10 frames: interval 3 gives 0, 3, 6, 9; max-frames 3 drops 9
    out = tmp_path / "vid"
    assert (
        run_cli(
            "run",
            video,
            "--checkpoint",
            TINY,
            "--out",
            out,
            "--size",
            SIZE,
            "--frame-interval",
            "3",
            "--max-frames",
            "3",
            "--chunk-size",
            "3",
            "--quiet",
            "--no-glb",
            "--no-previews",
        )
        == 0
    )
    with np.load(out / "predictions.npz") as z:
        np.testing.assert_array_equal(z["source_index"], [0, 3, 6])
        np.testing.assert_allclose(z["timestamp"], [0.0, 0.3, 0.6])
        assert z["depth"].shape == (3, H, W)
    for i, k in enumerate((0, 3, 6)):
        img = cv2.imread(str(out / "images" / f"frame_{i:05d}.png"))[..., ::-1]
        np.testing.assert_array_equal(img, to_uint8(preprocess_frame(decoded[k], int(SIZE))))
    assert not (out / "scene.glb").exists() and not (out / "depth_preview").exists()
    assert len(_strict_tum(out / "trajectory_tum.txt")) == 3
    info = json.loads((out / "run_info.json").read_text())
    assert info["input_kind"] == "video" and info["source_fps"] == pytest.approx(10.0)


def test_image_folder_frame_selection(tmp_path):
    out = tmp_path / "sel"
    assert (
        run_cli(
            "run",
            EXAMPLES,
            "--checkpoint",
            TINY,
            "--out",
            out,
            "--size",
            SIZE,
            "--frame-interval",
            "2",
            "--max-frames",
            "3",
            "--chunk-size",
            "3",
            "--update",
            "cut3r",
            "--quiet",
        )
        == 0
    )
    info = json.loads((out / "run_info.json").read_text())
    names = ["frame_0001.jpg", "frame_0003.jpg", "frame_0005.jpg"]
    assert [Path(p).name for p in info["source_frames"]] == names
    for i, name in enumerate(names):
        img = cv2.imread(str(out / "images" / f"frame_{i:05d}.png"))[..., ::-1]
        np.testing.assert_array_equal(img, to_uint8(preprocess_frame(EXAMPLES / name, int(SIZE))))
    with np.load(out / "predictions.npz") as z:
        np.testing.assert_array_equal(z["source_index"], [0, 2, 4])
        np.testing.assert_array_equal(z["update_rate"], 1.0)  # cut3r: full update


@pytest.mark.slow  # uses the module's CLI run / reference reconstruction (compiles the tiny model)
def test_convert_then_run_from_directory(tmp_path, reference, capsys):
    dst = tmp_path / "converted"
    assert run_cli("convert", TINY, dst, "--quiet") == 0
    text = capsys.readouterr().out
    assert "parameters" in text and "config" in text and str(dst) in text
    converted = reconstruct(load_model(dst), load_images(EXAMPLES, size=int(SIZE)), "ttsa3r")
    for key, value in reference.items():
        np.testing.assert_array_equal(np.asarray(converted[key]), value, err_msg=key)
    # refusing to overwrite, then overwriting
    assert run_cli("convert", TINY, dst, "--quiet") == 2
    assert "not empty" in capsys.readouterr().err
    assert run_cli("convert", TINY, dst, "--quiet", "--overwrite") == 0


# ttsa3r demo (the default model on the bundled synthetic sequence, and --photos): tests/test_demo.py


# ---------------------------------------------------------------------------------------------------------------------
# errors: one line, exit 2, nothing written
# ---------------------------------------------------------------------------------------------------------------------


def _assert_one_line_error(capsys, out: Path, needle: str):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ttsa3r: error: "), err
    assert needle in err[0], err[0]
    assert not out.exists()
    assert not list(out.parent.glob(f".{out.name}.*")), "temporary directory left behind"


def _not_cut3r_checkpoint(tmp_path):
    torch = pytest.importorskip("torch")
    path = tmp_path / "other.pth"
    torch.save({"model": {"layer.weight": torch.zeros(2, 2)}, "args": {"lr": 0.1}}, path)
    return path


@pytest.mark.parametrize(
    "case,needle",
    [
        ("missing_input", "input not found"),
        ("empty_folder", "no image files"),
        ("broken_video", "cannot open video"),
        ("missing_checkpoint", "no checkpoint"),
        ("text_checkpoint", "not a zip archive"),
        pytest.param("not_cut3r", "no model configuration", marks=pytest.mark.torch),
        ("mixed_sizes", "all frames need one size"),
        ("bad_size", "--size"),
        ("bad_update", "--update"),
        ("bad_tau", "--tau"),
        ("bad_chunk", "--chunk-size"),
        ("bad_interval", "--frame-interval"),
        ("bad_voxel", "--voxel-size"),
    ],
)
def test_bad_inputs_give_one_line_errors(tmp_path, capsys, case, needle):
    inp, ckpt, extra = EXAMPLES, TINY, []
    if case == "missing_input":
        inp = tmp_path / "nothing.mp4"
    elif case == "empty_folder":
        inp = tmp_path / "empty"
        inp.mkdir()
    elif case == "broken_video":
        inp = tmp_path / "broken.mp4"
        inp.write_bytes(b"\x00garbage" * 500)
    elif case == "missing_checkpoint":
        ckpt = tmp_path / "nope.pth"
    elif case == "text_checkpoint":
        ckpt = tmp_path / "ckpt.pth"
        ckpt.write_text("hello")
    elif case == "not_cut3r":
        ckpt = _not_cut3r_checkpoint(tmp_path)
    elif case == "mixed_sizes":
        inp = tmp_path / "mixed"
        inp.mkdir()
        cv2.imwrite(str(inp / "a.png"), np.full((90, 160, 3), 100, np.uint8))
        cv2.imwrite(str(inp / "b.png"), np.full((160, 90, 3), 100, np.uint8))
    else:
        extra = {
            "bad_size": ["--size", "100"],
            "bad_update": ["--update", "dust3r"],
            "bad_tau": ["--tau", "-1"],
            "bad_chunk": ["--chunk-size", "0"],
            "bad_interval": ["--frame-interval", "x"],
            "bad_voxel": ["--voxel-size", "nan"],
        }[case]
    out = tmp_path / "out"
    assert run_cli("run", inp, "--checkpoint", ckpt, "--out", out, "--size", SIZE, "--quiet", *extra) == 2
    _assert_one_line_error(capsys, out, needle)


def test_existing_output_is_refused_without_overwrite(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "precious.txt").write_text("keep me")
    assert run_cli("run", EXAMPLES, "--checkpoint", TINY, "--out", out, "--size", SIZE, "--quiet") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not empty" in err[0] and "--overwrite" in err[0]
    assert [p.name for p in out.iterdir()] == ["precious.txt"]
    assert (
        run_cli(
            "run",
            EXAMPLES,
            "--checkpoint",
            TINY,
            "--out",
            out,
            "--size",
            SIZE,
            "--quiet",
            "--overwrite",
            "--max-frames",
            "3",
            "--chunk-size",
            "3",
        )
        == 0
    )
    assert not (out / "precious.txt").exists() and (out / "run_info.json").is_file()
    assert not list(tmp_path.glob(".out.*"))


def test_eval_stub_when_the_eval_module_is_missing(monkeypatch, capsys):
    import sys

    monkeypatch.setitem(sys.modules, "ttsa3r_jax.eval.cli", None)  # makes the import fail like a missing file
    assert run_cli("eval", "anything", "--flag") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ttsa3r: error: the eval command is not available")


@pytest.mark.torch
def test_convert_rejects_a_non_cut3r_checkpoint(tmp_path, capsys):
    out = tmp_path / "conv"
    assert run_cli("convert", _not_cut3r_checkpoint(tmp_path), out) == 2
    _assert_one_line_error(capsys, out, "no model configuration")


def test_help_texts(capsys):
    assert run_cli("--help") == 0
    top = capsys.readouterr().out
    for cmd in ("convert", "run", "demo", "eval"):
        assert cmd in top
    assert run_cli("run", "--help") == 0
    text = capsys.readouterr().out
    for flag in (
        "--checkpoint",
        "--out",
        "--update",
        "--tau",
        "--fusion",
        "--reset-every",
        "--size",
        "--frame-interval",
        "--max-frames",
        "--square-ok",
        "--chunk-size",
        "--conf-threshold",
        "--voxel-size",
        "--stride",
        "--no-glb",
        "--overwrite",
    ):
        assert flag in text
    assert run_cli() == 2  # no command: a usage error


def test_a_size_other_than_the_trained_one_is_noted():
    """``run``/``live`` say when ``--size`` is not the long side the model was trained at (its img_size): the
    bundled 128-px model at the CLI's default 512, for example; nothing for the released models at their size."""
    from ttsa3r_jax.app.run_job import size_note
    from ttsa3r_jax.model.config import PRESETS

    small = PRESETS["cut3r_512_dpt"]().replace(img_size=(128, 128))
    assert size_note(small, 128) is None
    note = size_note(small, 512)
    assert note.startswith("note: this model was trained at 128 px") and "--size 128" in note
    assert size_note(PRESETS["cut3r_512_dpt"](), 512) is None
    assert size_note(PRESETS["cut3r_224_linear"](), 224) is None
