"""``python -m ttsa3r_jax``: the same command line as the ``ttsa3r`` console script."""

import sys

from .app.cli import main

sys.exit(main())
