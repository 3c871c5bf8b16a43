"""The one writer of a run's output folder: ``ttsa3r run``, ``batch``, ``run --global-align`` and ``demo`` feed it.

:class:`RunWriter` takes the predictions of a run chunk by chunk (:meth:`RunWriter.add_chunk`, with the frames they
came from) and writes each chunk's per-frame files at once; :meth:`RunWriter.finish` writes the whole-sequence files
and renames the folder into place. Memory stays bounded:

* per-frame prediction arrays are appended to raw files on disk and assembled into ``predictions.npz`` at the end
  (streamed, never loaded as a whole);
* the fused point cloud keeps a uniform random sample of at most ``max_points`` points (exact reservoir sampling);
* the per-frame poses, intrinsics, timestamps and the summary plot's small thumbnails (long side <= 192 px) go to
  raw files too (read back as memory maps at the end), so a stream of any length keeps only its frame names and
  statistics in memory.

Everything is written into a hidden temporary sibling of the output directory, which is renamed to the output
directory only once complete (and removed on any error), so the output is never half-written.

Poses are the model's camera-to-world matrices (OpenCV axes), unchanged: the world is the first frame's camera
frame as the model defines it, so poses stay consistent with ``pts3d_in_other_view``. TUM timestamps are seconds
(video with a known fps) or source frame indices (images).

Output layout (``DIR/``)::

    predictions.npz       every per-frame prediction (official key names) plus cam_to_world (OpenCV, first frame =
                          world), intrinsics, depth, focal, source_index, timestamp, focal_replaced
    depth/frame_XXXXX.png 16-bit depth, value = round(depth * depth_png_scale), 0 = invalid (<= 0 or too far)
    depth_preview/, conf_preview/  colour-mapped 8-bit previews (per-frame 2-98 percentile range)
    images/frame_XXXXX.png the model-resolution input frames (referenced by transforms.json and COLMAP)
    cameras/frame_XXXXX.npz (with save_cameras) cam_to_world, intrinsics, focal of that frame
    depth/%06d.npy, conf/%06d.npy, color/%06d.png, camera/%06d.npz (with layout="official") the CUT3R demo.py layout
    state/                (when the caller saves one) the final recurrent state, for ttsa3r query
    pointcloud.ply, scene.glb, trajectory_tum.txt, transforms.json, colmap/{cameras,images,points3D}.txt,
    summary.png, run_info.json
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..errors import UserError
from ..geometry import fov_focal
from ..model.config import config_to_string
from ..provenance import checkpoint_sha256, device_info, software_versions
from . import (
    exports,
    scale,
    summary_plot,
)
from .options import RunOptions, recorded_options
from .run_buffers import NpzStream, PointSample, PointsKept

__all__ = [
    "RunWriter",
    "RunResult",
    "FrameStats",
    "DEPTH_PNG_SCALE",
    "RUN_INFO_NAME",
    "STATE_DIR",
    "check_output_dir",
    "is_run_output",
    "write_staged",
    "export_intrinsics",
    "run_provenance",
    "frame_name",
]

#: depth PNGs store round(depth * DEPTH_PNG_SCALE): thousandths of the model's depth unit (max 65.535 units)
DEPTH_PNG_SCALE = 1000.0
RUN_INFO_NAME = "run_info.json"
STATE_DIR = "state"
_GENERATOR = "ttsa3r_jax run"
_THUMB_SIDE = 192
_DEPTH_NOTE = (
    "depth/*.png store round(depth * depth_png_scale) as uint16; 0 = invalid (depth <= 0 or not finite); "
    "depth is in the model's (scale-free) units"
)
_FOCAL_NOTE = (
    "exports use a 60-degree focal for frames whose estimated focal is unusable; predictions.npz keeps the "
    "model's focal/intrinsics and marks those frames in focal_replaced"
)
#: the two sources of the fused point cloud (RunWriter's ``cloud``)
CLOUDS = {
    # self-view points moved to the world by the chained pose, filtered by conf_self (the official demo's use_pose
    # path; consistent across resets), reservoir-sampled as chunks stream in
    "posed": "cam_to_world @ pts3d_in_self_view, conf_self >= conf_threshold",
    # the predicted world points filtered by conf (global alignment: cleaned confidences, 0 = removed), all kept and
    # subsampled once at the end
    "world": "global-alignment world points, cleaned conf >= conf_threshold",
}


@dataclasses.dataclass
class FrameStats:
    """A few numbers per frame, for the demo's printout."""

    frame: int
    source_index: int
    depth_min: float
    depth_max: float
    mean_conf: float
    position: tuple[float, float, float]
    mean_update_rate: float


@dataclasses.dataclass
class RunResult:
    out_dir: Path
    num_frames: int
    frame_size: tuple[int, int]
    num_points: int
    seconds: float
    fps: float
    frames: list[FrameStats]
    focal_replaced: list[int]


# ---------------------------------------------------------------------------------------------------------------------
# output directory handling
# ---------------------------------------------------------------------------------------------------------------------


def is_run_output(path) -> bool:
    """True when ``path/run_info.json`` was written by a previous ``ttsa3r run`` (our marker)."""
    info = Path(path) / RUN_INFO_NAME
    try:
        return json.loads(info.read_text()).get("generator") == _GENERATOR
    except (OSError, ValueError, AttributeError):
        return False


def check_output_dir(out, overwrite: bool, protected=()) -> Path:
    """Resolve ``out``; refuse a file, a non-empty directory without ``overwrite``, or a directory that contains
    one of ``protected`` (the input, the checkpoint) or is the home / root directory."""
    out = Path(out).expanduser().resolve()
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"output {out} exists and is not a directory")
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise FileExistsError(f"output directory {out} is not empty (pass --overwrite to replace it)")
        danger = [Path(p).expanduser().resolve() for p in protected if p is not None]
        if (
            out == Path(out.anchor)
            or out == Path.home().resolve()
            or out == Path.cwd().resolve()
            or any(p == out or out in p.parents for p in danger)
        ):
            raise UserError(
                f"refusing to overwrite {out}: it is the home, root or current directory, "
                "or it contains the input or the checkpoint"
            )
    return out


class _Staging:
    """A hidden temporary sibling of ``out``; :meth:`commit` swaps it in, :meth:`discard` removes it."""

    def __init__(self, out: Path):
        out.parent.mkdir(parents=True, exist_ok=True)
        self.out = out
        self.path = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
        umask = os.umask(0o22)
        os.umask(umask)
        os.chmod(self.path, 0o777 & ~umask)  # mkdtemp makes it private; the output should get normal permissions

    def commit(self) -> None:
        old = None
        if self.out.exists():
            old = self.out.parent / f".{self.out.name}.old-{os.getpid()}-{time.monotonic_ns()}"
            os.replace(self.out, old)
        os.replace(self.path, self.out)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)

    def discard(self) -> None:
        shutil.rmtree(self.path, ignore_errors=True)


def write_staged(out: Path, write: Callable[[Path], object], finalize=None):
    """``write(tmp)`` into a staging folder beside ``out``, then ``finalize(tmp)``, then one rename into place;
    on any failure the staging folder is removed (nothing half-written). Returns what ``write`` returned."""
    staging = _Staging(out)
    try:
        result = write(staging.path)
        if finalize is not None:
            finalize(staging.path)
        staging.commit()
    except BaseException:
        staging.discard()
        raise
    return result


# ---------------------------------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------------------------------


def export_intrinsics(focal: np.ndarray, intrinsics: np.ndarray, h: int, w: int):
    """Intrinsics for the exports; frames whose estimated focal is non-finite or outside [0.01, 100] x the
    60-degree focal (e.g. untrained weights) get the 60-degree focal. Returns ``(K (n,3,3), replaced (n,))``."""
    base = fov_focal(h, w)  # the 60-degree focal
    f = np.asarray(focal, np.float64)
    bad = ~np.isfinite(f) | (f < 0.01 * base) | (f > 100.0 * base)
    k = np.array(intrinsics, np.float64)
    k[bad, 0, 0] = k[bad, 1, 1] = base
    k[bad, 0, 2], k[bad, 1, 2] = w // 2, h // 2
    return k, bad


def thumbnail(a: np.ndarray) -> np.ndarray:
    """Every k-th pixel of ``a`` so that its long side is at most 192 (the summary plot's tiles)."""
    step = max(1, math.ceil(max(a.shape[:2]) / _THUMB_SIDE))
    return np.ascontiguousarray(a[::step, ::step])


def masked_depth(depth: np.ndarray) -> np.ndarray:
    """Depth as float64 with NaN where it is not finite or not positive (invalid)."""
    d = np.asarray(depth, np.float64)
    return np.where(np.isfinite(d) & (d > 0), d, np.nan)


def frame_name(i: int) -> str:
    return f"frame_{i:05d}"


def _write_png_rgb(path: Path, rgb: np.ndarray) -> None:
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:
        raise RuntimeError(f"OpenCV could not encode {path}")
    exports.atomic_write_bytes(path, buf.tobytes())


def _model_config_string(model) -> str:
    try:
        return config_to_string(model.cfg)
    except Exception:  # informational only
        return repr(model.cfg)


def run_provenance(source, model, checkpoint, opts: RunOptions) -> dict:
    """The fields of ``run_info.json`` every run command writes first: generator, input, checkpoint, model,
    options. ``source``: the run's :class:`~ttsa3r_jax.app.video.FrameSource` (path, kind, describe, fps)."""
    return {
        "generator": _GENERATOR,
        "command": "run",
        "input": os.path.abspath(source.path),
        "input_kind": source.kind,
        "input_description": source.describe(),
        "source_fps": source.source_fps,
        "checkpoint": os.path.abspath(os.fspath(checkpoint)),
        "checkpoint_sha256": checkpoint_sha256(checkpoint),
        "model_config": _model_config_string(model),
        "options": recorded_options(opts),
    }


# ---------------------------------------------------------------------------------------------------------------------
# the writer
# ---------------------------------------------------------------------------------------------------------------------


class RunWriter:
    """The output folder ``out`` of one run with ``options``, written chunk by chunk into a staging folder.

    ``info``: the leading fields of ``run_info.json`` (:func:`run_provenance`, plus what a command adds, e.g.
    ``global_align``). ``title``: the summary plot's title, before ``", N frames"``. ``cloud``: ``"posed"`` or
    ``"world"`` (:data:`CLOUDS`). ``depth_unit``: what the depth values measure (run_info's depth note).
    ``focal_note``: whether run_info explains the replaced focals. ``save_state(folder)``: called by
    :meth:`finish` to write ``state/`` (e.g. the Reconstructor's final state). ``finalize(folder)``: called with
    the complete staging folder just before the rename; an exception there discards the output like any other.
    ``truth(depth, cam_to_world)``: exact ground truth for the summary plot, called with the run's (T,h,w) depth
    and (T,4,4) poses; returns ``{"depth": (T,H,W), "cam_to_world": (T,4,4)}`` in the prediction's units and world
    (``ttsa3r demo``: :func:`ttsa3r_jax.app.demo.summary_truth`).
    ``started``: the ``time.time()`` the run began (default: now), for run_info's ``total_seconds``.

    Use it as a context manager (leaving it without :meth:`finish`, e.g. on an exception, discards the staging
    folder) or call :meth:`discard`.
    """

    def __init__(
        self,
        out,
        options: RunOptions,
        *,
        info: dict,
        title: str,
        cloud: str = "posed",
        depth_unit: str | None = None,
        focal_note: bool = True,
        save_state: Callable[[Path], None] | None = None,
        finalize: Callable[[Path], None] | None = None,
        truth: Callable | None = None,
        log: Callable[[str], None] = print,
        started: float | None = None,
    ):
        if cloud not in CLOUDS:
            raise ValueError(f"cloud must be one of {sorted(CLOUDS)}, got {cloud!r}")
        self.out = Path(out)
        self.opts = options
        self.info, self.title, self.cloud_kind = dict(info), title, cloud
        self.depth_note = (
            _DEPTH_NOTE if depth_unit is None else _DEPTH_NOTE.replace("in the model's (scale-free) units", depth_unit)
        )
        self.focal_note, self.save_state, self.finalize, self.truth, self.log = (
            focal_note,
            save_state,
            finalize,
            truth,
            log,
        )
        self.started = time.time() if started is None else started  # run_info's total_seconds count from here
        self._staging = _Staging(self.out)
        self.path = self._staging.path
        folders = (
            ["depth", "images"]
            + (["depth_preview", "conf_preview"] if options.previews else [])
            + (["cameras"] if options.save_cameras else [])
            + (["depth_source"] if options.source_resolution else [])
        )
        for name in folders:
            (self.path / name).mkdir()
        self._arrays = NpzStream(self.path / ".arrays")
        self._cloud = (PointSample if cloud == "posed" else PointsKept)(options.max_points, options.seed)
        self.stats: list[FrameStats] = []
        self._frames = NpzStream(self.path / ".frames")  # poses, intrinsics, timestamps, thumbnails
        self.names: list[str] = []
        self.replaced: list[int] = []
        self.num_frames = 0
        self.frame_size: tuple[int, int] | None = None
        self.geometry = scale.OutputGeometry(options)  # --intrinsics alone, --source-resolution, metric scale
        self._closed = False

    # --- context manager ---------------------------------------------------------------------------------------
    def __enter__(self) -> RunWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.discard()  # after finish(): nothing to do; otherwise (an error, no finish) nothing is left behind

    def discard(self) -> None:
        """Remove the staging folder (nothing of this run is left)."""
        if not self._closed:
            self._closed = True
            self._staging.discard()

    @property
    def intrinsics(self) -> np.ndarray:
        """(n, 3, 3) export intrinsics of the frames written so far."""
        return np.array(self._frames.memmap("intrinsics"))

    # --- chunks ------------------------------------------------------------------------------------------------
    def add_chunk(self, predictions: dict, frames) -> int:
        """Write the per-frame files of one chunk, append its arrays to ``predictions.npz`` (in the given key
        order, then ``source_index``, ``timestamp``, ``focal_replaced``) and its points to the cloud.
        ``frames``: the :class:`~ttsa3r_jax.app.video.FrameChunk` the predictions came from. Returns its frames."""
        opts, tmp = self.opts, self.path
        pred = predictions
        n, h, w = pred["depth"].shape
        if len(frames) != n:
            raise ValueError(f"{n} predicted frames for a chunk of {len(frames)}")
        conf = pred.get("conf", pred["conf_self"])  # world-frame confidence unless --outputs left it out
        self.frame_size = (h, w)
        k_exp, replaced = export_intrinsics(pred["focal"], pred["intrinsics"], h, w)
        c2w = pred["cam_to_world"].astype(np.float64)
        c2w, k_exp, pts_self, sources = self.geometry.chunk(pred, frames, c2w, k_exp)
        for key, value in pred.items():
            self._arrays.append(key, value)
        self._arrays.append("source_index", frames.indices)
        self._arrays.append("timestamp", frames.timestamps)
        self._arrays.append("focal_replaced", replaced)
        if self.cloud_kind == "posed":
            world = np.einsum("tij,thwj->thwi", c2w[:, :3, :3], pts_self) + c2w[:, None, None, :3, 3]
            world, cloud_conf = world.astype(np.float32), pred["conf_self"]
        else:
            world, cloud_conf = pred["pts3d_in_other_view"], conf
        pts, col, pts_conf = exports.fuse_point_cloud(
            world,
            frames.rgb,
            cloud_conf,
            conf_threshold=opts.conf_threshold,
            stride=opts.stride,
            voxel_size=opts.voxel_size,
            return_conf=True,
        )
        self._cloud.add(pts, col, pts_conf)
        thumbs = [self._write_frame(self.num_frames + j, frames, j, pred, conf, c2w, k_exp, sources) for j in range(n)]
        self.replaced.extend(self.num_frames + j for j in range(n) if replaced[j])
        if opts.layout == "official":
            exports.write_official_frames(
                tmp,
                self.num_frames,
                frames.images,
                pred["depth"],
                pred["conf_self"],
                pred["cam_to_world"],
                pred["intrinsics"],
            )
        for key, value in (("c2w", c2w), ("intrinsics", k_exp), ("timestamp", frames.timestamps)):
            self._frames.append(key, value)
        self._frames.append("thumb_rgb", np.stack([thumbnail(frames.rgb[j]) for j in range(n)]))
        self._frames.append("thumb_depth", np.stack(thumbs))
        self.names.extend(frames.names)
        self.num_frames += n
        return n

    def _write_frame(self, i: int, frames, j: int, pred: dict, conf, c2w, k_exp, sources) -> np.ndarray:
        """Frame ``i`` (row ``j`` of its chunk): depth PNG, image, previews, camera file, statistics; returns its
        depth thumbnail."""
        opts, tmp = self.opts, self.path
        stem = frame_name(i)
        depth = masked_depth(pred["depth"][j])  # z <= 0: invalid
        self._write_depth(i, pred["depth"][j])
        _write_png_rgb(tmp / "images" / f"{stem}.png", frames.rgb[j] if sources is None else sources[j])
        if opts.previews:
            exports.write_preview_png(tmp / "depth_preview" / f"{stem}.png", depth)
            exports.write_preview_png(tmp / "conf_preview" / f"{stem}.png", conf[j], cmap="viridis")
        if opts.save_cameras:
            with open(tmp / "cameras" / f"{stem}.npz", "wb") as f:
                np.savez(
                    f,
                    cam_to_world=c2w[j],
                    intrinsics=self.geometry.camera_files(k_exp[j], None)[0],
                    focal=pred["focal"][j],
                    source_index=frames.indices[j],
                )
        finite = np.isfinite(depth)
        rate = pred.get("update_rate")
        self.stats.append(
            FrameStats(
                frame=i,
                source_index=int(frames.indices[j]),
                depth_min=float(np.min(depth[finite])) if finite.any() else float("nan"),
                depth_max=float(np.max(depth[finite])) if finite.any() else float("nan"),
                mean_conf=float(np.mean(conf[j])),
                position=tuple(float(v) for v in c2w[j, :3, 3]),
                mean_update_rate=float(np.mean(rate[j])) if rate is not None else float("nan"),
            )
        )
        return thumbnail(depth.astype(np.float32))

    def _write_depth(self, i: int, depth) -> None:
        """Frame ``i``'s depth PNG (and with --source-resolution its depth_source/ files)."""
        exports.write_depth_png16(self.path / "depth" / f"{frame_name(i)}.png", depth, scale=DEPTH_PNG_SCALE)
        self.geometry.write_source_depth(self.path, frame_name(i), depth, DEPTH_PNG_SCALE)

    # --- the end -----------------------------------------------------------------------------------------------
    def finish(self, model_seconds: float, timing: dict | None = None) -> RunResult:
        """Write the state, the whole-sequence exports, ``summary.png`` and ``run_info.json``, call ``finalize``
        and rename the folder into place. ``model_seconds``: the model's time (the result's fps);
        ``timing``: run_info's timing after ``total_seconds`` (default: model seconds and fps)."""
        if self._closed:
            raise RuntimeError("this RunWriter was already finished or discarded")
        try:
            result = self._finish(model_seconds, timing)
            if self.finalize is not None:
                self.finalize(self.path)
            self._staging.commit()
        except BaseException:
            self.discard()
            raise
        self._closed = True
        return result

    def _finish(self, model_seconds: float, timing: dict | None) -> RunResult:
        opts, tmp, n = self.opts, self.path, self.num_frames
        if n == 0:
            raise UserError(f"{self.info.get('input', self.out)}: no frames to process")
        if self.save_state is not None:
            self.save_state(tmp / STATE_DIR)
        self.log(f"writing exports for {n} frames to {self.out}")
        points, update_rate = self._write_exports()
        fps = n / model_seconds if model_seconds > 0 else float("nan")
        if timing is None:
            timing = {
                "model_seconds": round(model_seconds, 3),
                "model_fps": round(fps, 4),
                "note": "model time includes JIT compilation",
            }
        seconds = time.time() - self.started
        info = {
            **self.info,
            "frames": n,
            "frame_size_hw": list(self.frame_size),
            "source_frames": self.names,
            "depth_png_scale": DEPTH_PNG_SCALE,
            "depth_png_note": self.depth_note if self.metric is None else self.depth_note + "; scaled to metres",
            "pointcloud": {
                "points": int(len(points)),
                "points_before_sampling": int(self._cloud.seen),
                "source": CLOUDS[self.cloud_kind],
                "max_points": opts.max_points,
            },
            "focal_replaced_frames": self.replaced,
            **({"focal_note": _FOCAL_NOTE} if self.focal_note else {}),
            **({"metric_scale": self.metric} if self.metric is not None else {}),
            **self.geometry.finish(n),
            "timing": {"total_seconds": round(seconds, 3), **timing},
            "device": device_info(),
            "versions": software_versions(),
            "created_unix": time.time(),
        }
        exports.atomic_write_bytes(tmp / RUN_INFO_NAME, (json.dumps(info, indent=2) + "\n").encode())
        return RunResult(
            out_dir=self.out,
            num_frames=n,
            frame_size=self.frame_size,
            num_points=int(len(points)),
            seconds=seconds,
            fps=fps,
            frames=self.stats,
            focal_replaced=self.replaced,
        )

    def _write_exports(self):
        """predictions.npz, trajectory, COLMAP, transforms.json, point cloud, GLB and the summary plot.
        Returns the exported points and the update rates (None when the predictions have none)."""

        opts, tmp = self.opts, self.path
        c2w, k_exp, ts = (np.array(self._frames.memmap(key)) for key in ("c2w", "intrinsics", "timestamp"))
        points, colors, conf = self._cloud.result()
        if self.cloud_kind == "posed" and opts.voxel_size is not None and len(points):
            n_pts = len(points)  # merge cells shared by points of different chunks
            points, colors, conf = exports.fuse_point_cloud(
                points.reshape(1, n_pts, 1, 3),
                colors.reshape(1, n_pts, 1, 3),
                conf.reshape(1, n_pts, 1),
                conf_threshold=-np.inf,
                voxel_size=opts.voxel_size,
                return_conf=True,
            )
        if opts.conf_percentile is not None and len(conf):  # the relative cut, over the cloud's points
            keep = conf >= np.percentile(conf, opts.conf_percentile)
            points, colors, conf = points[keep], colors[keep], conf[keep]
        self.metric = scale.metric_scale(opts, c2w, self.names, ts)
        if self.metric is not None:  # every length of the run times s
            points = scale.apply_scale(self.metric["scale"], self._arrays, c2w, points, self.stats)
            depth, official = self._arrays.memmap("depth"), opts.layout == "official"
            scale.rescale_frame_files(tmp, self.metric["scale"], depth, self._write_depth, official, opts.save_cameras)
            del depth
        self._arrays.write(tmp / "predictions.npz")
        update_rate = np.array(self._arrays.memmap("update_rate")) if "update_rate" in self._arrays.meta else None
        shown = {}
        if self.truth is not None:
            gt = self.truth(np.array(self._arrays.memmap("depth")), c2w)
            shown = dict(
                truth_cam_to_world=gt["cam_to_world"],
                truth_depth=np.stack([thumbnail(masked_depth(d).astype(np.float32)) for d in gt["depth"]]),
            )
        self._arrays.remove()
        k_cam, hw_cam = self.geometry.camera_files(k_exp, self.frame_size)
        write_scene_exports(
            tmp,
            c2w,
            k_cam,
            hw_cam,
            ts,
            points,
            colors,
            glb=opts.glb,
            confidence=conf if opts.ply_confidence else None,
            colmap_binary=opts.layout == "colmap",
        )
        thumb_depth = self._frames.memmap("thumb_depth")
        if self.metric is not None:  # the depth tiles in metres, as the trajectory
            thumb_depth = np.asarray(thumb_depth, np.float32) * np.float32(self.metric["scale"])
            shown["depth_unit"] = "m"
        summary_plot.plot_summary(
            tmp / "summary.png",
            c2w,
            self._frames.memmap("thumb_rgb"),
            thumb_depth,
            update_rate=update_rate,
            title=f"{self.title}, {self.num_frames} frames",
            **shown,
        )
        del thumb_depth
        self._frames.remove()
        return points, update_rate


def write_scene_exports(
    tmp: Path, c2w, k_exp, hw, timestamps, points, colors, glb: bool, confidence=None, colmap_binary: bool = False
) -> None:
    """The camera and scene files of a run folder: TUM trajectory, COLMAP text, transforms.json, PLY (with
    ``confidence``: its property), GLB, and with ``colmap_binary`` the binary model ``sparse/0/``."""
    image_names = [f"{frame_name(i)}.png" for i in range(len(c2w))]
    exports.write_tum(tmp / "trajectory_tum.txt", c2w, timestamps=timestamps)
    exports.write_colmap_text(tmp / "colmap", c2w, k_exp, hw, image_names, points=points, colors=colors)
    exports.write_transforms_json(tmp / "transforms.json", c2w, k_exp, hw, [f"images/{name}" for name in image_names])
    exports.write_ply(tmp / "pointcloud.ply", points, colors, confidence=confidence)
    if colmap_binary:
        exports.write_colmap_binary(tmp / exports.SPARSE_DIR, c2w, k_exp, hw, image_names, points, colors)
    if glb:
        exports.write_glb(tmp / "scene.glb", points, colors, c2w, k_exp, hw)
