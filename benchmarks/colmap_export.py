"""Time COLMAP `points3D.txt` writing: the vectorised writer against the earlier per-point loop.

    python benchmarks/colmap_export.py [--points 1000000] [--repeat 3]

Prints seconds per million points for both (the loop is re-stated here as the reference) and checks that the
two texts are byte-identical. CPU only; no model is loaded.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from ttsa3r_jax.app.exports.cameras import points3d_lines


def loop_lines(pts: np.ndarray, col: np.ndarray) -> bytes:
    out = []
    for i in range(len(pts)):
        x, y, z = pts[i]
        r, g, b = col[i]
        out.append(f"{i + 1} {float(x):.9g} {float(y):.9g} {float(z):.9g} {r} {g} {b} 0\n")
    return "".join(out).encode("ascii")


def best_of(fn, repeat: int) -> tuple[float, bytes]:
    best, result = float("inf"), b""
    for _ in range(repeat):
        t0 = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - t0)
    return best, result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    pts = rng.normal(0.0, 5.0, (args.points, 3)).astype(np.float32)  # scene-scale coordinates
    col = rng.integers(0, 256, (args.points, 3)).astype(np.uint8)
    per_m = 1e6 / args.points
    t_vec, vec = best_of(lambda: points3d_lines(pts, col), args.repeat)
    t_loop, ref = best_of(lambda: loop_lines(pts, col), max(1, args.repeat // 3))
    print(f"points3D.txt, {args.points} points ({len(vec) / 1e6:.1f} MB)")
    print(f"  vectorised: {t_vec * per_m:.3f} s per million points (best of {args.repeat})")
    print(f"  loop:       {t_loop * per_m:.3f} s per million points")
    print(f"  speed-up {t_loop / t_vec:.1f}x, byte-identical: {vec == ref}")


if __name__ == "__main__":
    main()
