"""Speed and memory of ``reconstruct``: compile time, seconds per frame, peak RSS, compiled temp memory.

    python benchmarks/bench_reconstruct.py --model tiny_dpt --hw 288x512 --frames 8
    python benchmarks/bench_reconstruct.py --model cut3r_512_dpt --hw 144x512 --frames 4   # random full-size weights

Prints one line per update rule. Timings exclude compilation (the first call) and are the best of --repeats.
"""

from __future__ import annotations

import argparse
import platform
import resource
import time
from pathlib import Path

import jax
import numpy as np

import ttsa3r_jax
from ttsa3r_jax import api, gates
from ttsa3r_jax.config import PRESETS
from ttsa3r_jax.network import random_params
from ttsa3r_jax.recurrent import StepOptions, view_schedule

ROOT = Path(__file__).resolve().parent.parent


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
    p.add_argument("--updates", default="cut3r,ttt3r,ttsa3r")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--sweep", type=int, default=0, help="also time a ttsa3r tau sweep of this many settings")
    args = p.parse_args()
    jax.config.update("jax_default_matmul_precision", "highest")
    h, w = (int(v) for v in args.hw.split("x"))
    print(f"# machine: {platform.machine()} {platform.processor() or ''}, devices: {jax.devices()}, "
          f"jax {jax.__version__}")
    t0 = time.perf_counter()
    model = build(args.model)
    n_params = sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(model.params))
    print(f"# model {args.model}: {n_params:,} parameters, built in {time.perf_counter() - t0:.1f} s, "
          f"RSS {peak_rss_gib():.2f} GiB; input {args.frames} frames of {h}x{w}")
    images = np.random.default_rng(0).uniform(-1, 1, (args.frames, h, w, 3)).astype(np.float32)
    for update in args.updates.split(","):
        t0 = time.perf_counter()
        jax.block_until_ready(dict(ttsa3r_jax.reconstruct(model, images, update=update)))
        first = time.perf_counter() - t0
        best = float("inf")
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(dict(ttsa3r_jax.reconstruct(model, images, update=update)))
            best = min(best, time.perf_counter() - t0)
        print(f"{update:8s} first call {first:7.1f} s (incl. compile)  {best / args.frames:7.3f} s/frame  "
              f"{args.frames / best:6.2f} frames/s  peak RSS {peak_rss_gib():.2f} GiB")
    fn = api._compiled(model.cfg, StepOptions(), False, False)
    frames, resets, _ = view_schedule(args.frames, None)
    mem = fn.lower(model.params, gates.gate_config("ttsa3r"), images, frames, resets,
                   np.ones(args.frames, bool)).compile().memory_analysis()
    if mem is not None:
        print(f"# compiled scan: temp {mem.temp_size_in_bytes / 2**20:.1f} MiB, "
              f"output {mem.output_size_in_bytes / 2**20:.1f} MiB, argument {mem.argument_size_in_bytes / 2**20:.1f} MiB")
    if args.sweep:
        taus = list(np.linspace(0.5, 3.0, args.sweep))
        jax.block_until_ready(dict(ttsa3r_jax.reconstruct_sweep(model, images, tau=taus)))
        t0 = time.perf_counter()
        jax.block_until_ready(dict(ttsa3r_jax.reconstruct_sweep(model, images, tau=taus)))
        dt = time.perf_counter() - t0
        print(f"sweep K={args.sweep}: {dt / args.frames:.3f} s/frame for all K settings "
              f"({dt / args.frames / args.sweep:.3f} s/frame/setting; encoder shared)")


if __name__ == "__main__":
    main()
