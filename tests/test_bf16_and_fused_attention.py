"""The opt-in bfloat16 compute path and the fused-attention path (``jax.nn.dot_product_attention``) on CPU.

float32 stays the default and the parity path (the parity files hold it to the official code); here bfloat16 is
checked for what it promises (kernels stored in bfloat16, float32 outputs, errors of bfloat16 size, not garbage)
and the fused attention against the explicit softmax it replaces on accelerators.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import FIXTURES, golden, rel_err

import ttsa3r_jax
from ttsa3r_jax.model import layers

KEYS = ("pts3d_in_self_view", "conf_self", "rgb", "camera_pose", "pts3d_in_other_view", "conf", "update_rate")


@pytest.fixture(scope="module")
def images():
    return golden("tiny_dpt_inputs.npz")["img"].transpose(0, 2, 3, 1)[:4]


@pytest.fixture(scope="module")
def f32(tiny_dpt, images):
    return ttsa3r_jax.reconstruct(tiny_dpt, images, update="ttsa3r", return_states=True)


def test_bfloat16_path(tiny_dpt, images, f32):
    model = ttsa3r_jax.with_dtype(tiny_dpt, "bfloat16")
    assert model.cfg.compute_dtype == "bfloat16" and tiny_dpt.cfg.compute_dtype == "float32"
    kernels = [x for p, x in jax.tree_util.tree_leaves_with_path(model.params) if p[-1].key == "kernel"]
    assert kernels and all(x.dtype == jnp.bfloat16 for x in kernels)
    others = [x for p, x in jax.tree_util.tree_leaves_with_path(model.params) if p[-1].key != "kernel"]
    assert all(x.dtype == jnp.float32 for x in others)
    pred = ttsa3r_jax.reconstruct(model, images, update="ttsa3r", return_states=True)
    errors = {}
    for key in KEYS + ("state_out",):
        assert pred[key].dtype == np.float32, key
        assert np.isfinite(pred[key]).all(), key
        errors[key] = rel_err(pred[key], f32[key])[1]
    # bfloat16 keeps 8 bits of mantissa (relative step 2^-8 = 0.4 %): errors of that order, far from garbage,
    # and clearly not the float32 program (which would be ~1e-7)
    assert max(errors.values()) < 0.1, errors
    assert max(errors.values()) > 1e-4, errors


def test_bad_dtype():
    with pytest.raises(ValueError, match="dtype must be one of"):
        ttsa3r_jax.load_model(FIXTURES / "tiny_dpt.pth", dtype="float16")


def test_fused_attention_matches_the_explicit_softmax(tiny_dpt, images, f32):
    fused = ttsa3r_jax.Model(cfg=tiny_dpt.cfg.replace(attention="fused"), params=tiny_dpt.params)
    pred = ttsa3r_jax.reconstruct(fused, images, update="ttsa3r", return_states=True)
    for key in KEYS + ("state_out",):
        assert rel_err(pred[key], f32[key])[1] < 2e-5, key


def test_attention_settings_key_the_program_cache(tiny_dpt, images):
    """The attention settings are static fields of the model config: another setting gets its own compiled
    program (no module global read while tracing, no stale program)."""
    from ttsa3r_jax import api
    from ttsa3r_jax.core.spec import RunSpec
    from ttsa3r_jax.core.stacking import Stacking

    spec = RunSpec(update="cut3r")
    layout = (spec.step_options(), spec.pose_chaining, spec.outputs, Stacking.MAP)
    base = api.chunk_program(tiny_dpt.cfg, *layout)
    assert api.chunk_program(tiny_dpt.cfg, *layout) is base
    changes = ({"attention": "fused"}, {"attention": "xla"}, {"attention_query_tile": 0}, {"encode_views": "batched"})
    for change in changes:
        assert api.chunk_program(tiny_dpt.cfg.replace(**change), *layout) is not base
    with pytest.raises(ValueError, match="attention"):
        tiny_dpt.cfg.replace(attention="magic").validate()


def test_fused_attention_only_where_logits_are_not_needed():
    q = jnp.asarray(np.random.default_rng(0).normal(size=(5, 2, 8)), jnp.float32)
    out, logits = layers.attention(q, q, q, 0.3, need_logits=False, impl="fused")
    assert logits is None and out.shape == (5, 16)
    out2, logits2 = layers.attention(q, q, q, 0.3, need_logits=True, impl="fused")
    assert logits2.shape == (2, 5, 5)
    np.testing.assert_allclose(out, out2, rtol=0, atol=1e-6)
    assert layers._use_fused_attention("auto") == (jax.default_backend() != "cpu")
    assert layers._use_fused_attention("fused") and not layers._use_fused_attention("xla")
