#!/usr/bin/env bash
# The accelerator check with the machine's preinstalled python, jax and torch (benchmarks/accelerator_check.py --help).
cd "$(dirname "$0")/.." && PYTHONUNBUFFERED=1 exec "${PYTHON:-python3}" benchmarks/accelerator_check.py "$@"
