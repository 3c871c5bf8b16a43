"""``python -m convert SRC.pth DST_DIR``: convert an official checkpoint into a Flax model directory."""

from __future__ import annotations

import argparse
import sys


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m convert",
                                     description="Convert an official CUT3R .pth checkpoint into a Flax params "
                                                 "directory (orbax checkpoint + config.json). torch is not needed.")
    parser.add_argument("src", help="official checkpoint, e.g. cut3r_512_dpt_4_64.pth")
    parser.add_argument("dst", help="output directory (must not exist unless --overwrite)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing output directory")
    args = parser.parse_args(argv)
    from . import CheckpointError, ConversionError, convert_checkpoint
    try:
        summary = convert_checkpoint(args.src, args.dst, overwrite=args.overwrite)
    except (CheckpointError, ConversionError, FileNotFoundError, FileExistsError, ValueError) as err:
        print(f"convert: error: {err}", file=sys.stderr)
        return 2
    print(f"converted {summary['n_checkpoint_keys']} tensors, {summary['n_parameters']:,} parameters")
    print(f"config: {summary['config']}")
    for key, why in summary["unused_keys"].items():
        print(f"unused: {key}: {why}")
    print(f"written: {summary['destination']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
