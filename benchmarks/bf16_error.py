"""Error of the opt-in bfloat16 compute path against float32, and its speed, on the same model and frames.

    python benchmarks/bf16_error.py --checkpoint /tmp/full_512_dpt_random.pth --hw 144x512 --frames 4
    python benchmarks/bf16_error.py --model tiny_dpt

Prints, per output and for the recurrent state, max |bf16 - f32| and that divided by max |f32| (never a mean),
plus s/frame of both paths (on CPU, XLA has no bfloat16 matrix engine, so expect no gain there).
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import jax
import numpy as np

import ttsa3r_jax

ROOT = Path(__file__).resolve().parent.parent
KEYS = (
    "pts3d_in_self_view",
    "conf_self",
    "depth",
    "rgb",
    "camera_pose",
    "cam_to_world",
    "pts3d_in_other_view",
    "conf",
    "update_rate",
    "state_out",
)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", help="official .pth or converted directory")
    p.add_argument(
        "--model",
        default="tiny_dpt",
        choices=["tiny_dpt", "tiny_linear"],
        help="bundled test model when no --checkpoint",
    )
    p.add_argument("--hw", default="144x512")
    p.add_argument("--frames", type=int, default=4)
    p.add_argument("--update", default="ttsa3r")
    args = p.parse_args()
    jax.config.update("jax_default_matmul_precision", "highest")
    path = args.checkpoint or ROOT / "tests" / "fixtures" / f"{args.model}.pth"
    h, w = (int(v) for v in args.hw.split("x"))
    images = np.random.default_rng(0).uniform(-1, 1, (args.frames, h, w, 3)).astype(np.float32)
    f32 = ttsa3r_jax.load_model(path)
    results, times = {}, {}
    for name, model in (("float32", f32), ("bfloat16", ttsa3r_jax.with_dtype(f32, "bfloat16"))):
        run = lambda model=model: ttsa3r_jax.reconstruct(model, images, update=args.update, return_states=True)
        run()
        t0 = time.perf_counter()
        results[name] = run()
        times[name] = (time.perf_counter() - t0) / args.frames
    print(
        f"# {Path(path).name}, {args.frames} frames {h}x{w}, {args.update}; "
        f"{platform.processor() or platform.machine()}, {jax.devices()[0].device_kind}, jax {jax.__version__}"
    )
    print(f"# s/frame: float32 {times['float32']:.2f}, bfloat16 {times['bfloat16']:.2f}")
    print("| output | max abs error | max abs / max abs float32 |")
    print("|---|---|---|")
    for key in KEYS:
        a, b = np.asarray(results["float32"][key], np.float64), np.asarray(results["bfloat16"][key], np.float64)
        err = np.abs(a - b).max()
        print(f"| {key} | {err:.3g} | {err / np.abs(a).max():.3g} |")


if __name__ == "__main__":
    main()
