"""Memory, measured from the OS in a fresh subprocess: loading a checkpoint holds one copy of the weights."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from helpers import FIXTURES

ROOT = Path(__file__).resolve().parent.parent

LOAD = r"""
import json, sys
def status(key):
    for line in open("/proc/self/status"):
        if line.startswith(key + ":"):
            return int(line.split()[1]) * 1024
import jax, numpy as np
import ttsa3r_jax
jax.numpy.zeros(1).block_until_ready()
before = status("VmRSS")
model = ttsa3r_jax.load_model(sys.argv[1])
n_bytes = sum(x.nbytes for x in jax.tree_util.tree_leaves(model.params))
print(json.dumps({"before": before, "after": status("VmRSS"), "peak": status("VmHWM"), "params": n_bytes}))
"""


def test_loading_a_pth_holds_one_copy_of_the_weights():
    r = subprocess.run(
        [sys.executable, "-c", LOAD, str(FIXTURES / "tiny_dpt.pth")],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=dict(os.environ, JAX_PLATFORMS="cpu"),
    )
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout.strip().splitlines()[-1])
    grew = m["peak"] - m["before"]
    # one copy of the weights plus what loading imports and traces (~60 MB: the converter, the abstract tree);
    # holding the checkpoint's pages and the converted tree together would be >= 2x
    assert grew < 1.5 * m["params"], (grew / 2**20, m["params"] / 2**20)
    assert m["after"] - m["before"] < 1.5 * m["params"]


def test_a_converted_directory_loads_onto_the_device(tmp_path):
    """Restored weights are device arrays: numpy leaves would be copied to the device on every jitted call."""
    import jax

    import ttsa3r_jax
    from ttsa3r_convert.converter import convert_checkpoint

    convert_checkpoint(FIXTURES / "tiny_dpt.pth", tmp_path / "model")
    model = ttsa3r_jax.load_model(tmp_path / "model")
    leaves = jax.tree_util.tree_leaves(model.params)
    assert leaves and all(isinstance(x, jax.Array) for x in leaves)


def test_freed_heap_is_trimmed_after_large_compiles_inside_our_calls_only(monkeypatch):
    """A large compile inside ``trim_after_compile`` is followed by a trim (before its program runs) and one more
    at the end of the block; compiles elsewhere (the user's own programs) and small ones are left alone."""
    import jax

    from ttsa3r_jax import memory

    calls = []
    monkeypatch.setattr(memory, "return_freed_memory", lambda collect=True: calls.append(collect))
    event = memory._BACKEND_COMPILE
    jax.monitoring.record_event_duration_secs(event, 5.0)
    assert calls == []
    with memory.trim_after_compile():
        jax.monitoring.record_event_duration_secs(event, 0.1)
        assert calls == []
        jax.monitoring.record_event_duration_secs(event, 5.0)
        assert calls == [False]
    assert calls == [False, False]
    with memory.trim_after_compile():
        pass
    assert calls == [False, False]
