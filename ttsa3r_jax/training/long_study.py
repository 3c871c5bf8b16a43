"""Long-sequence study: a model trained on short clips, run on long looping synthetic sequences with each state
update rule (cut3r, ttt3r, ttsa3r, and cut3r with periodic resets); depth Abs Rel and ATE against length.

    python -m ttsa3r_jax.training.long_study [--model PATH] [--lengths 32 64 128 256 512] [--out DIR]

Writes ``study.json``, ``study.md`` (a table) and ``study.png`` into ``--out``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from ..api import reconstruct, reconstruct_sweep
from ..eval.sequence_metrics import depth_errors, trajectory_errors
from ..loading import load_model
from ..synthetic.clips import TEST_SEED_BASE, render_clip
from .default_model import load_default_model

RULES = ("cut3r", "ttt3r", "ttsa3r")


def run_study(
    model,
    lengths,
    size=(128, 128),
    reset_every: int = 16,
    seed: int = TEST_SEED_BASE + 100,
    trajectory: str = "loop",
    log=print,
) -> list:
    rows = []
    for n in lengths:
        seq = render_clip(seed, n, size, stride=1, trajectory=trajectory)
        sweep = reconstruct_sweep(model, seq["images"], update=list(RULES), outputs=("depth", "cam_to_world"))
        runs = {
            rule: (np.asarray(sweep["depth"][k]), np.asarray(sweep["cam_to_world"][k])) for k, rule in enumerate(RULES)
        }
        reset = reconstruct(
            model, seq["images"], update="cut3r", reset_every=reset_every, outputs=("depth", "cam_to_world")
        )
        runs[f"cut3r reset {reset_every}"] = (np.asarray(reset["depth"]), np.asarray(reset["cam_to_world"]))
        for name, (depth, c2w) in runs.items():
            d, _ = depth_errors(depth, seq["depth"])
            t = trajectory_errors(c2w, seq["cam_to_world"])
            rows.append(
                dict(frames=n, method=name, abs_rel=d["abs_rel"], delta=d["delta"], ate=t["ate"], ate_pct=t["ate_pct"])
            )
            log(
                f"{n:4d} frames  {name:16s} Abs Rel {d['abs_rel']:.4f}  delta {d['delta']:.4f}  "
                f"ATE {t['ate']:.4f} ({t['ate_pct']:.1f} %)"
            )
    return rows


def write_outputs(rows, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "study.json").write_text(json.dumps(rows, indent=1))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    lengths = sorted({r["frames"] for r in rows})
    lines = [
        "| frames | " + " | ".join(f"{m} Abs Rel / ATE %" for m in methods) + " |",
        "|---|" + "---|" * len(methods),
    ]
    for n in lengths:
        cells = []
        for m in methods:
            r = next(r for r in rows if r["frames"] == n and r["method"] == m)
            cells.append(f"{r['abs_rel']:.3f} / {r['ate_pct']:.1f}")
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    (out / "study.md").write_text("\n".join(lines) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for m in methods:
        rs = sorted((r for r in rows if r["method"] == m), key=lambda r: r["frames"])
        axes[0].plot([r["frames"] for r in rs], [r["abs_rel"] for r in rs], "o-", label=m)
        axes[1].plot([r["frames"] for r in rs], [r["ate_pct"] for r in rs], "o-", label=m)
    for ax, title in zip(axes, ("depth Abs Rel (median scaled)", "ATE (% of trajectory extent)")):
        ax.set_xscale("log", base=2)
        ax.set_xlabel("sequence length (frames)")
        ax.set_title(title)
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(out / "study.png", dpi=90)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--model", default=None, help="checkpoint or converted directory (default: the bundled default model)"
    )
    ap.add_argument("--lengths", type=int, nargs="+", default=[32, 64, 128, 256, 512])
    ap.add_argument("--reset-every", type=int, default=16)
    ap.add_argument("--out", default="long_study")
    args = ap.parse_args(argv)
    model = load_default_model() if args.model is None else load_model(args.model)
    rows = []
    for n in args.lengths:  # write after every length, so a cut-short study keeps what it measured
        rows += run_study(model, [n], reset_every=args.reset_every)
        write_outputs(rows, Path(args.out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
