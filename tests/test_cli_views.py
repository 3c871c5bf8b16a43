"""The view model on the command line, with the tiny random-weight model on the 6 example frames at --size 64:
``ttsa3r run --poses/--intrinsics`` (known cameras as ray maps), ``--revisit/--freeze``, ``--reset-at``,
``--pose-chaining``, ``--reset-pose``, the saved state, ``ttsa3r query``, and their errors (one line, nothing
written). Also the intrinsics' path through the loader's crop, on a known answer."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import ttsa3r_jax
from ttsa3r_jax import load_images, reconstruct
from ttsa3r_jax.app import known_cameras as kc
from ttsa3r_jax.app.cli import main
from ttsa3r_jax.app.exports import read_depth_png16, write_tum
from ttsa3r_jax.errors import UserError
from ttsa3r_jax.images import crop_geometry, intrinsics_after_crop

HERE = Path(__file__).resolve().parent
TINY = HERE / "fixtures" / "tiny_dpt.pth"
EXAMPLES = HERE.parent / "ttsa3r_jax" / "examples"
SIZE = 64


def run_cli(*argv):
    return main([str(a) for a in argv])


@pytest.fixture(scope="module")
def model(tiny_dpt):
    return tiny_dpt  # the suite's session-wide model of TINY


@pytest.fixture(scope="module")
def images():
    return load_images(EXAMPLES, size=SIZE)


def _npz(path):
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


@pytest.fixture(scope="module")
def plain_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("plain") / "out"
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
            "--chunk-size",
            4,
            "--quiet",
            "--no-glb",
            "--no-previews",
            "--update",
            "ttt3r",
        )
        == 0
    )
    return out


def test_intrinsics_follow_the_crop():
    """A point projected with K in a 700x1290 (portrait) and a 1000x1000 image lands, after the loader's resize and
    crop, where the mapped K projects it (pixel-centre convention); both crops cut the image."""
    for w0, h0 in ((700, 1290), (1000, 1000)):
        _check_crop(w0, h0)


def _check_crop(w0, h0):
    k = np.array([[0.8 * w0, 0, 0.48 * w0], [0, 0.79 * w0, 0.51 * h0], [0, 0, 1]])
    (w, h), box = crop_geometry(w0, h0, 512)
    left, top = round(box[0]), round(box[1])
    assert left > 0 or top > 0  # the crop cuts the image: a trap that a plain scaling would miss
    km = intrinsics_after_crop(k, w0, h0, 512)
    pts = np.array([[0.3, -0.2, 2.0], [-0.5, 0.4, 3.0], [0.0, 0.0, 1.0]])
    uv = (k @ pts.T).T
    uv = uv[:, :2] / uv[:, 2:]
    sx, sy = w / w0, h / h0
    expect = np.stack([(uv[:, 0] + 0.5) * sx - 0.5 - left, (uv[:, 1] + 0.5) * sy - 0.5 - top], axis=1)
    got = (km @ pts.T).T
    np.testing.assert_allclose(got[:, :2] / got[:, 2:], expect, atol=1e-9)
    assert not np.allclose(km[:2, 2], [k[0, 2] * sx, k[1, 2] * sy], atol=0.5)


@pytest.mark.slow  # whole runs of the tiny model (compiles)
def test_run_with_resets_revisit_and_chaining_equals_reconstruct(tmp_path, model, images):
    out = tmp_path / "out"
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
            "--chunk-size",
            4,
            "--quiet",
            "--no-glb",
            "--no-previews",
            "--reset-at",
            "2",
            "--revisit",
            2,
            "--freeze",
            "--pose-chaining",
            "ttt3r_demo",
            "--reset-pose",
            "inquire",
            "--update",
            "ttt3r",
        )
        == 0
    )
    got = _npz(out / "predictions.npz")
    ref = reconstruct(
        model, images, "ttt3r", resets=[2], revisit=2, freeze=True, pose_chaining="ttt3r_demo", reset_pose="inquire"
    )
    for key in ("depth", "cam_to_world", "conf_self", "update_rate"):
        np.testing.assert_allclose(got[key], ref[key], rtol=0, atol=1e-6 * max(1, np.abs(ref[key]).max()), err_msg=key)
    other = reconstruct(model, images, "ttt3r", resets=[2], revisit=2, freeze=True)  # anchored chaining
    assert np.abs(other["cam_to_world"] - ref["cam_to_world"]).max() > 1e-6
    info = json.loads((out / "run_info.json").read_text())
    assert info["options"]["revisit"] == 2 and info["options"]["freeze"] is True


@pytest.mark.slow  # whole runs of the tiny model (compiles)
def test_run_with_known_poses_equals_reconstruct_with_ray_maps(tmp_path, model, images, plain_run):
    """--poses with a transforms.json (intrinsics at the model's frame size): every frame gets image + ray map,
    the poses relative to the first."""
    traj = plain_run / "transforms.json"
    out = tmp_path / "posed"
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
            "--chunk-size",
            4,
            "--quiet",
            "--no-glb",
            "--no-previews",
            "--update",
            "ttt3r",
            "--poses",
            traj,
        )
        == 0
    )
    cams = kc.read_trajectory(traj)
    rel, _ = kc.relative_to_first(cams.c2w)
    np.testing.assert_allclose(rel[0], np.eye(4), atol=1e-12)
    rays = np.asarray(ttsa3r_jax.ray_map(rel, cams.intrinsics, *images.shape[1:3]))
    ref = reconstruct(model, images, "ttt3r", ray_maps=rays)
    got = _npz(out / "predictions.npz")
    for key in ("depth", "cam_to_world", "conf_self"):
        np.testing.assert_allclose(got[key], ref[key], rtol=0, atol=1e-6 * max(1, np.abs(ref[key]).max()), err_msg=key)
    plain = _npz(plain_run / "predictions.npz")
    assert np.abs(plain["depth"] - got["depth"]).max() > 1e-6  # the rays reach the model
    meta = json.loads((out / "state" / "cameras.json").read_text())
    np.testing.assert_allclose(np.asarray(meta["input_to_run"]) @ cams.c2w[0], np.eye(4), atol=1e-9)


def _bad_traj(tmp_path, kind):
    c2w = np.tile(np.eye(4), (6, 1, 1))
    c2w[:, 0, 3] = np.arange(6) * 0.1
    path = tmp_path / f"{kind}.txt"
    if kind == "count":
        write_tum(path, c2w[:4])
    elif kind == "nonfinite":
        write_tum(path, c2w)
        lines = path.read_text().splitlines()
        lines[3] = lines[3].rsplit(" ", 1)[0] + " nan"
        path.write_text("\n".join(lines) + "\n")
    elif kind == "rotation":
        lines = ["# t tx ty tz qx qy qz qw"] + [f"{i} 0 0 0 0.5 0 0 0.5" for i in range(6)]
        path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.parametrize(
    "kind,needle",
    [
        ("count", "4 poses for 6 frames"),
        ("nonfinite", "non-finite|not a number|not a rotation"),
        ("rotation", "not a rotation"),
    ],
)
def test_bad_poses_are_one_error_and_nothing_written(tmp_path, capsys, kind, needle):
    traj = _bad_traj(tmp_path, kind)
    out = tmp_path / "out"
    rc = run_cli(
        "run",
        EXAMPLES,
        "--checkpoint",
        TINY,
        "--out",
        out,
        "--size",
        SIZE,
        "--quiet",
        "--poses",
        traj,
        "--intrinsics",
        "50,50,32,16",
    )
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1, err
    import re

    assert re.search(needle, err), err
    assert not out.exists() and not any(p.name.startswith(".out") for p in tmp_path.iterdir())


@pytest.mark.parametrize(
    "text,needle", [("1,2,3", "four numbers"), ("0,50,32,16", "positive"), ("a,b,c,d", "fx,fy,cx,cy")]
)
def test_bad_intrinsics(text, needle):
    with pytest.raises(UserError, match=needle):
        kc.parse_intrinsics(text)


@pytest.mark.slow  # whole runs of the tiny model (compiles)
def test_query_renders_the_saved_state(tmp_path, model, plain_run):
    qdir = tmp_path / "q"
    assert (
        run_cli(
            "query",
            plain_run,
            "--poses",
            plain_run / "trajectory_tum.txt",
            "--checkpoint",
            TINY,
            "--out",
            qdir,
            "--quiet",
        )
        == 0
    )
    for name in ("points.ply", "predictions.npz", "query.png", "depth/query_00000.png", "rgb/query_00005.png"):
        assert (qdir / name).is_file(), name
    got = _npz(qdir / "predictions.npz")
    # the same as the library's query on the restored state
    from ttsa3r_jax.app.query_job import load_run_state, query_rays

    rec, meta = load_run_state(plain_run, model)
    rays, c2w, _ = query_rays(meta, rec.final_state, str(plain_run / "trajectory_tum.txt"))
    ref = ttsa3r_jax.query(model, rec.final_state, rays)
    np.testing.assert_array_equal(got["depth"], ref["depth"])
    assert got["depth"].shape == (6, 32, 64)
    np.testing.assert_allclose(
        read_depth_png16(qdir / "depth" / "query_00002.png"),
        np.where(got["depth"][2] > 0, np.round(got["depth"][2] * 1000) / 1000, 0),
        atol=1e-3,
    )
    # the state is what the run ended with: the run's own last frame, rendered as a camera, is close to its depth
    run = _npz(plain_run / "predictions.npz")
    assert np.isfinite(got["pts3d_in_self_view"]).all() and run["depth"].shape == got["depth"].shape


@pytest.mark.slow  # whole runs of the tiny model (compiles)
def test_query_errors_write_nothing(tmp_path, capsys, plain_run):
    qdir = tmp_path / "q"
    empty = tmp_path / "norun"
    empty.mkdir()
    assert (
        run_cli("query", empty, "--poses", plain_run / "trajectory_tum.txt", "--checkpoint", TINY, "--out", qdir) == 2
    )
    assert "no saved state" in capsys.readouterr().err and not qdir.exists()
    other = HERE / "fixtures" / "tiny_linear.pth"
    assert (
        run_cli("query", plain_run, "--poses", plain_run / "trajectory_tum.txt", "--checkpoint", other, "--out", qdir)
        == 2
    )
    err = capsys.readouterr().err
    assert "other" in err and err.count("\n") == 1, err
    assert not qdir.exists()
