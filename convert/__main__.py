"""``python -m ttsa3r_convert SRC.pth DST_DIR [--overwrite]``: the same converter as ``ttsa3r convert``."""

from __future__ import annotations

import sys

from ttsa3r_jax.app.cli import main as cli_main


def main(argv=None) -> int:
    return cli_main(["convert", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
