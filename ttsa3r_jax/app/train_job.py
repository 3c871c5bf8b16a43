"""``ttsa3r train --config NAME --out DIR [--steps N] [--stop-at K] [--resume] [--init-from RUN[@STEP]]``:
train CUT3R on synthetic scenes."""

from __future__ import annotations

import argparse

from ..errors import UserError
from ..training.recipes import TRAIN_PRESETS, TrainConfig, train_config
from ..training.trainer import train
from .options import positive_int as _positive


def add_train_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "train",
        help="train a small CUT3R on synthetic scenes (CPU-sized configs)",
        description="Train a CUT3R model of the official architecture on procedural synthetic sequences with "
        "exact ground truth: the recurrent scan is differentiated through (truncated at the clip "
        "length), AdamW with warm-up + cosine decay and global-norm clipping, orbax checkpoints "
        "(DIR/checkpoints, keep-last-K, exact resume), DIR/metrics.csv, DIR/loss.png and held-out "
        "validation every N steps.",
    )
    p.add_argument("--config", required=True, choices=sorted(TRAIN_PRESETS), help="training recipe")
    p.add_argument("--out", required=True, metavar="DIR", help="run directory (new, or an earlier run with --resume)")
    p.add_argument(
        "--steps",
        type=_positive,
        default=None,
        metavar="N",
        help="total optimisation steps (default: the recipe's; on --resume it may extend the run, "
        "which stretches the cosine schedule)",
    )
    p.add_argument(
        "--stop-at",
        type=_positive,
        default=None,
        metavar="K",
        help="stop after step K, as if interrupted (checkpoint written; the schedule still spans the "
        "recipe's steps, and --resume continues it)",
    )
    p.add_argument("--resume", action="store_true", help="continue the run in DIR from its latest checkpoint")
    p.add_argument(
        "--init-from",
        default=None,
        metavar="RUN[@STEP]",
        help="start from the parameters of another run of the same model (its latest checkpoint, or "
        "STEP) or of a model of that architecture (a .pth or converted directory, e.g. the "
        "bundled ttsa3r_jax/examples/default_model/cut3r_small_synthetic.pth); the optimizer, "
        "schedule and data start afresh",
    )
    p.add_argument("--batch-size", type=_positive, default=None, metavar="B", help="override the recipe's batch")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(_ttsa3r_handler=run_train)
    return p


def run_train(args) -> int:
    from pathlib import Path

    overrides = {}
    if args.steps is not None:
        overrides["steps"] = args.steps
    if args.batch_size is not None:
        overrides["batch_size"] = args.batch_size
    if args.init_from is not None:
        if args.resume:
            raise UserError("--init-from starts a new run; it cannot be combined with --resume")
        overrides["init_from"] = args.init_from
    out = Path(args.out)
    if args.resume:
        cfg_path = out / "train_config.json"
        if not cfg_path.is_file():
            raise FileNotFoundError(f"--resume: {out} holds no run (train_config.json missing)")
        tc = TrainConfig.from_json(cfg_path.read_text())
        if args.steps is not None:
            tc = TrainConfig(**{**tc.__dict__, "steps": args.steps})
    else:
        tc = train_config(args.config, **overrides)
    result = train(tc, out, resume=args.resume, stop_at=args.stop_at, progress=not args.quiet)
    m = result["metrics"]
    if m:
        extra = "".join(f", {k} {m[k]:.4g}" for k in ("val_loss", "val_abs_rel", "val_delta", "val_ate_pct") if k in m)
        print(f"step {m['step']}: loss {m['loss']:.4g}{extra}")
    print(f"run directory: {out.resolve()}")
    return 0
