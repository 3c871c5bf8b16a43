"""The CPU attention kernel against XLA's attention: alone at the released model's shapes, and the whole step.

    python benchmarks/attention_kernel.py                      # the attentions alone (seconds)
    python benchmarks/attention_kernel.py --step 144x512 --outputs all   # + one in-process A/B of reconstruct

Both variants run in this process, called alternately (best of --repeats), so the ratios hold on a noisy machine.
The step A/B runs two configs, ``attention="xla"`` and ``"auto"`` (each its own compiled program), on the
released 512-DPT architecture with random weights, ttsa3r, --frames random frames, and prints the largest output
differences (float32 roundings of another summation order).
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

import ttsa3r_jax
from ttsa3r_jax.kernels import attention as kernel
from ttsa3r_jax.model import layers
from ttsa3r_jax.model.config import PRESETS
from ttsa3r_jax.model.network import random_params

SHAPES = {  # (queries, keys, heads, channels per head): where the released model runs them
    "encoder 512x384": (768, 768, 16, 64),
    "encoder 512x144": (288, 288, 16, 64),
    "state self-attention": (768, 768, 12, 64),
    "state reads image 512x144": (768, 289, 12, 64),
    "image reads state 512x144": (288, 768, 12, 64),
}


def _best(fns: dict, args, repeats: int) -> dict:
    best = {name: float("inf") for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t = time.perf_counter()
            jax.block_until_ready(fn(*args))
            best[name] = min(best[name], time.perf_counter() - t)
    return best


def attentions_alone(repeats: int) -> None:
    print("| attention | queries x keys, heads x channels | XLA ms | kernel ms | speed-up |")
    print("|---|---|---|---|---|")
    rng = np.random.default_rng(0)
    for name, (nq, nk, heads, dh) in SHAPES.items():
        q, k, v = (jax.numpy.asarray(rng.normal(size=(n, heads, dh)).astype(np.float32)) for n in (nq, nk, nk))
        scale = dh**-0.5

        def xla(q, k, v, scale=scale):
            return layers.attention(q, k, v, scale, need_logits=False, impl="xla")[0]

        fns = {"xla": jax.jit(xla), "kernel": jax.jit(lambda q, k, v, scale=scale: kernel.attention(q, k, v, scale))}
        for fn in fns.values():
            jax.block_until_ready(fn(q, k, v))
        best = _best(fns, (q, k, v), repeats)
        print(
            f"| {name} | {nq} x {nk}, {heads} x {dh} | {1e3 * best['xla']:.1f} | {1e3 * best['kernel']:.1f} | "
            f"{best['xla'] / best['kernel']:.2f}x |",
            flush=True,
        )


def whole_step(hw: str, outputs, frames: int, repeats: int) -> None:
    h, w = (int(v) for v in hw.split("x"))
    cfg = PRESETS["cut3r_512_dpt"]()
    params = random_params(cfg)
    models = {mode: ttsa3r_jax.Model(cfg.replace(attention=mode), params) for mode in ("xla", "auto")}
    images = np.random.default_rng(0).uniform(-1, 1, (frames, h, w, 3)).astype(np.float32)
    results, best = {}, {}
    for mode in ("xla", "auto"):  # first calls (compile)
        t = time.perf_counter()
        results[mode] = {
            k: np.asarray(v) for k, v in ttsa3r_jax.reconstruct(models[mode], images, "ttsa3r", outputs=outputs).items()
        }
        print(f"{mode}: first call {time.perf_counter() - t:.1f} s", flush=True)
        best[mode] = float("inf")
    for _ in range(repeats):
        for mode in best:
            t = time.perf_counter()
            jax.block_until_ready(dict(ttsa3r_jax.reconstruct(models[mode], images, "ttsa3r", outputs=outputs)))
            best[mode] = min(best[mode], (time.perf_counter() - t) / frames)
    for key, ref in results["xla"].items():
        if np.issubdtype(ref.dtype, np.floating):
            diff = np.abs(results["auto"][key] - ref).max()
            print(f"  {key}: max abs difference {diff:.2e} (max |value| {np.abs(ref).max():.2e})")
    print(
        f"{hw}, {outputs or 'all outputs'}: XLA attention {best['xla']:.3f} s/frame, kernel "
        f"{best['auto']:.3f} s/frame, {best['xla'] / best['auto']:.3f}x"
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=7, help="timed calls per variant (best is reported)")
    p.add_argument("--step", metavar="HxW", help="also A/B the whole reconstruct at this size (e.g. 144x512)")
    p.add_argument("--outputs", default="all", help="'all' or a comma-separated list (e.g. depth,camera_pose)")
    p.add_argument("--frames", type=int, default=4)
    p.add_argument("--step-repeats", type=int, default=2)
    args = p.parse_args()
    jax.config.update("jax_default_matmul_precision", "highest")
    if not kernel.available():
        raise SystemExit(f"the CPU attention kernel is not available here: {kernel.unavailable_reason()}")
    attentions_alone(args.repeats)
    if args.step:
        outputs = None if args.outputs == "all" else tuple(args.outputs.split(","))
        whole_step(args.step, outputs, args.frames, args.step_repeats)


if __name__ == "__main__":
    main()
