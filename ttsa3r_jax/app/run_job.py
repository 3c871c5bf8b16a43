"""The ``ttsa3r run`` pipeline: stream a video / image folder through a model and write every export.

Frames are read chunk by chunk (:class:`~ttsa3r_jax.app.video.FrameSource`), pushed through one
:class:`~ttsa3r_jax.streaming.Reconstructor` (the recurrent state carries across chunks, so the result equals one
``reconstruct`` call), and each chunk's per-frame files are written as soon as it is decoded. Memory stays bounded:

* per-frame prediction arrays are appended to raw files on disk and assembled into ``predictions.npz`` at the end
  (streamed, never loaded as a whole);
* the fused point cloud keeps a uniform random sample of at most ``max_points`` points (exact reservoir sampling);
* the summary plot uses small thumbnails (long side <= 192 px), the only per-frame images kept in memory.

Everything is written into a hidden temporary sibling of the output directory, which is renamed to the output
directory only once complete (and removed on any error), so the output is never half-written.

Poses are the model's camera-to-world matrices (OpenCV axes), unchanged: the world is the first frame's camera
frame as the model defines it (its predicted pose for frame 0 is close to, but not forced to, the identity), so
poses stay consistent with ``pts3d_in_other_view``. TUM timestamps are seconds (video with a known fps) or source
frame indices (images).

Output layout (``DIR/``)::

    predictions.npz       every per-frame prediction (official key names) plus cam_to_world (OpenCV, first frame =
                          world), intrinsics, depth, focal, source_index, timestamp, focal_replaced
    depth/frame_XXXXX.png 16-bit depth, value = round(depth * depth_png_scale), 0 = invalid (<= 0 or too far)
    depth_preview/, conf_preview/  colour-mapped 8-bit previews (per-frame 2-98 percentile range)
    images/frame_XXXXX.png the model-resolution input frames (referenced by transforms.json and COLMAP)
    cameras/frame_XXXXX.npz (with save_cameras) cam_to_world, intrinsics, focal of that frame
    depth/%06d.npy, conf/%06d.npy, color/%06d.png, camera/%06d.npz (with layout="official") the CUT3R demo.py layout
    pointcloud.ply, scene.glb, trajectory_tum.txt, transforms.json, colmap/{cameras,images,points3D}.txt,
    summary.png, run_info.json
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import sys
import tempfile
import time
import zipfile
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from . import exports
from ..provenance import checkpoint_sha256, device_info, load_model_cached, software_versions
from .options import RunOptions
from .video import FrameSource
from ..errors import UserError
from ..geometry import fov_focal

__all__ = ["RunOptions", "RunResult", "FrameStats", "run_job", "check_output_dir", "DEPTH_PNG_SCALE",
           "RUN_INFO_NAME", "is_run_output"]

#: depth PNGs store round(depth * DEPTH_PNG_SCALE): thousandths of the model's depth unit (max 65.535 units)
DEPTH_PNG_SCALE = 1000.0
RUN_INFO_NAME = "run_info.json"
_GENERATOR = "ttsa3r_jax run"
_THUMB_SIDE = 192


# What the exports need: always computed, whatever --outputs asks for (no world-frame or colour head among them).
EXPORT_OUTPUTS = ("pts3d_in_self_view", "conf_self", "depth", "focal", "intrinsics", "cam_to_world", "update_rate")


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
        if out == Path(out.anchor) or out == Path.home().resolve() or out == Path.cwd().resolve() or any(
                p == out or out in p.parents for p in danger):
            raise UserError(f"refusing to overwrite {out}: it is the home, root or current directory, "
                             "or it contains the input or the checkpoint")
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


# ---------------------------------------------------------------------------------------------------------------------
# bounded-memory accumulators
# ---------------------------------------------------------------------------------------------------------------------

class _NpzStream:
    """Append per-frame arrays key by key to raw files; :meth:`write` assembles an uncompressed ``.npz``
    (standard ``np.load`` format) by streaming those files, so the arrays are never all in memory."""

    def __init__(self, folder: Path):
        self.folder = folder
        folder.mkdir()
        self.meta: dict[str, tuple[np.dtype, tuple, int]] = {}

    def append(self, key: str, array) -> None:
        a = np.ascontiguousarray(array)
        if key not in self.meta:
            self.meta[key] = (a.dtype, a.shape[1:], 0)
        dtype, tail, n = self.meta[key]
        if a.dtype != dtype or a.shape[1:] != tail:
            raise RuntimeError(f"prediction {key!r} changed from {dtype}{tail} to {a.dtype}{a.shape[1:]}")
        with open(self.folder / f"{key}.raw", "ab") as f:
            f.write(a.tobytes())
        self.meta[key] = (dtype, tail, n + a.shape[0])

    def memmap(self, key: str) -> np.ndarray:
        dtype, tail, n = self.meta[key]
        return np.memmap(self.folder / f"{key}.raw", dtype=dtype, mode="r", shape=(n,) + tail)

    def write(self, path: Path) -> None:
        with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
            for key, (dtype, tail, n) in self.meta.items():
                with zf.open(f"{key}.npy", "w", force_zip64=True) as dst:
                    header = {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False,
                              "shape": (n,) + tail}
                    np.lib.format.write_array_header_1_0(dst, header)
                    with open(self.folder / f"{key}.raw", "rb") as src:
                        shutil.copyfileobj(src, dst, 16 << 20)

    def remove(self) -> None:
        shutil.rmtree(self.folder, ignore_errors=True)


class _PointSample:
    """Uniform sample without replacement of at most ``cap`` points from a stream (each point gets a random key;
    the ``cap`` smallest keys are kept), pruned whenever the buffer exceeds twice the cap."""

    def __init__(self, cap: int, seed: int):
        self.cap = cap
        self.rng = np.random.default_rng(seed)
        self.parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.count = 0
        self.seen = 0

    def add(self, pts: np.ndarray, col: np.ndarray) -> None:
        if not len(pts):
            return
        self.parts.append((pts, col, self.rng.random(len(pts))))
        self.count += len(pts)
        self.seen += len(pts)
        if self.count > 2 * self.cap:
            self._prune()

    def _prune(self) -> None:
        pts, col, keys = (np.concatenate(x) for x in zip(*self.parts))
        if len(keys) > self.cap:
            keep = np.sort(np.argpartition(keys, self.cap - 1)[: self.cap])
            pts, col, keys = pts[keep], col[keep], keys[keep]
        self.parts, self.count = [(pts, col, keys)], len(keys)

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        if not self.parts:
            return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8)
        self._prune()
        return self.parts[0][0], self.parts[0][1]


# ---------------------------------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------------------------------

def _export_intrinsics(focal: np.ndarray, intrinsics: np.ndarray, h: int, w: int):
    """Intrinsics for the exports; frames whose estimated focal is non-finite or outside [0.01, 100] x the
    60-degree focal (e.g. untrained weights) get the 60-degree focal. Returns ``(K (n,3,3), replaced (n,))``."""
    base = fov_focal(h, w)  # the 60-degree focal
    f = np.asarray(focal, np.float64)
    bad = ~np.isfinite(f) | (f < 0.01 * base) | (f > 100.0 * base)
    k = np.array(intrinsics, np.float64)
    k[bad, 0, 0] = k[bad, 1, 1] = base
    k[bad, 0, 2], k[bad, 1, 2] = w // 2, h // 2
    return k, bad


def _thumbnail(a: np.ndarray) -> np.ndarray:
    step = max(1, math.ceil(max(a.shape[:2]) / _THUMB_SIDE))
    return np.ascontiguousarray(a[::step, ::step])


def _masked_depth(depth: np.ndarray) -> np.ndarray:
    d = np.asarray(depth, np.float64)
    return np.where(np.isfinite(d) & (d > 0), d, np.nan)


def _frame_name(i: int) -> str:
    return f"frame_{i:05d}"


def _write_png_rgb(path: Path, rgb: np.ndarray) -> None:
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:
        raise RuntimeError(f"OpenCV could not encode {path}")
    exports.atomic_write_bytes(path, buf.tobytes())


# ---------------------------------------------------------------------------------------------------------------------
# the run
# ---------------------------------------------------------------------------------------------------------------------

def run_job(input_path, checkpoint, out, options: Optional[RunOptions] = None, *, model=None,
            log: Callable[[str], None] = print, finalize: Optional[Callable[[Path], None]] = None) -> RunResult:
    """Reconstruct ``input_path`` (video file, image folder or glob) with ``checkpoint`` into directory ``out``.

    ``model``: an already loaded :class:`~ttsa3r_jax.api.Model` for ``checkpoint`` (skips loading). ``finalize``:
    called with the complete, still temporary output directory just before it is renamed into place (e.g. to write
    a Rerun recording from it); an exception there discards the output like any other. Raises
    ValueError / FileNotFoundError / FileExistsError (and the converter's CheckpointError / ConversionError) on bad
    input, before anything is written or with the partial output removed.
    """
    opts = (options or RunOptions()).validate()
    out = check_output_dir(out, opts.overwrite, protected=(input_path, checkpoint))
    source = FrameSource(input_path, size=opts.size, frame_interval=opts.frame_interval,
                         max_frames=opts.max_frames, square_ok=opts.square_ok)
    try:
        if model is None:
            model = load_model_cached(checkpoint)
        return write_staged(out, lambda tmp: _run(source, model, checkpoint, out, tmp, opts, log), finalize)
    finally:
        source.close()


def write_staged(out: Path, write: Callable[[Path], "RunResult"], finalize=None) -> "RunResult":
    """``write(tmp)`` into a staging folder beside ``out``, then ``finalize(tmp)``, then one rename into place;
    on any failure the staging folder is removed (nothing half-written)."""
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


def reconstructor_for(model, opts: RunOptions):
    """The streaming :class:`~ttsa3r_jax.streaming.Reconstructor` of a run: its rule, gate, reset and pose-chaining
    options, and the outputs it asked for plus those the exports need (None: all)."""
    from ..streaming import Reconstructor

    outputs = None if opts.outputs is None else tuple(sorted(set(opts.outputs) | set(EXPORT_OUTPUTS)))
    return Reconstructor(model, opts.update, tau=opts.tau, fusion=opts.fusion, reset_every=opts.reset_every,
                         resets=opts.reset_at, reset_pose=opts.reset_pose, pose_chaining=opts.pose_chaining,
                         outputs=outputs)


STATE_DIR = "state"
CAMERAS_NAME = "cameras.json"  # in STATE_DIR: how the run's frames and world relate to the input (ttsa3r query)


class _KnownRays:
    """Ray maps of the frames of a run with ``--poses``: the trajectory re-expressed relative to its first pose,
    the intrinsics at the model's frames (app/known_cameras.py); checked before anything is computed."""

    def __init__(self, opts: RunOptions, source: FrameSource):
        from . import known_cameras as kc
        from ..images import crop_geometry

        cams = kc.read_trajectory(opts.poses)
        if source.num_frames is not None:
            kc.check_count(cams, source.num_frames, opts.poses)
        self.num = len(cams)
        self.rel, self.to_run = kc.relative_to_first(cams.c2w)
        self.source_size = source.original_size()
        (_, _), box = crop_geometry(self.source_size[1], self.source_size[0], opts.size, opts.square_ok)
        box = [int(round(v)) for v in box]
        self.frame_size = (box[3] - box[1], box[2] - box[0])
        if opts.intrinsics is not None:
            k, given = kc.parse_intrinsics(opts.intrinsics, len(cams)), None
        elif cams.intrinsics is not None:
            k, given = cams.intrinsics, cams.image_size
        else:
            raise UserError(f"{opts.poses} holds no intrinsics: give --intrinsics fx,fy,cx,cy (of the input frames)")
        k = kc.model_intrinsics(k, self.source_size, given, self.frame_size, opts.size, opts.square_ok,
                                opts.intrinsics or opts.poses)
        self.k = np.broadcast_to(k, (len(cams), 3, 3)) if len(k) == 1 else k

    def for_frames(self, first: int, n: int, hw) -> np.ndarray:
        from ..geometry import ray_map

        if first + n > self.num:
            raise UserError(f"the input has more frames than the {self.num} poses of the trajectory")
        if tuple(hw) != self.frame_size:
            raise UserError(f"frames are {hw[1]}x{hw[0]}, the intrinsics were mapped for {self.frame_size[1]}x"
                            f"{self.frame_size[0]}")
        return np.asarray(ray_map(self.rel[first:first + n], self.k[first:first + n], hw[0], hw[1]))


def _run(source: FrameSource, model, checkpoint, out: Path, tmp: Path, opts: RunOptions, log,
         rec=None) -> RunResult:
    """Stream ``source`` through the model into the staging folder ``tmp``: per-frame files as chunks arrive
    (:func:`_add_chunk`), then the whole-sequence exports (:func:`_write_exports`) and ``run_info.json``."""
    from tqdm import tqdm

    started = time.time()
    if rec is None:  # ttsa3r batch passes a stand-in that replays predictions computed for a whole batch
        rec = reconstructor_for(model, opts)
    folders = ["depth", "images"] + (["depth_preview", "conf_preview"] if opts.previews else []) + \
        (["cameras"] if opts.save_cameras else [])
    for name in folders:
        (tmp / name).mkdir()
    arrays = _NpzStream(tmp / ".arrays")
    cloud = _PointSample(opts.max_points, opts.seed)
    got = _Collected()
    rays = _KnownRays(opts, source) if opts.poses else None
    total = None if source.num_frames is None else source.num_frames * opts.revisit
    bar = tqdm(total=total, unit="frame", desc="reconstructing", disable=not opts.progress,
               dynamic_ncols=True, file=sys.stderr)
    n_frames = None
    try:
        for p in range(opts.revisit):  # revisit passes: only the last one is written
            src = source if p == 0 else reopen(source)
            last, seen = p == opts.revisit - 1, 0
            if p == 1 and opts.reset_at:  # the listed resets apply in every pass
                rec.resets = tuple(r + q * n_frames for q in range(opts.revisit) for r in opts.reset_at)
                rec.settings["resets"] = list(rec.resets)
            for chunk in src.chunks(opts.chunk_size):
                t0 = time.perf_counter()
                kw = {}
                if rays is not None:
                    kw["ray_maps"] = rays.for_frames(seen, len(chunk), chunk.images.shape[1:3])
                if opts.freeze and p > 0:
                    kw["write_mask"] = np.zeros(len(chunk), bool)
                pred = {k: np.asarray(v) for k, v in rec.push_chunk(chunk.images, **kw).items()}
                got.compute_s += time.perf_counter() - t0
                seen += len(chunk)
                bar.update(_add_chunk(tmp, opts, chunk, pred, arrays, cloud, got) if last else len(chunk))
            if p == 0:
                n_frames = seen
            elif seen != n_frames:
                raise UserError(f"{source.path}: pass {p + 1} read {seen} frames, the first {n_frames}")
    finally:
        bar.close()
    if got.n_done == 0:
        raise UserError(f"{source.path}: no frames to process")
    if rays is not None and rays.num != got.n_done:
        raise UserError(f"{opts.poses}: {rays.num} poses for {got.n_done} frames (one pose per processed frame)")
    if opts.save_state and hasattr(rec, "save"):
        _save_state(tmp / STATE_DIR, rec, opts, rays, got)

    log(f"writing exports for {got.n_done} frames to {out}")
    points = _write_exports(tmp, opts, source, arrays, cloud, got)
    seconds = time.time() - started
    fps = got.n_done / got.compute_s if got.compute_s > 0 else float("nan")
    info = _run_info(source, model, checkpoint, opts, got, cloud, len(points), seconds, fps)
    exports.atomic_write_bytes(tmp / RUN_INFO_NAME, (json.dumps(info, indent=2) + "\n").encode())
    return RunResult(out_dir=out, num_frames=got.n_done, frame_size=got.hw, num_points=int(len(points)),
                     seconds=seconds, fps=fps, frames=got.stats, focal_replaced=got.replaced)


def reopen(source: FrameSource) -> FrameSource:
    """A new reader of the same input with the same settings (a video is read once per reader)."""
    return FrameSource(source.path, size=source.size, frame_interval=source.frame_interval,
                       max_frames=source.max_frames, square_ok=source.square_ok)


def _save_state(folder: Path, rec, opts: RunOptions, rays: Optional[_KnownRays], got: "_Collected") -> None:
    """The run's final state (``Reconstructor.save``) and ``cameras.json``: the frames' size, the first frame's
    intrinsics at that size, and the transform from the input trajectory's world to the run's (``--poses``)."""
    rec.save(folder)
    k0 = np.asarray(rays.k[0] if rays is not None else got.intrinsics[0][0], np.float64)
    meta = {"frame_size": list(got.hw), "intrinsics": k0.tolist(), "size": opts.size, "square_ok": opts.square_ok,
            "source_size": None if rays is None else list(rays.source_size),
            "input_to_run": None if rays is None else rays.to_run.tolist()}
    exports.atomic_write_bytes(folder / CAMERAS_NAME, (json.dumps(meta, indent=2) + "\n").encode())


@dataclasses.dataclass
class _Collected:
    """What the chunk loop keeps for the whole-sequence exports (small: poses, thumbnails, statistics)."""
    stats: list = dataclasses.field(default_factory=list)
    thumbs_rgb: list = dataclasses.field(default_factory=list)
    thumbs_depth: list = dataclasses.field(default_factory=list)
    c2w: list = dataclasses.field(default_factory=list)
    intrinsics: list = dataclasses.field(default_factory=list)
    names: list = dataclasses.field(default_factory=list)
    timestamps: list = dataclasses.field(default_factory=list)
    replaced: list = dataclasses.field(default_factory=list)
    n_done: int = 0
    hw: Optional[tuple] = None
    compute_s: float = 0.0


def _add_chunk(tmp: Path, opts: RunOptions, chunk, pred: dict, arrays: "_NpzStream", cloud: "_PointSample",
               got: _Collected) -> int:
    """Write one chunk's per-frame files and arrays, add its points to the cloud sample; returns its frames."""
    n, h, w = pred["depth"].shape
    conf = pred.get("conf", pred["conf_self"])  # world-frame confidence unless --outputs left it out
    got.hw = (h, w)
    k_exp, replaced = _export_intrinsics(pred["focal"], pred["intrinsics"], h, w)
    c2w = pred["cam_to_world"].astype(np.float64)
    for key, value in pred.items():
        arrays.append(key, value)
    arrays.append("source_index", chunk.indices)
    arrays.append("timestamp", chunk.timestamps)
    arrays.append("focal_replaced", replaced)
    # fused cloud: self-view points moved to the world by the chained pose, filtered by conf_self
    # (the official demo's use_pose path; consistent across resets)
    world = np.einsum("tij,thwj->thwi", c2w[:, :3, :3], pred["pts3d_in_self_view"]) + c2w[:, None, None, :3, 3]
    pts, col = exports.fuse_point_cloud(world.astype(np.float32), chunk.rgb, pred["conf_self"],
                                        conf_threshold=opts.conf_threshold, stride=opts.stride,
                                        voxel_size=opts.voxel_size)
    cloud.add(pts, col)
    for j in range(n):
        _write_frame(tmp, opts, got.n_done + j, chunk, j, pred, conf, c2w, k_exp, got)
        if replaced[j]:
            got.replaced.append(got.n_done + j)
    if opts.layout == "official":
        exports.write_official_frames(tmp, got.n_done, chunk.images, pred["depth"], pred["conf_self"],
                                      pred["cam_to_world"], pred["intrinsics"])
    got.c2w.append(c2w)
    got.intrinsics.append(k_exp)
    got.names.extend(chunk.names)
    got.timestamps.append(chunk.timestamps)
    got.n_done += n
    return n


def _write_frame(tmp: Path, opts: RunOptions, i: int, chunk, j: int, pred: dict, conf, c2w, k_exp,
                 got: _Collected) -> None:
    """Frame ``i`` (row ``j`` of its chunk): depth PNG, image, previews, camera file, statistics, thumbnails."""
    stem = _frame_name(i)
    depth = _masked_depth(pred["depth"][j])  # z <= 0: invalid
    exports.write_depth_png16(tmp / "depth" / f"{stem}.png", pred["depth"][j], scale=DEPTH_PNG_SCALE)
    _write_png_rgb(tmp / "images" / f"{stem}.png", chunk.rgb[j])
    if opts.previews:
        exports.write_preview_png(tmp / "depth_preview" / f"{stem}.png", depth)
        exports.write_preview_png(tmp / "conf_preview" / f"{stem}.png", conf[j], cmap="viridis")
    if opts.save_cameras:
        with open(tmp / "cameras" / f"{stem}.npz", "wb") as f:
            np.savez(f, cam_to_world=c2w[j], intrinsics=k_exp[j], focal=pred["focal"][j],
                     source_index=chunk.indices[j])
    finite = np.isfinite(depth)
    got.stats.append(FrameStats(
        frame=i, source_index=int(chunk.indices[j]),
        depth_min=float(np.min(depth[finite])) if finite.any() else float("nan"),
        depth_max=float(np.max(depth[finite])) if finite.any() else float("nan"),
        mean_conf=float(np.mean(conf[j])), position=tuple(float(v) for v in c2w[j, :3, 3]),
        mean_update_rate=float(np.mean(pred["update_rate"][j]))))
    got.thumbs_rgb.append(_thumbnail(chunk.rgb[j]))
    got.thumbs_depth.append(_thumbnail(depth.astype(np.float32)))


def write_scene_exports(tmp: Path, c2w, k_exp, hw, timestamps, points, colors, glb: bool) -> None:
    """The camera and scene files of a run folder: TUM trajectory, COLMAP text, transforms.json, PLY, GLB."""
    image_names = [f"{_frame_name(i)}.png" for i in range(len(c2w))]
    exports.write_tum(tmp / "trajectory_tum.txt", c2w, timestamps=timestamps)
    exports.write_colmap_text(tmp / "colmap", c2w, k_exp, hw, image_names, points=points, colors=colors)
    exports.write_transforms_json(tmp / "transforms.json", c2w, k_exp, hw, [f"images/{name}" for name in image_names])
    exports.write_ply(tmp / "pointcloud.ply", points, colors)
    if glb:
        exports.write_glb(tmp / "scene.glb", points, colors, c2w, k_exp, hw)


def _write_exports(tmp: Path, opts: RunOptions, source, arrays: "_NpzStream", cloud: "_PointSample",
                   got: _Collected) -> np.ndarray:
    """The whole-sequence exports: predictions.npz, trajectory, COLMAP, transforms.json, point cloud, GLB and the
    summary plot. Returns the exported points."""
    from .summary_plot import plot_summary

    c2w = np.concatenate(got.c2w)
    k_exp = np.concatenate(got.intrinsics)
    ts = np.concatenate(got.timestamps)
    h, w = got.hw
    points, colors = cloud.result()
    if opts.voxel_size is not None and len(points):  # merge cells shared by points of different chunks
        n_pts = len(points)
        points, colors = exports.fuse_point_cloud(points.reshape(1, n_pts, 1, 3), colors.reshape(1, n_pts, 1, 3),
                                                  np.full((1, n_pts, 1), 2.0, np.float32), conf_threshold=1.0,
                                                  voxel_size=opts.voxel_size)

    arrays.write(tmp / "predictions.npz")
    update_rate = np.array(arrays.memmap("update_rate"))  # (T, S): small
    arrays.remove()
    write_scene_exports(tmp, c2w, k_exp, (h, w), ts, points, colors, glb=opts.glb)
    plot_summary(tmp / "summary.png", c2w, np.stack(got.thumbs_rgb), np.stack(got.thumbs_depth),
                 update_rate=update_rate, title=f"{Path(source.path).name}: {opts.update}, {got.n_done} frames")
    return points


def run_provenance(source, model, checkpoint, opts: RunOptions) -> dict:
    """The fields of ``run_info.json`` every run command writes: generator, input, checkpoint, model, options."""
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
        "options": dataclasses.asdict(opts),
    }


def _run_info(source, model, checkpoint, opts: RunOptions, got: _Collected, cloud: "_PointSample", n_points: int,
              seconds: float, fps: float) -> dict:
    """``run_info.json``: what was run on what, with which settings, and how long it took."""
    return {
        **run_provenance(source, model, checkpoint, opts),
        "frames": got.n_done,
        "frame_size_hw": list(got.hw),
        "source_frames": got.names,
        "depth_png_scale": DEPTH_PNG_SCALE,
        "depth_png_note": "depth/*.png store round(depth * depth_png_scale) as uint16; 0 = invalid (depth <= 0 "
                          "or not finite); depth is in the model's (scale-free) units",
        "pointcloud": {"points": int(n_points), "points_before_sampling": int(cloud.seen),
                       "source": "cam_to_world @ pts3d_in_self_view, conf_self >= conf_threshold",
                       "max_points": opts.max_points},
        "focal_replaced_frames": got.replaced,
        "focal_note": "exports use a 60-degree focal for frames whose estimated focal is unusable; predictions.npz "
                      "keeps the model's focal/intrinsics and marks those frames in focal_replaced",
        "timing": {"total_seconds": round(seconds, 3), "model_seconds": round(got.compute_s, 3),
                   "model_fps": round(fps, 4), "note": "model time includes JIT compilation"},
        "device": device_info(),
        "versions": software_versions(),
        "created_unix": time.time(),
    }


def _model_config_string(model) -> str:
    from ..model.config import config_to_string

    try:
        return config_to_string(model.cfg)
    except Exception:  # informational only
        return repr(model.cfg)
