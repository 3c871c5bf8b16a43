"""Protocol tables and dataset loaders on tiny synthetic datasets in each on-disk layout."""

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from ttsa3r_jax.eval import datasets as DS
from ttsa3r_jax.eval import protocols as P
from ttsa3r_jax.eval.depth_metrics import SINTEL_TAG


def _png(path, value=1, dtype=np.uint8, shape=(4, 6)):
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.full(shape, value, dtype)).save(path)


def test_protocol_slicing():
    assert P.BONN_DEPTH.frames.indices(200) == list(range(30, 140))
    assert P.KITTI_DEPTH.frames.indices(300) == list(range(110))
    assert P.TUM_POSE.frames.indices(400) == list(range(0, 270, 3))
    assert P.SCANNET_POSE.frames.indices(1000) == list(range(0, 270, 3))
    assert P.SCANNET_POSE.frames.indices(100) == list(range(0, 100, 3))  # [:270:3] on 100 frames: 34
    long_scannet = P.long_pose_protocol("scannet", 50)
    assert long_scannet.frames.indices(100) == list(range(0, 99, 3))  # whole strides only: 33
    assert P.long_pose_protocol("tum", 1000).frames.indices(1500) == list(range(1000))
    assert P.long_depth_protocol("bonn", 500).frames.indices(400) == list(range(30, 400))
    assert P.long_depth_protocol("kitti", 50).name == "kitti_s1_50"
    with pytest.raises(ValueError):
        P.long_depth_protocol("tum", 50)
    assert (P.SINTEL_DEPTH.max_depth, P.SINTEL_DEPTH.clip_pred) == (70.0, 70.0)
    assert (P.BONN_DEPTH.max_depth, P.BONN_DEPTH.clip_pred, P.KITTI_DEPTH.max_depth) == (70.0, None, None)
    assert len(P.SINTEL_SEQUENCES) == 14 and len(P.BONN_SEQUENCES) == 5
    assert P.BONN_LONG_LENGTHS[0] == 50 and P.BONN_LONG_LENGTHS[-1] == 500
    assert P.TUM_LONG_LENGTHS[-1] == P.SCANNET_LONG_LENGTHS[-1] == 1000
    assert P.RESET_EVERY == 100
    assert P.FrameSelection(start=1, stride=2).apply(list("abcdef")) == ["b", "d", "f"]


def _write_cam(path, k, w2c):
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        np.array([SINTEL_TAG], np.float32).tofile(f)
        k.astype(np.float64).tofile(f)
        w2c.astype(np.float64).tofile(f)


def test_sintel_loader(tmp_path):
    seq = "alley_2"
    k = np.array([[100.0, 0, 8], [0, 100, 6], [0, 0, 1]])
    poses = []
    for i in (1, 2, 3):
        _png(tmp_path / "training" / "final" / seq / f"frame_{i:04d}.png")
        dpt = tmp_path / "training" / "depth" / seq / f"frame_{i:04d}.dpt"
        dpt.parent.mkdir(parents=True, exist_ok=True)
        with open(dpt, "wb") as f:
            np.array([SINTEL_TAG], np.float32).tofile(f)
            np.array([3, 2], np.int32).tofile(f)
            np.full(6, float(i), np.float32).tofile(f)
        w2c = np.eye(4)
        w2c[:3, :3] = Rotation.from_rotvec([0.1 * i, 0, 0]).as_matrix()
        w2c[:3, 3] = [i, 0, 0]
        poses.append(np.linalg.inv(w2c))
        _write_cam(tmp_path / "training" / "camdata_left" / seq / f"frame_{i:04d}.cam", k, w2c[:3])
    (seqs,) = DS.load_sintel(tmp_path, sequences=[seq])
    assert [p.split("/")[-1] for p in seqs.image_paths] == ["frame_0001.png", "frame_0002.png", "frame_0003.png"]
    assert np.abs(seqs.c2w - np.array(poses)).max() < 1e-12
    assert np.array_equal(seqs.timestamps, [1.0, 2.0, 3.0]) and np.array_equal(seqs.intrinsics[0], k)
    depth = DS.read_depth_sequence("sintel", seqs.depth_paths)
    assert depth.shape == (3, 2, 3) and depth[2, 0, 0] == 3.0
    with pytest.raises(FileNotFoundError, match=r"training/\{final"):
        DS.load_sintel(tmp_path, sequences=["cave_2"])


def _tum_lines(n, t0=100.0):
    rows = []
    for i in range(n):
        q = Rotation.from_rotvec([0, 0.05 * i, 0]).as_quat()  # x y z w
        rows.append(" ".join(map(str, [t0 + 0.1 * i, i, 2 * i, 0.5, *q])))
    return "# comment\n" + "\n".join(rows) + "\n"


def test_bonn_loader(tmp_path):
    base = tmp_path / "rgbd_bonn_dataset"
    for seq in P.BONN_SEQUENCES:
        d = base / f"rgbd_bonn_{seq}"
        for i in range(3):
            _png(d / "rgb_110" / f"{1000 + i}.png")
            _png(d / "depth_110" / f"{1000 + i}.png", value=5000, dtype=np.uint16)
        (d / "groundtruth_110.txt").write_text(_tum_lines(3))
    out = DS.load_bonn(tmp_path)
    assert [s.name for s in out] == list(P.BONN_SEQUENCES)
    assert len(out[0].image_paths) == 3 and out[0].c2w.shape == (3, 4, 4)
    assert np.allclose(out[0].c2w[2, :3, 3], [2, 4, 0.5]) and out[0].timestamps[1] == pytest.approx(100.1)
    assert np.all(DS.read_depth_sequence("bonn", out[0].depth_paths) == 1.0)
    with pytest.raises(FileNotFoundError, match="rgb_<N>"):
        DS.load_bonn(tmp_path, num_frames=500)


def test_kitti_loader(tmp_path):
    base = tmp_path / "depth_selection" / "val_selection_cropped"
    for suffix in ("", "_50"):
        for drive in ("drive_b_02", "drive_a_02"):
            for i in range(2):
                _png(base / f"image_gathered{suffix}" / drive / f"{i:010d}.png")
                _png(base / f"groundtruth_depth_gathered{suffix}" / drive / f"{i:010d}.png", 512, np.uint16)
    short = DS.load_kitti(tmp_path)  # N=110 falls back to the suffix-less CUT3R folders
    assert [s.name for s in short] == ["drive_a_02", "drive_b_02"] and "gathered/" in short[0].depth_paths[0]
    long = DS.load_kitti(tmp_path, num_frames=50)
    assert "gathered_50" in long[0].depth_paths[0]
    assert np.all(DS.read_depth_sequence("kitti", long[0].depth_paths) == 2.0)
    with pytest.raises(FileNotFoundError, match="image_gathered"):
        DS.load_kitti(tmp_path / "nothing")


def test_tum_and_scannet_loaders(tmp_path):
    tum = tmp_path / "tum"
    for seq in ("rgbd_dataset_freiburg3_walking_xyz", "rgbd_dataset_freiburg3_sitting_static"):
        for i in range(4):
            _png(tum / seq / "rgb_90" / f"{1.0 + i:.6f}.png")
        (tum / seq / "groundtruth_90.txt").write_text(_tum_lines(4))
    out = DS.load_tum(tum)
    assert out[0].name.endswith("sitting_static") and len(out[1].image_paths) == 4
    assert out[1].c2w.shape == (4, 4, 4)

    scannet = tmp_path / "scannet"
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, :3, 3] = np.arange(9).reshape(3, 3)
    for i in range(3):
        _png(scannet / "scene0707_00" / "color_90" / f"frame_{i:04d}.jpg")
    (scannet / "scene0707_00" / "pose_90.txt").write_text("\n".join(" ".join(map(str, p.ravel())) for p in poses))
    (sc,) = DS.load_scannet(scannet)
    assert np.array_equal(sc.c2w, poses) and len(sc.image_paths) == 3
    with pytest.raises(FileNotFoundError, match="pose_<N>"):
        DS.load_scannet(scannet, num_frames=1000)


def test_7scenes_and_nrgbd_loaders(tmp_path):
    seven = tmp_path / "7scenes"
    (seven / "chess").mkdir(parents=True)
    (seven / "chess" / "TestSplit.txt").write_text("sequence3\nsequence5\n")
    for seq in ("seq-03", "seq-05"):
        for i in range(5):
            _png(seven / "chess" / seq / f"frame-{i:06d}.color.png")
            _png(seven / "chess" / seq / f"frame-{i:06d}.depth.proj.png", 65535 if i == 0 else 1500, np.uint16)
            np.savetxt(seven / "chess" / seq / f"frame-{i:06d}.pose.txt", np.eye(4) + i)
    out = DS.load_7scenes(seven, kf_every=2, max_frames=2)
    assert [s.name for s in out] == ["chess/seq-03", "chess/seq-05"]
    assert [p.split("/")[-1] for p in out[0].image_paths] == ["frame-000000.color.png", "frame-000002.color.png"]
    assert out[0].c2w[1, 0, 0] == 3.0 and out[0].intrinsics[0, 0] == 525
    d = DS.read_depth_sequence("7scenes", out[0].depth_paths)
    assert d[0].max() == 0.0 and np.allclose(d[1], 1.5)

    nr = tmp_path / "nrgbd" / "kitchen"
    blocks = []
    for i in range(6):
        _png(nr / "images" / f"img{i}.png")
        _png(nr / "depth" / f"depth{i}.png", 2000, np.uint16)
        blocks.append("nan nan nan nan\n" * 4 if i == 2 else "\n".join(" ".join(map(str, r)) for r in np.eye(4)) + "\n")
    (nr / "poses.txt").write_text("".join(blocks))
    (scene,) = DS.load_nrgbd(tmp_path / "nrgbd", kf_every=2)
    assert [p.split("/")[-1] for p in scene.image_paths] == ["img0.png", "img2.png", "img4.png"]
    assert np.array_equal(scene.pose_valid, [True, False, True])
    assert np.array_equal(scene.c2w[0], np.diag([1.0, -1.0, -1.0, 1.0]))  # OpenGL -> OpenCV
    (big,) = DS.load_nrgbd(tmp_path / "nrgbd", kf_every=500)  # step min(500, 6 // 2) = 3
    assert len(big.image_paths) == 2
    assert np.allclose(DS.read_depth_sequence("nrgbd", scene.depth_paths), 2.0)
    with pytest.raises(FileNotFoundError, match="poses.txt"):
        DS.load_nrgbd(tmp_path / "missing")
