"""What a trained run learned, measured on held-out sequences: does its depth depend on the image at all?

    python -m ttsa3r_jax.training.diagnose RUN_DIR [--step K] [--sequences 6] [--prior-sequences 40]

Prints, for the run's checkpoint (latest or ``--step``):

* how far each part of the network moved from its initialisation (relative Frobenius change of the encoder,
  decoders, pose retriever and head weights: a body that barely moved learned little);
* the spread of the predicted log depth across views (per pixel, after one median scale per view) against the
  ground truth's: a model that outputs the same depth image for every view has a spread near 0;
* the correlation of the per-view deviation from the mean depth image with the ground truth's, on the first view
  of each sequence (monocular cues only: the state has seen nothing yet) and on the later views (the state has);
* the fixed-prior baseline: one depth image for every frame (the mean median-normalised log depth of training
  sequences), scored like the model (Abs Rel, delta < 1.25 after one median scale per sequence), beside the model;
* the camera poses against the "no motion" baseline: the mean angle between the predicted and the true rotation
  of each later view relative to the first (a model that predicts no rotation scores the true rotations' mean
  angle), and the ATE in % of the extent against that of a trajectory standing still (which Sim(3) can only
  place at the true centres' mean).
"""

from __future__ import annotations

import argparse

import numpy as np
from flax.traverse_util import flatten_dict

from ..eval.sequence_metrics import depth_errors, trajectory_errors
from ..loading import Model
from ..synthetic.clips import TEST_SEED_BASE, render_clip
from . import trainer as T
from .evaluate import lean_predict

SIZE_DEFAULT = (128, 128)


def weight_change(params, init) -> dict:
    """Relative change ``|p - p0| / |p0|`` per part of the network."""

    parts = {
        "encoder": ("enc_blocks", "patch_embed", "enc_norm"),
        "decoders": ("dec_blocks", "decoder_embed", "dec_norm"),
        "pose retriever": ("pose_retriever",),
        "heads": ("downstream",),
    }
    a, b = flatten_dict(params), flatten_dict(init)
    acc = {name: [0.0, 0.0] for name in parts}
    for key, value in a.items():
        if "ray_map" in key[0]:  # the ray-map encoder: unused at inference, never trained here
            continue
        for name, prefixes in parts.items():
            if key[0].startswith(prefixes):
                x, y = np.asarray(value, np.float64), np.asarray(b[key], np.float64)
                acc[name][0] += float(((x - y) ** 2).sum())
                acc[name][1] += float((y**2).sum())
    return {name: float(np.sqrt(d / n)) for name, (d, n) in acc.items() if n > 0}


def _log_normalised(depth):
    depth = np.maximum(np.asarray(depth, np.float64), 1e-6)
    return np.log(depth / np.median(depth, axis=(-2, -1), keepdims=True))


def _corr(x, y) -> float:
    """Correlation (uncentred: the deviations are already centred); 0 when either has none (a constant map: RMS
    deviation of log depth below 1e-9, float64 rounding)."""
    if min(np.sqrt(np.mean(x**2)), np.sqrt(np.mean(y**2))) < 1e-9:
        return 0.0
    return float((x * y).sum() / np.sqrt((x**2).sum() * (y**2).sum()))


def image_dependence(pred_depth, gt_depth) -> dict:
    """``pred_depth, gt_depth (S, T, H, W)``: spread across views and correlations of the deviations."""
    p, g = _log_normalised(pred_depth), _log_normalised(gt_depth)
    dp, dg = p - p.mean((0, 1)), g - g.mean((0, 1))
    h, w = p.shape[-2:]
    return dict(
        spread_pred=float(p.reshape(-1, h, w).std(0).mean()),
        spread_gt=float(g.reshape(-1, h, w).std(0).mean()),
        corr_all=_corr(dp, dg),
        corr_first_view=_corr(dp[:, 0], dg[:, 0]),
        corr_later_views=_corr(dp[:, 1:], dg[:, 1:]) if p.shape[1] > 1 else float("nan"),
    )


def _relative(c2w) -> np.ndarray:
    c2w = np.asarray(c2w, np.float64)
    return np.linalg.inv(c2w[..., :1, :, :]) @ c2w


def _angle_deg(ra, rb) -> np.ndarray:
    """Angle of ``ra^T rb`` for stacks of rotations ``(..., 3, 3)``, in degrees."""
    cos = (np.trace(np.swapaxes(ra, -1, -2) @ rb, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def pose_dependence(pred_c2w, gt_c2w) -> dict:
    """``pred_c2w, gt_c2w (S, T, 4, 4)``: rotation error of the later views relative to the first (degrees) and
    ATE (% of the extent), each beside the baseline of a camera that does not move."""
    pr, gt = _relative(pred_c2w), _relative(gt_c2w)
    rot = _angle_deg(pr[:, 1:, :3, :3], gt[:, 1:, :3, :3])
    rot_static = _angle_deg(np.broadcast_to(np.eye(3), gt[:, 1:, :3, :3].shape), gt[:, 1:, :3, :3])
    ate, ate_static = [], []
    for p, g in zip(pr, gt):
        e = trajectory_errors(p, g)
        ate.append(e["ate_pct"])
        centres = g[:, :3, 3]  # best Sim(3) of one point: the centres' mean
        ate_static.append(100.0 * np.sqrt(np.mean(np.sum((centres - centres.mean(0)) ** 2, -1))) / e["extent"])
    return dict(
        rot_err_deg=float(rot.mean()),
        rot_err_static_deg=float(rot_static.mean()),
        ate_pct=float(np.nanmean(ate)),
        ate_static_pct=float(np.mean(ate_static)),
    )


def prior_image(num_sequences: int, size=SIZE_DEFAULT, frames: int = 8):
    """The mean median-normalised log depth of training sequences 0.. (seeds the training uses first), as depth."""
    logs = [_log_normalised(render_clip(s, frames, size, stride=2)["depth"]) for s in range(num_sequences)]
    return np.exp(np.mean(logs, axis=(0, 1)))


def diagnose(run_dir, step: int | None = None, sequences: int = 6, frames: int = 8, prior_sequences: int = 40) -> dict:
    tc, cfg, params, step = T.load_run(run_dir, step)
    out = dict(step=step, weight_change=weight_change(params, T.init_state(tc)["params"]))
    model = Model(cfg, params)
    seqs = [render_clip(TEST_SEED_BASE + s, frames, tc.size, stride=2) for s in range(sequences)]
    lean = [lean_predict(model, s["images"]) for s in seqs]
    preds = np.stack([np.asarray(p["depth"]) for p in lean])
    gts = np.stack([s["depth"] for s in seqs])
    out.update(image_dependence(preds, gts))
    out.update(
        pose_dependence(np.stack([p["cam_to_world"] for p in lean]), np.stack([s["cam_to_world"] for s in seqs]))
    )
    prior = prior_image(prior_sequences, tc.size)
    model_err = [depth_errors(p, g)[0] for p, g in zip(preds, gts)]
    prior_err = [depth_errors(np.broadcast_to(prior, g.shape), g)[0] for g in gts]
    for name, errs in (("model", model_err), ("prior", prior_err)):
        out[f"{name}_abs_rel"] = float(np.mean([e["abs_rel"] for e in errs]))
        out[f"{name}_delta"] = float(np.mean([e["delta"] for e in errs]))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ttsa3r_jax.training.diagnose", description=__doc__.split("\n")[0])
    ap.add_argument("run_dir")
    ap.add_argument("--step", type=int, default=None, help="checkpoint step (default: the latest)")
    ap.add_argument("--sequences", type=int, default=6, help="held-out sequences (seeds from 1,500,000)")
    ap.add_argument("--frames", type=int, default=8, help="frames per sequence (every 2nd frame of the path)")
    ap.add_argument("--prior-sequences", type=int, default=40, help="training sequences for the prior image")
    args = ap.parse_args(argv)
    r = diagnose(args.run_dir, args.step, args.sequences, args.frames, args.prior_sequences)
    print(f"{args.run_dir} step {r['step']}")
    print("  weights moved from init: " + ", ".join(f"{k} {v:.3f}" for k, v in r["weight_change"].items()))
    print(f"  log-depth spread across views: predicted {r['spread_pred']:.3f}, ground truth {r['spread_gt']:.3f}")
    print(
        f"  correlation with the ground truth's deviations: first view {r['corr_first_view']:.3f}, later views "
        f"{r['corr_later_views']:.3f}, all {r['corr_all']:.3f}"
    )
    print(
        f"  depth on these sequences: model Abs Rel {r['model_abs_rel']:.3f} / delta {r['model_delta']:.3f}; "
        f"fixed prior image {r['prior_abs_rel']:.3f} / {r['prior_delta']:.3f}"
    )
    print(
        f"  camera rotation error (later views vs the first): {r['rot_err_deg']:.1f} deg; a camera that does not "
        f"turn {r['rot_err_static_deg']:.1f} deg"
    )
    print(f"  ATE: {r['ate_pct']:.1f} % of the extent; a camera that does not move {r['ate_static_pct']:.1f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
