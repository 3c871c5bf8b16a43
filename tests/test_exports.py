"""Tests for ttsa3r_jax.app.exports and ttsa3r_jax.app.summary_plot on small synthetic scenes (cameras on a circle)."""

from __future__ import annotations

import json
import os
import re
import struct

import cv2
import numpy as np
import pytest

from ttsa3r_jax import geometry
from ttsa3r_jax.app import exports as ex
from ttsa3r_jax.app.colormaps import colorize
from ttsa3r_jax.app.summary_plot import plot_summary, strip_frame_indices

T, H, W = 3, 8, 12
FLOAT = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"


# ------------------------------------------------------------------------------------------------------------------
# synthetic data
# ------------------------------------------------------------------------------------------------------------------


def look_at_c2w(centre, target=(0.0, 0.0, 0.0), down=(0.0, 1.0, 0.0)) -> np.ndarray:
    """OpenCV camera-to-world (x right, y down, z forward) at `centre` looking at `target`."""
    c = np.asarray(centre, np.float64)
    z = np.asarray(target, np.float64) - c
    z /= np.linalg.norm(z)
    x = np.cross(np.asarray(down, np.float64), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, z, c
    return m


def circle_cameras(n=T, radius=3.0) -> np.ndarray:
    angles = np.linspace(0, np.pi, n, endpoint=False) + 0.3
    return np.stack([look_at_c2w((radius * np.sin(a), -0.5, -radius * np.cos(a))) for a in angles]).astype(np.float32)


def intrinsics(n=T, f=10.0) -> np.ndarray:
    k = np.array([[f, 0, W / 2], [0, f * 1.1, H / 2], [0, 0, 1]], np.float32)
    return np.repeat(k[None], n, axis=0)


@pytest.fixture
def scene():
    rng = np.random.default_rng(0)
    c2w = circle_cameras()
    k = intrinsics()
    depth = rng.uniform(1.0, 4.0, (T, H, W)).astype(np.float32)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - k[0, 0, 2]) / k[0, 0, 0], (v - k[0, 1, 2]) / k[0, 1, 1], np.ones_like(u)], -1)
    cam = rays[None] * depth[..., None]
    world = np.einsum("tij,thwj->thwi", c2w[:, :3, :3], cam) + c2w[:, None, None, :3, 3]
    return dict(
        c2w=c2w,
        K=k,
        depth=depth,
        pts=world.astype(np.float32),
        colors=rng.uniform(0, 1, (T, H, W, 3)).astype(np.float32),
        conf=rng.uniform(1.0, 3.0, (T, H, W)).astype(np.float32),
        images=rng.integers(0, 256, (T, H, W, 3), dtype=np.uint8),
    )


def random_cloud(n=50, seed=1):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, 3)).astype(np.float32), rng.integers(0, 256, (n, 3), dtype=np.uint8)


# ------------------------------------------------------------------------------------------------------------------
# PLY
# ------------------------------------------------------------------------------------------------------------------


def test_ply_read_by_plyfile(tmp_path):
    plyfile = pytest.importorskip("plyfile")
    pts, col = random_cloud()
    path = tmp_path / "cloud.ply"
    ex.write_ply(path, pts, col)
    assert path.read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\n")
    ply = plyfile.PlyData.read(str(path))
    assert not ply.text and ply.byte_order == "<"
    v = ply["vertex"]
    assert v.count == len(pts)
    for name, dtype in [("x", np.float32), ("y", np.float32), ("z", np.float32)]:
        assert v[name].dtype == dtype
    for name in ("red", "green", "blue"):
        assert v[name].dtype == np.uint8
    np.testing.assert_array_equal(np.stack([v["x"], v["y"], v["z"]], 1), pts)
    np.testing.assert_array_equal(np.stack([v["red"], v["green"], v["blue"]], 1), col)


def test_ply_read_by_trimesh_and_empty(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    plyfile = pytest.importorskip("plyfile")
    pts, col = random_cloud(20)
    ex.write_ply(tmp_path / "a.ply", pts, col)
    cloud = trimesh.load(tmp_path / "a.ply")
    np.testing.assert_array_equal(np.asarray(cloud.vertices, np.float32), pts)
    np.testing.assert_array_equal(np.asarray(cloud.colors)[:, :3], col)
    ex.write_ply(tmp_path / "empty.ply", np.zeros((0, 3)), np.zeros((0, 3), np.uint8))
    assert plyfile.PlyData.read(str(tmp_path / "empty.ply"))["vertex"].count == 0


def test_ply_rejects_float_colours(tmp_path):
    pts, _ = random_cloud(4)
    with pytest.raises(ValueError, match="colors_u8"):
        ex.write_ply(tmp_path / "x.ply", pts, np.full((4, 3), 0.5))


# ------------------------------------------------------------------------------------------------------------------
# GLB
# ------------------------------------------------------------------------------------------------------------------

_COMPONENT_SIZE = {5120: 1, 5121: 1, 5122: 2, 5123: 2, 5125: 4, 5126: 4}
_TYPE_COUNT = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}
_NP_COMPONENT = {5121: np.uint8, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}


def parse_glb_strict(blob: bytes):
    """Validate GLB container and JSON basics; return (gltf dict, {accessor index: ndarray})."""
    assert len(blob) >= 28
    magic, version, length = struct.unpack_from("<III", blob, 0)
    assert magic == 0x46546C67 and version == 2 and length == len(blob)
    json_len, json_type = struct.unpack_from("<II", blob, 12)
    assert json_type == 0x4E4F534A and json_len % 4 == 0
    json_bytes = blob[20 : 20 + json_len]
    assert json_bytes.rstrip(b" ") == json_bytes.rstrip()  # padding is spaces only
    gltf = json.loads(json_bytes.decode("utf-8"))
    off = 20 + json_len
    bin_len, bin_type = struct.unpack_from("<II", blob, off)
    assert bin_type == 0x004E4942 and bin_len % 4 == 0 and off + 8 + bin_len == len(blob)
    binary = blob[off + 8 :]

    assert gltf["asset"]["version"] == "2.0"
    assert len(gltf["buffers"]) == 1 and gltf["buffers"][0]["byteLength"] <= bin_len
    assert bin_len - gltf["buffers"][0]["byteLength"] < 4
    scene = gltf["scenes"][gltf.get("scene", 0)]
    assert all(0 <= n < len(gltf["nodes"]) for n in scene["nodes"])
    for node in gltf["nodes"]:
        assert 0 <= node["mesh"] < len(gltf["meshes"])
    for bv in gltf["bufferViews"]:
        assert bv["buffer"] == 0 and bv["byteOffset"] % 4 == 0 and bv["byteLength"] > 0
        assert bv["byteOffset"] + bv["byteLength"] <= gltf["buffers"][0]["byteLength"]
    data = {}
    for i, acc in enumerate(gltf["accessors"]):
        bv = gltf["bufferViews"][acc["bufferView"]]
        csize = _COMPONENT_SIZE[acc["componentType"]]
        ncomp = _TYPE_COUNT[acc["type"]]
        start = acc.get("byteOffset", 0)
        assert start % csize == 0 and acc["count"] >= 1
        assert "byteStride" not in bv and (ncomp * csize) % 4 == 0  # tightly packed, 4-byte aligned elements
        assert start + acc["count"] * ncomp * csize <= bv["byteLength"]
        raw = binary[bv["byteOffset"] + start : bv["byteOffset"] + start + acc["count"] * ncomp * csize]
        data[i] = np.frombuffer(raw, _NP_COMPONENT[acc["componentType"]]).reshape(acc["count"], ncomp)
    for mesh in gltf["meshes"]:
        for prim in mesh["primitives"]:
            assert prim["mode"] in (0, 1)
            pos = gltf["accessors"][prim["attributes"]["POSITION"]]
            assert pos["type"] == "VEC3" and pos["componentType"] == 5126
            arr = data[prim["attributes"]["POSITION"]]
            np.testing.assert_array_equal(np.array(pos["min"], np.float32), arr.min(0))
            np.testing.assert_array_equal(np.array(pos["max"], np.float32), arr.max(0))
            if "COLOR_0" in prim["attributes"]:
                c = gltf["accessors"][prim["attributes"]["COLOR_0"]]
                assert c["count"] == pos["count"] and c["type"] in ("VEC3", "VEC4")
                assert c["componentType"] == 5126 or c.get("normalized") is True
            if prim["mode"] == 1:
                assert pos["count"] % 2 == 0 and "indices" not in prim
    return gltf, data


def expected_frustum_segments(c2w, k, s):
    """Set of unordered segments (rounded tuples) of the pyramid frustum, in glTF coordinates."""
    kinv = np.linalg.inv(k.astype(np.float64))
    corners_cam = [kinv @ np.array([u, v, 1.0]) * s for u, v in [(0, 0), (W, 0), (W, H), (0, H)]]
    corners = [c2w[:3, :3].astype(np.float64) @ p + c2w[:3, 3] for p in corners_cam]
    centre = c2w[:3, 3].astype(np.float64)
    flip = np.array([1.0, -1.0, -1.0])
    pairs = [(centre, c) for c in corners] + [(corners[i], corners[(i + 1) % 4]) for i in range(4)]
    return {frozenset([tuple(np.round(a * flip, 4)), tuple(np.round(b * flip, 4))]) for a, b in pairs}


def test_glb_strict_container_and_content(tmp_path, scene):
    pts, col = random_cloud(37)
    path = tmp_path / "scene.glb"
    ex.write_glb(path, pts, col, scene["c2w"], scene["K"], (H, W), frustum_scale=0.5)
    gltf, data = parse_glb_strict(path.read_bytes())
    modes = [m["primitives"][0]["mode"] for m in gltf["meshes"]]
    assert modes.count(0) == 1 and modes.count(1) == T
    pmesh = gltf["meshes"][modes.index(0)]["primitives"][0]["attributes"]
    np.testing.assert_array_equal(data[pmesh["POSITION"]], pts * np.array([1, -1, -1], np.float32))
    np.testing.assert_array_equal(data[pmesh["COLOR_0"]][:, :3], col)
    cams = [m for m in gltf["meshes"] if m["primitives"][0]["mode"] == 1]
    for i, m in enumerate(cams):
        v = data[m["primitives"][0]["attributes"]["POSITION"]].astype(np.float64)
        assert len(v) == 16
        got = {frozenset([tuple(np.round(a, 4)), tuple(np.round(b, 4))]) for a, b in v.reshape(8, 2, 3)}
        assert got == expected_frustum_segments(scene["c2w"][i], scene["K"][i], 0.5)


def test_glb_loaded_by_trimesh(tmp_path, scene):
    trimesh = pytest.importorskip("trimesh")
    pts, col = random_cloud(41)
    path = tmp_path / "scene.glb"
    ex.write_glb(path, pts, col, scene["c2w"], scene["K"], (H, W))
    loaded = trimesh.load(path)
    clouds = [g for g in loaded.geometry.values() if isinstance(g, trimesh.PointCloud)]
    paths = [g for g in loaded.geometry.values() if isinstance(g, trimesh.path.Path3D)]
    assert len(clouds) == 1 and len(paths) == T
    cloud = clouds[0]
    assert len(cloud.vertices) == len(pts)
    np.testing.assert_allclose(cloud.vertices, pts * np.array([1, -1, -1]), atol=0)
    np.testing.assert_array_equal(np.asarray(cloud.colors)[:, :3], col)
    # trimesh ignores the GL_LINES pairing (one polyline through all vertices), so count vertex pairs instead
    for p in paths:
        assert len(p.vertices) // 2 == 8 and len(p.vertices) % 2 == 0


def test_glb_axis_convention_and_default_scale(tmp_path):
    c2w = np.eye(4, dtype=np.float32)[None]
    k = intrinsics(1)
    path = tmp_path / "one.glb"
    ex.write_glb(path, np.array([[0.0, -1.0, 5.0]]), np.array([[1, 2, 3]], np.uint8), c2w, k, (H, W))
    gltf, data = parse_glb_strict(path.read_bytes())
    pos = data[gltf["meshes"][0]["primitives"][0]["attributes"]["POSITION"]]
    np.testing.assert_array_equal(pos, [[0.0, 1.0, -5.0]])  # OpenCV "up and forward" -> glTF +y, -z
    lines = data[gltf["meshes"][1]["primitives"][0]["attributes"]["POSITION"]]
    corners = lines[lines[:, 2] != 0]
    # default scale: 5% of the robust diagonal of {point, camera centre}
    lo, hi = np.percentile([[0, -1, 5], [0, 0, 0]], 2, axis=0), np.percentile([[0, -1, 5], [0, 0, 0]], 98, axis=0)
    s = 0.05 * np.linalg.norm(hi - lo)
    np.testing.assert_allclose(corners[:, 2], -s, rtol=1e-6)  # frustum opens towards glTF -z
    # top image row (v=0) is OpenCV -y, i.e. glTF +y
    assert corners[:, 1].max() > 0 and np.isclose(corners[:, 1].max(), s * (H / 2) / k[0, 1, 1], rtol=1e-5)


def test_glb_cameras_only_and_bad_inputs(tmp_path, scene):
    path = tmp_path / "cams.glb"
    ex.write_glb(path, np.zeros((0, 3)), np.zeros((0, 3), np.uint8), scene["c2w"], scene["K"], (H, W))
    gltf, _ = parse_glb_strict(path.read_bytes())
    assert len(gltf["meshes"]) == T
    pts, col = random_cloud(3)
    bad = np.array(scene["c2w"])
    bad[0, :3, :3] *= 2.0
    with pytest.raises(ValueError, match="orthonormal"):
        ex.write_glb(tmp_path / "b.glb", pts, col, bad, scene["K"], (H, W))
    with pytest.raises(ValueError, match="image_size"):
        ex.write_glb(tmp_path / "b.glb", pts, col, scene["c2w"], scene["K"], (H, W, 3))
    with pytest.raises(ValueError, match="non-finite"):
        ex.write_glb(tmp_path / "b.glb", pts * np.nan, col, scene["c2w"], scene["K"], (H, W))
    assert sorted(os.listdir(tmp_path)) == ["cams.glb"]


# ------------------------------------------------------------------------------------------------------------------
# rotations / TUM
# ------------------------------------------------------------------------------------------------------------------


def test_quaternion_conversion_all_branches():
    rotation = pytest.importorskip("scipy.spatial.transform").Rotation
    mats = [np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])]
    mats += list(rotation.random(200, random_state=3).as_matrix())
    mats = np.array(mats)
    q = geometry.rotation_to_quaternion(mats)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    assert np.all(q[:, 0] >= 0)
    ref = rotation.from_matrix(mats).as_quat()  # x y z w
    ref = np.concatenate([ref[:, 3:], ref[:, :3]], 1)
    dots = np.abs(np.sum(ref * q, axis=1))
    assert np.max(np.abs(dots - 1.0)) < 1e-12
    assert np.max(np.abs(geometry.quaternion_to_rotation(q) - mats)) < 1e-12


def parse_tum_strict(path):
    stamps, poses = [], []
    for line in open(path).read().splitlines():
        if line.startswith("#"):
            continue
        tok = line.split(" ")
        assert len(tok) == 8 and all(re.fullmatch(FLOAT, t) for t in tok), line
        v = np.array([float(t) for t in tok])
        assert abs(np.linalg.norm(v[4:]) - 1.0) < 1e-6
        stamps.append(v[0])
        poses.append(v[1:])
    return np.array(stamps), np.array(poses)


def tum_to_c2w(p):
    rotation = pytest.importorskip("scipy.spatial.transform").Rotation
    m = np.eye(4)
    m[:3, :3] = rotation.from_quat(p[3:7]).as_matrix()  # scipy: scalar last, like TUM
    m[:3, 3] = p[:3]
    return m


def test_tum_round_trip(tmp_path, scene):
    path = tmp_path / "traj.txt"
    ex.write_tum(path, scene["c2w"])
    ts, poses = parse_tum_strict(path)
    np.testing.assert_array_equal(ts, np.arange(T, dtype=float))
    err = max(np.max(np.abs(tum_to_c2w(p) - scene["c2w"][i])) for i, p in enumerate(poses))
    assert err < 1e-6, err
    ex.write_tum(path, scene["c2w"], timestamps=[0.5, 1.25, 2.0])
    np.testing.assert_array_equal(parse_tum_strict(path)[0], [0.5, 1.25, 2.0])
    with pytest.raises(ValueError, match=r"timestamps must have shape \(T,\)"):
        ex.write_tum(path, scene["c2w"], timestamps=[0.0, 1.0])


def test_tum_read_by_evo(tmp_path, scene):
    pytest.importorskip("evo")
    from evo.tools import file_interface

    path = tmp_path / "traj.tum"
    ex.write_tum(path, scene["c2w"], timestamps=[10.0, 10.1, 10.2])
    traj = file_interface.read_tum_trajectory_file(str(path))
    np.testing.assert_allclose(traj.timestamps, [10.0, 10.1, 10.2], atol=1e-9)
    assert np.max(np.abs(np.array(traj.poses_se3) - scene["c2w"])) < 1e-6


# ------------------------------------------------------------------------------------------------------------------
# COLMAP text
# ------------------------------------------------------------------------------------------------------------------


def parse_colmap_strict(d):
    cams = open(os.path.join(d, "cameras.txt")).read().splitlines()
    assert cams[0] == "# Camera list with one line of data per camera:"
    assert cams[1] == "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]"
    n_cams = int(re.fullmatch(r"# Number of cameras: (\d+)", cams[2]).group(1))
    cameras = {}
    for line in cams[3:]:
        m = re.fullmatch(rf"(\d+) PINHOLE (\d+) (\d+) ({FLOAT}) ({FLOAT}) ({FLOAT}) ({FLOAT})", line)
        assert m, line
        cameras[int(m.group(1))] = (int(m.group(2)), int(m.group(3)), *map(float, m.groups()[3:]))
    assert len(cameras) == n_cams

    imgs = open(os.path.join(d, "images.txt")).read().split("\n")
    assert imgs[0] == "# Image list with two lines of data per image:"
    assert imgs[1] == "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME"
    assert imgs[2] == "#   POINTS2D[] as (X, Y, POINT3D_ID)"
    n_img = int(re.fullmatch(r"# Number of images: (\d+), mean observations per image: 0", imgs[3]).group(1))
    body = imgs[4:]
    assert body[-1] == "" and len(body) == 2 * n_img + 1  # file ends with a newline
    images = []
    for j in range(n_img):
        m = re.fullmatch(rf"(\d+)((?: {FLOAT}){{7}}) (\d+) (\S+)", body[2 * j])
        assert m, body[2 * j]
        assert body[2 * j + 1] == ""  # empty POINTS2D line
        vals = np.array(m.group(2).split(), float)
        assert int(m.group(1)) == j + 1 and int(m.group(3)) in cameras
        assert abs(np.linalg.norm(vals[:4]) - 1.0) < 1e-6
        images.append((vals, int(m.group(3)), m.group(4)))

    pts = open(os.path.join(d, "points3D.txt")).read().splitlines()
    assert pts[0] == "# 3D point list with one line of data per point:"
    assert pts[1] == "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)"
    n_pts = int(re.fullmatch(r"# Number of points: (\d+), mean track length: 0", pts[2]).group(1))
    points = []
    for i, line in enumerate(pts[3:]):
        m = re.fullmatch(rf"(\d+) ({FLOAT}) ({FLOAT}) ({FLOAT}) (\d+) (\d+) (\d+) ({FLOAT})", line)
        assert m and int(m.group(1)) == i + 1, line
        points.append([float(v) for v in m.groups()[1:]])
    assert len(points) == n_pts
    return cameras, images, np.array(points).reshape(-1, 7)


def test_colmap_text_round_trip(tmp_path, scene):
    rotation = pytest.importorskip("scipy.spatial.transform").Rotation
    pts, col = random_cloud(5)
    names = [f"frame_{i:04d}.png" for i in range(T)]
    out = tmp_path / "sparse" / "0"
    ex.write_colmap_text(out, scene["c2w"], scene["K"], (H, W), names, points=pts, colors=col)
    cameras, images, points = parse_colmap_strict(out)
    assert cameras == {1: (W, H, 10.0, 11.0, W / 2, H / 2)}  # identical intrinsics -> one shared camera
    for i, (vals, cam_id, name) in enumerate(images):
        assert cam_id == 1 and name == names[i]
        w2c = np.eye(4)
        w2c[:3, :3] = rotation.from_quat([vals[1], vals[2], vals[3], vals[0]]).as_matrix()
        w2c[:3, 3] = vals[4:7]
        assert np.max(np.abs(np.linalg.inv(w2c) - scene["c2w"][i])) < 1e-6
    np.testing.assert_array_equal(points[:, :3].astype(np.float32), pts)
    np.testing.assert_array_equal(points[:, 3:6], col)
    np.testing.assert_array_equal(points[:, 6], 0)


def test_colmap_per_camera_and_header_only(tmp_path, scene):
    k = np.array(scene["K"])
    k[1, 0, 0] = 12.5
    out = tmp_path / "model"
    ex.write_colmap_text(out, scene["c2w"], k, (H, W), ["a.jpg", "b.jpg", "c.jpg"])
    cameras, images, points = parse_colmap_strict(out)
    assert sorted(cameras) == [1, 2, 3] and cameras[2][2] == 12.5
    assert [im[1] for im in images] == [1, 2, 3] and len(points) == 0
    ex.write_colmap_text(out, scene["c2w"], k, (H, W), ["a.jpg", "b.jpg", "c.jpg"], shared_camera=True)
    cameras, _, _ = parse_colmap_strict(out)
    assert list(cameras) == [1] and np.isclose(cameras[1][2], (10 + 12.5 + 10) / 3)
    with pytest.raises(ValueError, match="whitespace"):
        ex.write_colmap_text(tmp_path / "bad", scene["c2w"], k, (H, W), ["a b.jpg", "b.jpg", "c.jpg"])
    with pytest.raises(ValueError, match="image_names"):
        ex.write_colmap_text(tmp_path / "bad", scene["c2w"], k, (H, W), ["a.jpg"])
    assert not (tmp_path / "bad").exists()


# ------------------------------------------------------------------------------------------------------------------
# nerfstudio transforms.json
# ------------------------------------------------------------------------------------------------------------------


def check_transforms_schema(meta, n):
    for key, typ in [
        ("camera_model", str),
        ("fl_x", float),
        ("fl_y", float),
        ("cx", float),
        ("cy", float),
        ("w", int),
        ("h", int),
        ("frames", list),
    ]:
        assert isinstance(meta[key], typ) and not isinstance(meta[key], bool), key
    assert meta["camera_model"] == "OPENCV" and len(meta["frames"]) == n
    for fr in meta["frames"]:
        assert isinstance(fr["file_path"], str)
        m = fr["transform_matrix"]
        assert len(m) == 4 and all(len(r) == 4 and all(isinstance(v, float) for v in r) for r in m)
        assert m[3] == [0.0, 0.0, 0.0, 1.0]


def test_transforms_json(tmp_path, scene):
    path = tmp_path / "transforms.json"
    paths = [f"images/frame_{i:05d}.png" for i in range(T)]
    ex.write_transforms_json(path, scene["c2w"], scene["K"], (H, W), paths)
    meta = json.loads(path.read_text())
    check_transforms_schema(meta, T)
    assert (meta["w"], meta["h"], meta["fl_x"], meta["fl_y"], meta["cx"], meta["cy"]) == (W, H, 10.0, 11.0, 6.0, 4.0)
    assert "fl_x" not in meta["frames"][0]
    for i, fr in enumerate(meta["frames"]):
        m = np.array(fr["transform_matrix"])
        assert fr["file_path"] == paths[i]
        np.testing.assert_allclose(m[:, 0], scene["c2w"][i][:, 0], atol=0)  # x axis kept
        np.testing.assert_allclose(m[:, 1:3], -scene["c2w"][i][:, 1:3] * [1, 1], atol=0)  # y, z axes negated
        np.testing.assert_allclose(m[:, 3], scene["c2w"][i][:, 3], atol=0)  # centre unchanged
    k = np.array(scene["K"])
    k[2, 1, 2] = 4.5
    ex.write_transforms_json(path, scene["c2w"], k, (H, W), paths)
    meta = json.loads(path.read_text())
    check_transforms_schema(meta, T)
    assert [fr["cy"] for fr in meta["frames"]] == [4.0, 4.0, 4.5]


# ------------------------------------------------------------------------------------------------------------------
# depth PNG16 and previews
# ------------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("scale", [1000.0, 256.0])
def test_depth_png16_round_trip(tmp_path, scale):
    rng = np.random.default_rng(5)
    depth = rng.uniform(0.01, 60000.0 / scale, (H, W)).astype(np.float32)
    depth[0, 0], depth[0, 1], depth[0, 2], depth[0, 3], depth[0, 4] = np.nan, np.inf, -1.0, 0.0, 1e9
    path = tmp_path / "d.png"
    ex.write_depth_png16(path, depth, scale=scale)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == (H, W)
    assert list(raw[0, :5]) == [0, 0, 0, 0, 65535]
    back = ex.read_depth_png16(path, scale=scale)
    assert back.dtype == np.float32
    valid = np.ones((H, W), bool)
    valid[0, :5] = False
    err = np.max(np.abs(back[valid].astype(np.float64) - depth[valid]))
    assert err <= 0.5 / scale + np.finfo(np.float32).eps * depth[valid].max(), err
    assert np.all(back[0, :4] == 0) and np.isclose(back[0, 4], 65535 / scale)


def test_depth_png16_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        ex.read_depth_png16(tmp_path / "missing.png")
    ex.write_preview_png(tmp_path / "rgb.png", np.ones((H, W)))
    with pytest.raises(ValueError, match="16-bit"):
        ex.read_depth_png16(tmp_path / "rgb.png")
    with pytest.raises(ValueError, match=r"depth must have shape \(H,W\)"):
        ex.write_depth_png16(tmp_path / "d.png", np.ones((1, H, W)))


def test_colorize_and_preview(tmp_path):
    import matplotlib

    turbo = matplotlib.colormaps["turbo"]
    v = np.linspace(0, 1, H * W).reshape(H, W)
    v[0, 0] = np.nan
    rgb = colorize(v, vmin=0.0, vmax=1.0)
    assert rgb.shape == (H, W, 3) and rgb.dtype == np.uint8
    np.testing.assert_array_equal(rgb[0, 0], [0, 0, 0])
    np.testing.assert_array_equal(rgb[-1, -1], np.rint(np.array(turbo(1.0)[:3]) * 255))
    np.testing.assert_array_equal(rgb[0, 1], np.rint(np.array(turbo(v[0, 1])[:3]) * 255))
    # robust default range: one huge outlier must not flatten the rest of the map
    w = np.linspace(0, 1, 1000).reshape(20, 50)
    w[0, 0] = 1e6
    lo, hi = np.percentile(w, [2, 98])
    mid = colorize(w)[10, 25]
    np.testing.assert_array_equal(mid, np.rint(np.array(turbo((w[10, 25] - lo) / (hi - lo))[:3]) * 255))
    ex.write_preview_png(tmp_path / "p.png", v, vmin=0.0, vmax=1.0)
    back = cv2.imread(str(tmp_path / "p.png"), cv2.IMREAD_COLOR)[..., ::-1]
    np.testing.assert_array_equal(back, rgb)
    with pytest.raises(ValueError, match="colormap"):
        colorize(v, cmap="no_such_map")


# ------------------------------------------------------------------------------------------------------------------
# point fusion
# ------------------------------------------------------------------------------------------------------------------


def test_fuse_threshold_percentile_and_nonfinite(scene):
    pts, cols, conf = scene["pts"].copy(), scene["colors"], scene["conf"]
    pts[0, 0, 0] = np.nan
    keep = (conf >= 2.0) & np.all(np.isfinite(pts), -1)
    p, c = ex.fuse_point_cloud(pts, cols, conf, conf_threshold=2.0)
    assert p.dtype == np.float32 and c.dtype == np.uint8
    np.testing.assert_array_equal(p, pts[keep])
    np.testing.assert_array_equal(c, np.rint(cols[keep] * 255).astype(np.uint8))
    p_all, _ = ex.fuse_point_cloud(pts, cols, conf, conf_threshold=1.0)
    assert len(p_all) == T * H * W - 1
    p50, _ = ex.fuse_point_cloud(pts, cols, conf, conf_threshold=1.0, conf_percentile=50)
    thr = np.percentile(conf, 50)
    np.testing.assert_array_equal(p50, pts[(conf >= thr) & np.all(np.isfinite(pts), -1)])
    assert abs(len(p50) - T * H * W / 2) <= 2


def test_fuse_stride(scene):
    p, _ = ex.fuse_point_cloud(scene["pts"], scene["colors"], scene["conf"], conf_threshold=1.0, stride=3)
    np.testing.assert_array_equal(p, scene["pts"][:, ::3, ::3].reshape(-1, 3))
    assert len(p) == T * len(range(0, H, 3)) * len(range(0, W, 3))
    with pytest.raises(ValueError, match="stride"):
        ex.fuse_point_cloud(scene["pts"], scene["colors"], scene["conf"], stride=0)


def test_fuse_voxel_known_answer():
    pts = np.array([[0.1, 0.1, 0.1], [0.3, 0.3, 0.5], [1.5, 0.2, 0.2], [-0.5, 0.0, 0.0], [-0.25, 0.5, 0.5]], np.float32)
    cols = np.array([[10, 20, 30], [20, 30, 40], [1, 2, 3], [100, 100, 100], [200, 0, 50]], np.uint8)
    p, c = ex.fuse_point_cloud(
        pts.reshape(1, 1, 5, 3), cols.reshape(1, 1, 5, 3), np.full((1, 1, 5), 2.0), voxel_size=1.0
    )
    # cells sorted: (-1,0,0) <- points 3,4; (0,0,0) <- points 0,1; (1,0,0) <- point 2
    np.testing.assert_allclose(p, [[-0.375, 0.25, 0.25], [0.2, 0.2, 0.3], [1.5, 0.2, 0.2]], rtol=1e-6)
    np.testing.assert_array_equal(c, [[150, 50, 75], [15, 25, 35], [1, 2, 3]])


def test_fuse_shape_errors(scene):
    with pytest.raises(ValueError, match=r"conf must have shape \(3,8,12\)"):
        ex.fuse_point_cloud(scene["pts"], scene["colors"], scene["conf"][:, :4])
    with pytest.raises(ValueError, match=r"pts3d_world must have shape \(T,H,W,3\)"):
        ex.fuse_point_cloud(scene["pts"][0], scene["colors"], scene["conf"])


# ------------------------------------------------------------------------------------------------------------------
# summary plot
# ------------------------------------------------------------------------------------------------------------------


def test_strip_indices():
    assert list(strip_frame_indices(3)) == [0, 1, 2]
    assert list(strip_frame_indices(11)) == [0, 2, 4, 6, 8, 10]
    assert list(strip_frame_indices(1)) == [0]


@pytest.mark.parametrize("with_rate", [False, True])
def test_summary_png(tmp_path, scene, with_rate):
    n = 8
    c2w = circle_cameras(n)
    rng = np.random.default_rng(2)
    rate = rng.uniform(0.2, 0.9, (n, 16)) if with_rate else np.ones((n, 16))
    depth = np.tile(scene["depth"][:1], (n, 1, 1))
    images = np.tile(scene["images"][:1], (n, 1, 1, 1))
    path = tmp_path / "summary.png"
    plot_summary(path, c2w, images, depth, update_rate=rate, title="synthetic")
    blob = path.read_bytes()
    assert blob[:8] == b"\x89PNG\r\n\x1a\n" and len(blob) > 20_000
    img = cv2.imread(str(path))
    assert img is not None and img.shape[1] >= 1000 and img.shape[0] >= 800
    assert os.listdir(tmp_path) == ["summary.png"]


def test_summary_bad_input(tmp_path, scene):
    with pytest.raises(ValueError, match=r"update_rate must have shape \(T,S\)"):
        plot_summary(tmp_path / "s.png", scene["c2w"], scene["images"], scene["depth"], update_rate=np.ones((2, 4)))
    with pytest.raises(ValueError, match="depth"):
        plot_summary(tmp_path / "s.png", scene["c2w"], scene["images"], scene["depth"][:2])
    assert os.listdir(tmp_path) == []


# ------------------------------------------------------------------------------------------------------------------
# atomic writes
# ------------------------------------------------------------------------------------------------------------------


def _bad_calls(scene, d):
    pts, col = random_cloud(4)
    c2w, k, names = scene["c2w"], scene["K"], ["a", "b", "c"]
    return [
        (lambda: ex.write_ply(d / "x.ply", pts[:, :2], col), r"points must have shape \(P,3\)"),
        (lambda: ex.write_ply(d / "x.ply", pts, col[:3]), r"colors_u8 must have shape \(P,3\)"),
        (lambda: ex.write_glb(d / "x.glb", pts, col, c2w[:, :3], k, (H, W)), r"cam_to_world must have shape \(T,4,4\)"),
        (lambda: ex.write_glb(d / "x.glb", pts, col, c2w, k[:2], (H, W)), r"intrinsics must have shape \(T,3,3\)"),
        (lambda: ex.write_tum(d / "x.txt", c2w[0]), r"cam_to_world must have shape \(T,4,4\)"),
        (lambda: ex.write_colmap_text(d / "colmap", c2w, k, (H, W), names, points=pts), "together"),
        (lambda: ex.write_transforms_json(d / "t.json", c2w, k, (H, W), names[:2]), "image_paths"),
        (lambda: ex.write_depth_png16(d / "x.png", np.ones((H, W)), scale=0), "scale"),
        (lambda: ex.write_preview_png(d / "x.png", np.ones((H, W, 3))), r"values must have shape \(H,W\)"),
        (lambda: plot_summary(d / "s.png", c2w, scene["images"][..., :2], scene["depth"]), "images_uint8"),
    ]


def test_writers_leave_nothing_on_bad_input(tmp_path, scene):
    for call, msg in _bad_calls(scene, tmp_path):
        with pytest.raises(ValueError, match=msg):
            call()
    assert os.listdir(tmp_path) == []


def test_atomic_write_failure_keeps_old_file(tmp_path, monkeypatch):
    target = tmp_path / "out.ply"
    target.write_bytes(b"old")

    def broken_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", broken_replace)
    pts, col = random_cloud(4)
    with pytest.raises(OSError, match="disk full"):
        ex.write_ply(target, pts, col)
    assert os.listdir(tmp_path) == ["out.ply"] and target.read_bytes() == b"old"
    monkeypatch.undo()
    ex.write_ply(target, pts, col)
    assert target.read_bytes().startswith(b"ply\n") and os.listdir(tmp_path) == ["out.ply"]


def _points3d_by_loop(pts, col):
    """points3D.txt as the earlier per-point loop wrote it (the reference for the vectorised writer)."""
    lines = [
        "# 3D point list with one line of data per point:",
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
        f"# Number of points: {len(pts)}, mean track length: 0",
    ]
    for i in range(len(pts)):
        x, y, z = pts[i]
        r, g, b = col[i]
        lines.append(f"{i + 1} {float(x):.9g} {float(y):.9g} {float(z):.9g} {r} {g} {b} 0")
    return ("\n".join(lines) + "\n").encode("ascii")


def test_colmap_points3d_byte_identical_to_the_loop(tmp_path):
    rng = np.random.default_rng(11)
    special = np.array(
        [
            0.0,
            -0.0,
            1.0,
            -1.0,
            1e-4,
            9.99999e-5,
            1e-5,
            0.5,
            123456789.0,
            1234567890.0,
            999999999.5,
            1e9,
            1e8,
            1e16,
            3.4e38,
            -3.4e38,
            2.0**-149,
            1.17549435e-38,
            99999.9999,
            0.1,
            1 / 3,
            np.nan,
            np.inf,
            -np.inf,
        ],
        np.float64,
    )
    with np.errstate(over="ignore"):
        wide = 10.0 ** rng.uniform(-44, 38, 3000) * rng.choice([-1.0, 1.0], 3000)
    vals = np.concatenate([special, rng.normal(0, 20, 6000), rng.normal(0, 1e-3, 3000), wide])
    vals = vals[: (len(vals) // 3) * 3].astype(np.float32)
    pts = vals.reshape(-1, 3)
    col = rng.integers(0, 256, pts.shape).astype(np.uint8)
    col[:4] = [[0, 0, 0], [255, 255, 255], [9, 10, 99], [100, 0, 7]]
    c2w = np.tile(np.eye(4), (2, 1, 1))
    k = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    ex.write_colmap_text(tmp_path / "m", c2w, k, (48, 64), ["a.png", "b.png"], points=pts, colors=col)
    assert (tmp_path / "m" / "points3D.txt").read_bytes() == _points3d_by_loop(pts, col)
    ex.write_colmap_text(tmp_path / "e", c2w, k, (48, 64), ["a.png", "b.png"])  # no points: the header only
    assert (tmp_path / "e" / "points3D.txt").read_bytes() == _points3d_by_loop(pts[:0], col[:0])
