"""Known intrinsics without poses and metric scale, for the run writer (``ttsa3r run --intrinsics`` alone,
``--metric-poses TRAJ``, ``--scale-distance I,J,D``).

Known intrinsics (:class:`KnownIntrinsics`): the given K of the input frames is mapped through the loader's resize
and crop (:func:`ttsa3r_jax.images.intrinsics_after_crop`); each frame's self-view points are the model's depth
unprojected with that K, and its camera-to-world pose is the weighted rigid fit of those points onto the model's
world points (:func:`ttsa3r_jax.eval.pose_metrics.solve_pose`, the official relpose ``--solve_pose``). The
exports, the point cloud and the camera files use these; ``predictions.npz`` keeps the model's own values.

Metric scale (:func:`metric_scale`): the camera centres of the frames a metric trajectory covers are aligned to it by
the Sim(3) Umeyama fit the pose evaluation uses (:func:`ttsa3r_jax.eval.pose_metrics.umeyama_alignment`); its scale
``s`` multiplies every length the run writes. The residual is the RMS (and the largest) distance, in metres,
between the trajectory's centres and the aligned ones. ``--scale-distance I,J,D`` sets ``s = D / |c_I - c_J|``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import UserError
from ..images import intrinsics_after_crop

__all__ = [
    "KnownIntrinsics",
    "metric_scale",
    "scale_predictions",
    "scaled_lengths",
    "scale_in_place",
    "holds_lengths",
    "apply_scale",
    "rescale_frame_files",
    "LENGTH_KEYS",
    "unproject",
]

#: predictions.npz members that are lengths (scaled by metric scale); cam_to_world / camera_pose: translation only
LENGTH_KEYS = ("pts3d_in_self_view", "pts3d_in_other_view", "depth")


def unproject(depth, k) -> np.ndarray:
    """(T,H,W) depth and (T,3,3) intrinsics -> (T,H,W,3) camera-frame points (OpenCV axes)."""
    depth = np.asarray(depth, np.float64)
    k = np.asarray(k, np.float64)
    _, h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    x = (u[None] - k[:, None, None, 0, 2]) / k[:, None, None, 0, 0]
    y = (v[None] - k[:, None, None, 1, 2]) / k[:, None, None, 1, 1]
    return np.stack([x * depth, y * depth, depth], axis=-1)


class KnownIntrinsics:
    """``--intrinsics`` without ``--poses``: the given K at the model's frames, and the poses solved with it."""

    NEEDS = ("pts3d_in_self_view", "pts3d_in_other_view", "conf_self", "conf")

    def __init__(self, text: str, size: int, square_ok: bool):
        from .known_cameras import parse_intrinsics

        self.text, self.size, self.square_ok = text, size, square_ok
        self.k_source = parse_intrinsics(text)  # (1 or N, 3, 3) of the input frames
        self.first = 0

    def for_chunk(self, pred: dict, source_hw, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(cam_to_world (n,4,4), K (n,3,3), self-view points (n,h,w,3))`` of the next ``n`` frames."""
        from ..eval.pose_metrics import solve_pose

        missing = [key for key in self.NEEDS if key not in pred]
        if missing:
            raise UserError(f"--intrinsics without --poses solves the poses from {', '.join(missing)}: keep them")
        ks = self.k_source
        if len(ks) != 1:
            if self.first + n > len(ks):
                raise UserError(f"{self.text}: {len(ks)} intrinsics for more frames (give one, or one per frame)")
            ks = ks[self.first : self.first + n]
        h0, w0 = source_hw
        k = np.broadcast_to(intrinsics_after_crop(ks, w0, h0, self.size, self.square_ok), (n, 3, 3)).copy()
        self.first += n
        pts = unproject(pred["depth"], k)
        c2w = solve_pose(pts, pred["pts3d_in_other_view"], pred["conf_self"], pred["conf"])
        return c2w, k, pts.astype(np.float32)

    def check_count(self, n: int) -> None:
        if len(self.k_source) not in (1, n):
            raise UserError(f"{self.text}: {len(self.k_source)} intrinsics for {n} frames (give one, or one per frame)")


def _tum_timestamps(path: Path) -> np.ndarray:
    rows = [ln.split() for ln in path.read_text().splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    return np.array([float(r[0].rstrip(",")) for r in rows], np.float64)


def _matches(path: str, cams, names: list[str], timestamps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(frame indices, trajectory rows)`` of the frames the trajectory covers: by file name where it names its
    poses (COLMAP, transforms.json), by timestamp (TUM: seconds of a video, source indices of images)."""
    if cams.names is not None:
        by_name = {os.path.basename(str(n)): i for i, n in enumerate(names)}
        rows = list(range(len(cams)))
        frames = [by_name.get(os.path.basename(str(n))) for n in cams.names]
        unknown = [str(cams.names[r]) for r, f in zip(rows, frames) if f is None]
        if unknown:
            raise UserError(f"{path}: {len(unknown)} poses name no input frame (first: {unknown[0]!r})")
        return np.asarray(frames, int), np.asarray(rows, int)
    ts = _tum_timestamps(Path(path))
    if len(ts) != len(cams):
        raise UserError(f"{path}: cannot read the timestamps of its {len(cams)} poses")
    gap = np.abs(ts[:, None] - np.asarray(timestamps, np.float64)[None])
    frames = np.argmin(gap, axis=1)
    far = np.flatnonzero(gap[np.arange(len(ts)), frames] > 1e-3)
    if len(far):
        raise UserError(
            f"{path}: the pose at timestamp {ts[far[0]]:g} matches no frame (frame timestamps are seconds of a video "
            "or source indices of images, as in trajectory_tum.txt)"
        )
    return frames, np.arange(len(ts))


def metric_scale(opts, c2w, names: list[str], timestamps) -> dict | None:
    """The run_info record of the metric scale of poses ``c2w (T,4,4)`` (None without a metric option):
    ``scale`` and, for ``--metric-poses``, ``residual_m`` (RMS), ``residual_max_m``, ``frames`` and
    ``out_to_trajectory`` (the rigid map from the scaled outputs to the trajectory's world)."""
    from ..eval.pose_metrics import DegenerateAlignmentError, umeyama_alignment

    centres = np.asarray(c2w, np.float64)[:, :3, 3]
    if opts.scale_distance is not None:
        i, j, dist = opts.scale_distance
        if max(i, j) >= len(centres):
            raise UserError(f"--scale-distance: frame {max(i, j)} is past the run's {len(centres)} frames")
        d = float(np.linalg.norm(centres[int(i)] - centres[int(j)]))
        if not d > 1e-9:
            raise UserError(f"--scale-distance: the cameras of frames {i} and {j} coincide in the reconstruction")
        return {"source": f"--scale-distance {i},{j},{dist:g}", "scale": float(dist) / d, "unit": "metre"}
    if opts.metric_poses is None:
        return None
    from .known_cameras import read_trajectory

    cams = read_trajectory(opts.metric_poses)
    frames, rows = _matches(opts.metric_poses, cams, names, timestamps)
    if len(set(frames.tolist())) != len(frames):
        raise UserError(f"{opts.metric_poses}: two poses belong to the same frame")
    src, dst = centres[frames], cams.c2w[rows, :3, 3]
    if len(frames) < 2 or np.linalg.norm(dst - dst.mean(0), axis=1).max() < 1e-9:
        raise UserError(f"{opts.metric_poses}: the scale needs at least two frames at different places")
    try:
        r, t, s = umeyama_alignment(src, dst, with_scale=True)
    except DegenerateAlignmentError:  # centres on a line: the scale is still the ratio of spreads
        r, t = None, None
        s = float(np.sqrt(np.sum((dst - dst.mean(0)) ** 2) / max(np.sum((src - src.mean(0)) ** 2), 1e-300)))
    if not (np.isfinite(s) and s > 0):
        raise UserError(f"{opts.metric_poses}: the reconstruction's cameras do not spread; no scale")
    if r is not None:
        err = np.linalg.norm(dst - (s * src @ r.T + t), axis=1)
        to_traj = np.eye(4)
        to_traj[:3, :3], to_traj[:3, 3] = r, t
    else:
        err = np.abs(s * np.linalg.norm(src - src.mean(0), axis=1) - np.linalg.norm(dst - dst.mean(0), axis=1))
        to_traj = None
    return {
        "source": f"--metric-poses {os.path.abspath(opts.metric_poses)}",
        "scale": float(s),
        "unit": "metre",
        "frames": [int(f) for f in frames],
        "residual_m": float(np.sqrt(np.mean(err**2))),
        "residual_max_m": float(err.max()),
        "residual_per_frame_m": [float(e) for e in err],
        "out_to_trajectory": None if to_traj is None else to_traj.tolist(),
        "note": "every length written (depth, points, poses, PLY, COLMAP, predictions.npz) is multiplied by scale; "
        "out_to_trajectory maps the scaled world onto the trajectory's (None: centres on a line)",
    }


def apply_scale(s: float, arrays, c2w, points, stats) -> np.ndarray:
    """Scale by ``s`` the writer's raw prediction arrays (in place), its poses ``c2w`` (translations, in place), its
    per-frame statistics; returns the scaled cloud ``points``."""
    scale_predictions(arrays, s)
    scale_in_place("cam_to_world", c2w, s)
    for st in stats:
        st.position, st.depth_min, st.depth_max = tuple(v * s for v in st.position), st.depth_min * s, st.depth_max * s
    return (np.asarray(points) * s).astype(np.float32)


def holds_lengths(key: str) -> bool:
    """Whether the prediction array ``key`` holds lengths (:data:`LENGTH_KEYS`, or a pose's translation)."""
    return key in LENGTH_KEYS or key in ("cam_to_world", "camera_pose")


def scale_in_place(key: str, a: np.ndarray, s: float) -> None:
    """Multiply the lengths of the prediction array ``a`` named ``key`` by ``s`` in place: all of
    :data:`LENGTH_KEYS`, the translations of ``cam_to_world (..., 4, 4)`` and ``camera_pose (..., 7)``; nothing of
    the others (confidences, colours, focals, intrinsics)."""
    if key in LENGTH_KEYS:
        a *= s
    elif key == "cam_to_world":
        a[..., :3, 3] *= s
    elif key == "camera_pose":
        a[..., :3] *= s


def scale_predictions(arrays, s: float) -> None:
    """Multiply the lengths of the writer's raw prediction arrays (an ``_NpzStream``) by ``s`` in place."""
    for key in arrays.meta:
        if holds_lengths(key):
            a = arrays.memmap(key, mode="r+")
            for lo in range(0, len(a), 64):
                scale_in_place(key, a[lo : lo + 64], s)
            a.flush()
            del a


def scaled_lengths(pred: dict, s: float) -> dict:
    """A copy of the prediction arrays ``pred`` with every length times ``s`` (:func:`scale_in_place`); the rest as
    they are. ``s == 1``: the same arrays."""
    if s == 1.0:
        return dict(pred)
    out = {}
    for key, value in pred.items():
        a = np.asarray(value)
        if holds_lengths(key):
            a = a.copy()
            scale_in_place(key, a, s)
        out[key] = a
    return out


def rescale_frame_files(tmp: Path, s: float, depth, write_depth, official: bool, cameras: bool) -> None:
    """Rewrite the per-frame files that hold lengths with scale ``s``: ``write_depth(i, depth_i)`` for each frame
    (the depth PNG and the source-resolution depth), ``cameras/*.npz`` and the official ``depth/*.npy`` and
    ``camera/*.npz``."""
    import io

    from . import exports

    for i in range(len(depth)):
        write_depth(i, np.asarray(depth[i]))

    def rescale_poses(folder: Path, key: str, factor) -> None:  # each .npz's 4x4 pose ``key``: its translation
        for p in sorted(folder.glob("*.npz")):
            with np.load(p) as z:
                data = {k: z[k] for k in z.files}
            data[key][:3, 3] *= factor
            buf = io.BytesIO()
            np.savez(buf, **data)
            exports.atomic_write_bytes(p, buf.getvalue())

    if cameras:
        rescale_poses(tmp / "cameras", "cam_to_world", s)
    if official:
        for p in sorted((tmp / "depth").glob("*.npy")):
            buf = io.BytesIO()
            np.save(buf, (np.load(p) * np.float32(s)).astype(np.float32))
            exports.atomic_write_bytes(p, buf.getvalue())
        rescale_poses(tmp / "camera", "pose", np.float32(s))


class OutputGeometry:
    """What ``--intrinsics`` (without ``--poses``), ``--source-resolution`` and the metric options change in a run's
    outputs; the run writer holds one and asks it chunk by chunk (:meth:`chunk`) and at the end."""

    def __init__(self, opts):
        from .source_frames import SourceFrames

        self.opts = opts
        self.known = (
            KnownIntrinsics(opts.intrinsics, opts.size, opts.square_ok)
            if opts.intrinsics is not None and opts.poses is None
            else None
        )
        self.sources = SourceFrames() if (opts.source_resolution or self.known is not None) else None
        self.mapping = None  # the loader's crop of the source frames (source_frames.CropMapping), from the first
        self.scaled = opts.metric_poses is not None or opts.scale_distance is not None
        self.info: dict = {}

    def chunk(self, pred: dict, frames, c2w, k_exp):
        """``(cam_to_world, K, self-view points, source frames or None)`` of a chunk's exports."""
        from .source_frames import CropMapping

        pts_self, rgb = pred["pts3d_in_self_view"], None
        if self.sources is None:
            return c2w, k_exp, pts_self, rgb
        rgb = [self.sources.read(name) for name in frames.names]
        if self.mapping is None:
            self.mapping = CropMapping(self.sources.size, self.opts.size, self.opts.square_ok)
            if self.mapping.hw != tuple(pred["depth"].shape[1:]):
                raise UserError(
                    f"--source-resolution: the input frames ({self.sources.size[1]}x{self.sources.size[0]}) crop to "
                    f"{self.mapping.hw[1]}x{self.mapping.hw[0]}, the predictions are "
                    f"{pred['depth'].shape[2]}x{pred['depth'].shape[1]}"
                )
        if self.known is not None:
            c2w, k_exp, pts_self = self.known.for_chunk(pred, self.sources.size, len(frames))
        return c2w, k_exp, pts_self, rgb if self.opts.source_resolution else None

    def camera_files(self, k, hw):
        """``(K, (h, w))`` of the camera files: the source frames' with ``--source-resolution``."""
        from .source_frames import intrinsics_to_source

        if not self.opts.source_resolution or self.mapping is None:
            return k, hw
        return intrinsics_to_source(k, self.mapping), (self.mapping.h0, self.mapping.w0)

    def write_source_depth(self, tmp: Path, stem: str, depth, scale: float) -> None:
        """``depth_source/STEM.png`` (round(depth * scale) as uint16, 0 invalid) and ``.npy`` (float32, 0 invalid)
        at the source frame's size."""
        import io

        from . import exports
        from .source_frames import depth_to_source

        if not self.opts.source_resolution:
            return
        d = depth_to_source(depth, self.mapping)
        exports.write_depth_png16(tmp / "depth_source" / f"{stem}.png", d, scale=scale)
        buf = io.BytesIO()
        np.save(buf, d)
        exports.atomic_write_bytes(tmp / "depth_source" / f"{stem}.npy", buf.getvalue())

    def finish(self, n: int) -> dict:
        """run_info's record of the cameras and frames these options changed."""
        if self.sources is not None:
            self.sources.close()
        out = {}
        if self.known is not None:
            self.known.check_count(n)
            out["cameras"] = (
                "intrinsics from --intrinsics through the loader's crop; each frame's pose the weighted rigid fit of "
                "its depth unprojected with them onto pts3d_in_other_view (weights log(conf_self) * log(conf)); "
                "predictions.npz keeps the model's own"
            )
        if self.opts.source_resolution and self.mapping is not None:
            m = self.mapping
            out["source_resolution"] = {
                "size_hw": [m.h0, m.w0],
                "model_pixel_of_source_pixel": f"u = (x + 0.5) * {m.sx:.9g} - 0.5 - {m.left}, "
                f"v = (y + 0.5) * {m.sy:.9g} - 0.5 - {m.top}",
                "note": "images/ are the input frames; camera files use their intrinsics; depth_source/ samples the "
                "model's depth at (u, v) bilinearly, 0 outside the loader's crop",
            }
        return out
