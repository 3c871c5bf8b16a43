"""``reconstruct(..., mesh=...)`` / ``reconstruct_sweep(..., mesh=...)`` on 4 virtual CPU devices vs one device.

The device count of a JAX process is fixed when JAX starts, and this test process already runs on one CPU device,
so the 4-device checks run in a subprocess started with ``XLA_FLAGS=--xla_force_host_platform_device_count=4``.
A batch of 3 videos is padded to 4, one video per device, through the one path: the jitted chunk program with its
batch axis placed with ``NamedSharding`` (compiled once for the mesh). The model is ``tiny_linear``: what is sharded
does not depend on the head, and its programs compile faster than ``tiny_dpt``'s.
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
# helpers.max_rel_predictions explains is ill-conditioned with random weights; intrinsics carry the focal too).
# XLA compiles the partitioned program (batched arithmetic over the mesh) with other float32 roundings than one
# device's single runs: measured ~2e-6 on CPU.
SHARD_BAR = 1e-5


def test_pad_batch():
    mesh = sharding.make_mesh()
    n = sharding.mesh_size(mesh)
    imgs = np.ones((3, 2, 16, 16, 3), np.float32)
    rays = np.ones((3, 2, 16, 16, 6), np.float32)
    padded, lengths, padded_rays = sharding.pad_batch(mesh, imgs, [2, 1, 2], rays)
    assert padded.shape[0] % n == 0 and padded.shape[0] - 3 < n and padded_rays.shape[0] == padded.shape[0]
    assert lengths.tolist()[:3] == [2, 1, 2] and all(v == 1 for v in lengths.tolist()[3:])
    assert not padded[3:].any() and not padded_rays[3:].any()
    assert sharding.pad_batch(mesh, imgs, [2, 1, 2])[2] is None


def test_mesh_errors(tiny_dpt):
    from ttsa3r_jax import reconstruct

    mesh = sharding.make_mesh()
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

    assert jax.device_count() == 4, jax.devices()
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
    # one device, one video at a time
    plain = stack([reconstruct(model, videos[i:i + 1], "ttsa3r", lengths=lengths[i:i + 1]) for i in range(3)], 0)
    sweep = dict(update=["ttsa3r", "cut3r"], tau=[1.5, 2.0])
    got_sweep = reconstruct_sweep(model, videos, lengths=lengths, mesh=mesh, **sweep)
    plain_sweep = stack([reconstruct_sweep(model, videos[i:i + 1], lengths=lengths[i:i + 1], **sweep)
                         for i in range(3)], 1)
    # the batch really is split: one video of the padded batch of 4 per device
    placed = sharding.place_batch(mesh, np.zeros((4, 2, 32, 32, 3), np.float32), axis=0)
    shards = sorted((s.device.id, s.data.shape[0]) for s in placed.addressable_shards)
    from ttsa3r_jax.core.checks import check_views
    from ttsa3r_jax.core.sequence import gather_views, schedule
    from ttsa3r_jax.core.spec import RunSpec
    host = check_views(np.zeros((4, 2, 32, 32, 3), np.float32), 16, lengths=[2, 2, 2, 2])
    views = gather_views(np, schedule(2, RunSpec()), host)
    views = sharding.place_views(mesh, views)
    view_shards = sorted((s.device.id, s.data.shape) for s in views.image.addressable_shards)

    print("RESULT " + json.dumps({
        "vs_plain": rel(got, plain), "sweep_vs_plain": rel(got_sweep, plain_sweep), "shards": shards,
        "view_shards": [[d, list(shape)] for d, shape in view_shards],
        "shapes": {k: list(v.shape) for k, v in got.items()},
        "sweep_shapes": {k: list(v.shape) for k, v in got_sweep.items()}}))
""")


@pytest.fixture(scope="module")
def four_devices(tmp_path_factory):
    script = tmp_path_factory.mktemp("shard") / "check.py"
    script.write_text(_SCRIPT)
    env = dict(
        os.environ,
        XLA_FLAGS="--xla_force_host_platform_device_count=4",
        JAX_PLATFORMS="cpu",
        TTSA3R_COMPILE_CACHE="off",
    )
    proc = subprocess.run(
        [sys.executable, str(script), str(ROOT / "tests" / "fixtures" / "tiny_linear.pth")],
        env=env,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=1800,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT ") :])


@pytest.mark.slow
def test_sharded_reconstruct_equals_one_device(four_devices):
    res = four_devices
    assert res["shards"] == [[0, 1], [1, 1], [2, 1], [3, 1]]
    assert res["view_shards"] == [[d, [2, 1, 32, 32, 3]] for d in range(4)]  # (views, its video, H, W, 3)
    assert res["shapes"]["depth"] == [3, 2, 32, 32] and res["shapes"]["cam_to_world"] == [3, 2, 4, 4]
    worst = max(res["vs_plain"].values())
    assert worst <= SHARD_BAR, res["vs_plain"]
    print(f"sharded vs one device: max rel {worst:.3g}")


@pytest.mark.slow
def test_sharded_sweep_equals_one_device(four_devices):
    res = four_devices
    assert res["sweep_shapes"]["depth"] == [2, 3, 2, 32, 32]
    worst = max(res["sweep_vs_plain"].values())
    assert worst <= SHARD_BAR, res["sweep_vs_plain"]
    print(f"sharded sweep vs one device: max rel {worst:.3g}")


@pytest.mark.slow
def test_eval_runner_batches_sequences(tmp_path):
    """The pose evaluation with both TUM sequences in one sharded batched call equals one call per sequence."""
    import math

    from test_eval_runner import CKPT, make_tum

    from ttsa3r_jax.eval.common import Setup, expand_settings
    from ttsa3r_jax.eval.tasks import pose

    root = make_tum(tmp_path / "tum")
    results = {}
    for n in (1, 2):
        setup = Setup(
            dataset="tum",
            root=str(root),
            checkpoint=str(CKPT),
            size=64,
            settings=expand_settings(["ttsa3r"], [1.0, 2.0]),
            batch_sequences=n,
            progress=False,
        )
        results[n] = pose.run(pose.Config(setup))
    assert "2 sequences per call" in results[2].protocol["execution"]
    one = {(r["setting"], r["sequence"]): r for r in results[1].per_sequence}
    two = {(r["setting"], r["sequence"]): r for r in results[2].per_sequence}
    assert one.keys() == two.keys() and len(one) == 4
    for key, r in one.items():
        for k in ("ate", "rpe_trans", "rpe_rot"):
            a, b = float(r[k]), float(two[key][k])
            assert math.isfinite(a) and abs(a - b) <= 1e-5 * max(1.0, abs(a)), (key, k, a, b)
