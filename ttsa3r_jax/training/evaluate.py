"""Held-out evaluation on synthetic sequences through the inference API (any update rule).

Metrics per sequence (:mod:`ttsa3r_jax.eval.sequence_metrics`): depth Abs Rel and delta < 1.25 after ONE median
scale for the whole sequence (the model's depth is z of ``pts3d_in_self_view``), per frame and overall, and the
trajectory ATE after a Sim(3) Umeyama alignment, also in percent of the trajectory's extent.
The summary is the mean over the sequences, each with its standard error (``*_se``).

    python -m ttsa3r_jax.training.evaluate [--model PATH] [--frames 16] [--sequences 32] [--update cut3r ...]

The bundled demo sequence ``ttsa3r_jax/examples/synthetic_room/`` (what ``ttsa3r demo`` scores) is one held-out
sequence rendered by :func:`ttsa3r_jax.synthetic.clips.write_demo_sequence`:

    python -m ttsa3r_jax.training.evaluate --write-demo-sequence [DIR]
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Iterable

import jax.numpy as jnp
import numpy as np

from ..api import reconstruct
from ..assets import DEMO_SEQUENCE_DIR, GROUND_TRUTH_NAME
from ..eval.sequence_metrics import depth_errors, trajectory_errors
from ..geometry import pose_encoding_to_c2w
from ..loading import Model, load_model
from ..model.network import random_params
from ..synthetic.clips import DEMO_SEQUENCE, TEST_SEED_BASE, render_clip, write_demo_sequence
from .default_model import load_default_model
from .trainer import forward_jit


def lean_predict(model, images) -> dict:
    """Depth and camera-to-world poses of one clip through the training forward (CUT3R's update, no resets)."""
    out = forward_jit(model.params, model.cfg, jnp.asarray(images))
    return dict(
        depth=np.asarray(out["pts3d_in_self_view"][..., 2]),
        cam_to_world=np.asarray(pose_encoding_to_c2w(out["camera_pose"])),
    )


def evaluate_model(
    model,
    seeds: Iterable[int],
    num_frames: int = 16,
    size=(128, 128),
    update: str = "cut3r",
    reset_every: int | None = None,
    stride: int = 2,
    sequences=None,
) -> dict:
    """Run ``model`` (a :class:`ttsa3r_jax.Model`) on synthetic sequences and score them. ``sequences``: already
    rendered sequences (else rendered from ``seeds``: frames 0, stride, 2*stride, ...)."""
    rows = []
    seqs = sequences if sequences is not None else [render_clip(s, num_frames, size, stride=stride) for s in seeds]
    for seq in seqs:
        if update == "cut3r" and reset_every is None:  # the training forward (equal to the API's, tested)
            pred = lean_predict(model, seq["images"])
        else:
            pred = reconstruct(
                model, seq["images"], update=update, reset_every=reset_every, outputs=("depth", "cam_to_world")
            )
        depth, per_frame = depth_errors(pred["depth"], seq["depth"])
        rows.append(
            dict(
                kind=seq.get("kind", ""),
                **depth,
                **trajectory_errors(pred["cam_to_world"], seq["cam_to_world"]),
                per_frame=per_frame,
            )
        )
    summary = {}
    for k in ("abs_rel", "delta", "ate", "ate_pct"):
        values = np.array([r[k] for r in rows], np.float64)
        values = values[np.isfinite(values)]
        summary[k] = float(np.mean(values)) if values.size else float("nan")
        # the standard error of that mean over the sequences (how far another set of seeds may land)
        summary[k + "_se"] = float(np.std(values, ddof=1) / np.sqrt(values.size)) if values.size > 1 else float("nan")
    return dict(summary=summary, sequences=rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--model", default=None, help="checkpoint (.pth) or converted directory (default: the bundled default model)"
    )
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--sequences", type=int, default=32, help="held-out sequences (seeds from TEST_SEED_BASE)")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--update", default="cut3r")
    ap.add_argument("--random-baseline", action="store_true", help="also score the same architecture, random weights")
    ap.add_argument("--per-frame", action="store_true", help="print per-frame depth metrics too")
    ap.add_argument("--json", default=None, help="write the results here")
    ap.add_argument(
        "--write-demo-sequence",
        nargs="?",
        const=str(DEMO_SEQUENCE_DIR),
        default=None,
        metavar="DIR",
        help="only (re)write the bundled demo sequence (default DIR: examples/synthetic_room) and exit",
    )
    args = ap.parse_args(argv)
    if args.write_demo_sequence is not None:
        dst = write_demo_sequence(args.write_demo_sequence)
        print(f"wrote {DEMO_SEQUENCE['num_frames']} frames and {GROUND_TRUTH_NAME} to {dst} ({DEMO_SEQUENCE})")
        return 0
    model = load_default_model() if args.model is None else load_model(args.model)
    seeds = [TEST_SEED_BASE + i for i in range(args.sequences)]
    seqs = [render_clip(s, args.frames, (args.size, args.size), stride=2) for s in seeds]
    results = {"trained": evaluate_model(model, seeds, args.frames, update=args.update, sequences=seqs)}
    if args.random_baseline:
        rnd = Model(model.cfg, random_params(model.cfg, seed=0, hw=(args.size, args.size)))
        results["random"] = evaluate_model(rnd, seeds, args.frames, update=args.update, sequences=seqs)
    for name, res in results.items():
        s = res["summary"]
        print(
            f"{name:8s} depth Abs Rel {s['abs_rel']:.4f} +- {s['abs_rel_se']:.4f}  delta<1.25 {s['delta']:.4f} "
            f"+- {s['delta_se']:.4f}  ATE {s['ate']:.4f} m ({s['ate_pct']:.2f} +- {s['ate_pct_se']:.2f} % of "
            f"extent)  [mean +- standard error over {len(res['sequences'])} sequences]"
        )
        for i, r in enumerate(res["sequences"]):
            print(
                f"  seq {i} ({r['kind']}): Abs Rel {r['abs_rel']:.4f} delta {r['delta']:.4f} ATE {r['ate_pct']:.2f} %"
            )
            if args.per_frame:
                print("    per frame Abs Rel: " + " ".join(f"{f['abs_rel']:.3f}" for f in r["per_frame"]))
                print("    per frame delta:   " + " ".join(f"{f['delta']:.3f}" for f in r["per_frame"]))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
