"""``ttsa3r run INPUT --global-align``: the official ``demo_ga.py`` pipeline with the usual exports.

All frames are read (the aligner needs them at once), the official pair sequences run through the model in one
batched call, ``global_align`` optimises depth maps, poses and focals (300 Adam iterations, official settings),
and the aligned result is written in the layout of a plain run (see ``run_job``) so that every consumer
(``ttsa3r view``, the exports) reads it the same way:

* ``predictions.npz``: ``depth``, ``cam_to_world``, ``intrinsics``, ``focal`` of the aligned cameras;
  ``pts3d_in_self_view`` (the aligned depth maps unprojected in each camera), ``pts3d_in_other_view`` (world
  points), ``conf_self`` = ``conf`` (per-image confidence after ``clean_pointcloud``: 0 = removed), ``conf_init``
  (before cleaning), ``source_index``, ``timestamp``, ``focal_replaced``;
* ``global_alignment.npz``: ``loss_history``, ``lr_history``, ``edges``, ``final_loss``, the init state
  (``init_cam_to_world``, ``init_focal``, ``init_depth``) and the raw parameters;
* ``ga_loss.png``: the loss curve; the other files as in a plain run (no update-rate panel: the pair sequences
  have no single state-update history).

The number of pairs grows as n^2 (n = 16 frames: 120 pairs of full-resolution point maps), so the frame count
is capped at ``GA_MAX_FRAMES``; subsample with ``--frame-interval`` / ``--max-frames``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from ..errors import UserError
from . import exports
from ..provenance import device_info, load_model_cached, software_versions
from .run_job import (DEPTH_PNG_SCALE, RUN_INFO_NAME, FrameStats, RunOptions, RunResult, _export_intrinsics,
                      _frame_name, _masked_depth, _thumbnail, _write_png_rgb, check_output_dir, run_provenance,
                      write_scene_exports, write_staged)
from .video import FrameSource

__all__ = ["GA_MAX_FRAMES", "GA_NITER", "run_ga_job", "plot_loss"]

#: most frames --global-align accepts: pairs grow as n^2 (16 frames -> 120 pairs; at 512x384 their point maps
#: alone take 0.75 GB in float32, the optimiser several times that)
GA_MAX_FRAMES = 16
#: the official demo's optimisation settings
GA_NITER = 300
GA_LR = 0.01
GA_SCHEDULE = "linear"


def plot_loss(path: Path, loss_history: np.ndarray, lr_history: np.ndarray, title: str = "") -> None:
    """PNG of the loss per iteration (log scale when it is positive) with the learning rate on a second axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=100)
    it = np.arange(len(loss_history))
    ax.plot(it, loss_history, color="tab:blue", lw=1.5, label="loss")
    if len(loss_history) and np.all(np.asarray(loss_history) > 0):
        ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss", color="tab:blue")
    ax.grid(alpha=0.3)
    ax2 = ax.twinx()
    ax2.plot(it, lr_history, color="tab:orange", lw=1.0, ls="--", label="learning rate")
    ax2.set_ylabel("learning rate", color="tab:orange")
    ax.set_title(title or "global alignment")
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    exports.atomic_write_bytes(path, buf.getvalue())


def _self_view_points(depth: np.ndarray, focal: np.ndarray, pp: np.ndarray) -> np.ndarray:
    """(n, H, W, 3) camera-frame points of the aligned depth maps: D (u - cx)/f, D (v - cy)/f, D."""
    n, h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32), indexing="xy")
    f = focal.reshape(n, 1, 1)
    x = depth * (u[None] - pp[:, 0, None, None]) / f
    y = depth * (v[None] - pp[:, 1, None, None]) / f
    return np.stack([x, y, depth], axis=-1).astype(np.float32)


def run_ga_job(input_path, checkpoint, out, options: Optional[RunOptions] = None, *, model=None,
               log: Callable[[str], None] = print, finalize: Optional[Callable[[Path], None]] = None,
               niter: int = GA_NITER) -> RunResult:
    """Global alignment of ``input_path`` (video, image folder or glob) into directory ``out``.

    Refuses (UserError, a ValueError; before any model work or output) more than ``GA_MAX_FRAMES`` frames,
    fewer than 2, and ``reset_every`` (each pair sequence starts from a fresh state already).
    """
    opts = (options or RunOptions()).validate()
    if opts.reset_every is not None:
        raise UserError("--reset-every does not apply to --global-align (every pair sequence starts from a "
                        "fresh state)")
    out = check_output_dir(out, opts.overwrite, protected=(input_path, checkpoint))
    source = FrameSource(input_path, size=opts.size, frame_interval=opts.frame_interval,
                         max_frames=opts.max_frames, square_ok=opts.square_ok)
    try:
        if source.num_frames is not None and source.num_frames > GA_MAX_FRAMES:
            raise UserError(_too_many(source.num_frames))
        frames = []
        for frame in source.frames():
            frames.append(frame)
            if len(frames) > GA_MAX_FRAMES:
                raise UserError(_too_many(f"more than {GA_MAX_FRAMES}"))
        if len(frames) < 2:
            raise UserError(f"--global-align needs at least 2 frames, {source.path} gives {len(frames)}")
        if model is None:
            model = load_model_cached(checkpoint)
        return write_staged(out, lambda tmp: _run(source, frames, model, checkpoint, out, tmp, opts, log, niter),
                            finalize)
    finally:
        source.close()


def _too_many(count) -> str:
    return (f"--global-align accepts at most {GA_MAX_FRAMES} frames (pairs grow as n^2), the input gives "
            f"{count}; subsample with --frame-interval or --max-frames")


def _run(source, frames, model, checkpoint, out: Path, tmp: Path, opts: RunOptions, log, niter: int) -> RunResult:
    from ..global_alignment import global_align, num_pairs, pair_predictions
    from .summary_plot import plot_summary

    started = time.time()
    images = np.stack([f.image for f in frames])
    rgb = np.stack([f.rgb for f in frames])
    n, h, w = images.shape[:3]
    log(f"global alignment of {n} frames: {num_pairs(n)} pairs")
    t0 = time.perf_counter()
    pairs = pair_predictions(model, images, update=opts.update, tau=opts.tau, fusion=opts.fusion)
    model_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = global_align(pairs["edges"], pairs["pred1_pts3d_in_self_view"], pairs["pred1_conf_self"],
                       pairs["pred2_pts3d_in_other_view"], pairs["pred2_conf"], niter=niter, lr=GA_LR,
                       schedule=GA_SCHEDULE, progress=opts.progress)
    align_s = time.perf_counter() - t0
    if not np.isfinite(res["final_loss"]) or not np.isfinite(res["final"]["c2w"]).all():
        zero = [int(i) for i in np.flatnonzero(~(res["init"]["focals"] > 0))]
        why = (f"the initial Weiszfeld focal of image(s) {zero} is 0, as the official code gives for points that "
               "are not a pinhole image (e.g. untrained weights)" if zero else "non-finite loss or poses")
        raise UserError(f"global alignment diverged ({why}); nothing was written")
    fin = res["final"]
    c2w = fin["c2w"].astype(np.float64)
    focal = fin["focals"].astype(np.float32)
    intr = np.zeros((n, 3, 3), np.float32)
    intr[:, 0, 0] = intr[:, 1, 1] = focal
    intr[:, :2, 2] = fin["pp"]
    intr[:, 2, 2] = 1
    k_exp, replaced = _export_intrinsics(focal, intr, h, w)
    depth = fin["depth"]
    conf = fin["conf"]
    indices = np.array([f.index for f in frames], np.int64)
    stamps = np.array([f.timestamp for f in frames], np.float64)
    pred = {
        "depth": depth, "cam_to_world": c2w.astype(np.float32), "intrinsics": intr, "focal": focal,
        "pts3d_in_self_view": _self_view_points(depth, focal, fin["pp"]), "pts3d_in_other_view": fin["pts3d"],
        "conf_self": conf, "conf": conf, "conf_init": res["init"]["conf"],
        "source_index": indices, "timestamp": stamps, "focal_replaced": replaced,
    }
    np.savez(tmp / "predictions.npz", **pred)
    ga_arrays = {"loss_history": res["loss_history"], "lr_history": res["lr_history"], "edges": res["edges"],
                 "final_loss": np.float64(res["final_loss"]), "init_cam_to_world": res["init"]["c2w"],
                 "init_focal": res["init"]["focals"], "init_depth": res["init"]["depth"]}
    ga_arrays.update({f"raw_{stage}_{k}": v for stage in ("init", "final") for k, v in res["raw"][stage].items()})
    np.savez(tmp / "global_alignment.npz", **ga_arrays)

    folders = ["depth", "images"] + (["depth_preview", "conf_preview"] if opts.previews else []) + \
        (["cameras"] if opts.save_cameras else [])
    for name in folders:
        (tmp / name).mkdir()
    stats = []
    for i in range(n):
        stem = _frame_name(i)
        exports.write_depth_png16(tmp / "depth" / f"{stem}.png", depth[i], scale=DEPTH_PNG_SCALE)
        _write_png_rgb(tmp / "images" / f"{stem}.png", rgb[i])
        if opts.previews:
            exports.write_preview_png(tmp / "depth_preview" / f"{stem}.png", _masked_depth(depth[i]))
            exports.write_preview_png(tmp / "conf_preview" / f"{stem}.png", conf[i], cmap="viridis")
        if opts.save_cameras:
            with open(tmp / "cameras" / f"{stem}.npz", "wb") as fh:
                np.savez(fh, cam_to_world=c2w[i], intrinsics=k_exp[i], focal=focal[i], source_index=indices[i])
        d = _masked_depth(depth[i])
        finite = np.isfinite(d)
        stats.append(FrameStats(frame=i, source_index=int(indices[i]),
                                depth_min=float(np.min(d[finite])) if finite.any() else float("nan"),
                                depth_max=float(np.max(d[finite])) if finite.any() else float("nan"),
                                mean_conf=float(np.mean(conf[i])), position=tuple(float(v) for v in c2w[i, :3, 3]),
                                mean_update_rate=float("nan")))

    # fused cloud: the aligned world points whose cleaned confidence passes the threshold (removed points have 0)
    points, colors = exports.fuse_point_cloud(fin["pts3d"], rgb, conf, conf_threshold=opts.conf_threshold,
                                              stride=opts.stride, voxel_size=opts.voxel_size)
    seen = len(points)
    if len(points) > opts.max_points:
        keep = np.sort(np.random.default_rng(opts.seed).choice(len(points), opts.max_points, replace=False))
        points, colors = points[keep], colors[keep]
    write_scene_exports(tmp, c2w, k_exp, (h, w), stamps, points, colors, glb=opts.glb)
    plot_summary(tmp / "summary.png", c2w, np.stack([_thumbnail(x) for x in rgb]),
                 np.stack([_thumbnail(_masked_depth(x).astype(np.float32)) for x in depth]),
                 title=f"{Path(source.path).name}: global alignment, {n} frames")
    plot_loss(tmp / "ga_loss.png", res["loss_history"], res["lr_history"],
              title=f"global alignment: {len(res['edges'])} pairs, final loss {res['final_loss']:.4g}")
    seconds = time.time() - started
    info = {
        **run_provenance(source, model, checkpoint, opts),
        "global_align": {"niter": niter, "lr": GA_LR, "schedule": GA_SCHEDULE, "init": "mst",
                         "pairs": int(len(res["edges"])), "final_loss": float(res["final_loss"]),
                         "initial_loss": float(res["loss_history"][0]) if len(res["loss_history"]) else None,
                         "max_frames": GA_MAX_FRAMES,
                         "note": "official demo_ga.py pipeline: forward/backward pair sequences, MST init, Adam, "
                                 "clean_pointcloud; conf = per-image max confidence after cleaning (0 = removed)"},
        "frames": n,
        "frame_size_hw": [h, w],
        "source_frames": [f.name for f in frames],
        "depth_png_scale": DEPTH_PNG_SCALE,
        "depth_png_note": "depth/*.png store round(depth * depth_png_scale) as uint16; 0 = invalid (depth <= 0 "
                          "or not finite); depth is in the aligner's units (pairwise scales' geometric mean 0.5)",
        "pointcloud": {"points": int(len(points)), "points_before_sampling": int(seen),
                       "source": "global-alignment world points, cleaned conf >= conf_threshold",
                       "max_points": opts.max_points},
        "focal_replaced_frames": [int(i) for i in np.flatnonzero(replaced)],
        "timing": {"total_seconds": round(seconds, 3), "model_seconds": round(model_s, 3),
                   "align_seconds": round(align_s, 3), "note": "times include JIT compilation"},
        "device": device_info(),
        "versions": software_versions(),
        "created_unix": time.time(),
    }
    exports.atomic_write_bytes(tmp / RUN_INFO_NAME, (json.dumps(info, indent=2) + "\n").encode())
    return RunResult(out_dir=out, num_frames=n, frame_size=(h, w), num_points=int(len(points)), seconds=seconds,
                     fps=n / model_s if model_s > 0 else float("nan"), frames=stats,
                     focal_replaced=[int(i) for i in np.flatnonzero(replaced)])
