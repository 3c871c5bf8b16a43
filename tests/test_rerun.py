"""``ttsa3r run ... --rerun FILE.rrd``: the Rerun recording, read back with rerun's own RRD reader.

One CLI run of 3 example frames at --size 64 (one chunk of 3, the program test_cli compiles too) with --rerun;
every entity must hold one row per frame on the ``frame`` timeline with the values of predictions.npz / images/.
"""

import shutil
from pathlib import Path

import numpy as np
import pytest

from ttsa3r_jax.app import cli, rerun_log
from ttsa3r_jax.app.cli import main
from ttsa3r_jax.app.rerun_log import ENTITIES, TIMELINE, write_recording
from ttsa3r_jax.app.viewer.run_output import RunOutput

rr = pytest.importorskip("rerun", reason="the rerun extra (rerun-sdk) is not installed")

HERE = Path(__file__).resolve().parent
TINY = HERE / "fixtures" / "tiny_dpt.pth"
EXAMPLES = HERE.parent / "ttsa3r_jax" / "examples"
T = 3


def read_rrd(path) -> dict:
    """{entity path without the leading '/': {frame: {column: value}}} from rerun's own reader; static rows under
    frame None."""
    try:
        from rerun.chunk import RrdReader
    except ImportError:  # older SDKs (<= 0.2x): the dataframe API
        pytest.skip(f"rerun {rr.__version__} has no rerun.chunk.RrdReader")
    out: dict = {}
    for chunk in RrdReader(path).stream().to_chunks():
        batch = chunk.to_record_batch()
        cols = {n: batch.column(n).to_pylist() for n in batch.schema.names if ":" in n}
        frames = batch.column(TIMELINE).to_pylist() if TIMELINE in batch.schema.names else [None] * batch.num_rows
        entity = out.setdefault(chunk.entity_path.lstrip("/"), {})
        for row, frame in enumerate(frames):
            assert frame not in entity, f"{chunk.entity_path} logged twice at frame {frame}"
            entity[frame] = {n: v[row] for n, v in cols.items()}
    return out


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    base = tmp_path_factory.mktemp("rerun")
    out, rrd = base / "out", base / "rec" / "run.rrd"
    rrd.parent.mkdir()
    rc = main(
        [
            str(a)
            for a in (
                "run",
                EXAMPLES,
                "--checkpoint",
                TINY,
                "--out",
                out,
                "--size",
                64,
                "--chunk-size",
                3,
                "--max-frames",
                T,
                "--no-glb",
                "--no-previews",
                "--quiet",
                "--conf-threshold",
                1.8,
                "--rerun",
                rrd,
            )
        ]
    )
    assert rc == 0
    assert sorted(p.name for p in rrd.parent.iterdir()) == ["run.rrd"]  # no temporary left behind
    return out, rrd


@pytest.fixture(scope="module")
def recording(run):
    return read_rrd(run[1])


@pytest.fixture(scope="module")
def pred(run):
    with np.load(run[0] / "predictions.npz") as z:
        return {k: z[k] for k in z.files}


def test_every_entity_on_every_frame(recording):
    for entity in ENTITIES:
        assert entity in recording, (entity, sorted(recording))
        assert sorted(recording[entity]) == list(range(T)), entity
    assert "ViewCoordinates:xyz" in recording["world"][None]  # static world axes (RDF)


def test_camera_pose_and_pinhole(recording, pred, run):
    k = RunOutput.open(run[0]).intrinsics
    h, w = pred["depth"].shape[1:]
    for i in range(T):
        c2w = pred["cam_to_world"][i]
        tf = recording["world/camera"][i]
        np.testing.assert_allclose(np.reshape(tf["Transform3D:translation"], 3), c2w[:3, 3], rtol=0, atol=1e-6)
        # rerun stores 3x3 matrices column-major
        np.testing.assert_allclose(np.reshape(tf["Transform3D:mat3x3"], (3, 3)).T, c2w[:3, :3], rtol=0, atol=1e-6)
        pin = recording["world/camera/image"][i]
        np.testing.assert_allclose(np.reshape(pin["Pinhole:image_from_camera"], (3, 3)).T, k[i], rtol=1e-6)
        assert np.reshape(pin["Pinhole:resolution"], 2).tolist() == [w, h]


def test_images_depth_confidence(recording, pred, run):
    out = RunOutput.open(run[0])
    h, w = pred["depth"].shape[1:]
    for i in range(T):
        rgb = recording["world/camera/image/rgb"][i]
        fmt = rgb["Image:format"][0]
        assert (fmt["width"], fmt["height"]) == (w, h)
        np.testing.assert_array_equal(np.asarray(rgb["Image:buffer"][0], np.uint8).reshape(h, w, 3), out.image(i))
        depth = recording["world/camera/image/depth"][i]
        got = np.frombuffer(bytes(depth["DepthImage:buffer"][0]), np.float32).reshape(h, w)
        np.testing.assert_array_equal(got, pred["depth"][i])
        assert depth["DepthImage:meter"] == [1.0]
        conf = recording["world/camera/image/confidence"][i]
        got = np.frombuffer(bytes(conf["Image:buffer"][0]), np.float32).reshape(h, w)
        np.testing.assert_array_equal(got, pred["conf_self"][i])
        rate = recording["metrics/mean_update_rate"][i]["Scalars:scalars"]
        np.testing.assert_allclose(rate, [np.mean(pred["update_rate"][i])], rtol=1e-6)


def test_points_per_frame(recording, pred, run):
    out = RunOutput.open(run[0])
    thr, stride = out.conf_threshold, out.stride
    assert (thr, stride) == (1.8, 2)  # the run's --conf-threshold and default --stride
    kept = 0
    for i in range(T):
        c2w = pred["cam_to_world"][i].astype(np.float64)
        p = pred["pts3d_in_self_view"][i, ::stride, ::stride].astype(np.float64) @ c2w[:3, :3].T + c2w[:3, 3]
        keep = pred["conf_self"][i, ::stride, ::stride] >= thr
        row = recording["world/points"][i]
        got = np.asarray(row["Points3D:positions"], np.float32)
        assert 0 < len(got) <= keep.size
        kept += len(got)
        np.testing.assert_allclose(got, p[keep].astype(np.float32), rtol=0, atol=1e-6)
        rgb = out.image(i)[::stride, ::stride][keep].astype(np.uint32)
        packed = (rgb[:, 0] << 24) | (rgb[:, 1] << 16) | (rgb[:, 2] << 8) | 255  # rerun's 0xRRGGBBAA
        np.testing.assert_array_equal(np.asarray(row["Points3D:colors"], np.uint32), packed)
        strip = np.asarray(recording["world/trajectory"][i]["LineStrips3D:strips"][0], np.float32)
        np.testing.assert_allclose(strip, pred["cam_to_world"][: i + 1, :3, 3], atol=1e-6)
    assert kept < T * keep.size  # the threshold removed points


def test_refused_before_running(run, tmp_path, capsys):
    out = tmp_path / "out"
    args = ("run", EXAMPLES, "--checkpoint", TINY, "--out", out, "--size", 64, "--quiet")
    assert main([str(a) for a in args + ("--rerun", run[1])]) == 2  # exists, no --overwrite
    assert "exists" in capsys.readouterr().err
    assert main([str(a) for a in args + ("--rerun", tmp_path / "x.txt")]) == 2
    assert ".rrd" in capsys.readouterr().err
    assert not out.exists()


def test_missing_extra_is_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(rerun_log, "rerun_missing", lambda: "--rerun needs rerun-sdk (test)")
    out = tmp_path / "out"
    assert (
        main(
            [
                str(a)
                for a in (
                    "run",
                    EXAMPLES,
                    "--checkpoint",
                    TINY,
                    "--out",
                    out,
                    "--size",
                    64,
                    "--quiet",
                    "--rerun",
                    tmp_path / "a.rrd",
                )
            ]
        )
        == 2
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["ttsa3r: error: --rerun needs rerun-sdk (test)"]
    assert not out.exists() and not (tmp_path / "a.rrd").exists()


def test_recording_inside_the_output_goes_into_the_staged_copy(run, tmp_path):
    """--rerun OUT/rec.rrd: written into the temporary output before it is renamed into place."""
    import argparse

    staged = tmp_path / ".out.partial"
    shutil.copytree(run[0], staged)
    out = tmp_path / "out"
    args = argparse.Namespace(view=False, rerun=str(out / "sub" / "rec.rrd"), overwrite=False, out=str(out))
    finalize, view = cli._viewer_hooks(args, log=lambda msg: None)
    assert view is None
    finalize(staged)
    assert (staged / "sub" / "rec.rrd").is_file() and not out.exists()
    assert sorted(read_rrd(staged / "sub" / "rec.rrd")["world/camera"]) == list(range(T))


def test_failed_recording_leaves_nothing(run, tmp_path, monkeypatch):
    def broken(rec, rr_, run_, thr, step):
        rec.log("world", rr_.ViewCoordinates.RDF, static=True)
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(rerun_log, "_log_run", broken)
    with pytest.raises(RuntimeError, match="disk on fire"):
        write_recording(run[0], tmp_path / "r.rrd")
    assert list(tmp_path.iterdir()) == []
