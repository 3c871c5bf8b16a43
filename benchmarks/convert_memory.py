"""Peak memory of ``ttsa3r convert`` on a checkpoint, measured from the OS.

    python benchmarks/convert_memory.py /tmp/full512.pth                 # converts into a temporary directory
    python benchmarks/convert_memory.py /tmp/full512.pth --verify        # then compares every leaf bit for bit
    python benchmarks/random_checkpoint.py --manifest tests/fixtures/full_512_dpt_manifest.json --out /tmp/full512.pth

The conversion runs as its own process (``python -m ttsa3r_jax convert SRC DST --quiet``), exactly as a user runs
it; its peak resident set size is the kernel's high-water mark of that child (``getrusage(RUSAGE_CHILDREN)``,
the same number as ``/usr/bin/time -v``'s "Maximum resident set size"). Printed: the checkpoint's size, the
peak, their ratio and the wall time; ``--json`` prints the same as one JSON line. With ``--verify`` the converted
directory is restored and each leaf compared with the checkpoint's tensor mapped through the key table (one leaf
at a time, from the memory-mapped checkpoint). The output directory is removed unless ``--keep DIR`` is given.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def measure(src: str | os.PathLike, dst: str | os.PathLike) -> dict:
    """Run the converter CLI as a child process; its peak RSS (bytes), wall time and exit status."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "ttsa3r_jax", "convert", str(src), str(dst), "--quiet"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    wall = time.perf_counter() - t0
    peak_kib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    if proc.returncode != 0:
        raise SystemExit(f"convert failed ({proc.returncode}): {proc.stderr.strip()[-2000:]}")
    if peak_kib <= before:
        raise SystemExit("could not measure the child's peak (an earlier child peaked higher)")
    size = os.path.getsize(src)
    return {
        "checkpoint": str(src),
        "checkpoint_bytes": size,
        "peak_rss_bytes": peak_kib * 1024,
        "peak_over_checkpoint": peak_kib * 1024 / size,
        "wall_s": wall,
    }


def verify(src, dst) -> int:
    """Compare every converted leaf with the checkpoint's tensor, bit for bit; returns the number of leaves."""
    import numpy as np
    from flax.traverse_util import flatten_dict

    from ttsa3r_convert.converter import load_converted, read_official
    from ttsa3r_convert.key_table import alias_target, classify, to_flax

    cfg0, sd, _ = read_official(src)
    cfg, params = load_converted(dst)
    if cfg != cfg0:
        raise SystemExit("converted config differs from the checkpoint's")
    flat = flatten_dict(params)
    seen = 0
    for key, value in sd.items():
        if alias_target(key):
            continue
        path, kind = classify(key)
        ours = np.asarray(flat.pop(path))
        ref = to_flax(kind, value)
        if ours.dtype != ref.dtype or ours.shape != ref.shape or ours.tobytes() != ref.tobytes():
            raise SystemExit(f"{key}: converted leaf differs from the checkpoint")
        seen += 1
    if flat:
        raise SystemExit(f"{len(flat)} converted leaves have no checkpoint key")
    return seen


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--keep", metavar="DIR", help="write the converted model here and keep it")
    ap.add_argument("--verify", action="store_true", help="compare every converted leaf with the checkpoint")
    ap.add_argument("--json", action="store_true", help="print one JSON line")
    args = ap.parse_args(argv)
    tmp = None
    if args.keep:
        dst = Path(args.keep)
    else:
        tmp = tempfile.mkdtemp(prefix="convert_memory-", dir=os.path.dirname(os.path.abspath(args.checkpoint)))
        dst = Path(tmp) / "model"
    try:
        result = measure(args.checkpoint, dst)
        if args.verify:
            result["verified_leaves"] = verify(args.checkpoint, dst)
    finally:
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)
    if args.json:
        print(json.dumps(result))
    else:
        gib = 2**30
        print(f"checkpoint {result['checkpoint']}: {result['checkpoint_bytes'] / gib:.2f} GiB")
        print(
            f"ttsa3r convert peak RSS: {result['peak_rss_bytes'] / gib:.2f} GiB "
            f"({result['peak_over_checkpoint']:.2f}x the checkpoint), {result['wall_s']:.1f} s"
        )
        if "verified_leaves" in result:
            print(f"verified: {result['verified_leaves']} leaves bit-identical to the checkpoint")
    return 0


if __name__ == "__main__":
    sys.exit(main())
