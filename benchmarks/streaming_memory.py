r"""Peak RSS of the streaming CLI (``ttsa3r run``) against the number of frames (the target: 64 frames within 5 %
of 8 frames).

    python benchmarks/streaming_memory.py                                    # tiny test model, 256x128, 8 and 64
    python benchmarks/streaming_memory.py --size 128 --square \
        --checkpoint ttsa3r_jax/examples/default_model/cut3r_small_synthetic.pth

Each run is a fresh process (``ttsa3r run`` on a folder of rendered synthetic frames, chunks of ``--chunk-size``,
compile cache off, every export on) whose peak RSS (``VmHWM``) is read from ``/proc/self/status`` when it ends.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

_WRAPPER = r"""
import json, sys
from ttsa3r_jax.app.cli import main
rc = main(sys.argv[1:])
status = {l.split(":")[0]: int(l.split()[1]) for l in open("/proc/self/status") if l.startswith(("VmHWM", "VmRSS"))}
print("RESULT " + json.dumps({"rc": rc, "peak_kib": status["VmHWM"], "rss_kib": status["VmRSS"]}))
"""


def write_frames(folder: Path, n: int, hw: tuple[int, int], seed: int = 3) -> None:
    from PIL import Image

    from ttsa3r_jax.synthetic import render_sequence

    seq = render_sequence(seed, n, size=hw)
    folder.mkdir(parents=True)
    for i, img in enumerate(seq["images"]):
        Image.fromarray(((img + 1.0) * 127.5).round().clip(0, 255).astype("uint8")).save(folder / f"{i:05d}.png")


def run_once(frames: Path, checkpoint: str, out: Path, args) -> dict:
    cmd = [
        sys.executable,
        "-c",
        _WRAPPER,
        "run",
        str(frames),
        "--checkpoint",
        checkpoint,
        "--out",
        str(out),
        "--size",
        str(args.size),
        "--chunk-size",
        str(args.chunk_size),
        "--quiet",
    ]
    if args.square:
        cmd.append("--square-ok")
    env = dict(os.environ, TTSA3R_COMPILE_CACHE="off", JAX_PLATFORMS="cpu")
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode != 0 or not lines:
        raise SystemExit(f"ttsa3r run failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    res = json.loads(lines[-1][len("RESULT ") :])
    if res["rc"] != 0:
        raise SystemExit(f"ttsa3r run exited {res['rc']}:\n{proc.stderr[-3000:]}")
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", default=str(ROOT / "tests" / "fixtures" / "tiny_dpt.pth"))
    p.add_argument("--size", type=int, default=256, help="model resolution (long side), as `ttsa3r run --size`")
    p.add_argument("--hw", default="128x256", help="rendered frame size HxW")
    p.add_argument("--square", action="store_true", help="pass --square-ok (square models)")
    p.add_argument("--frames", default="8,64")
    p.add_argument("--chunk-size", type=int, default=8)
    args = p.parse_args(argv)
    hw = tuple(int(v) for v in args.hw.split("x"))
    counts = [int(v) for v in args.frames.split(",")]
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs; checkpoint "
        f"{args.checkpoint}; frames {hw[0]}x{hw[1]} -> --size {args.size}, chunks of {args.chunk_size}"
    )
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in counts:
            frames = Path(tmp) / f"frames_{n}"
            write_frames(frames, n, hw)
            res = run_once(frames, args.checkpoint, Path(tmp) / f"out_{n}", args)
            rows.append((n, res["peak_kib"] / 1024, res["rss_kib"] / 1024))
    base = rows[0][1]
    print("| frames | peak RSS (MiB) | vs first | RSS at exit (MiB) |")
    print("|---|---|---|---|")
    for n, peak, rss in rows:
        print(f"| {n} | {peak:.0f} | {100 * (peak / base - 1):+.1f} % | {rss:.0f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
