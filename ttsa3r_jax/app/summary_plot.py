"""One-page PNG summary of a reconstruction: camera trajectory top view, sample frames with depth, update rates,
and, where exact ground truth is known (``ttsa3r demo``), its depth and its trajectory beside the prediction.

Uses matplotlib's object API with the Agg canvas directly (no pyplot), so it never changes the global backend.
"""

from __future__ import annotations

import io

import numpy as np

from .exports.common import atomic_write_bytes, check_array, check_len, colors_to_uint8, shape_str

__all__ = ["plot_summary", "strip_frame_indices"]

_MAX_STRIP = 6
_MAX_ARROWS = 24


def strip_frame_indices(num_frames: int, max_frames: int = _MAX_STRIP) -> np.ndarray:
    """Up to `max_frames` evenly spaced frame indices from 0 to num_frames-1 (both ends included)."""
    if num_frames <= 0:
        return np.zeros(0, dtype=int)
    return np.unique(np.rint(np.linspace(0, num_frames - 1, min(max_frames, num_frames))).astype(int))


def _draw_trajectory(ax, c2w: np.ndarray, marked: np.ndarray, truth: np.ndarray | None = None, unit: str = "") -> None:
    """Top view (x-z plane, seen from above, i.e. from -y in the OpenCV world) with heading arrows; ``truth``:
    ground-truth poses in the same frame, drawn dashed with their own arrows."""
    x, z = c2w[:, 0, 3], c2w[:, 2, 3]
    n = len(x)
    xs, zs = (x, z) if truth is None else (np.concatenate([x, truth[:, 0, 3]]), np.concatenate([z, truth[:, 2, 3]]))
    ax.plot(x, z, "-", color="0.6", lw=1.2, zorder=1)
    sc = ax.scatter(x, z, c=np.arange(n), cmap="viridis", s=14, zorder=2)
    extent = float(max(np.ptp(xs), np.ptp(zs))) if len(xs) > 1 else 0.0
    arrow_len = 0.08 * extent if extent > 1e-9 else 1.0
    sel = strip_frame_indices(n, _MAX_ARROWS)
    fwd = c2w[sel][:, [0, 2], 2]  # camera z axis projected on x-z; shorter when the camera looks up or down
    ax.quiver(
        x[sel],
        z[sel],
        fwd[:, 0] * arrow_len,
        fwd[:, 1] * arrow_len,
        angles="xy",
        scale_units="xy",
        scale=1,
        color="tab:blue",
        width=0.004,
        zorder=3,
        label=None if truth is None else "prediction",
    )
    if truth is not None:
        tx, tz = truth[:, 0, 3], truth[:, 2, 3]
        tf = truth[sel][:, [0, 2], 2]
        ax.plot(tx, tz, "--", color="k", lw=1.2, zorder=1, label="ground truth, Sim(3)-aligned as for the ATE")
        ax.quiver(
            tx[sel],
            tz[sel],
            tf[:, 0] * arrow_len,
            tf[:, 1] * arrow_len,
            angles="xy",
            scale_units="xy",
            scale=1,
            color="k",
            width=0.003,
            alpha=0.6,
            zorder=3,
        )
        ax.plot(tx[0], tz[0], "o", ms=8, mfc="none", mec="k", zorder=4, label="ground-truth start")
    ax.plot(x[0], z[0], "o", ms=10, mfc="tab:green", mec="k", zorder=4, label="start")
    ax.plot(x[-1], z[-1], "s", ms=9, mfc="tab:red", mec="k", zorder=4, label="end")
    for i in marked:
        ax.annotate(str(i), (x[i], z[i]), textcoords="offset points", xytext=(4, 4), fontsize=7)
    # square limits around the path (plus room for the arrows) keep the x and z scales equal
    half = 0.5 * extent + (0.15 * extent if extent > 1e-9 else 1.0)
    cx, cz = 0.5 * (xs.min() + xs.max()), 0.5 * (zs.min() + zs.max())
    ax.set_xlim(cx - half, cx + half)
    ax.set_ylim(cz - half, cz + half)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel(f"x{unit}")
    ax.set_ylabel(f"z{unit} (forward of the world frame)")
    ax.set_title("Camera trajectory, top view (arrows: viewing direction)", fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.figure.colorbar(sc, ax=ax, label="frame", shrink=0.8)


def _draw_update_rate(ax, rate: np.ndarray) -> None:
    """Mean state update rate per frame with a min-max band."""
    frames = np.arange(rate.shape[0])
    mean, lo, hi = rate.mean(axis=1), rate.min(axis=1), rate.max(axis=1)
    ax.fill_between(frames, lo, hi, color="tab:orange", alpha=0.25, label="min-max over state tokens")
    ax.plot(frames, mean, "-", color="tab:orange", lw=1.5, marker="." if len(frames) < 60 else None, label="mean")
    ax.set_xlabel("frame")
    ax.set_ylabel("state update rate")
    ax.set_title("State update rate per frame", fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)


def plot_summary(
    path,
    cam_to_world,
    images_uint8,
    depth,
    update_rate=None,
    title: str = "",
    truth_depth=None,
    truth_cam_to_world=None,
    depth_unit: str | None = None,
) -> None:
    """Save a PNG with the trajectory top view, up to 6 evenly spaced frames above their depth maps, and
    (when `update_rate` (T,S) is given and not all ones) the per-frame mean update rate with its min-max band.

    Exact ground truth, when known: `truth_depth` (T,h,w) in the prediction's units (e.g. divided by the median
    scale of the depth metrics) gets a row under the predicted depth, on the same colour scale;
    `truth_cam_to_world` (T,4,4) in the prediction's world (e.g. moved by the ATE's Sim(3) alignment,
    ``eval.sequence_metrics.ground_truth_in_prediction_frame``) is drawn dashed in the trajectory panel.
    ``depth_unit`` (e.g. "m"): the unit of ``depth`` and of the positions, named on the colour bar and the axes
    (None: the model's scale-free units)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    c2w = check_array(cam_to_world, "cam_to_world", 3, (4, 4), "(T,4,4)").astype(np.float64)
    n = c2w.shape[0]
    if n == 0:
        raise ValueError("cam_to_world must hold at least one camera, got shape (0,4,4)")
    if not np.all(np.isfinite(c2w)):
        raise ValueError("cam_to_world contains non-finite values")
    imgs = check_array(images_uint8, "images_uint8", 4, (3,), "(T,H,W,3)")
    check_len(imgs, n, "images_uint8", "(T,H,W,3)")
    imgs = colors_to_uint8(imgs)
    dep = check_array(depth, "depth", 3, (), "(T,H,W)").astype(np.float32)
    check_len(dep, n, "depth", "(T,H,W)")
    gt_dep = gt_c2w = None
    if truth_depth is not None:
        gt_dep = check_array(truth_depth, "truth_depth", 3, (), "(T,H,W)").astype(np.float32)
        check_len(gt_dep, n, "truth_depth", "(T,H,W)")
    if truth_cam_to_world is not None:
        gt_c2w = check_array(truth_cam_to_world, "truth_cam_to_world", 3, (4, 4), "(T,4,4)").astype(np.float64)
        check_len(gt_c2w, n, "truth_cam_to_world", "(T,4,4)")
        if not np.all(np.isfinite(gt_c2w)):
            raise ValueError("truth_cam_to_world contains non-finite values")
    rate, rate_note = None, "no update-rate data given"
    if update_rate is not None:
        rate = check_array(update_rate, "update_rate", 2, (), "(T,S)").astype(np.float64)
        check_len(rate, n, "update_rate", "(T,S)")
        if rate.shape[1] == 0:
            raise ValueError(f"update_rate must have shape (T,S) with S >= 1, got {shape_str(rate.shape)}")
        if np.allclose(rate, 1.0):
            # a constant full update (plain CUT3R) carries no information worth a plot
            rate, rate_note = None, "update rate is 1 for every state token and frame\n(full state update, as in CUT3R)"

    shown = strip_frame_indices(n)
    k = len(shown)
    width, top_h = 14.0, 5.0
    # rows of tiles (image, depth, ground-truth depth) of the strip's aspect ratio, plus room for titles and the
    # colour bar
    rows = 2 if gt_dep is None else 3
    aspect = max(imgs.shape[1] / imgs.shape[2], dep.shape[1] / dep.shape[2])
    tile_h = min((width - 1.5) / max(k, 3) * aspect, 3.0)
    bottom_h = rows * tile_h + 0.8
    fig = Figure(figsize=(width, top_h + bottom_h), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    top, bottom = fig.subfigures(2, 1, height_ratios=[top_h, bottom_h])
    ax_traj, ax_rate = top.subplots(1, 2, width_ratios=[1.0, 1.3])
    if rate is not None:
        _draw_update_rate(ax_rate, rate)
    else:
        ax_rate.set_axis_off()
        ax_rate.text(
            0.5, 0.5, rate_note, ha="center", va="center", fontsize=11, color="0.4", transform=ax_rate.transAxes
        )
    unit = "" if depth_unit is None else f" in {depth_unit}"
    _draw_trajectory(ax_traj, c2w, shown, gt_c2w, unit)

    finite = dep[shown][np.isfinite(dep[shown])]
    vmin, vmax = np.percentile(finite, [2, 98]) if finite.size else (0.0, 1.0)
    if vmax <= vmin:
        vmax = vmin + 1.0
    axes = np.asarray(bottom.subplots(rows, k, squeeze=False))
    im = None
    for j, i in enumerate(shown):
        axes[0, j].imshow(imgs[i])
        axes[0, j].set_title(f"frame {i}", fontsize=9)
        im = axes[1, j].imshow(np.ma.masked_invalid(dep[i]), cmap="turbo", vmin=vmin, vmax=vmax)
        if gt_dep is not None:
            axes[2, j].imshow(np.ma.masked_invalid(gt_dep[i]), cmap="turbo", vmin=vmin, vmax=vmax)
        for a in axes[:, j]:
            a.set_xticks([])
            a.set_yticks([])
    axes[0, 0].set_ylabel("image", fontsize=9)
    axes[1, 0].set_ylabel("depth" if gt_dep is None else "predicted depth", fontsize=9)
    if gt_dep is not None:
        axes[2, 0].set_ylabel("ground-truth depth\n(/ median scale)", fontsize=9)
    bottom.colorbar(im, ax=axes.ravel().tolist(), label=f"depth{unit} (2-98 percentile range)", shrink=0.9)
    if title:
        fig.suptitle(title, fontsize=13)

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    atomic_write_bytes(path, buf.getvalue())
