"""``ttsa3r demo``: the bundled trained model on the bundled synthetic sequence, scored against its ground truth.

The demo does what a user does: convert the official-layout checkpoint (``examples/default_model/
cut3r_small_synthetic.pth``) into a temporary model directory, then ``run_job`` (``ttsa3r run``) on the frames of
``examples/synthetic_room`` (16 held-out frames, 128x128, rendered by ``synthetic.clips.write_demo_sequence``).
From the ``predictions.npz`` the run wrote it scores depth (Abs Rel, delta < 1.25 after one median scale for the
sequence) and the camera trajectory (per-frame camera-centre error after a Sim(3) alignment, ATE = their RMS,
also in % of the ground-truth trajectory's extent: ``eval/sequence_metrics.py``), and does the same
for random weights of the same architecture (``random_params(cfg, seed=0)``, jitted, streamed in memory through
the run's own chunk programs: :func:`stream_like_the_run`).
The numbers go to stdout and to ``DIR/metrics.json`` (written into the run's staging folder, so the output folder
appears complete or not at all). ``summary.png`` shows the ground truth beside the prediction: its depth (divided by
the metrics' median scale) under the predicted depth, and its trajectory after the ATE's Sim(3) alignment
(:func:`summary_truth`). ``--photos`` runs the same model on the 6 example photos instead.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import numpy as np

import ttsa3r_jax
from ttsa3r_convert.converter import convert_checkpoint

from ..assets import DEFAULT_MODEL as DEMO_CHECKPOINT
from ..assets import (
    DEMO_SEQUENCE_DIR,
    EXAMPLE_PHOTOS_DIR,
)
from ..assets import DEMO_SEQUENCE_DIR as DEMO_SEQUENCE
from ..core.spec import RunSpec
from ..eval.pose_metrics import DegenerateAlignmentError
from ..eval.sequence_metrics import aligned_position_errors, depth_errors, trajectory_errors
from ..images import load_images
from ..model.network import random_params
from ..provenance import load_model_cached
from ..synthetic.clips import load_demo_sequence
from .options import RunOptions
from .run_job import check_output_dir, is_run_output, reconstructor_for, run_job

METRICS_NAME = "metrics.json"
PHOTOS_NOTE = "a model trained only on synthetic rooms; real photos are out of its domain"


def run_demo(
    out="demo_output",
    photos: bool = False,
    size: int = 128,
    update: str = "ttsa3r",
    chunk_size: int = 16,
    quiet: bool = False,
) -> int:

    if not DEMO_CHECKPOINT.is_file():
        raise FileNotFoundError(f"bundled demo checkpoint missing: {DEMO_CHECKPOINT} (broken installation)")
    source = EXAMPLE_PHOTOS_DIR if photos else DEMO_SEQUENCE
    if not photos and not (DEMO_SEQUENCE / "ground_truth.npz").is_file():
        raise FileNotFoundError(f"bundled demo sequence missing: {DEMO_SEQUENCE} (broken installation)")
    out = Path(out).expanduser().resolve()
    overwrite = out.is_dir() and any(out.iterdir()) and is_run_output(out)
    check_output_dir(out, overwrite)  # refuses a non-empty directory that is not an earlier run's output
    # conf_threshold 1: every pixel in the point cloud (the default model's confidences are all close to 1, so
    # the usual threshold of 1.5 would keep no point)
    opts = RunOptions(
        spec=RunSpec(update=update),
        size=size,
        square_ok=not photos,
        chunk_size=chunk_size,
        progress=not quiet,
        overwrite=overwrite,
        conf_threshold=1.0,
    )
    log = (lambda msg: None) if quiet else (lambda msg: print(msg, file=sys.stderr))
    if photos:
        log(
            f"demo --photos: the default model, {PHOTOS_NOTE}; converted from {DEMO_CHECKPOINT.name}; the 6 "
            f"example photos from {EXAMPLE_PHOTOS_DIR}, size {size}, update {update}"
        )
    else:
        log(
            f"demo: the default model (trained on synthetic rooms), converted from {DEMO_CHECKPOINT.name}; "
            f"held-out sequence {DEMO_SEQUENCE}, size {size}, update {update}"
        )

    # The main job as a user runs it: convert the official-format checkpoint, then reconstruct from the result.
    with tempfile.TemporaryDirectory(prefix="ttsa3r-demo-") as tmp:
        model_dir = Path(tmp) / "model"
        summary = convert_checkpoint(DEMO_CHECKPOINT, model_dir)
        log(
            f"demo: converted {DEMO_CHECKPOINT.name} ({summary['n_checkpoint_keys']} tensors, "
            f"{summary['n_parameters']:,} parameters, {len(summary['unused_keys'])} alias keys skipped)"
        )
        model = load_model_cached(model_dir)
        scored = {}

        def finalize(staging: Path) -> None:  # before the rename: metrics.json is part of the atomic output
            scored.update(score_run(staging, model, opts, log))
            (staging / METRICS_NAME).write_text(json.dumps(scored, indent=1) + "\n")

        truth = None
        if not photos:
            from ..synthetic.clips import load_demo_sequence

            truth = summary_truth(load_demo_sequence(DEMO_SEQUENCE))
        result = run_job(
            source, model_dir, out, opts, model=model, log=log, finalize=None if photos else finalize, truth=truth
        )
    if quiet:
        return 0
    if photos:
        _print_photo_table(result)
    else:
        print(format_metrics(scored))
    print(
        f"outputs in {result.out_dir}: {'' if photos else METRICS_NAME + ', '}predictions.npz, pointcloud.ply "
        f"({result.num_points} points), scene.glb, trajectory_tum.txt, colmap/, transforms.json, depth/, "
        "summary.png, run_info.json"
    )
    if photos:
        print(
            f"(the default model is {PHOTOS_NOTE}: expect rough depth and poses, and there is no ground truth "
            "to score them; run 'ttsa3r demo' without --photos for the scored synthetic sequence)"
        )
    return 0


def _print_photo_table(result) -> None:
    print(f"default model on the example photos ({PHOTOS_NOTE})")
    print(
        f"{'frame':>5}  {'depth min':>9}  {'depth max':>9}  {'mean conf':>9}  "
        f"{'camera position (x, y, z)':>28}  {'update rate':>11}"
    )
    for s in result.frames:
        pos = "(" + ", ".join(f"{v:+.3f}" for v in s.position) + ")"
        print(
            f"{s.frame:>5}  {s.depth_min:>9.3f}  {s.depth_max:>9.3f}  {s.mean_conf:>9.3f}  "
            f"{pos:>28}  {s.mean_update_rate:>11.3f}"
        )


# ---------------------------------------------------------------------------------------------------------------------
# scoring
# ---------------------------------------------------------------------------------------------------------------------


def score(pred_depth, pred_c2w, gt) -> dict:
    """Depth and trajectory metrics of one prediction against the ground truth (``eval/sequence_metrics.py``)."""

    depth, per_frame = depth_errors(pred_depth, gt["depth"])
    traj = trajectory_errors(pred_c2w, gt["cam_to_world"])
    try:
        pos = aligned_position_errors(pred_c2w, gt["cam_to_world"])
    except DegenerateAlignmentError:
        pos = np.full(len(pred_c2w), np.nan)
    frames = [
        dict(frame=t, abs_rel=f["abs_rel"], delta=f["delta"], camera_error_m=float(pos[t]))
        for t, f in enumerate(per_frame)
    ]
    return dict(
        abs_rel=depth["abs_rel"],
        delta=depth["delta"],
        median_scale=depth["scale"],
        ate_m=traj["ate"],
        ate_pct=traj["ate_pct"],
        extent_m=traj["extent"],
        per_frame=frames,
    )


def summary_truth(gt):
    """The ground truth of ``summary.png`` (the run writer's ``truth``): a function of the run's depth and poses
    giving the ground-truth depth divided by the median scale of the depth metrics (the prediction's units) and
    the ground-truth poses moved into the prediction's world by the inverse of the ATE's Sim(3) alignment
    (``eval.sequence_metrics.ground_truth_in_prediction_frame``; None when that alignment is degenerate)."""
    from ..eval.sequence_metrics import depth_errors, ground_truth_in_prediction_frame

    def truth(depth, cam_to_world) -> dict:
        at_gt, _ = _depth_at(np.asarray(depth, np.float32), gt["depth"].shape[1:])
        scale = depth_errors(at_gt, gt["depth"])[0]["scale"]
        try:
            poses = ground_truth_in_prediction_frame(cam_to_world, gt["cam_to_world"])
        except DegenerateAlignmentError:
            poses = None
        return {"depth": np.asarray(gt["depth"], np.float64) / scale, "cam_to_world": poses}

    return truth


def _depth_at(depth: np.ndarray, hw) -> tuple[np.ndarray, bool]:
    """``depth`` (T,h,w) at the ground truth's (H,W): unchanged when equal, else resized bilinearly."""
    if depth.shape[1:] == tuple(hw):
        return depth, False
    import cv2

    return np.stack([cv2.resize(d, (hw[1], hw[0]), interpolation=cv2.INTER_LINEAR) for d in depth]), True


def score_run(run_dir: Path, model, opts, log=lambda msg: None) -> dict:
    """Score the run in ``run_dir`` (its ``predictions.npz``) and random weights of ``model``'s architecture on
    the same input frames against ``examples/synthetic_room/ground_truth.npz``."""

    gt = load_demo_sequence(DEMO_SEQUENCE_DIR)
    T, H, W = gt["depth"].shape
    with np.load(run_dir / "predictions.npz") as z:
        depth, c2w = z["depth"], z["cam_to_world"]
    if depth.shape[0] != T or c2w.shape != (T, 4, 4):
        raise RuntimeError(f"the run gave {depth.shape[0]} frames for {T} ground-truth frames")
    if opts.size == H == W and depth.shape[1:] != (H, W):
        raise RuntimeError(f"the run's depth is {depth.shape[1:]} at size {opts.size}, not the frames' {(H, W)}")
    # Random weights of the same architecture on exactly the frames the run read (same preprocessing).
    images = load_images([str(f) for f in gt["frame_files"]], size=opts.size, square_ok=opts.square_ok)
    assert images.shape[1:3] == depth.shape[1:], (images.shape, depth.shape)
    log("demo: random weights of the same architecture on the same frames")
    rnd = ttsa3r_jax.Model(model.cfg, random_weights(model.cfg, images.shape[1:3]))
    rp = stream_like_the_run(rnd, images, opts)
    trained_depth, resized = _depth_at(np.asarray(depth, np.float32), (H, W))
    random_depth, _ = _depth_at(np.asarray(rp["depth"], np.float32), (H, W))
    trained = score(trained_depth, c2w, gt)
    return dict(
        sequence=dict(
            path=str(DEMO_SEQUENCE_DIR),
            frames=T,
            height=H,
            width=W,
            seed=gt["seed"],
            trajectory=gt["trajectory"],
            stride=gt["stride"],
        ),
        update=opts.spec.update,
        size=opts.size,
        model_input_hw=list(depth.shape[1:]),
        depth_resized_to_ground_truth=resized,
        conventions="depth: one median scale (median gt / median prediction over the sequence), then Abs Rel = "
        "mean |d - gt| / gt and delta = fraction with max(d/gt, gt/d) < 1.25, over all valid pixels "
        "(overall) or a frame's pixels; camera_error_m: camera-centre distance after a Sim(3) "
        "Umeyama alignment of the predicted centres onto the ground truth's (first camera as world "
        "frame); ate_m: their RMS; ate_pct: in % of the largest distance between two ground-truth "
        "camera centres",
        extent_m=trained["extent_m"],
        trained=dict(model="bundled default model (examples/default_model), converted from its .pth", **trained),
        random=dict(
            model="random weights of the same architecture (random_params seed 0, jitted)",
            **score(random_depth, rp["cam_to_world"], gt),
        ),
    )


def stream_like_the_run(model, images: np.ndarray, opts) -> dict:
    """``depth`` and ``cam_to_world`` of ``model`` on ``images``, through the streaming :class:`Reconstructor`
    with the run's options and chunks, so the run's compiled chunk programs serve it (the weights are
    arguments); equal to ``reconstruct`` with the same options (tests/test_streaming.py)."""

    rec = reconstructor_for(model, opts)
    parts = [rec.push_chunk(images[i : i + opts.chunk_size]) for i in range(0, len(images), opts.chunk_size)]
    return {k: np.concatenate([np.asarray(p[k]) for p in parts]) for k in ("depth", "cam_to_world")}


def random_weights(cfg, hw, seed: int = 0):
    """``random_params(cfg, seed, hw)`` under ``jax.jit``: equal to the eager call to float32 rounding (6e-8
    measured), and compiled once into the persistent cache instead of ~20 s of eager initialisation per demo."""
    import functools

    import jax

    return jax.jit(functools.partial(random_params, cfg, seed, tuple(int(v) for v in hw)))()


def format_metrics(m: dict) -> str:
    """The demo's table: per frame and overall, the trained model beside random weights."""
    seq, tr, rn = m["sequence"], m["trained"], m["random"]
    lines = [
        f"sequence {Path(seq['path']).name}: {seq['frames']} frames {seq['width']}x{seq['height']}, held-out "
        f"seed {seq['seed']} ({seq['trajectory']} trajectory, frame stride {seq['stride']}), update "
        f"{m['update']}",
        "depth after one median scale for the sequence (trained x{:.3f}, random x{:.3f}){}; camera error after a "
        "Sim(3) alignment".format(
            tr["median_scale"],
            rn["median_scale"],
            ", resized to the ground truth" if m["depth_resized_to_ground_truth"] else "",
        ),
        "",
        f"{'':>5}  {'trained default model':^30}  |  {'random weights, same architecture':^33}",
        f"{'frame':>5}  {'Abs Rel':>8} {'delta<1.25':>10} {'cam err m':>10}  |  "
        f"{'Abs Rel':>8} {'delta<1.25':>10} {'cam err m':>10}",
    ]
    for a, b in zip(tr["per_frame"], rn["per_frame"]):
        lines.append(
            f"{a['frame']:>5}  {a['abs_rel']:>8.3f} {a['delta']:>10.3f} {a['camera_error_m']:>10.3f}  |  "
            f"{b['abs_rel']:>8.3f} {b['delta']:>10.3f} {b['camera_error_m']:>10.3f}"
        )
    lines.append(
        f"{'all':>5}  {tr['abs_rel']:>8.3f} {tr['delta']:>10.3f} {tr['ate_m']:>10.3f}  |  "
        f"{rn['abs_rel']:>8.3f} {rn['delta']:>10.3f} {rn['ate_m']:>10.3f}"
    )
    lines.append(
        f"ATE (Sim(3)): trained {tr['ate_m']:.3f} m = {tr['ate_pct']:.1f} % of the {m['extent_m']:.2f} m "
        f"trajectory extent; random {rn['ate_m']:.3f} m = {rn['ate_pct']:.1f} %"
    )
    return "\n".join(lines)
