"""`ttsa3r run --layout official`: the CUT3R demo.py output folders, read back by a reader written from the demo's
conventions (depth/ conf/ %06d.npy, color/ %06d.png, camera/ %06d.npz with `pose` and `intrinsics`)."""

import os
from pathlib import Path

import numpy as np
import PIL.Image
import pytest

from ttsa3r_jax.app import exports

FIXTURES = Path(__file__).parent / "fixtures"


def read_demo_output(outdir):
    """What a downstream script of the official demo does with its --output_dir: every frame id found in camera/,
    its depth and confidence maps, colour image and camera (pose = camera-to-world, intrinsics = pinhole K)."""
    ids = sorted(name[:-4] for name in os.listdir(os.path.join(outdir, "camera")) if name.endswith(".npz"))
    frames = []
    for fid in ids:
        cam = np.load(os.path.join(outdir, "camera", f"{fid}.npz"))
        frames.append(
            {
                "id": fid,
                "depth": np.load(os.path.join(outdir, "depth", f"{fid}.npy")),
                "conf": np.load(os.path.join(outdir, "conf", f"{fid}.npy")),
                "color": np.asarray(PIL.Image.open(os.path.join(outdir, "color", f"{fid}.png"))),
                "pose": cam["pose"],
                "intrinsics": cam["intrinsics"],
                "keys": sorted(cam.files),
            }
        )
    return frames


def _check_frames(frames, n, h, w):
    assert [f["id"] for f in frames] == [f"{i:06d}" for i in range(n)]
    for f in frames:
        assert f["keys"] == ["intrinsics", "pose"]
        assert f["depth"].dtype == np.float32 and f["depth"].shape == (h, w)
        assert f["conf"].dtype == np.float32 and f["conf"].shape == (h, w)
        assert f["color"].dtype == np.uint8 and f["color"].shape == (h, w, 3)
        assert f["pose"].dtype == np.float32 and f["pose"].shape == (4, 4)
        assert f["intrinsics"].dtype == np.float32 and f["intrinsics"].shape == (3, 3)
        k = f["intrinsics"]
        assert k[0, 0] == k[1, 1] and (k[0, 2], k[1, 2]) == (w // 2, h // 2) and k[2].tolist() == [0, 0, 1]


def test_writer_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    t, h, w = 3, 8, 12
    u8 = rng.integers(0, 256, (t, h, w, 3), dtype=np.uint8)
    images = (u8.astype(np.float32) / np.float32(255) - np.float32(0.5)) / np.float32(0.5)
    depth = rng.uniform(0.5, 4.0, (t, h, w)).astype(np.float32)
    conf = rng.uniform(1.0, 9.0, (t, h, w)).astype(np.float32)
    c2w = np.tile(np.eye(4), (t, 1, 1))
    c2w[:, :3, 3] = rng.normal(size=(t, 3))
    k = np.tile(np.array([[20.0, 0, w // 2], [0, 20.0, h // 2], [0, 0, 1]]), (t, 1, 1))
    assert exports.write_official_frames(tmp_path, 0, images[:2], depth[:2], conf[:2], c2w[:2], k[:2]) == 2
    assert exports.write_official_frames(tmp_path, 2, images[2:], depth[2:], conf[2:], c2w[2:], k[2:]) == 1
    frames = read_demo_output(tmp_path)
    _check_frames(frames, t, h, w)
    for i, f in enumerate(frames):
        assert np.array_equal(f["depth"], depth[i]) and np.array_equal(f["conf"], conf[i])
        assert np.array_equal(f["pose"], c2w[i].astype(np.float32)) and np.array_equal(f["intrinsics"], k[i])
        # the demo truncates 0.5 * (img + 1) * 255 in float32: never above the original byte, at most one below
        diff = u8[i].astype(int) - f["color"].astype(int)
        assert diff.min() >= 0 and diff.max() <= 1
        assert np.array_equal(f["color"], exports.official_colors(images[i]))
    assert (u8.astype(int) - exports.official_colors(images).astype(int)).max() == 1  # truncation is visible
    assert not [p for p in tmp_path.rglob("*") if p.name.endswith(".tmp")]


def test_writer_checks_before_writing(tmp_path):
    z = np.zeros((2, 4, 4), np.float32)
    with pytest.raises(ValueError, match="depth must have shape"):
        exports.write_official_frames(
            tmp_path, 0, np.zeros((2, 4, 4, 3)), z[:1], z, np.tile(np.eye(4), (2, 1, 1)), np.tile(np.eye(3), (2, 1, 1))
        )
    with pytest.raises(ValueError, match="intrinsics must have 2 entries"):
        exports.write_official_frames(
            tmp_path, 0, np.zeros((2, 4, 4, 3)), z, z, np.tile(np.eye(4), (2, 1, 1)), np.tile(np.eye(3), (1, 1, 1))
        )
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_run_writes_the_official_layout(tmp_path):
    """run_job with layout="official" and the tiny checkpoint: the folders load with the reader, and they hold
    the run's own predictions (predictions.npz) at the demo's dtypes."""
    from ttsa3r_jax.app.run_job import RunOptions, run_job

    rng = np.random.default_rng(1)
    frames = tmp_path / "frames"
    frames.mkdir()
    for i in range(5):
        PIL.Image.fromarray(rng.integers(0, 255, (32, 64, 3), dtype=np.uint8)).save(frames / f"{i:03d}.png")
    opts = dict(size=64, chunk_size=2, glb=False, previews=False, progress=False)
    ckpt = str(FIXTURES / "tiny_dpt.pth")
    run_job(str(frames), ckpt, tmp_path / "run", RunOptions(layout="official", **opts), log=lambda m: None)
    got = read_demo_output(tmp_path / "run")
    _check_frames(got, 5, 32, 64)
    with np.load(tmp_path / "run" / "predictions.npz") as p:
        for i, f in enumerate(got):
            assert np.array_equal(f["depth"], p["depth"][i].astype(np.float32))
            assert np.array_equal(f["conf"], p["conf_self"][i].astype(np.float32))
            assert np.array_equal(f["pose"], p["cam_to_world"][i].astype(np.float32))
            assert np.array_equal(f["intrinsics"], p["intrinsics"][i].astype(np.float32))
    # the default layout writes none of it
    run_job(str(frames), ckpt, tmp_path / "plain", RunOptions(**opts), log=lambda m: None)
    assert not (tmp_path / "plain" / "camera").exists() and not list((tmp_path / "plain" / "depth").glob("*.npy"))
    with pytest.raises(ValueError, match="--layout must be"):
        RunOptions(layout="dust3r").validate()


def test_cli_layout_flag():
    from ttsa3r_jax.app import cli
    from ttsa3r_jax.app.options import run_options

    parser = cli.build_parser()
    args = parser.parse_args(["run", "in", "--checkpoint", "c.pth", "--out", "o", "--layout", "official"])
    assert run_options(args).layout == "official"
    args = parser.parse_args(["run", "in", "--checkpoint", "c.pth", "--out", "o"])
    assert run_options(args).layout == "default"
