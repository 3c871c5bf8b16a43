"""Known-camera readers against the formats' own tools: COLMAP text read as pycolmap reads it (blank lines between
records, empty POINTS2D lines, comments, CRLF), poses matched to the input frames by file name (COLMAP, nerfstudio;
TUM by order), and a run's own COLMAP export read back by ``ttsa3r query``, every camera rendered."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from helpers import FIXTURES

from ttsa3r_jax.app import exports
from ttsa3r_jax.app import known_cameras as kc
from ttsa3r_jax.errors import UserError
from ttsa3r_jax.geometry import quaternion_to_rotation

N = 6
EXAMPLES = Path(__file__).resolve().parents[1] / "ttsa3r_jax" / "examples"


def _cameras(n=N, seed=0):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    c2w = np.tile(np.eye(4), (n, 1, 1))
    c2w[:, :3, :3] = quaternion_to_rotation(q)
    c2w[:, :3, 3] = rng.normal(size=(n, 3))
    return c2w


def _colmap_model(d: Path, names, variant: str) -> Path:
    c2w = _cameras(len(names))
    k = np.tile(np.array([[50.0, 0, 32], [0, 52.0, 16], [0, 0, 1]]), (len(names), 1, 1))
    exports.write_colmap_text(d, c2w, k, (32, 64), names)
    lines = (d / "images.txt").read_text().split("\n")
    heads = [i for i, ln in enumerate(lines) if ln and not ln.startswith("#")]
    if variant == "blank_between_records":  # COLMAP skips blank lines before an image line
        lines.insert(heads[0] + 2, "")
    elif variant == "blank_after_header":
        lines.insert(heads[0], "")
    elif variant == "comments_between":
        lines.insert(heads[2], "# a comment between records")
    elif variant == "points2d":
        lines[heads[1] + 1] = "10.5 3.25 -1 11 4 -1"
    elif variant == "shuffled_ids":  # ids not in frame order: only names say which frame is which
        ids = list(range(1, len(names) + 1))[::-1]
        for h, i in zip(heads, ids):
            lines[h] = f"{i} " + lines[h].split(" ", 1)[1]
    text = "\n".join(lines)
    if variant == "crlf":
        text = text.replace("\n", "\r\n")
    (d / "images.txt").write_bytes(text.encode())
    return d / "images.txt"


VARIANTS = [
    "plain",
    "blank_between_records",
    "blank_after_header",
    "comments_between",
    "points2d",
    "crlf",
    "shuffled_ids",
]


@pytest.mark.parametrize("variant", VARIANTS)
def test_colmap_text_reads_as_pycolmap_reads_it(tmp_path, variant):
    pycolmap = pytest.importorskip("pycolmap")
    names = [f"img_{i:03d}.jpg" for i in range(N)]
    images = _colmap_model(tmp_path, names, variant)
    ours = kc.read_trajectory(images)
    rec = pycolmap.Reconstruction(str(tmp_path))
    assert len(ours) == len(rec.images) == N  # a blank line between records once gave 1 of 6
    by_name = {im.name: im for im in rec.images.values()}
    assert sorted(ours.names) == sorted(by_name)
    for i, name in enumerate(ours.names):
        w2c = np.eye(4)
        w2c[:3] = by_name[name].cam_from_world().matrix()
        np.testing.assert_allclose(ours.c2w[i], np.linalg.inv(w2c), atol=1e-7, err_msg=name)
        cam = rec.cameras[by_name[name].camera_id]
        fx, fy, cx, cy = cam.params
        np.testing.assert_allclose(ours.intrinsics[i], [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
        assert ours.image_size == (cam.height, cam.width)


def test_colmap_one_line_records_are_refused(tmp_path):
    """pycolmap silently takes every other image of a file without POINTS2D lines; we refuse it."""
    images = _colmap_model(tmp_path, [f"img_{i}.jpg" for i in range(N)], "plain")
    text = "\n".join(ln for ln in images.read_text().split("\n") if ln)
    images.write_text(text + "\n")
    with pytest.raises(UserError, match="POINTS2D line"):
        kc.read_trajectory(images)


def test_poses_matched_by_name(tmp_path):
    names = [f"img_{i:03d}.jpg" for i in range(N)]
    images = _colmap_model(tmp_path, names, "shuffled_ids")
    cams = kc.read_trajectory(images)  # sorted by IMAGE_ID: the reverse of the file's order
    assert cams.names == names[::-1]
    frames = [f"/data/scene/{n}" for n in names]
    got = kc.match_frames(cams, frames, "/data/scene", str(images))
    assert got.names == names
    np.testing.assert_allclose(got.c2w, _cameras(N), atol=1e-7)  # the poses written for each name, frame order
    # a subset of frames (e.g. --frame-interval 2) takes its own poses
    sub = kc.match_frames(cams, frames[::2], "/data/scene", str(images))
    np.testing.assert_allclose(sub.c2w, _cameras(N)[::2], atol=1e-7)
    # a path relative to another folder still matches by its file name; a folder that matches wins
    got = kc.match_frames(cams, [f"/copy/{n}" for n in names], "/copy", str(images))
    assert got.names == names
    # frames the trajectory does not name: refused, naming the first
    with pytest.raises(UserError, match="no pose for the input frame /data/other.jpg"):
        kc.match_frames(cams, [*frames[:3], "/data/other.jpg"], "/data", str(images))
    with pytest.raises(UserError, match="video"):
        kc.match_frames(cams, None, "clip.mp4", str(images))
    # TUM has no names: kept in order
    exports.write_tum(tmp_path / "t.txt", _cameras(N))
    tum = kc.read_trajectory(tmp_path / "t.txt")
    assert kc.match_frames(tum, frames[::-1], "/data", "t.txt") is tum


def test_run_exports_match_by_frame_index(tmp_path):
    """A run's own transforms.json / images.txt names its frames images/frame_XXXXX.png: processed frame XXXXX."""
    names = [f"frame_{i:05d}.png" for i in range(N)]
    exports.write_transforms_json(
        tmp_path / "transforms.json",
        _cameras(N),
        np.tile(np.eye(3), (N, 1, 1)) * [[50], [50], [1]],
        (32, 64),
        [f"images/{n}" for n in names],
    )
    cams = kc.read_trajectory(tmp_path / "transforms.json")
    got = kc.match_frames(cams, [f"/in/photo_{i}.jpg" for i in range(4)], "/in", "transforms.json")
    np.testing.assert_allclose(got.c2w, _cameras(N)[:4], atol=1e-12)
    with pytest.raises(UserError, match="frame_00006"):
        kc.match_frames(cams, [f"/in/photo_{i}.jpg" for i in range(7)], "/in", "transforms.json")


def test_one_intrinsics_check_for_every_source(tmp_path):
    images = _colmap_model(tmp_path, [f"img_{i}.jpg" for i in range(N)], "plain")
    cams = images.with_name("cameras.txt")
    cams.write_text(cams.read_text().replace("PINHOLE 64 32 50", "PINHOLE 64 32 -50"))
    with pytest.raises(UserError, match="focal lengths must be positive"):
        kc.read_trajectory(images)
    with pytest.raises(UserError, match="focal lengths must be positive"):
        kc.parse_intrinsics("-50,50,32,16")
    exports.write_transforms_json(tmp_path / "t.json", _cameras(2), np.tile(np.eye(3), (2, 1, 1)), (32, 64), ["a", "b"])
    text = (tmp_path / "t.json").read_text().replace('"fl_x": 1.0', '"fl_x": -1.0')
    (tmp_path / "t.json").write_text(text)
    with pytest.raises(UserError, match="focal lengths must be positive"):
        kc.read_trajectory(tmp_path / "t.json")


@pytest.mark.slow  # a run and a query of the tiny model (compiles)
def test_run_colmap_export_round_trips_through_query(tmp_path, capsys):
    from ttsa3r_jax.app.cli import main

    out, qdir = tmp_path / "run", tmp_path / "q"
    common = ["--checkpoint", str(FIXTURES / "tiny_dpt.pth"), "--quiet"]
    argv = ["run", str(EXAMPLES), "--out", str(out), "--size", "64", "--no-glb", "--no-previews", *common]
    assert main(argv) == 0, capsys.readouterr().err
    images = out / "colmap" / "images.txt"
    n = len(kc.read_trajectory(images))
    assert main(["query", str(out), "--poses", str(images), "--out", str(qdir), *common]) == 0
    with np.load(qdir / "predictions.npz") as z:
        assert (
            z["depth"].shape[0]
            == n
            == len(list(EXAMPLES.iterdir()))
            - sum(1 for p in EXAMPLES.iterdir() if p.suffix.lower() not in (".jpg", ".jpeg", ".png"))
        )
        np.testing.assert_allclose(z["query_c2w"], kc.read_trajectory(images).c2w, atol=1e-5)
