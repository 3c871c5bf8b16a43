"""``ttsa3r run INPUT --global-align``: the official ``demo_ga.py`` pipeline with the usual exports.

All frames are read (the aligner needs them at once), the official pair sequences run through the model in one
batched call, ``global_align`` optimises depth maps, poses and focals (300 Adam iterations, official settings),
and the aligned result goes, as one chunk, to the run writer (``run_writer.RunWriter``) so that every consumer
(``ttsa3r view``, the exports) reads it the same way:

* ``predictions.npz``: ``depth``, ``cam_to_world``, ``intrinsics``, ``focal`` of the aligned cameras;
  ``pts3d_in_self_view`` (the aligned depth maps unprojected in each camera), ``pts3d_in_other_view`` (world
  points), ``conf_self`` = ``conf`` (per-image confidence after ``clean_pointcloud``: 0 = removed), ``conf_init``
  (before cleaning), ``source_index``, ``timestamp``, ``focal_replaced``;
* ``global_alignment.npz``: ``loss_history``, ``lr_history``, ``edges``, ``final_loss``, the init state
  (``init_cam_to_world``, ``init_focal``, ``init_depth``) and the raw parameters;
* ``ga_loss.png``: the loss curve; the other files as in a plain run, ``--layout official`` included (no update-rate
  panel: the pair sequences have no single state-update history).

The output options for the next tools work as in a plain run (``--layout colmap``, ``--source-resolution``,
``--ply-confidence``, ``--conf-percentile``, ``--metric-poses``, ``--scale-distance``: the writer applies them to the
aligned result); known cameras (``--poses``, ``--intrinsics``) are refused: the aligner has no fixed poses or focals.

The number of pairs grows as n^2 (n = 16 frames: 120 pairs of full-resolution point maps), so the frame count
is capped at ``GA_MAX_FRAMES``; subsample with ``--frame-interval`` / ``--max-frames``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..errors import UserError
from ..global_alignment import global_align, num_pairs, pair_predictions
from ..provenance import load_model_cached
from . import exports
from .options import RunOptions
from .run_writer import RunResult, RunWriter, check_output_dir, run_provenance
from .video import FrameChunk, FrameSource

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


def run_ga_job(
    input_path,
    checkpoint,
    out,
    options: RunOptions | None = None,
    *,
    model=None,
    log: Callable[[str], None] = print,
    finalize: Callable[[Path], None] | None = None,
    niter: int = GA_NITER,
) -> RunResult:
    """Global alignment of ``input_path`` (video, image folder or glob) into directory ``out``.

    Refuses (UserError, a ValueError; before any model work or output) more than ``GA_MAX_FRAMES`` frames,
    fewer than 2, and ``reset_every`` (each pair sequence starts from a fresh state already).
    """
    opts = (options or RunOptions()).validate()
    if opts.spec.reset_every is not None:
        raise UserError(
            "--reset-every does not apply to --global-align (every pair sequence starts from a fresh state)"
        )
    if opts.poses is not None or opts.intrinsics is not None:
        raise UserError(
            f"{'--poses' if opts.poses is not None else '--intrinsics'} does not apply to --global-align (the "
            "aligner optimises its own poses and focals from the pair predictions): run without --global-align"
        )
    out = check_output_dir(out, opts.overwrite, protected=(input_path, checkpoint))
    source = FrameSource(
        input_path,
        size=opts.size,
        frame_interval=opts.frame_interval,
        max_frames=opts.max_frames,
        square_ok=opts.square_ok,
    )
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
        return _run(source, frames, model, checkpoint, out, opts, log, niter, finalize)
    finally:
        source.close()


def _too_many(count) -> str:
    return (
        f"--global-align accepts at most {GA_MAX_FRAMES} frames (pairs grow as n^2), the input gives "
        f"{count}; subsample with --frame-interval or --max-frames"
    )


def _run(source, frames, model, checkpoint, out: Path, opts: RunOptions, log, niter: int, finalize) -> RunResult:
    started = time.time()
    chunk = FrameChunk(
        images=np.stack([f.image for f in frames]),
        rgb=np.stack([f.rgb for f in frames]),
        indices=np.array([f.index for f in frames], np.int64),
        names=[f.name for f in frames],
        timestamps=np.array([f.timestamp for f in frames], np.float64),
    )
    n, h, w = chunk.images.shape[:3]
    log(f"global alignment of {n} frames: {num_pairs(n)} pairs")
    t0 = time.perf_counter()
    pairs = pair_predictions(model, chunk.images, opts.spec)
    model_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = global_align(
        pairs["edges"],
        pairs["pred1_pts3d_in_self_view"],
        pairs["pred1_conf_self"],
        pairs["pred2_pts3d_in_other_view"],
        pairs["pred2_conf"],
        niter=niter,
        lr=GA_LR,
        schedule=GA_SCHEDULE,
        progress=opts.progress,
    )
    align_s = time.perf_counter() - t0
    if not np.isfinite(res["final_loss"]) or not np.isfinite(res["final"]["c2w"]).all():
        zero = [int(i) for i in np.flatnonzero(~(res["init"]["focals"] > 0))]
        why = (
            f"the initial Weiszfeld focal of image(s) {zero} is 0, as the official code gives for points that "
            "are not a pinhole image (e.g. untrained weights)"
            if zero
            else "non-finite loss or poses"
        )
        raise UserError(f"global alignment diverged ({why}); nothing was written")
    fin = res["final"]
    focal = fin["focals"].astype(np.float32)
    intr = np.zeros((n, 3, 3), np.float32)
    intr[:, 0, 0] = intr[:, 1, 1] = focal
    intr[:, :2, 2] = fin["pp"]
    intr[:, 2, 2] = 1
    depth, conf = fin["depth"], fin["conf"]
    pred = {
        "depth": depth,
        "cam_to_world": fin["c2w"].astype(np.float32),
        "intrinsics": intr,
        "focal": focal,
        "pts3d_in_self_view": _self_view_points(depth, focal, fin["pp"]),
        "pts3d_in_other_view": fin["pts3d"],
        "conf_self": conf,
        "conf": conf,
        "conf_init": res["init"]["conf"],
    }
    info = {
        **run_provenance(source, model, checkpoint, opts),
        "global_align": {
            "niter": niter,
            "lr": GA_LR,
            "schedule": GA_SCHEDULE,
            "init": "mst",
            "pairs": int(len(res["edges"])),
            "final_loss": float(res["final_loss"]),
            "initial_loss": float(res["loss_history"][0]) if len(res["loss_history"]) else None,
            "max_frames": GA_MAX_FRAMES,
            "note": "official demo_ga.py pipeline: forward/backward pair sequences, MST init, "
            "Adam, clean_pointcloud; conf = per-image max confidence after cleaning "
            "(0 = removed)",
        },
    }
    # the cloud: the aligned world points whose cleaned confidence passes the threshold (removed points have 0)
    with RunWriter(
        out,
        opts,
        info=info,
        title=f"{Path(source.path).name}: global alignment",
        cloud="world",
        depth_unit="in the aligner's units (pairwise scales' geometric mean 0.5)",
        focal_note=False,
        finalize=finalize,
        log=log,
        started=started,
    ) as writer:
        writer.add_chunk(pred, chunk)
        ga_arrays = {
            "loss_history": res["loss_history"],
            "lr_history": res["lr_history"],
            "edges": res["edges"],
            "final_loss": np.float64(res["final_loss"]),
            "init_cam_to_world": res["init"]["c2w"],
            "init_focal": res["init"]["focals"],
            "init_depth": res["init"]["depth"],
        }
        ga_arrays.update({f"raw_{stage}_{k}": v for stage in ("init", "final") for k, v in res["raw"][stage].items()})
        np.savez(writer.path / "global_alignment.npz", **ga_arrays)
        plot_loss(
            writer.path / "ga_loss.png",
            res["loss_history"],
            res["lr_history"],
            title=f"global alignment: {len(res['edges'])} pairs, final loss {res['final_loss']:.4g}",
        )
        return writer.finish(
            model_s,
            timing={
                "model_seconds": round(model_s, 3),
                "align_seconds": round(align_s, 3),
                "note": "times include JIT compilation",
            },
        )
