"""``reconstruct(..., mesh=...)`` / ``reconstruct_sweep(..., mesh=...)`` on 2 virtual CPU devices vs one device.

The device count of a JAX process is fixed when JAX starts, and this test process already runs on one CPU device,
so the 2-device checks run in a subprocess started with ``XLA_FLAGS=--xla_force_host_platform_device_count=2``.
A batch of 3 videos is padded to 4, so each device runs 2 videos (the per-device program compiles once per device
on CPU, which is why the mesh is 2 devices and not more: the suite's time is mostly compiles). The model is
``tiny_linear``: what is sharded (the batch, the per-device program) does not depend on the head, and its programs
compile in 0.7x the time of ``tiny_dpt``'s (the subprocess: 153 vs 219 s, measured on the 2-core machine).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from ttsa3r_jax import sharding
from ttsa3r_jax.errors import UserError

ROOT = Path(__file__).resolve().parent.parent

# Sharded vs one device, max abs error / max |reference| per prediction (every one but the focal, which
# conftest.max_rel_predictions explains is ill-conditioned with random weights; intrinsics carry the focal too).
# The default mesh_program="per_device" runs the one-device program on every device: measured 0.0 (CPU default
# stacking="map"), sharded vs one device's single runs and for the sweep (a batch equals its single runs on one
# device: tests/test_api.py).
SHARD_BAR = 1e-6
# mesh_program="spmd" (one shard_map program over the mesh): XLA compiles the partitioned program with other float32
# roundings, measured 2.1e-6 (cam_to_world; the same with single-threaded Eigen).
SPMD_BAR = 1e-5
# stacking="vmap" (batched arithmetic, the accelerator default): per device it equals one device's vmapped run of the
# same per-device batch (SHARD_BAR); against the mapped run it differs by float32 summation order: measured 8.8e-6
# (depth, 4-device mesh of an earlier version of this test), 0.0 with single-threaded Eigen.
VMAP_BAR = 2e-5


def test_pad_and_unpad_batch():
    mesh = sharding.make_mesh()
    n = sharding.mesh_size(mesh)
    imgs = np.ones((3, 2, 16, 16, 3), np.float32)
    padded, lengths, real = sharding.pad_batch(mesh, imgs, [2, 1, 2])
    assert real == 3 and padded.shape[0] % n == 0 and padded.shape[0] - 3 < n
    assert lengths.tolist()[:3] == [2, 1, 2] and all(v == 1 for v in lengths.tolist()[3:])
    assert not padded[3:].any()
    pred = {"a": np.arange(padded.shape[0] * 2).reshape(padded.shape[0], 2)}
    assert sharding.unpad_batch(pred, 3, sweep=False)["a"].shape == (3, 2)
    assert sharding.unpad_batch({"a": np.zeros((5, padded.shape[0], 2))}, 3, sweep=True)["a"].shape == (5, 3, 2)


def test_mesh_errors(tiny_dpt):
    from ttsa3r_jax import reconstruct

    mesh = sharding.make_mesh()
    with pytest.raises(UserError, match="mesh_program"):
        reconstruct(tiny_dpt, np.zeros((1, 2, 16, 16, 3), np.float32), lengths=[2], mesh=mesh, mesh_program="pmap")
    with pytest.raises(UserError, match="lengths"):
        reconstruct(tiny_dpt, np.zeros((2, 16, 16, 3), np.float32), mesh=mesh)
    with pytest.raises(TypeError, match="jax.sharding.Mesh"):
        reconstruct(tiny_dpt, np.zeros((1, 2, 16, 16, 3), np.float32), lengths=[2], mesh="gpu")
    with pytest.raises(UserError, match="at least one device"):
        sharding.make_mesh([])


_SCRIPT = textwrap.dedent("""
    import json, sys
    import jax
    import numpy as np
    jax.config.update("jax_default_matmul_precision", "highest")
    import ttsa3r_jax
    from ttsa3r_jax import reconstruct, reconstruct_sweep, sharding

    assert jax.device_count() == 2, jax.devices()
    model = ttsa3r_jax.load_model(sys.argv[1])
    rng = np.random.default_rng(0)
    videos = rng.uniform(-1, 1, (3, 2, 32, 32, 3)).astype(np.float32)
    lengths = [2, 1, 2]
    mesh = sharding.make_mesh()

    def rel(a, b):
        out = {}
        for k in b:
            if k == "focal":
                continue
            assert a[k].shape == b[k].shape, (k, a[k].shape, b[k].shape)
            d = np.abs(a[k].astype(np.float64) - b[k].astype(np.float64))
            out[k] = float(d.max() / max(np.abs(b[k]).max(), 1e-30))
        return out

    def stack(parts, axis):
        return {k: np.concatenate([p[k] for p in parts], axis=axis) for k in parts[0]}

    got = reconstruct(model, videos, "ttsa3r", lengths=lengths, mesh=mesh)
    got_spmd = reconstruct(model, videos, "ttsa3r", lengths=lengths, mesh=mesh, mesh_program="spmd")
    # stacking="vmap" (2 videos per device); device 0's share against one device's vmapped batch of the same 2
    # videos (the same program)
    got_vmap = reconstruct(model, videos, "ttsa3r", lengths=lengths, mesh=mesh, stacking="vmap")
    first_two_vmap = reconstruct(model, videos[:2], "ttsa3r", lengths=lengths[:2], stacking="vmap")
    # one device, one video at a time
    plain = stack([reconstruct(model, videos[i:i + 1], "ttsa3r", lengths=lengths[i:i + 1]) for i in range(3)], 0)
    sweep = dict(update=["ttsa3r", "cut3r"], tau=[1.5, 2.0])
    # the sweep: each device holds 2 videos of the padded batch of 4 (one after the other)
    got_sweep = reconstruct_sweep(model, videos, lengths=lengths, mesh=mesh, **sweep)
    plain_sweep = stack([reconstruct_sweep(model, videos[i:i + 1], lengths=lengths[i:i + 1], **sweep)
                         for i in range(3)], 1)

    # the batch really is split: each device gets 2 videos of the padded batch of 4, committed to it
    from ttsa3r_jax.gates import gate_config
    args = (model.params, gate_config("ttsa3r"), np.zeros((4, 2, 32, 32, 3), np.float32), np.arange(2),
            np.zeros(2, bool), np.ones((4, 2), bool), np.arange(2, dtype=np.int32), np.ones((4, 2), bool))
    parts = sharding.split_arguments(mesh, *args)
    shards = [sorted({d.id for x in jax.tree_util.tree_leaves(p) for d in x.devices()}) + [p[2].shape[0]]
              for p in parts]
    placed = sharding.place_arguments(mesh, *args)[2]
    spmd_shards = sorted((s.device.id, s.data.shape[0]) for s in placed.addressable_shards)

    print("RESULT " + json.dumps({
        "vs_plain": rel(got, plain),
        "spmd_vs_plain": rel(got_spmd, plain),
        "vmap_first_two": rel({k: v[:2] for k, v in got_vmap.items()}, first_two_vmap),
        "vmap_vs_map": rel(got_vmap, got),
        "sweep_vs_plain": rel(got_sweep, plain_sweep), "shards": shards, "spmd_shards": spmd_shards,
        "shapes": {k: list(v.shape) for k, v in got.items()},
        "spmd_shapes": {k: list(v.shape) for k, v in got_spmd.items()},
        "sweep_shapes": {k: list(v.shape) for k, v in got_sweep.items()}}))
""")


@pytest.fixture(scope="module")
def two_devices(tmp_path_factory):
    script = tmp_path_factory.mktemp("shard") / "check.py"
    script.write_text(_SCRIPT)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu",
               TTSA3R_COMPILE_CACHE="off")
    proc = subprocess.run([sys.executable, str(script), str(ROOT / "tests" / "fixtures" / "tiny_linear.pth")],
                          env=env, cwd=ROOT, capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stderr[-4000:]
    line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT "):])


@pytest.mark.slow
def test_sharded_reconstruct_equals_one_device(two_devices):
    res = two_devices
    assert res["shards"] == [[0, 2], [1, 2]]
    assert res["shapes"]["depth"] == [3, 2, 32, 32] and res["shapes"]["cam_to_world"] == [3, 2, 4, 4]
    worst = max(res["vs_plain"].values())
    assert worst <= SHARD_BAR, res["vs_plain"]
    print(f"sharded vs one device: max rel {worst:.3g}")


@pytest.mark.slow
def test_spmd_program_equals_one_device(two_devices):
    """mesh_program="spmd": one shard_map program, NamedSharding placement, equal up to its own float32 roundings."""
    res = two_devices
    assert res["spmd_shards"] == [[0, 2], [1, 2]]
    assert res["spmd_shapes"] == res["shapes"]
    assert max(res["spmd_vs_plain"].values()) <= SPMD_BAR, res["spmd_vs_plain"]


@pytest.mark.slow
def test_sharded_vmap_stacking_equals_one_device(two_devices):
    """The accelerators' default (batched arithmetic): a device's share equals one device's vmapped
    run of it, and the mapped run up to float32 summation order (vmapped batches of other sizes against each other:
    tests/test_api.py)."""
    res = two_devices
    assert max(res["vmap_first_two"].values()) <= SHARD_BAR, res["vmap_first_two"]
    assert max(res["vmap_vs_map"].values()) <= VMAP_BAR, res["vmap_vs_map"]


@pytest.mark.slow
def test_sharded_sweep_equals_one_device(two_devices):
    res = two_devices
    assert res["sweep_shapes"]["depth"] == [2, 3, 2, 32, 32]
    worst = max(res["sweep_vs_plain"].values())
    assert worst <= SHARD_BAR, res["sweep_vs_plain"]
    print(f"sharded sweep vs one device: max rel {worst:.3g}")


@pytest.mark.slow
def test_eval_runner_batches_sequences(tmp_path):
    """The pose evaluation with both TUM sequences in one sharded batched call equals one call per sequence."""
    import math

    from test_eval_runner import CKPT, make_tum
    from ttsa3r_jax.eval import runner

    root = make_tum(tmp_path / "tum")
    results = {}
    for n in (1, 2):
        cfg = runner.EvalConfig(task="pose", dataset="tum", root=str(root), checkpoint=str(CKPT), size=64,
                                settings=runner.expand_settings(["ttsa3r"], [1.0, 2.0]), batch_sequences=n,
                                progress=False)
        results[n] = runner.run(cfg)
    assert "2 sequences per call" in results[2].protocol["execution"]
    one = {(r["setting"], r["sequence"]): r for r in results[1].per_sequence}
    two = {(r["setting"], r["sequence"]): r for r in results[2].per_sequence}
    assert one.keys() == two.keys() and len(one) == 4
    for key, r in one.items():
        for k in ("ate", "rpe_trans", "rpe_rot"):
            a, b = float(r[k]), float(two[key][k])
            assert math.isfinite(a) and abs(a - b) <= 1e-5 * max(1.0, abs(a)), (key, k, a, b)
