"""Several processes / hosts: ``jax.distributed.initialize`` from command-line flags or environment variables.

Flags ``--coordinator HOST:PORT --num-processes N --process-id I`` (or the environment variables
``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID``; flags win) start JAX's distributed runtime
explicitly; ``--distributed`` alone lets JAX detect the cluster (Cloud TPU pod slices, Slurm, Open MPI). Without
any of them the job runs as one process and nothing is initialised.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from collections.abc import Callable

from ..errors import UserError

__all__ = ["add_distributed_arguments", "DistributedSetup", "setup_from_args", "initialize"]

ENV_COORDINATOR = "JAX_COORDINATOR_ADDRESS"
ENV_NUM_PROCESSES = "JAX_NUM_PROCESSES"
ENV_PROCESS_ID = "JAX_PROCESS_ID"


def add_distributed_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("several processes / hosts (jax.distributed)")
    g.add_argument(
        "--coordinator",
        metavar="HOST:PORT",
        default=None,
        help=f"address of process 0's coordinator (env {ENV_COORDINATOR}); every process passes the same",
    )
    g.add_argument(
        "--num-processes", type=int, default=None, metavar="N", help=f"number of processes (env {ENV_NUM_PROCESSES})"
    )
    g.add_argument(
        "--process-id", type=int, default=None, metavar="I", help=f"this process's id in [0, N) (env {ENV_PROCESS_ID})"
    )
    g.add_argument(
        "--distributed",
        action="store_true",
        help="call jax.distributed.initialize() and let JAX detect the cluster (TPU pod slice, Slurm, "
        "Open MPI); not needed with --coordinator",
    )


@dataclasses.dataclass(frozen=True)
class DistributedSetup:
    coordinator: str | None
    num_processes: int | None
    process_id: int | None
    auto: bool

    @property
    def enabled(self) -> bool:
        return self.auto or self.coordinator is not None or (self.num_processes or 1) > 1


def _env_int(name: str) -> int | None:
    text = os.environ.get(name, "").strip()
    if not text:
        return None
    try:
        return int(text)
    except ValueError:
        raise UserError(f"environment variable {name} must be an integer, got {text!r}") from None


def setup_from_args(args) -> DistributedSetup:
    """Flags, else environment variables; checks them (ValueError)."""
    coord = getattr(args, "coordinator", None) or os.environ.get(ENV_COORDINATOR) or None
    n = getattr(args, "num_processes", None)
    n = _env_int(ENV_NUM_PROCESSES) if n is None else n
    i = getattr(args, "process_id", None)
    i = _env_int(ENV_PROCESS_ID) if i is None else i
    auto = bool(getattr(args, "distributed", False))
    if coord is not None:
        host, _, port = coord.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise UserError(f"--coordinator must be HOST:PORT, got {coord!r}")
        if n is None or i is None:
            raise UserError(
                "--coordinator needs --num-processes and --process-id (or JAX_NUM_PROCESSES and JAX_PROCESS_ID)"
            )
    elif (n is not None and n > 1) and not auto:
        raise UserError("--num-processes > 1 needs --coordinator HOST:PORT (or --distributed on a cluster JAX detects)")
    if n is not None and n < 1:
        raise UserError(f"--num-processes must be >= 1, got {n}")
    if i is not None and not 0 <= i < (n if n is not None else 1 << 30):
        raise UserError(f"--process-id must be in [0, {n}), got {i}")
    return DistributedSetup(coord, n, i, auto)


def initialize(setup: DistributedSetup) -> tuple[int, int, Callable[[str], None] | None]:
    """Start ``jax.distributed`` when ``setup`` asks for it; returns ``(process_id, num_processes, barrier)``
    (barrier None for one process). Call before any other JAX work."""
    import jax

    if not setup.enabled:
        return 0, 1, None
    jax.distributed.initialize(
        coordinator_address=setup.coordinator, num_processes=setup.num_processes, process_id=setup.process_id
    )
    pid, count = jax.process_index(), jax.process_count()
    return pid, count, (_barrier if count > 1 else None)


def _barrier(name: str, timeout_s: int = 24 * 3600) -> None:
    """Wait until every process reaches ``name``: the distributed runtime's barrier (no device collective)."""
    from jax._src import distributed

    client = distributed.global_state.client
    if client is not None and hasattr(client, "wait_at_barrier"):
        client.wait_at_barrier(name, timeout_in_ms=timeout_s * 1000)
        return
    from jax.experimental import multihost_utils  # older runtimes: a tiny all-device collective

    multihost_utils.sync_global_devices(name)
