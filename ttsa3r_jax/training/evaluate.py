"""Held-out evaluation on synthetic sequences through the inference API (any update rule).

Metrics per sequence: depth Abs Rel and delta < 1.25 after ONE median scale for the whole sequence (the model's
depth is z of ``pts3d_in_self_view``), per frame and overall, and the trajectory ATE after a Sim(3) Umeyama
alignment (``ttsa3r_jax.eval.pose_metrics``), also in percent of the trajectory's extent (the largest distance
between two ground-truth camera centres).
The summary is the mean over the sequences, each with its standard error (``*_se``).

    python -m ttsa3r_jax.training.evaluate [--model DIR] [--frames 16] [--sequences 32] [--update cut3r ...]

The bundled demo sequence ``ttsa3r_jax/examples/synthetic_room/`` (PNG frames + ``ground_truth.npz``, what
``ttsa3r demo`` scores) is one held-out sequence rendered by :func:`write_demo_sequence`:

    python -m ttsa3r_jax.training.evaluate --write-demo-sequence [DIR]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Iterable, Optional

import numpy as np

from .trainer import VAL_SEED_BASE

TEST_SEED_BASE = VAL_SEED_BASE + 500_000  # never seen in training nor used for validation during training


def depth_errors(pred_depth, gt_depth):
    """``(overall, per_frame)`` Abs Rel and delta<1.25 after one median scale (gt / pred medians)."""
    pred = np.asarray(pred_depth, np.float64)
    gt = np.asarray(gt_depth, np.float64)
    mask = gt > 0
    scale = np.median(gt[mask]) / max(float(np.median(pred[mask])), 1e-12)
    p = np.maximum(pred * scale, 1e-5)

    def metrics(pp, gg):
        return dict(abs_rel=float(np.mean(np.abs(pp - gg) / gg)),
                    delta=float(np.mean(np.maximum(pp / gg, gg / pp) < 1.25)))

    per_frame = [metrics(p[t][mask[t]], gt[t][mask[t]]) for t in range(len(gt))]
    return dict(metrics(p[mask], gt[mask]), scale=float(scale)), per_frame


def _in_first_camera(c2w) -> np.ndarray:
    """Camera-to-world poses re-expressed in the first camera's frame (the model's world frame), float64."""
    c2w = np.asarray(c2w, np.float64)
    return np.linalg.inv(c2w[0]) @ c2w


def trajectory_errors(pred_c2w, gt_c2w):
    from ..eval.pose_metrics import evaluate_poses

    gt = _in_first_camera(gt_c2w)
    centres = gt[:, :3, 3]
    extent = float(np.max(np.linalg.norm(centres[:, None] - centres[None], axis=-1)))
    res = evaluate_poses(np.asarray(pred_c2w, np.float64), gt)
    pct = 100.0 * res.ate / extent if extent > 0 and np.isfinite(res.ate) else float("nan")
    return dict(ate=float(res.ate), ate_pct=float(pct), extent=extent)


def aligned_position_errors(pred_c2w, gt_c2w) -> np.ndarray:
    """Per-frame camera-centre error (metres) after the Sim(3) Umeyama alignment of the predicted centres onto the
    ground truth's (first camera as world frame, as :func:`trajectory_errors`); its RMS is the ATE."""
    from ..eval.pose_metrics import umeyama_alignment

    gt = _in_first_camera(gt_c2w)
    est = np.asarray(pred_c2w, np.float64)[:, :3, 3]
    r, t, s = umeyama_alignment(est, gt[:, :3, 3], with_scale=True)
    return np.linalg.norm(gt[:, :3, 3] - ((s * est) @ r.T + t), axis=1)


# ---------------------------------------------------------------------------------------------------------------
# the bundled demo sequence (examples/synthetic_room): one held-out sequence with its ground truth

#: how ``examples/synthetic_room`` is rendered: ``render_clip(seed, num_frames, size, stride, trajectory=...)``
DEMO_SEQUENCE = dict(seed=TEST_SEED_BASE + 1001, num_frames=16, size=(128, 128), stride=2, trajectory="walk")
DEMO_SEQUENCE_DIR = Path(__file__).resolve().parent.parent / "examples" / "synthetic_room"
GROUND_TRUTH_NAME = "ground_truth.npz"


def _frame_file(i: int) -> str:
    return f"frame_{i:03d}.png"


def render_demo_sequence() -> dict:
    """The demo sequence rendered afresh: ``images`` (T,H,W,3) float32 in [-1, 1], ``frames`` (T,H,W,3) uint8
    (what the PNGs hold: ``round((image + 1) * 127.5)``), ``depth``, ``cam_to_world``, ``intrinsics`` (float32),
    ``seed``, ``trajectory``, ``stride``."""
    from .trainer import render_clip

    d = DEMO_SEQUENCE
    seq = render_clip(d["seed"], d["num_frames"], d["size"], stride=d["stride"], trajectory=d["trajectory"])
    frames = np.clip(np.rint((seq["images"].astype(np.float64) + 1.0) * 127.5), 0, 255).astype(np.uint8)
    return dict(seq, frames=frames, seed=d["seed"], trajectory=d["trajectory"], stride=d["stride"])


def write_demo_sequence(dst=DEMO_SEQUENCE_DIR) -> Path:
    """Write the demo sequence into ``dst``: ``frame_000.png`` ... (RGB, 8 bit) and ``ground_truth.npz``
    (compressed: ``depth`` (T,H,W) metres along the camera z, ``cam_to_world`` (T,4,4) OpenCV axes,
    ``intrinsics`` (T,3,3), ``seed``, ``trajectory``, ``stride``). Other files in ``dst`` (its README) are kept;
    stale frames are removed. Deterministic: the same seed gives the same pixels and arrays."""
    from PIL import Image

    dst = Path(dst)
    dst.mkdir(parents=True, exist_ok=True)
    seq = render_demo_sequence()
    for old in dst.glob("frame_*.png"):
        old.unlink()
    for i, frame in enumerate(seq["frames"]):
        Image.fromarray(frame).save(dst / _frame_file(i), optimize=True)
    np.savez_compressed(dst / GROUND_TRUTH_NAME, depth=seq["depth"], cam_to_world=seq["cam_to_world"],
                        intrinsics=seq["intrinsics"], seed=np.int64(seq["seed"]),
                        trajectory=np.array(seq["trajectory"]), stride=np.int64(seq["stride"]))
    return dst


def load_demo_sequence(src=DEMO_SEQUENCE_DIR) -> dict:
    """The bundled demo sequence: ``frames`` (T,H,W,3) uint8 from the PNGs, ``images`` in [-1, 1] (the model
    input, ``(u8 / 255 - 0.5) / 0.5``), ``frame_files`` and the arrays of ``ground_truth.npz``."""
    from PIL import Image

    src = Path(src)
    files = sorted(src.glob("frame_*.png"))
    if not files or not (src / GROUND_TRUTH_NAME).is_file():
        raise FileNotFoundError(f"no demo sequence in {src} (expected frame_*.png and {GROUND_TRUTH_NAME})")
    frames = np.stack([np.asarray(Image.open(f).convert("RGB")) for f in files])
    with np.load(src / GROUND_TRUTH_NAME) as z:
        gt = {k: z[k] for k in z.files}
    out = dict(frames=frames, images=(frames.astype(np.float32) / np.float32(255.0) - np.float32(0.5))
               / np.float32(0.5), frame_files=files, depth=gt["depth"], cam_to_world=gt["cam_to_world"],
               intrinsics=gt["intrinsics"], seed=int(gt["seed"]), trajectory=str(gt["trajectory"]),
               stride=int(gt["stride"]))
    if out["depth"].shape != frames.shape[:3]:
        raise ValueError(f"{src}: depth {out['depth'].shape} does not match the frames {frames.shape[:3]}")
    return out


def _lean_predict(model, images) -> dict:
    import jax.numpy as jnp

    from ..geometry import pose_encoding_to_c2w
    from .trainer import _forward_jit

    out = _forward_jit(model.params, model.cfg, jnp.asarray(images))
    return dict(depth=np.asarray(out["pts3d_in_self_view"][..., 2]),
                cam_to_world=np.asarray(pose_encoding_to_c2w(out["camera_pose"])))


def evaluate_model(model, seeds: Iterable[int], num_frames: int = 16, size=(128, 128), update: str = "cut3r",
                   reset_every: Optional[int] = None, stride: int = 2, sequences=None) -> dict:
    """Run ``model`` (a :class:`ttsa3r_jax.Model`) on synthetic sequences and score them. ``sequences``: already
    rendered sequences (else rendered from ``seeds``: frames 0, stride, 2*stride, ...)."""
    import ttsa3r_jax

    from .trainer import render_clip

    rows = []
    seqs = sequences if sequences is not None else [render_clip(s, num_frames, size, stride=stride) for s in seeds]
    for seq in seqs:
        if update == "cut3r" and reset_every is None:  # the training forward (equal to the API's, tested)
            pred = _lean_predict(model, seq["images"])
        else:
            pred = ttsa3r_jax.reconstruct(model, seq["images"], update=update, reset_every=reset_every,
                                          outputs=("depth", "cam_to_world"))
        depth, per_frame = depth_errors(pred["depth"], seq["depth"])
        rows.append(dict(kind=seq.get("kind", ""), **depth, **trajectory_errors(pred["cam_to_world"],
                                                                                 seq["cam_to_world"]),
                         per_frame=per_frame))
    summary = {}
    for k in ("abs_rel", "delta", "ate", "ate_pct"):
        values = np.array([r[k] for r in rows], np.float64)
        values = values[np.isfinite(values)]
        summary[k] = float(np.mean(values)) if values.size else float("nan")
        # the standard error of that mean over the sequences (how far another set of seeds may land)
        summary[k + "_se"] = float(np.std(values, ddof=1) / np.sqrt(values.size)) if values.size > 1 else float("nan")
    return dict(summary=summary, sequences=rows)


def main(argv=None) -> int:
    import ttsa3r_jax
    from ..model.network import random_params
    from .default_model import DEFAULT_DIR

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=str(DEFAULT_DIR))
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--sequences", type=int, default=32,
                    help="held-out sequences (seeds from TEST_SEED_BASE; the first 8 were the table's until 2026-12-18)")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--update", default="cut3r")
    ap.add_argument("--random-baseline", action="store_true", help="also score the same architecture, random weights")
    ap.add_argument("--per-frame", action="store_true", help="print per-frame depth metrics too")
    ap.add_argument("--json", default=None, help="write the results here")
    ap.add_argument("--write-demo-sequence", nargs="?", const=str(DEMO_SEQUENCE_DIR), default=None, metavar="DIR",
                    help="only (re)write the bundled demo sequence (default DIR: examples/synthetic_room) and exit")
    args = ap.parse_args(argv)
    if args.write_demo_sequence is not None:
        dst = write_demo_sequence(args.write_demo_sequence)
        print(f"wrote {DEMO_SEQUENCE['num_frames']} frames and {GROUND_TRUTH_NAME} to {dst} ({DEMO_SEQUENCE})")
        return 0
    model = ttsa3r_jax.load_model(args.model)
    seeds = [TEST_SEED_BASE + i for i in range(args.sequences)]
    from .trainer import render_clip
    seqs = [render_clip(s, args.frames, (args.size, args.size), stride=2) for s in seeds]
    results = {"trained": evaluate_model(model, seeds, args.frames, update=args.update, sequences=seqs)}
    if args.random_baseline:
        rnd = ttsa3r_jax.Model(model.cfg, random_params(model.cfg, seed=0, hw=(args.size, args.size)))
        results["random"] = evaluate_model(rnd, seeds, args.frames, update=args.update, sequences=seqs)
    for name, res in results.items():
        s = res["summary"]
        print(f"{name:8s} depth Abs Rel {s['abs_rel']:.4f} +- {s['abs_rel_se']:.4f}  delta<1.25 {s['delta']:.4f} "
              f"+- {s['delta_se']:.4f}  ATE {s['ate']:.4f} m ({s['ate_pct']:.2f} +- {s['ate_pct_se']:.2f} % of "
              f"extent)  [mean +- standard error over {len(res['sequences'])} sequences]")
        for i, r in enumerate(res["sequences"]):
            print(f"  seq {i} ({r['kind']}): Abs Rel {r['abs_rel']:.4f} delta {r['delta']:.4f} "
                  f"ATE {r['ate_pct']:.2f} %")
            if args.per_frame:
                print("    per frame Abs Rel: " + " ".join(f"{f['abs_rel']:.3f}" for f in r["per_frame"]))
                print("    per frame delta:   " + " ".join(f"{f['delta']:.3f}" for f in r["per_frame"]))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
