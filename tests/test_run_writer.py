"""The one run writer (``app/run_writer.RunWriter``) behind ``ttsa3r run``, ``batch`` and ``run --global-align``.

With the tiny checkpoint on 4 example photos at size 128 (``--save-cameras --layout official``): a batch of that
input, handed to the writer in chunks of 2 frames, writes the files of its run in one chunk (the same names, npz
members, frames; values up to the float32 roundings of the batch's program); and the
files of a run and of a global alignment equal the ones rebuilt here from their own ``predictions.npz`` and the input
frames with the exporters directly (depth PNGs, previews, camera files, the official folders, TUM, COLMAP,
transforms.json, PLY, GLB, summary.png). Digests as in ``tests/run_folders.py``.
"""

from __future__ import annotations

import json
import shutil
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest
from run_folders import ROOT, TINY, folder_digest, run_info_view

from ttsa3r_jax.app import exports
from ttsa3r_jax.app.cli import main
from ttsa3r_jax.app.run_writer import DEPTH_PNG_SCALE, export_intrinsics, masked_depth, thumbnail
from ttsa3r_jax.app.summary_plot import plot_summary
from ttsa3r_jax.app.video import FrameSource

pytestmark = pytest.mark.slow  # three tiny-model runs at 128x64 and a 300-iteration global alignment

SIZE = 128
FLAGS = ["--checkpoint", str(TINY), "--size", str(SIZE), "--quiet", "--save-cameras", "--layout", "official"]
# the batch's sharded program and the stream's round float32 differently: 2.4e-7 measured on poses; the tiny
# model's Weiszfeld focal (~2e-4 px, ill-conditioned) moves by 9e-6 of itself
BAR = 1e-5
FOCAL_BAR = 1e-4
FOCAL_KEYS = ("focal", "intrinsics")


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    base = tmp_path_factory.mktemp("writer")
    photos = sorted((ROOT / "ttsa3r_jax" / "examples").glob("frame_*.jpg"))
    (base / "four").mkdir()
    for p in photos[:4]:
        shutil.copy(p, base / "four" / p.name)
    assert main(["run", str(base / "four"), "--out", str(base / "run"), "--no-state", *FLAGS]) == 0
    # a batch of one input in chunks of 2: the writer gets the batch's predictions in two pieces, the run's in one
    (base / "manifest.txt").write_text("four\n")
    assert main(["batch", str(base / "manifest.txt"), "--out", str(base / "batch"), "--chunk-size", "2", *FLAGS]) == 0
    assert main(["run", str(base / "four"), "--out", str(base / "ga"), "--global-align", *FLAGS]) == 0
    return base


def _npz_members(path: Path) -> dict:
    with zipfile.ZipFile(path) as zf:
        names = [m.filename for m in zf.infolist()]
    with np.load(path) as z:
        return {n[:-4]: z[n[:-4]] for n in names}


def test_batch_of_an_input_equals_its_run(folders):
    """The same files; the frames' PNGs byte for byte; npz members in the same order, dtype and shape, their values
    equal up to the float32 roundings of the batch's sharded program (each batch file's bytes are checked against
    its own predictions by test_files_equal_a_rebuild_from_predictions); run_info the same but for the chunk
    size and the timing."""
    run, batch = folders / "run", folders / "batch" / "four"
    a, b = folder_digest(run), folder_digest(batch)
    assert sorted(a) == sorted(b)
    for name in a:
        if name.startswith(("images/", "color/")):
            assert a[name] == b[name], name
        elif name.endswith(".npz"):
            ma, mb = _npz_members(run / name), _npz_members(batch / name)
            assert list(ma) == list(mb), name  # same members in the same order
            for key in ma:
                assert ma[key].dtype == mb[key].dtype and ma[key].shape == mb[key].shape, (name, key)
                if ma[key].dtype.kind in "biu":
                    np.testing.assert_array_equal(mb[key], ma[key], err_msg=f"{name}:{key}")
                else:
                    r = ma[key].astype(np.float64)
                    rel = FOCAL_BAR if key in FOCAL_KEYS else BAR
                    assert np.max(np.abs(mb[key] - r), initial=0) <= rel * max(1.0, np.max(np.abs(r))), (name, key)
    ia, ib = run_info_view(run / "run_info.json"), run_info_view(batch / "run_info.json")
    assert (ia["options"].pop("chunk_size"), ib["options"].pop("chunk_size")) == (16, 2)
    assert ia == ib
    timing = json.loads((batch / "run_info.json").read_text())["timing"]
    assert timing["note"].startswith("ttsa3r batch") and timing["model_seconds"] > 0


def test_global_align_folder_has_the_run_layout(folders):
    run, ga = set(folder_digest(folders / "run")), set(folder_digest(folders / "ga"))
    assert ga == run | {"global_alignment.npz", "ga_loss.png"}
    pr, pg = _npz_members(folders / "run" / "predictions.npz"), _npz_members(folders / "ga" / "predictions.npz")
    assert list(pg)[-3:] == list(pr)[-3:] == ["source_index", "timestamp", "focal_replaced"]
    for key in ("source_index", "timestamp"):
        np.testing.assert_array_equal(pg[key], pr[key])
    ir, ig = (json.loads((folders / d / "run_info.json").read_text()) for d in ("run", "ga"))
    assert ig["source_frames"] == ir["source_frames"] and ig["frame_size_hw"] == ir["frame_size_hw"]
    assert "global_align" in ig and ig["pointcloud"]["source"].startswith("global-alignment")


def _rebuild(folder: Path, input_dir: Path, title: str, cloud: str, out: Path) -> None:
    """The exports of a run folder from its predictions.npz and the input frames, with the exporters directly."""
    p = _npz_members(folder / "predictions.npz")
    frames = list(FrameSource(str(input_dir), size=SIZE).chunks(64))
    assert len(frames) == 1
    f = frames[0]
    n, h, w = p["depth"].shape
    c2w = p["cam_to_world"].astype(np.float64)
    k, replaced = export_intrinsics(p["focal"], p["intrinsics"], h, w)
    np.testing.assert_array_equal(replaced, p["focal_replaced"])
    np.testing.assert_array_equal(f.indices, p["source_index"])
    conf = p.get("conf", p["conf_self"])
    for name in ("depth", "images", "depth_preview", "conf_preview", "cameras"):
        (out / name).mkdir(parents=True)
    for i in range(n):
        stem = f"frame_{i:05d}"
        exports.write_depth_png16(out / "depth" / f"{stem}.png", p["depth"][i], scale=DEPTH_PNG_SCALE)
        ok, png = cv2.imencode(".png", np.ascontiguousarray(f.rgb[i][..., ::-1]))
        (out / "images" / f"{stem}.png").write_bytes(png.tobytes())
        exports.write_preview_png(out / "depth_preview" / f"{stem}.png", masked_depth(p["depth"][i]))
        exports.write_preview_png(out / "conf_preview" / f"{stem}.png", conf[i], cmap="viridis")
        np.savez(
            out / "cameras" / f"{stem}.npz",
            cam_to_world=c2w[i],
            intrinsics=k[i],
            focal=p["focal"][i],
            source_index=f.indices[i],
        )
    exports.write_official_frames(out, 0, f.images, p["depth"], p["conf_self"], p["cam_to_world"], p["intrinsics"])
    if cloud == "posed":
        world = (
            np.einsum("tij,thwj->thwi", c2w[:, :3, :3], p["pts3d_in_self_view"]) + c2w[:, None, None, :3, 3]
        ).astype(np.float32)
        pts, col = exports.fuse_point_cloud(world, f.rgb, p["conf_self"], conf_threshold=1.5, stride=2)
    else:
        pts, col = exports.fuse_point_cloud(p["pts3d_in_other_view"], f.rgb, conf, conf_threshold=1.5, stride=2)
    names = [f"frame_{i:05d}.png" for i in range(n)]
    exports.write_tum(out / "trajectory_tum.txt", c2w, timestamps=p["timestamp"])
    exports.write_colmap_text(out / "colmap", c2w, k, (h, w), names, points=pts, colors=col)
    exports.write_transforms_json(out / "transforms.json", c2w, k, (h, w), [f"images/{m}" for m in names])
    exports.write_ply(out / "pointcloud.ply", pts, col)
    exports.write_glb(out / "scene.glb", pts, col, c2w, k, (h, w))
    rate = p.get("update_rate")
    plot_summary(
        out / "summary.png",
        c2w,
        np.stack([thumbnail(x) for x in f.rgb]),
        np.stack([thumbnail(masked_depth(d).astype(np.float32)) for d in p["depth"]]),
        update_rate=rate,
        title=title,
    )


@pytest.mark.parametrize("kind", ["run", "batch/four", "ga"])
def test_files_equal_a_rebuild_from_predictions(folders, tmp_path, kind):
    title = "four: global alignment, 4 frames" if kind == "ga" else "four: ttsa3r, 4 frames"
    _rebuild(folders / kind, folders / "four", title, "world" if kind == "ga" else "posed", tmp_path / "re")
    got, want = folder_digest(folders / kind), folder_digest(tmp_path / "re")
    assert set(want) <= set(got)
    assert [k for k in want if got[k] != want[k]] == []
    left = set(got) - set(want)
    expected = {"predictions.npz", "run_info.json"}
    if kind == "ga":
        expected |= {"global_alignment.npz", "ga_loss.png"}
    assert left == expected
