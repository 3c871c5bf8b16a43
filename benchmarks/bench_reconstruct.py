"""Speed and memory of ``reconstruct``: compile time, seconds per frame, peak RSS, compiled temp memory.

    python benchmarks/bench_reconstruct.py --model tiny_dpt --hw 288x512 --frames 8
    python benchmarks/bench_reconstruct.py --model cut3r_512_dpt --hw 144x512 --frames 4   # random full-size weights

Prints one line per update rule. Timings exclude compilation (the first call) and are the best of --repeats.
"""

from __future__ import annotations

import argparse
import functools
import platform
import resource
import time
from pathlib import Path

import jax
import numpy as np

import ttsa3r_jax
from ttsa3r_jax.model.config import PRESETS
from ttsa3r_jax.model.network import random_params

ROOT = Path(__file__).resolve().parent.parent


COMPILE_EVENTS = {
    "/jax/core/compile/jaxpr_trace_duration": "trace",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
    "/jax/core/compile/backend_compile_duration": "XLA compile",
}
COMPILE_SECONDS: dict[str, float] = {}


def _on_event(event, duration, **kwargs):
    if event in COMPILE_EVENTS:
        COMPILE_SECONDS[COMPILE_EVENTS[event]] = COMPILE_SECONDS.get(COMPILE_EVENTS[event], 0.0) + duration


jax.monitoring.register_event_duration_secs_listener(_on_event)


def compile_summary() -> str:
    """Seconds spent tracing, lowering and compiling since the last call (then reset)."""
    text = ", ".join(f"{k} {v:.1f} s" for k, v in COMPILE_SECONDS.items()) or "nothing compiled"
    COMPILE_SECONDS.clear()
    return text


def best_of(fn, repeats: int) -> float:
    """Seconds of the fastest of ``repeats`` calls of ``fn()`` (results are numpy, so each call has finished)."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def peak_rss_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def build(name: str) -> ttsa3r_jax.Model:
    if name in ("tiny_dpt", "tiny_linear"):
        return ttsa3r_jax.load_model(ROOT / "tests" / "fixtures" / f"{name}.pth")
    cfg = PRESETS[name]()
    return ttsa3r_jax.Model(cfg, random_params(cfg))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default="tiny_dpt", choices=["tiny_dpt", "tiny_linear", *PRESETS])
    p.add_argument("--hw", default="288x512", help="HxW of the input frames (multiples of 16)")
    p.add_argument("--frames", type=int, default=8)
    p.add_argument("--updates", default="cut3r,ttt3r,ttsa3r", help="rules to time one by one ('' for none)")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--sweep", type=int, default=0, help="also time a ttsa3r tau sweep of this many settings")
    p.add_argument("--batches", default="", help="also time batches of this many videos, e.g. 1,2,4")
    p.add_argument("--checkpoint", default=None, help="an official .pth or converted directory instead of --model")
    args = p.parse_args()
    jax.config.update("jax_default_matmul_precision", "highest")
    h, w = (int(v) for v in args.hw.split("x"))
    print(
        f"# machine: {platform.machine()} {platform.processor() or ''}, devices: {jax.devices()}, jax {jax.__version__}"
    )
    t0 = time.perf_counter()
    model = ttsa3r_jax.load_model(args.checkpoint) if args.checkpoint else build(args.model)
    n_params = sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(model.params))
    print(
        f"# model {args.checkpoint or args.model}: {n_params:,} parameters, built in {time.perf_counter() - t0:.1f} s, "
        f"RSS {peak_rss_gib():.2f} GiB; input {args.frames} frames of {h}x{w}"
    )
    images = np.random.default_rng(0).uniform(-1, 1, (args.frames, h, w, 3)).astype(np.float32)
    for update in [u for u in args.updates.split(",") if u]:
        compile_summary()
        t0 = time.perf_counter()
        ttsa3r_jax.reconstruct(model, images, update=update)
        first = time.perf_counter() - t0
        best = best_of(functools.partial(ttsa3r_jax.reconstruct, model, images, update=update), args.repeats)
        print(
            f"{update:8s} first call {first:7.1f} s ({compile_summary()})  {best / args.frames:7.3f} s/frame  "
            f"{args.frames / best:6.2f} frames/s  peak RSS {peak_rss_gib():.2f} GiB",
            flush=True,
        )
    if args.batches:
        print("| videos B | s per call | frames/s | frames/s vs B=1 |")
        print("|---|---|---|---|")
        base = None
        for b in (int(v) for v in args.batches.split(",")):
            batch = np.stack([np.roll(images, i, axis=0) for i in range(b)])
            lengths = [args.frames] * b
            ttsa3r_jax.reconstruct(model, batch, update="ttsa3r", lengths=lengths)
            call = functools.partial(ttsa3r_jax.reconstruct, model, batch, update="ttsa3r", lengths=lengths)
            best = best_of(call, args.repeats)
            fps = b * args.frames / best
            base = base or fps
            print(f"| {b} | {best:.2f} | {fps:.3f} | {fps / base:.2f}x |", flush=True)
    if args.sweep:
        taus = list(np.linspace(0.5, 3.0, args.sweep))
        ttsa3r_jax.reconstruct(model, images, update="ttsa3r")
        one = best_of(lambda: ttsa3r_jax.reconstruct(model, images, update="ttsa3r"), args.repeats)
        ttsa3r_jax.reconstruct_sweep(model, images, tau=taus)
        dt = best_of(lambda: ttsa3r_jax.reconstruct_sweep(model, images, tau=taus), args.repeats)
        print(
            f"sweep K={args.sweep}: {dt / args.frames:.3f} s/frame for all K settings, one run "
            f"{one / args.frames:.3f} s/frame: {dt / one:.2f}x one run (encoder shared)"
        )


if __name__ == "__main__":
    main()
