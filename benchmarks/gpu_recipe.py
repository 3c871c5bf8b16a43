"""Train the bundled default model's architecture on an accelerator in one ~8-minute run, then score it.

    python benchmarks/gpu_recipe.py --out /tmp/gpu_run            # the "small-gpu" recipe, time-boxed
    python benchmarks/gpu_recipe.py --out /tmp/dry --dry-run       # CPU, 2 steps at 32x32: the same code path

The recipe is ``ttsa3r train --config small-gpu`` (``ttsa3r_jax/training/recipes.py``): 128 clips of 4 views per
step, 13,500 steps, 50x the views of the bundled default's CPU training. Training stops at ``--minutes`` (the
latest checkpoint is kept, every 500 steps), the final parameters are written as an official-layout ``.pth``
(``training/default_model.export``, read back bit for bit; at most 16 MiB, else the run fails), and
``training/evaluate.py``'s held-out numbers are printed for it (``--sequences`` synthetic sequences).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

MAX_BYTES = 16 * 2**20


class _TimeUp(Exception):
    pass


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="new directory: run/, model/, result.json")
    ap.add_argument("--minutes", type=float, default=6.5, help="training stops after this (the score follows)")
    ap.add_argument("--sequences", type=int, default=16, help="held-out sequences scored")
    ap.add_argument("--dry-run", action="store_true", help="CPU, 32x32, 2 steps of 1 clip of 2 views, 1 sequence")
    args = ap.parse_args(argv)
    if args.dry_run:
        import os

        os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax

    from ttsa3r_jax.loading import load_model
    from ttsa3r_jax.synthetic.clips import TEST_SEED_BASE
    from ttsa3r_jax.training import default_model, evaluate, trainer
    from ttsa3r_jax.training import recipes as R

    overrides = {}
    if args.dry_run:
        overrides = dict(size=(32, 32), batch_size=1, clip_len=2, steps=2, warmup=1, ckpt_every=1, val_sequences=0)
    tc = R.train_config("small-gpu", **overrides)
    out = Path(args.out)
    t0 = time.perf_counter()
    deadline = t0 + 60 * args.minutes

    def on_step(step, row):
        if time.perf_counter() > deadline:
            raise _TimeUp

    try:
        trainer.train(tc, out / "run", progress=False, on_step=on_step)
        stopped = "all steps"
    except _TimeUp:
        stopped = f"time box of {args.minutes:g} min"
    train_s = time.perf_counter() - t0
    recipe, cfg, params, step = trainer.load_run(out / "run")
    meta = {"source": "benchmarks/gpu_recipe.py", "recipe": json.loads(recipe.to_json()), "steps": step}
    default_model.export(params, cfg, out / "model", meta=meta)
    pth = out / "model" / default_model.DEFAULT_MODEL.name
    size = pth.stat().st_size
    if size > MAX_BYTES:
        print(f"gpu_recipe: error: {pth} is {size / 2**20:.1f} MiB (> 16 MiB)", file=sys.stderr)
        return 1
    model = load_model(pth, encoder_fp16_rope=cfg.encoder_fp16_rope)
    n, frames = (1, 3) if args.dry_run else (args.sequences, 16)
    scores = evaluate.evaluate_model(
        model, [TEST_SEED_BASE + i for i in range(n)], num_frames=frames, size=tuple(recipe.size)
    )["summary"]
    result = {
        "device": str(jax.devices()[0]),
        "steps": step,
        "of_steps": recipe.steps,
        "stopped": stopped,
        "train_s": train_s,
        "steps_per_s": step / train_s if train_s else None,
        "checkpoint": str(pth),
        "checkpoint_mib": size / 2**20,
        "held_out": scores,
    }
    (out / "result.json").write_text(json.dumps(result, indent=1, default=float) + "\n")
    print(json.dumps(result, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
