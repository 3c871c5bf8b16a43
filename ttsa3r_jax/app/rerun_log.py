"""``ttsa3r run ... --rerun FILE.rrd``: a Rerun recording of a run output directory.

Every frame is logged at its index on the ``frame`` sequence timeline (entity paths below ``world``, whose axes are
the run's world frame: OpenCV, x right, y down, z forward)::

    world                          ViewCoordinates RDF (static)
    world/trajectory               LineStrips3D: the camera centres up to this frame
    world/points                   Points3D: this frame's points (pts3d_in_self_view moved by cam_to_world,
                                   conf_self >= the run's --conf-threshold, the run's --stride), coloured by the frame
    world/camera                   Transform3D: camera-to-world (rotation + translation)
    world/camera/image             Pinhole: the exports' intrinsics, resolution W x H (RDF camera axes)
    world/camera/image/rgb         Image: the model-resolution input frame (uint8 RGB)
    world/camera/image/depth       DepthImage: depth (float32, model units, meter=1)
    world/camera/image/confidence  Image: conf_self (float32, >= 1)
    metrics/mean_update_rate       Scalars: the frame's mean state-update rate

The file is written to a temporary sibling and renamed into place, so it is either complete or absent. Needs the
optional ``rerun`` extra (``pip install 'ttsa3r-jax[rerun]'``, i.e. rerun-sdk).
"""

from __future__ import annotations

import importlib
import os
import uuid
from pathlib import Path

import numpy as np

from ..errors import UserError
from .viewer.run_output import RunOutput

__all__ = ["write_recording", "log_frame", "rerun_missing", "check_rrd_path", "ENTITIES", "TIMELINE"]

TIMELINE = "frame"
#: the entities logged on every frame
ENTITIES = (
    "world/trajectory",
    "world/points",
    "world/camera",
    "world/camera/image",
    "world/camera/image/rgb",
    "world/camera/image/depth",
    "world/camera/image/confidence",
    "metrics/mean_update_rate",
)


def rerun_missing() -> str | None:
    """None when rerun-sdk can be imported, otherwise the message to show."""
    try:
        importlib.import_module("rerun")
    except ImportError as err:
        return f"--rerun needs rerun-sdk ({err}); install it with: pip install 'ttsa3r-jax[rerun]'"
    return None


def check_rrd_path(path, overwrite: bool = False) -> Path:
    """Resolve ``path`` for a recording; refuse a directory, a missing parent or (without ``overwrite``) an
    existing file, before anything is computed."""
    p = Path(path).expanduser().resolve()
    if p.suffix.lower() != ".rrd":
        raise UserError(f"--rerun expects a file name ending in .rrd, got {path}")
    if p.is_dir():
        raise IsADirectoryError(f"--rerun {path} is a directory")
    if p.exists() and not overwrite:
        raise FileExistsError(f"--rerun {p} exists (pass --overwrite to replace it)")
    return p


def write_recording(
    out_dir,
    rrd_path,
    *,
    application_id: str = "ttsa3r",
    conf_threshold: float | None = None,
    stride: int | None = None,
) -> Path:
    """Log the run output ``out_dir`` to the Rerun file ``rrd_path`` (atomically). ``conf_threshold`` / ``stride``
    default to the run's point-cloud options. Returns the path written."""
    missing = rerun_missing()
    if missing:
        raise ModuleNotFoundError(missing, name="rerun")
    import rerun as rr

    run = RunOutput.open(out_dir)
    thr = run.conf_threshold if conf_threshold is None else float(conf_threshold)
    step = run.stride if stride is None else int(stride)
    rrd_path = Path(rrd_path)
    rrd_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = rrd_path.parent / f".{rrd_path.name}.{uuid.uuid4().hex[:12]}.partial"
    rec = rr.RecordingStream(application_id, recording_id=uuid.uuid4().hex)
    try:
        rec.save(str(tmp))
        _log_run(rec, rr, run, thr, step)
        rec.flush()
        rec.disconnect()
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, rrd_path)
    except BaseException:
        try:
            rec.disconnect()
        finally:
            tmp.unlink(missing_ok=True)
        raise
    return rrd_path


def _log_run(rec, rr, run: RunOutput, thr: float, step: int) -> None:
    a = run.arrays
    rec.log("world", rr.ViewCoordinates.RDF, static=True)
    centres = run.cam_to_world[:, :3, 3].astype(np.float32)
    for i in range(run.num_frames):
        image = run.image(i)
        depth = np.asarray(a["depth"][i] if "depth" in a else a["pts3d_in_self_view"][i, ..., 2], np.float32)
        log_frame(
            rec,
            rr,
            i,
            cam_to_world=run.cam_to_world[i],
            intrinsics=run.intrinsics[i],
            image=image,
            points=run.world_points(i, "pts3d_in_self_view", step),
            conf_self=np.asarray(a["conf_self"][i], np.float32),
            depth=depth,
            update_rate=np.asarray(a["update_rate"][i]) if "update_rate" in a else None,
            centres=centres[: i + 1],
            conf_threshold=thr,
            stride=step,
        )


def log_frame(
    rec,
    rr,
    i: int,
    *,
    cam_to_world,
    intrinsics,
    image,
    points,
    conf_self,
    depth,
    update_rate,
    centres,
    conf_threshold: float,
    stride: int,
) -> None:
    """Log frame ``i`` (the :data:`ENTITIES`) to the recording stream ``rec``: ``points`` (h', w', 3) its world
    points at pixel stride ``stride``, ``image`` (H, W, 3) uint8, ``conf_self``/``depth`` (H, W), ``centres`` the
    camera centres up to this frame. The .rrd recording and the live stream (``ttsa3r live --rerun-*``) both log
    through here, so they hold the same entities."""
    h, w = depth.shape
    c2w = np.asarray(cam_to_world, np.float64)
    rec.set_time(TIMELINE, sequence=int(i))
    pts = np.asarray(points, np.float32).reshape(-1, 3)
    conf_s = np.asarray(conf_self[::stride, ::stride], np.float32).reshape(-1)
    keep = (conf_s >= conf_threshold) & np.all(np.isfinite(pts), axis=1)
    rec.log("world/trajectory", rr.LineStrips3D([np.asarray(centres, np.float32)], colors=[(230, 120, 20)]))
    rec.log("world/points", rr.Points3D(pts[keep], colors=image[::stride, ::stride].reshape(-1, 3)[keep]))
    rec.log("world/camera", rr.Transform3D(translation=c2w[:3, 3], mat3x3=c2w[:3, :3]))
    rec.log(
        "world/camera/image",
        rr.Pinhole(image_from_camera=intrinsics, resolution=[w, h], camera_xyz=rr.ViewCoordinates.RDF),
    )
    rec.log("world/camera/image/rgb", rr.Image(image))
    rec.log("world/camera/image/depth", rr.DepthImage(np.asarray(depth, np.float32), meter=1.0))
    rec.log("world/camera/image/confidence", rr.Image(np.asarray(conf_self, np.float32)))
    if update_rate is not None:
        rec.log("metrics/mean_update_rate", rr.Scalars(float(np.mean(update_rate))))
