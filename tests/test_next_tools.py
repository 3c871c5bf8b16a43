"""Outputs the next tools open: the splatting-ready folder (``--layout colmap``: images/ and sparse/0/*.bin), the
input frames' resolution (``--source-resolution``), the PLY's confidence property and ``--conf-percentile``, known
intrinsics without poses, metric scale (``--metric-poses``, ``--scale-distance``) and query.png's grid.

Every folder is read back by the client that opens it: pycolmap for the binary model, a reader of the Gaussian-
splatting scene convention written here from COLMAP's binary format (``sparse/0/cameras.bin``, ``images.bin``,
``images/NAME``) that checks each image's size against its camera, plyfile for the PLY.
"""

from __future__ import annotations

import json
import shutil
import struct
from pathlib import Path

import numpy as np
import pytest
from helpers import EXAMPLES, FIXTURES

from ttsa3r_jax.app import exports, scale
from ttsa3r_jax.app.cli import main
from ttsa3r_jax.app.options import RunOptions
from ttsa3r_jax.app.source_frames import CropMapping, depth_to_source, intrinsics_to_source
from ttsa3r_jax.assets import DEFAULT_MODEL, DEMO_SEQUENCE_DIR
from ttsa3r_jax.errors import UserError
from ttsa3r_jax.images import intrinsics_after_crop

TINY = ["--checkpoint", str(FIXTURES / "tiny_dpt.pth"), "--size", "64", "--quiet", "--no-state"]
ROOM = ["--checkpoint", str(DEFAULT_MODEL), "--size", "128", "--square-ok", "--quiet", "--no-state"]
PHOTO_HW = (1080, 1920)  # the example photos


# ---------------------------------------------------------------------------------------------------------------------
# a reader of the Gaussian-splatting scene convention: DIR/sparse/0/{cameras,images}.bin, DIR/images/NAME
# ---------------------------------------------------------------------------------------------------------------------

_PARAMS = {0: 3, 1: 4, 2: 4, 3: 5, 4: 8}  # COLMAP model id -> parameter count (SIMPLE_PINHOLE, PINHOLE, ...)


def read_scene(folder: Path) -> tuple[dict, list]:
    """``({camera_id: (model, w, h, params)}, [(image_id, qvec, tvec, camera_id, name)])`` of a scene folder,
    parsed from COLMAP's little-endian binary layout; every image file must exist and have its camera's size."""
    import PIL.Image

    data = (folder / "sparse" / "0" / "cameras.bin").read_bytes()
    cams, at = {}, 8
    for _ in range(struct.unpack_from("<Q", data, 0)[0]):
        cid, model, w, h = struct.unpack_from("<iiQQ", data, at)
        at += 24
        params = struct.unpack_from(f"<{_PARAMS[model]}d", data, at)
        at += 8 * _PARAMS[model]
        cams[cid] = (model, w, h, np.array(params))
    assert at == len(data)
    data = (folder / "sparse" / "0" / "images.bin").read_bytes()
    images, at = [], 8
    for _ in range(struct.unpack_from("<Q", data, 0)[0]):
        iid, *vals, cid = struct.unpack_from("<i7di", data, at)
        at += 64
        end = data.index(b"\0", at)
        name = data[at:end].decode()
        at = end + 1
        (n2d,) = struct.unpack_from("<Q", data, at)
        at += 8 + 24 * n2d
        images.append((iid, np.array(vals[:4]), np.array(vals[4:]), cid, name))
    assert at == len(data)
    for _, _, _, cid, name in images:
        with PIL.Image.open(folder / "images" / name) as im:
            assert im.size == (cams[cid][1], cams[cid][2]), (name, im.size, cams[cid][1:3])
    return cams, images


def _qvec_to_rot(q):
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _random_poses(n, rng):
    from scipy.spatial.transform import Rotation

    c2w = np.tile(np.eye(4), (n, 1, 1))
    c2w[:, :3, :3] = Rotation.random(n, random_state=rng.integers(1 << 31)).as_matrix()
    c2w[:, :3, 3] = rng.normal(size=(n, 3))
    return c2w


def test_binary_model_read_by_pycolmap_and_the_splatting_reader(tmp_path):
    pycolmap = pytest.importorskip("pycolmap")
    rng = np.random.default_rng(0)
    n, (h, w) = 3, (48, 64)
    c2w = _random_poses(n, rng)
    k = np.array([[[50.0 + i, 0, 31.5], [0, 52.0 - i, 23.5], [0, 0, 1]] for i in range(n)])
    pts = rng.normal(size=(20, 3)).astype(np.float32)
    col = rng.integers(0, 256, (20, 3), dtype=np.uint8)
    names = [f"frame_{i:05d}.png" for i in range(n)]
    (tmp_path / "images").mkdir()
    for name in names:
        exports.atomic_write_bytes(tmp_path / "images" / name, _png(np.zeros((h, w, 3), np.uint8)))
    exports.write_colmap_binary(tmp_path / exports.SPARSE_DIR, c2w, k, (h, w), names, pts, col)

    rec = pycolmap.Reconstruction(str(tmp_path / "sparse" / "0"))
    assert (rec.num_cameras(), rec.num_images(), rec.num_points3D()) == (n, n, 20)
    for image in rec.images.values():
        i = names.index(image.name)
        cam = rec.cameras[image.camera_id]
        assert (cam.model_name, cam.width, cam.height) == ("PINHOLE", w, h)
        np.testing.assert_allclose(cam.calibration_matrix(), k[i], atol=1e-12)
        np.testing.assert_allclose(image.cam_from_world().matrix(), np.linalg.inv(c2w[i])[:3], atol=1e-9)
    got = np.array(sorted(tuple(p.xyz) for p in rec.points3D.values()))
    np.testing.assert_allclose(got, np.array(sorted(map(tuple, pts.astype(np.float64)))), atol=1e-6)

    cams, images = read_scene(tmp_path)
    assert len(images) == n
    for _, q, t, cid, name in images:
        i = names.index(name)
        assert cams[cid][0] == 1  # PINHOLE
        np.testing.assert_allclose(cams[cid][3], [k[i, 0, 0], k[i, 1, 1], k[i, 0, 2], k[i, 1, 2]])
        w2c = np.linalg.inv(c2w[i])
        np.testing.assert_allclose(_qvec_to_rot(q), w2c[:3, :3], atol=1e-9)
        np.testing.assert_allclose(t, w2c[:3, 3], atol=1e-9)


def test_missing_pycolmap_is_one_user_error(monkeypatch, tmp_path):
    import builtins

    real = builtins.__import__

    def no_pycolmap(name, *args, **kwargs):
        if name == "pycolmap":
            raise ImportError("no pycolmap")
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_pycolmap)
    with pytest.raises(UserError, match=r"pycolmap.*\[colmap\]"):
        exports.write_colmap_binary(tmp_path / "m", np.eye(4)[None], np.eye(3), (4, 4), ["a.png"])
    assert not (tmp_path / "m").exists()


def _png(rgb):
    import cv2

    return cv2.imencode(".png", rgb[..., ::-1])[1].tobytes()


# ---------------------------------------------------------------------------------------------------------------------
# the mapping between the model's frames and the input frames
# ---------------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "hw,size,square_ok", [((1080, 1920), 64, False), ((480, 640), 224, False), ((96, 96), 64, False)]
)
def test_source_intrinsics_invert_the_loader_crop(hw, size, square_ok):
    m = CropMapping(hw, size, square_ok)
    k_src = np.array([[700.0, 0, 950.3], [0, 690.0, 530.1], [0, 0, 1]])
    k_model = intrinsics_after_crop(k_src, hw[1], hw[0], size, square_ok)
    np.testing.assert_allclose(intrinsics_to_source(k_model, m), k_src, rtol=1e-12, atol=1e-9)


def test_source_depth_samples_the_model_depth_bilinearly():
    m = CropMapping(PHOTO_HW, 64, False)
    h, w = m.hw
    rng = np.random.default_rng(1)
    depth = rng.uniform(1, 3, (h, w)).astype(np.float32)
    up = depth_to_source(depth, m)
    assert up.shape == PHOTO_HW
    for y, x in rng.integers(0, PHOTO_HW, (200, 2)):
        u = (x + 0.5) * m.sx - 0.5 - m.left
        v = (y + 0.5) * m.sy - 0.5 - m.top
        if not (-0.5 <= u <= w - 0.5 and -0.5 <= v <= h - 0.5):
            assert up[y, x] == 0
            continue
        u, v = np.clip(u, 0, w - 1), np.clip(v, 0, h - 1)
        u0, v0 = min(int(u), w - 2), min(int(v), h - 2)
        a, b = u - u0, v - v0
        ref = (1 - b) * ((1 - a) * depth[v0, u0] + a * depth[v0, u0 + 1]) + b * (
            (1 - a) * depth[v0 + 1, u0] + a * depth[v0 + 1, u0 + 1]
        )
        assert abs(up[y, x] - ref) < 1e-3 * ref, (y, x)
    assert (up[: m.top * 30] == 0).all() or m.top == 0  # the rows the crop cut off hold no depth


# ---------------------------------------------------------------------------------------------------------------------
# a run of the tiny checkpoint: the splatting-ready folder at the input frames' size, the PLY's confidence
# ---------------------------------------------------------------------------------------------------------------------


def _example_photos(tmp_path_factory, name: str, pattern: str) -> Path:
    """A folder holding the example photos that match ``pattern``."""
    folder = tmp_path_factory.mktemp(name)
    for p in sorted(EXAMPLES.glob(pattern)):
        shutil.copy(p, folder / p.name)
    return folder


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    return _example_photos(tmp_path_factory, "photos", "frame_000[1-2].jpg")


@pytest.mark.slow  # the tiny checkpoint's compile at 64x32 (~50 s on 2 cores without the compile cache)
def test_splatting_folder_at_source_resolution(photos, tmp_path):
    pycolmap = pytest.importorskip("pycolmap")
    plyfile = pytest.importorskip("plyfile")
    import PIL.Image

    out = tmp_path / "run"
    flags = ["--layout", "colmap", "--source-resolution", "--ply-confidence", "--conf-percentile", "50"]
    assert main(["run", str(photos), "--out", str(out), *TINY, "--conf-threshold", "1.0", *flags]) == 0
    info = json.loads((out / "run_info.json").read_text())
    m = CropMapping(PHOTO_HW, 64, False)
    pred = np.load(out / "predictions.npz")
    k_model, _ = __import__("ttsa3r_jax.app.run_writer", fromlist=["x"]).export_intrinsics(
        pred["focal"], pred["intrinsics"], *m.hw
    )

    cams, images = read_scene(out)  # image sizes equal their cameras'
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert rec.num_images() == 2 and rec.num_points3D() == info["pointcloud"]["points"]
    for _, _, _, cid, name in images:
        i = int(name[6:11])
        assert cams[cid][1:3] == (PHOTO_HW[1], PHOTO_HW[0])
        k = np.array([[cams[cid][3][0], 0, cams[cid][3][2]], [0, cams[cid][3][1], cams[cid][3][3]], [0, 0, 1]])
        np.testing.assert_allclose(intrinsics_after_crop(k, PHOTO_HW[1], PHOTO_HW[0], 64), k_model[i], rtol=1e-9)
        src = sorted(photos.iterdir())[i]
        with PIL.Image.open(src) as a, PIL.Image.open(out / "images" / name) as b:
            np.testing.assert_array_equal(np.asarray(a.convert("RGB")), np.asarray(b))
    tj = json.loads((out / "transforms.json").read_text())
    assert (tj["w"], tj["h"]) == (PHOTO_HW[1], PHOTO_HW[0])

    for i in range(2):
        d = np.load(out / "depth_source" / f"frame_{i:05d}.npy")
        np.testing.assert_allclose(d, depth_to_source(pred["depth"][i], m))
        png = exports.read_depth_png16(out / "depth_source" / f"frame_{i:05d}.png", scale=1000.0)
        np.testing.assert_allclose(np.nan_to_num(png), d, atol=5.01e-4)  # round(d * 1000) / 1000

    v = plyfile.PlyData.read(str(out / "pointcloud.ply"))["vertex"]
    assert [p.name for p in v.properties] == ["x", "y", "z", "red", "green", "blue", "confidence"]
    conf = np.asarray(v["confidence"])
    kept = info["pointcloud"]["points"]
    assert len(conf) == kept and (conf >= 1.0).all()
    assert (
        0.4 * info["pointcloud"]["points_before_sampling"] <= kept <= 0.6 * info["pointcloud"]["points_before_sampling"]
    )
    assert info["options"]["conf_percentile"] == 50.0 and info["source_resolution"]["size_hw"] == list(PHOTO_HW)


def test_bad_next_tool_options_are_refused_with_nothing_written(photos, tmp_path, capsys):
    traj = tmp_path / "far.txt"
    traj.write_text("0 0 0 0 0 0 0 1\n7 1 0 0 0 0 0 1\n")
    for flags, msg in [
        (["--conf-percentile", "150"], "--conf-percentile must lie in [0, 100]"),
        (["--scale-distance", "0,1,2", "--metric-poses", str(traj)], "give one"),
        (["--scale-distance", "0,5,2"], "past the run"),
        (["--metric-poses", str(traj)], "timestamp 7 matches no frame"),
    ]:
        out = tmp_path / "out"
        capsys.readouterr()
        assert main(["run", str(photos), "--out", str(out), *TINY, *flags]) == 2, flags
        assert msg in capsys.readouterr().err, flags
        assert not out.exists() and not list(tmp_path.glob(".out*")), flags


# ---------------------------------------------------------------------------------------------------------------------
# the writer with exact predictions: metric scale and known intrinsics without a model
# ---------------------------------------------------------------------------------------------------------------------


def _room():
    gt = np.load(DEMO_SEQUENCE_DIR / "ground_truth.npz")
    c2w = np.linalg.inv(gt["cam_to_world"][0].astype(np.float64)) @ gt["cam_to_world"].astype(np.float64)
    return gt["depth"].astype(np.float64), c2w, gt["intrinsics"].astype(np.float64)


def _write_exact(out: Path, opts: RunOptions, s_model: float, focal_off: float = 1.0) -> Path:
    """A run folder written from the room's exact geometry divided by ``s_model`` (a reconstruction that is right
    up to its scale), in two chunks. ``focal_off`` != 1: the predicted focal is that much off, the self-view points
    unprojected with it, and the predicted poses the identity (right are only the world points and the depth)."""
    from ttsa3r_jax.app.run_writer import RunWriter
    from ttsa3r_jax.app.video import FrameChunk

    depth, c2w, k = _room()
    n = len(depth)
    pts_self = scale.unproject(depth, k) / s_model
    world = np.einsum("tij,thwj->thwi", c2w[:, :3, :3], pts_self) + c2w[:, None, None, :3, 3] / s_model
    c2w_model = c2w.copy()
    c2w_model[:, :3, 3] /= s_model
    if focal_off != 1.0:
        k = k.copy()
        k[:, :2, :2] *= focal_off
        pts_self = scale.unproject(depth, k) / s_model
        c2w_model = np.tile(np.eye(4), (n, 1, 1))
    pred = {
        "pts3d_in_self_view": pts_self.astype(np.float32),
        "conf_self": np.full(depth.shape, 3.0, np.float32),
        "pts3d_in_other_view": world.astype(np.float32),
        "conf": np.full(depth.shape, 3.0, np.float32),
        "depth": (depth / s_model).astype(np.float32),
        "focal": k[:, 0, 0].astype(np.float32),
        "intrinsics": k.astype(np.float32),
        "cam_to_world": c2w_model.astype(np.float32),
    }
    files = sorted(DEMO_SEQUENCE_DIR.glob("frame_*.png"))
    with RunWriter(out, opts, info={"generator": "test"}, title="exact", log=lambda _: None) as writer:
        for lo in (0, 8):
            sl = slice(lo, lo + 8)
            rgb = np.zeros((8, *depth.shape[1:], 3), np.uint8)
            frames = FrameChunk(
                rgb * 0.0, rgb, np.arange(lo, lo + 8), [str(f) for f in files[sl]], np.arange(lo, lo + 8.0)
            )
            writer.add_chunk({key: v[sl] for key, v in pred.items()}, frames)
        writer.finish(1.0)
    assert n == 16
    return out


def test_metric_poses_put_an_exact_reconstruction_in_metres(tmp_path):
    depth, c2w, _ = _room()
    traj = tmp_path / "half_tum.txt"  # the ground truth of the even frames, in a world of its own
    offset = np.eye(4)
    offset[:3, 3] = [5.0, -2.0, 1.0]
    lines = [f"{i} " + " ".join(f"{v:.9f}" for v in _tum(offset @ c2w[i])) for i in range(0, 16, 2)]
    traj.write_text("\n".join(lines) + "\n")
    opts = RunOptions(size=128, square_ok=True, previews=False, glb=False, save_cameras=True, metric_poses=str(traj))
    out = _write_exact(tmp_path / "run", opts, s_model=3.7)
    info = json.loads((out / "run_info.json").read_text())["metric_scale"]
    assert abs(info["scale"] - 3.7) < 1e-5 and info["residual_m"] < 1e-5 and info["frames"] == list(range(0, 16, 2))
    pred = np.load(out / "predictions.npz")
    np.testing.assert_allclose(pred["depth"], depth, rtol=1e-5)
    np.testing.assert_allclose(pred["cam_to_world"][:, :3, 3], c2w[:, :3, 3], atol=1e-5)
    png = exports.read_depth_png16(out / "depth" / "frame_00005.png", scale=1000.0)
    np.testing.assert_allclose(png, depth[5], atol=6e-4)
    cam = np.load(out / "cameras" / "frame_00007.npz")
    np.testing.assert_allclose(cam["cam_to_world"], c2w[7], atol=1e-5)
    tum = np.loadtxt(out / "trajectory_tum.txt")
    np.testing.assert_allclose(tum[:, 1:4], c2w[:, :3, 3], atol=1e-5)
    import plyfile

    ply = plyfile.PlyData.read(str(out / "pointcloud.ply"))["vertex"]
    xyz = np.stack([ply["x"], ply["y"], ply["z"]], axis=1)
    # the cloud of an exact reconstruction in metres lies on the room's metric surfaces: project into frame 0
    k0 = _room()[2][0]
    cam_pts = xyz @ c2w[0][:3, :3] - c2w[0][:3, 3] @ c2w[0][:3, :3]
    front = cam_pts[:, 2] > 0.1
    uv = cam_pts[front, :2] / cam_pts[front, 2:] * [k0[0, 0], k0[1, 1]] + k0[:2, 2]
    inside = (uv >= 0).all(1) & (uv < 127).all(1)
    assert inside.sum() > 100


def _tum(c2w):
    from ttsa3r_jax.geometry import rotation_to_quaternion

    q = np.asarray(rotation_to_quaternion(c2w[None, :3, :3]))[0]
    return [*c2w[:3, 3], q[1], q[2], q[3], q[0]]


def test_scale_distance_sets_the_distance_between_two_cameras(tmp_path, monkeypatch):
    from ttsa3r_jax.app import run_writer, summary_plot

    plotted = {}
    plot = summary_plot.plot_summary

    def recording_plot(path, c2w, rgb, depth, **kw):
        plotted.update(c2w=np.array(c2w), depth=np.array(depth), unit=kw.get("depth_unit"))
        plot(path, c2w, rgb, depth, **kw)

    monkeypatch.setattr(summary_plot, "plot_summary", recording_plot)
    depth, c2w, _ = _room()
    d = float(np.linalg.norm(c2w[0, :3, 3] - c2w[15, :3, 3]))
    opts = RunOptions(size=128, square_ok=True, previews=False, glb=False, scale_distance=(0, 15, d))
    out = _write_exact(tmp_path / "run", opts, s_model=0.4)
    info = json.loads((out / "run_info.json").read_text())["metric_scale"]
    assert abs(info["scale"] - 0.4) < 1e-5
    np.testing.assert_allclose(np.load(out / "predictions.npz")["depth"], depth, rtol=1e-5)
    # summary.png: the trajectory and the depth tiles in metres, and says so
    assert plotted["unit"] == "m" and (out / "summary.png").is_file()
    tiles = np.stack([run_writer.thumbnail(d) for d in depth])
    np.testing.assert_allclose(plotted["depth"], tiles, rtol=1e-5)
    np.testing.assert_allclose(plotted["c2w"][:, :3, 3], c2w[:, :3, 3], rtol=1e-5, atol=1e-6)


def test_metric_scale_reaches_the_official_layout_and_the_camera_files(tmp_path):
    """--layout official and --save-cameras with a metric scale: the official depth/*.npy and camera/*.npz poses,
    and cameras/*.npz, in metres like the rest."""
    depth, c2w, _ = _room()
    d = float(np.linalg.norm(c2w[0, :3, 3] - c2w[15, :3, 3]))
    opts = RunOptions(
        size=128,
        square_ok=True,
        previews=False,
        glb=False,
        layout="official",
        save_cameras=True,
        scale_distance=(0, 15, d),
    )
    out = _write_exact(tmp_path / "run", opts, s_model=0.4)
    np.testing.assert_allclose(np.load(out / "depth" / "000005.npy"), depth[5], rtol=1e-5)
    with np.load(out / "camera" / "000007.npz") as z:
        np.testing.assert_allclose(z["pose"][:3, 3], c2w[7, :3, 3], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(z["pose"][:3, :3], c2w[7, :3, :3], atol=1e-6)
    cams = sorted((out / "cameras").glob("*.npz"))
    with np.load(cams[7]) as z:
        np.testing.assert_allclose(z["cam_to_world"], c2w[7], rtol=1e-5, atol=1e-6)


def test_known_intrinsics_give_the_exports_k_and_poses_solved_with_it(tmp_path):
    depth, c2w, k = _room()
    kk = k[0]
    opts = RunOptions(size=128, square_ok=True, previews=False, glb=False, intrinsics=f"{kk[0, 0]},{kk[1, 1]},64,64")
    out = _write_exact(tmp_path / "run", opts, s_model=1.0, focal_off=1.3)  # the model's focal 30 % off
    tj = json.loads((out / "transforms.json").read_text())
    want = intrinsics_after_crop(kk, 128, 128, 128, True)
    assert (tj["fl_x"], tj["fl_y"], tj["cx"], tj["cy"]) == pytest.approx(
        (want[0, 0], want[1, 1], want[0, 2], want[1, 2])
    )
    tum = np.loadtxt(out / "trajectory_tum.txt")
    np.testing.assert_allclose(tum[:, 1:4], c2w[:, :3, 3], atol=1e-4)  # exact points: the solved poses are exact


# ---------------------------------------------------------------------------------------------------------------------
# the bundled model on the bundled synthetic room: known intrinsics against the predicted focal, metric scale
# ---------------------------------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_room_known_intrinsics_and_metric_poses(tmp_path, capsys):
    from ttsa3r_jax.eval.sequence_metrics import trajectory_errors

    depth, c2w, k = _room()
    kk = k[0]
    plain, known, metric = tmp_path / "plain", tmp_path / "known", tmp_path / "metric"
    room = str(DEMO_SEQUENCE_DIR)
    assert main(["run", room, "--out", str(plain), *ROOM]) == 0
    assert main(["run", room, "--out", str(known), *ROOM, "--intrinsics", f"{kk[0, 0]},{kk[1, 1]},64,64"]) == 0
    tj = json.loads((known / "transforms.json").read_text())
    assert (tj["fl_x"], tj["fl_y"], tj["cx"], tj["cy"]) == pytest.approx((kk[0, 0], kk[1, 1], 64.0, 64.0))
    pred = np.load(known / "predictions.npz")
    from ttsa3r_jax.eval.pose_metrics import solve_pose

    solved = solve_pose(
        scale.unproject(pred["depth"], np.broadcast_to(kk, (16, 3, 3))),
        pred["pts3d_in_other_view"],
        pred["conf_self"],
        pred["conf"],
    )
    tum = np.loadtxt(known / "trajectory_tum.txt")
    np.testing.assert_allclose(tum[:, 1:4], solved[:, :3, 3], atol=1e-5)

    def ate(folder):
        from ttsa3r_jax.app.known_cameras import read_trajectory

        return trajectory_errors(read_trajectory(folder / "trajectory_tum.txt").c2w, c2w)["ate"]

    ate_plain, ate_known = ate(plain), ate(known)
    with capsys.disabled():
        print(f"\nsynthetic room ATE (m): predicted focal {ate_plain:.4f}, known intrinsics {ate_known:.4f}")

    traj = tmp_path / "half.txt"
    traj.write_text("\n".join(f"{i} " + " ".join(f"{v:.9f}" for v in _tum(c2w[i])) for i in range(0, 16, 2)) + "\n")
    assert main(["run", room, "--out", str(metric), *ROOM, "--metric-poses", str(traj)]) == 0
    info = json.loads((metric / "run_info.json").read_text())["metric_scale"]
    err = np.asarray(info["residual_per_frame_m"])
    out = np.load(metric / "predictions.npz")
    centres = out["cam_to_world"][:, :3, 3].astype(np.float64)
    for a, i in enumerate(range(0, 16, 2)):  # camera distances in metres, to within the alignment's errors
        for b, j in enumerate(range(0, 16, 2)):
            got = np.linalg.norm(centres[i] - centres[j])
            assert abs(got - np.linalg.norm(c2w[i, :3, 3] - c2w[j, :3, 3])) <= err[a] + err[b] + 1e-6
    ratio = float(np.median(out["depth"] / depth))
    with capsys.disabled():
        print(
            f"metric scale {info['scale']:.4f}, residual {info['residual_m']:.4f} m, depth / truth median {ratio:.3f}"
        )
    # the depth is the model's, in the metres of its own trajectory: the run's depth times the one scale (how far
    # it is from the true depth is the model's error, not the scaling's: the bundled model's is ~3x here)
    plain_depth = np.load(plain / "predictions.npz")["depth"].astype(np.float64)
    np.testing.assert_allclose(out["depth"], plain_depth * info["scale"], rtol=1e-5)


def test_query_png_is_a_grid(tmp_path):
    import PIL.Image

    from ttsa3r_jax.app import query_job

    rgb = np.zeros((16, 32, 32, 3), np.uint8)
    query_job._contact_sheet(tmp_path / "q.png", rgb, np.ones((16, 32, 32)))
    w, h = PIL.Image.open(tmp_path / "q.png").size
    assert w < 1.5 * h and w < 1300, (w, h)


# ---------------------------------------------------------------------------------------------------------------------
# ttsa3r query (and the viewer's novel view) on a run scaled to metres
# ---------------------------------------------------------------------------------------------------------------------


def test_run_scale_is_read_from_run_info(tmp_path):
    from ttsa3r_jax.app.query_job import run_scale

    assert run_scale(tmp_path) == 1.0  # no run_info.json (a state saved by hand)
    info = tmp_path / "run_info.json"
    info.write_text(json.dumps({"frames": 2}))
    assert run_scale(tmp_path) == 1.0
    info.write_text(json.dumps({"metric_scale": {"scale": 2.75, "unit": "metre"}}))
    assert run_scale(tmp_path) == 2.75
    for bad, needle in [
        ('{"metric_scale": {"scale": -1}}', "positive"),
        ('{"metric_scale": {"scale": "big"}}', "expected a number"),
        ('{"metric_scale": {}}', "scale"),
        ('{"metric_scale": 3}', "metric_scale"),
        ("not json", "run_info.json"),
    ]:
        info.write_text(bad)
        with pytest.raises(UserError, match=needle) as err:
            run_scale(tmp_path)
        assert str(info) in str(err.value), bad


def test_scaled_lengths_scale_lengths_only():
    rng = np.random.default_rng(3)
    pred = {
        "depth": rng.uniform(1, 2, (2, 4, 4)).astype(np.float32),
        "pts3d_in_self_view": rng.normal(size=(2, 4, 4, 3)).astype(np.float32),
        "pts3d_in_other_view": rng.normal(size=(2, 4, 4, 3)).astype(np.float32),
        "cam_to_world": np.tile(np.eye(4, dtype=np.float32), (2, 1, 1)),
        "camera_pose": rng.normal(size=(2, 7)).astype(np.float32),
        "conf": rng.uniform(1, 2, (2, 4, 4)).astype(np.float32),
        "focal": np.array([50.0, 51.0], np.float32),
    }
    pred["cam_to_world"][:, :3, 3] = [[1, 2, 3], [4, 5, 6]]
    before = {k: v.copy() for k, v in pred.items()}
    got = scale.scaled_lengths(pred, 2.5)
    for key in ("depth", "pts3d_in_self_view", "pts3d_in_other_view"):
        np.testing.assert_array_equal(got[key], before[key] * np.float32(2.5))
        assert got[key].dtype == np.float32
    np.testing.assert_array_equal(got["cam_to_world"][:, :3, 3], before["cam_to_world"][:, :3, 3] * 2.5)
    np.testing.assert_array_equal(got["cam_to_world"][:, :3, :3], before["cam_to_world"][:, :3, :3])
    np.testing.assert_array_equal(got["camera_pose"][:, :3], before["camera_pose"][:, :3] * np.float32(2.5))
    np.testing.assert_array_equal(got["camera_pose"][:, 3:], before["camera_pose"][:, 3:])
    for key in ("conf", "focal"):
        np.testing.assert_array_equal(got[key], before[key])
    for key in pred:  # the input is left as it was
        np.testing.assert_array_equal(pred[key], before[key])


@pytest.mark.slow  # two runs and two queries of the tiny model (compiles)
def test_query_of_a_metric_run_is_the_scale_times_the_plain_query(photos, tmp_path):
    """A run scaled by --scale-distance keeps the state in the model's units; ttsa3r query and the viewer's novel view
    take cameras in the run's metres and answer in metres: s times the query of the same run unscaled."""
    import math

    import plyfile

    from ttsa3r_jax.app.known_cameras import read_trajectory
    from ttsa3r_jax.app.viewer.queries import NovelViews

    flags = ["--checkpoint", str(FIXTURES / "tiny_dpt.pth"), "--size", "64", "--quiet", "--no-glb", "--no-previews"]
    plain, metric = tmp_path / "plain", tmp_path / "metric"
    assert main(["run", str(photos), "--out", str(plain), *flags]) == 0
    assert main(["run", str(photos), "--out", str(metric), *flags, "--scale-distance", "0,1,2.5"]) == 0
    s = json.loads((metric / "run_info.json").read_text())["metric_scale"]["scale"]
    assert abs(s - 1.0) > 0.1  # a scale that shows
    c2w = read_trajectory(plain / "trajectory_tum.txt").c2w  # the run's cameras, and one between them
    mid = c2w[0].copy()
    mid[:3, 3] = 0.5 * (c2w[0, :3, 3] + c2w[1, :3, 3])
    cams = np.concatenate([c2w, mid[None]])
    cams_m = cams.copy()
    cams_m[:, :3, 3] *= s  # the same cameras in the metric run's world
    got = read_trajectory(metric / "trajectory_tum.txt").c2w[:, :3, 3]
    np.testing.assert_allclose(got, cams_m[:2, :3, 3], rtol=1e-6, atol=1e-7)
    exports.write_tum(tmp_path / "q.txt", cams)
    exports.write_tum(tmp_path / "q_m.txt", cams_m)
    common = ["--checkpoint", str(FIXTURES / "tiny_dpt.pth"), "--quiet", "--conf-threshold", "1.0"]
    assert main(["query", str(plain), "--poses", str(tmp_path / "q.txt"), "--out", str(tmp_path / "qp"), *common]) == 0
    assert (
        main(["query", str(metric), "--poses", str(tmp_path / "q_m.txt"), "--out", str(tmp_path / "qm"), *common]) == 0
    )
    a, b = np.load(tmp_path / "qp" / "predictions.npz"), np.load(tmp_path / "qm" / "predictions.npz")
    assert sorted(a.files) == sorted(b.files)
    for key in a.files:
        want = a[key].astype(np.float64)
        if key in scale.LENGTH_KEYS:
            want = want * s
        elif key in ("cam_to_world", "query_c2w"):
            want[:, :3, 3] *= s
        elif key == "camera_pose":
            want[:, :3] *= s
        np.testing.assert_allclose(b[key], want, rtol=1e-5, atol=1e-6 * max(1.0, np.abs(want).max()), err_msg=key)
    assert np.abs(a["depth"]).max() > 0 and not np.allclose(a["depth"], b["depth"], rtol=1e-2)
    pa = plyfile.PlyData.read(str(tmp_path / "qp" / "points.ply"))["vertex"]
    pb = plyfile.PlyData.read(str(tmp_path / "qm" / "points.ply"))["vertex"]
    assert len(pa) == len(pb) > 0
    for axis in "xyz":
        np.testing.assert_allclose(pb[axis], pa[axis] * s, rtol=1e-5, atol=1e-5 * s)

    # the viewer's "render from this viewpoint": the camera in the viewer's (the run's written) world
    va = NovelViews(plain, FIXTURES / "tiny_dpt.pth").render(mid, math.radians(55.0))
    vb = NovelViews(metric, FIXTURES / "tiny_dpt.pth").render(cams_m[-1], math.radians(55.0))
    np.testing.assert_allclose(vb["depth"], va["depth"] * s, rtol=1e-5)
    np.testing.assert_allclose(vb["pts3d_in_self_view"], va["pts3d_in_self_view"] * s, rtol=1e-5, atol=1e-6 * s)
    np.testing.assert_allclose(vb["cam_to_world"][:, :3, 3], va["cam_to_world"][:, :3, 3] * s, rtol=1e-5, atol=1e-6)


# ---------------------------------------------------------------------------------------------------------------------
# every front end: what it does with the options for the next tools
# ---------------------------------------------------------------------------------------------------------------------

NEXT_FLAGS = [
    ["--layout", "colmap"],
    ["--source-resolution"],
    ["--ply-confidence"],
    ["--conf-percentile", "50"],
    ["--intrinsics", "1500,1500,960,540"],
    ["--metric-poses", "traj.txt"],
    ["--scale-distance", "0,1,2"],
]


def _refused(argv, out: Path, capsys, needle: str) -> None:
    capsys.readouterr()
    assert main(argv) == 2, argv
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ttsa3r: error: ") and needle in err, (argv, err)
    assert not out.exists() and not list(out.parent.glob(f".{out.name}*")), argv


def test_front_ends_refuse_what_they_cannot_honour(photos, tmp_path, capsys):
    traj = tmp_path / "traj.txt"
    traj.write_text("0 0 0 0 0 0 0 1\n1 1 0 0 0 0 0 1\n")
    out = tmp_path / "out"
    # ttsa3r demo has none of them (its run is fixed): a usage error, nothing written
    for flags in NEXT_FLAGS:
        flags = [str(traj) if f == "traj.txt" else f for f in flags]
        _refused(["demo", "--out", str(out), "--quiet", *flags], out, capsys, "unrecognized arguments")
    # ttsa3r batch: a metric trajectory belongs to one input
    manifest = tmp_path / "manifest.txt"
    manifest.write_text(f"{photos}\n")
    tiny = ["--checkpoint", str(FIXTURES / "tiny_dpt.pth"), "--size", "64", "--quiet"]
    _refused(["batch", str(manifest), "--out", str(out), *tiny, "--metric-poses", str(traj)], out, capsys, "one input")
    # --global-align optimises its own poses and focals
    ga = ["run", str(photos), "--out", str(out), *tiny, "--global-align"]
    _refused([*ga, "--intrinsics", "1500,1500,960,540"], out, capsys, "--intrinsics does not apply to --global-align")
    _refused([*ga, "--poses", str(traj)], out, capsys, "--poses does not apply to --global-align")


def _tum_line(t, c2w):
    return f"{t} " + " ".join(f"{v:.12g}" for v in _tum(c2w))


@pytest.mark.slow  # a run of the tiny model (compiles)
def test_run_known_intrinsics_through_the_crop_and_metric_poses(photos, tmp_path):
    """``ttsa3r run`` on 1920x1080 photos at --size 64 (a real resize and crop): the exports carry the given K mapped
    through the loader's crop, the poses are those solved with it, and --metric-poses puts the two cameras the
    trajectory's distance apart (two frames: the scale is the ratio of the spreads)."""
    from ttsa3r_jax.app.known_cameras import read_trajectory
    from ttsa3r_jax.eval.pose_metrics import solve_pose

    k = np.array([[1500.0, 0, 955.0], [0, 1490.0, 545.0], [0, 0, 1]])
    traj = tmp_path / "metric.txt"
    far = np.eye(4)
    far[:3, 3] = [3.0, 0.0, 4.0]  # 5 m from the first
    traj.write_text(_tum_line(0, np.eye(4)) + "\n" + _tum_line(1, far) + "\n")
    out = tmp_path / "run"
    flags = ["--intrinsics", "1500,1490,955,545", "--metric-poses", str(traj), "--save-cameras"]
    assert main(["run", str(photos), "--out", str(out), *TINY, *flags]) == 0
    m = CropMapping(PHOTO_HW, 64, False)
    want = intrinsics_after_crop(k, PHOTO_HW[1], PHOTO_HW[0], 64)
    assert not np.allclose(want, k)  # the crop does change K
    tj = json.loads((out / "transforms.json").read_text())
    assert (tj["w"], tj["h"]) == (m.hw[1], m.hw[0])
    assert (tj["fl_x"], tj["fl_y"], tj["cx"], tj["cy"]) == pytest.approx(
        (want[0, 0], want[1, 1], want[0, 2], want[1, 2]), rel=1e-7
    )
    for i in range(2):
        np.testing.assert_allclose(np.load(out / "cameras" / f"frame_{i:05d}.npz")["intrinsics"], want, rtol=1e-9)
    info = json.loads((out / "run_info.json").read_text())
    s = info["metric_scale"]["scale"]
    pred = np.load(out / "predictions.npz")  # the model's own values, in metres
    solved = solve_pose(
        scale.unproject(pred["depth"] / s, np.broadcast_to(want, (2, 3, 3))),
        pred["pts3d_in_other_view"] / s,
        pred["conf_self"],
        pred["conf"],
    )
    c2w = read_trajectory(out / "trajectory_tum.txt").c2w
    np.testing.assert_allclose(c2w[:, :3, :3], solved[:, :3, :3], atol=1e-5)
    np.testing.assert_allclose(c2w[:, :3, 3], solved[:, :3, 3] * s, atol=1e-5 * max(1.0, s))
    assert np.linalg.norm(c2w[1, :3, 3] - c2w[0, :3, 3]) == pytest.approx(5.0, rel=1e-6)


@pytest.fixture(scope="module")
def four_photos(tmp_path_factory):
    return _example_photos(tmp_path_factory, "four", "frame_000[1-4].jpg")


def _check_next_tool_folder(out: Path, n: int, distance: float | None, k_source=None) -> dict:
    """The splatting folder at the photos' size read back by pycolmap and the scene reader, the PLY's confidence,
    the cameras ``distance`` apart (frames 0 and 1), the source K where given."""
    pycolmap = pytest.importorskip("pycolmap")
    plyfile = pytest.importorskip("plyfile")
    from ttsa3r_jax.app.known_cameras import read_trajectory

    info = json.loads((out / "run_info.json").read_text())
    cams, images = read_scene(out)  # every image has its camera's size
    assert len(images) == n and all(c[1:3] == (PHOTO_HW[1], PHOTO_HW[0]) for c in cams.values())
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert rec.num_images() == n and rec.num_points3D() == info["pointcloud"]["points"] > 0
    if k_source is not None:
        for cam in rec.cameras.values():
            np.testing.assert_allclose(cam.calibration_matrix(), k_source, rtol=1e-9)
    v = plyfile.PlyData.read(str(out / "pointcloud.ply"))["vertex"]
    assert "confidence" in [p.name for p in v.properties] and len(v) == info["pointcloud"]["points"]
    before = info["pointcloud"]["points_before_sampling"]
    assert 0.4 * before <= len(v) <= 0.6 * before + 1  # --conf-percentile 50
    if distance is not None:
        c2w = read_trajectory(out / "trajectory_tum.txt").c2w
        assert np.linalg.norm(c2w[1, :3, 3] - c2w[0, :3, 3]) == pytest.approx(distance, rel=1e-6)
        assert info["metric_scale"]["unit"] == "metre"
    return info


@pytest.mark.slow  # a batch of the tiny model (compiles)
def test_batch_writes_the_next_tool_folder(photos, tmp_path):
    manifest = tmp_path / "manifest.txt"
    manifest.write_text(f"{photos}\n")
    flags = ["--layout", "colmap", "--source-resolution", "--ply-confidence", "--conf-percentile", "50"]
    flags += ["--intrinsics", "1500,1490,955,545", "--scale-distance", "0,1,2.5", "--conf-threshold", "1.0"]
    tiny = ["--checkpoint", str(FIXTURES / "tiny_dpt.pth"), "--size", "64", "--quiet"]
    assert main(["batch", str(manifest), "--out", str(tmp_path / "b"), *tiny, *flags]) == 0
    k = np.array([[1500.0, 0, 955.0], [0, 1490.0, 545.0], [0, 0, 1]])
    info = _check_next_tool_folder(tmp_path / "b" / photos.name, 2, 2.5, k_source=k)
    assert info["options"]["intrinsics"] == "1500,1490,955,545" and "cameras" in info


@pytest.mark.slow  # pair predictions of the tiny model and a short global alignment
def test_global_align_writes_the_next_tool_folder(four_photos, tmp_path):
    from ttsa3r_jax.app.ga_job import run_ga_job

    opts = RunOptions(
        size=128,  # the tiny model's Weiszfeld focal is 0 on some photos at 64 (the aligner refuses)
        layout="colmap",
        source_resolution=True,
        ply_confidence=True,
        conf_percentile=50.0,
        scale_distance=(0, 1, 2.5),
        conf_threshold=1.0,
        progress=False,
    )
    run_ga_job(four_photos, FIXTURES / "tiny_dpt.pth", tmp_path / "ga", opts, log=lambda _: None, niter=30)
    info = _check_next_tool_folder(tmp_path / "ga", 4, 2.5)
    assert info["global_align"]["niter"] == 30


# ---------------------------------------------------------------------------------------------------------------------
# poses matched by name on the command line
# ---------------------------------------------------------------------------------------------------------------------


def _colmap_of_photos(folder: Path, names: list[str], c2w) -> Path:
    k = np.tile([[1500.0, 0, 960.0], [0, 1500.0, 540.0], [0, 0, 1]], (len(names), 1, 1))
    folder.mkdir()
    exports.write_colmap_text(folder, c2w, k, PHOTO_HW, names)
    return folder / "images.txt"


def test_a_colmap_model_of_other_images_is_refused_with_nothing_written(photos, tmp_path, capsys):
    images = _colmap_of_photos(
        tmp_path / "m", ["other_1.jpg", "other_2.jpg"], _random_poses(2, np.random.default_rng(5))
    )
    out = tmp_path / "out"
    argv = ["run", str(photos), "--out", str(out), *TINY, "--poses", str(images)]
    _refused(argv, out, capsys, "no pose for the input frame")


@pytest.mark.slow  # a run of the tiny model with ray maps (compiles)
def test_a_shuffled_colmap_model_gives_each_frame_the_pose_of_its_name(photos, tmp_path):
    """IMAGE_ID 1 is the second photo: matched by order, the first frame would get its pose. The run's world is its
    first frame's camera (state/cameras.json's input_to_run = inv(c2w of frame_0001.jpg))."""
    c2w = _random_poses(2, np.random.default_rng(6))  # c2w[0] belongs to frame_0002.jpg, c2w[1] to frame_0001.jpg
    images = _colmap_of_photos(tmp_path / "m", ["frame_0002.jpg", "frame_0001.jpg"], c2w)
    out = tmp_path / "run"
    flags = [f for f in TINY if f != "--no-state"]
    assert main(["run", str(photos), "--out", str(out), *flags, "--poses", str(images)]) == 0
    meta = json.loads((out / "state" / "cameras.json").read_text())
    np.testing.assert_allclose(meta["input_to_run"], np.linalg.inv(c2w[1]), atol=1e-6)  # (9-digit text)
    assert not np.allclose(meta["input_to_run"], np.linalg.inv(c2w[0]), atol=1e-2)


def test_readme_next_tools_has_the_commands_and_every_output_unit():
    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    section = readme.split("\n## Next tools\n", 1)[1].split("\n## ", 1)[0]
    commands = section.split("```bash\n", 1)[1].split("```", 1)[0]
    assert "ttsa3r run" in commands and "--layout colmap" in commands
    assert "train.py -s" in commands and "ns-train splatfacto" in commands  # the two trainers a user types
    table = section.split("| output | without | with |", 1)[1].split("\n\n", 1)[0]
    for name in (
        "depth/*.png",
        "depth_source/",
        "predictions.npz",
        "pointcloud.ply",
        "scene.glb",
        "points3D",
        "trajectory_tum.txt",
        "colmap/images.txt",
        "sparse/0/images.bin",
        "transforms.json",
        "cameras/*.npz",
        "camera/*.npz",
        "summary.png",
        "millimetres",
        "metres",
        "model units",
    ):
        assert name in table, name
    assert "ttsa3r query" in section and "render from this viewpoint" in section
