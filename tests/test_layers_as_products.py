"""The convolutions written as matrix products (``layers.PatchConv``, ``layers.PatchConvTranspose``) against the
flax modules they replace: the same parameter trees from the same key, and the same values up to float32 summation
order (bit for bit at the model's own shapes, measured on CPU; other shapes can differ by an ulp because XLA's
convolution and its product accumulate the channels in different orders)."""

import functools

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ttsa3r_jax.model.layers import PatchConv, PatchConvTranspose


def _same_tree(a, b):
    """Same paths, shapes, dtypes and values (chex, strict: no dtype promotion)."""
    as_numpy = functools.partial(jax.tree_util.tree_map, np.asarray)
    chex.assert_trees_all_equal(as_numpy(a), as_numpy(b), strict=True)


@pytest.mark.parametrize(
    "shape,features,size,use_bias",
    [
        ((9, 32, 64), 4, 1, True),
        ((10, 6, 48), 33, 1, True),
        ((8, 12, 7), 5, 1, False),
        ((32, 48, 3), 40, 16, True),
        ((16, 16, 6), 24, 8, True),
    ],
)
def test_patch_conv_equals_flax_conv(shape, features, size, use_bias):
    x = jax.random.normal(jax.random.PRNGKey(0), shape)
    ref_mod = nn.Conv(features, (size, size), strides=(size, size), padding="VALID", use_bias=use_bias)
    new_mod = PatchConv(features, size, use_bias=use_bias)
    ref_p = ref_mod.init(jax.random.PRNGKey(1), x)
    new_p = new_mod.init(jax.random.PRNGKey(1), x)
    _same_tree(ref_p, new_p)
    # non-zero biases, so a wrongly placed bias shows
    p = jax.tree_util.tree_map(lambda a: a + 0.1 * jax.random.normal(jax.random.PRNGKey(2), a.shape), ref_p)
    ref, got = ref_mod.apply(p, x), new_mod.apply(p, x)
    assert got.shape == ref.shape == (shape[0] // size, shape[1] // size, features)
    np.testing.assert_allclose(np.asarray(got), np.asarray(ref), rtol=0, atol=1e-6)


@pytest.mark.parametrize("shape,features,size", [((9, 32, 24), 16, 4), ((5, 7, 12), 8, 2), ((3, 4, 5), 6, 3)])
def test_patch_conv_transpose_equals_flax(shape, features, size):
    x = jax.random.normal(jax.random.PRNGKey(0), shape)
    ref_mod = nn.ConvTranspose(features, (size, size), strides=(size, size), padding="VALID")
    new_mod = PatchConvTranspose(features, size)
    ref_p = ref_mod.init(jax.random.PRNGKey(1), x)
    _same_tree(ref_p, new_mod.init(jax.random.PRNGKey(1), x))
    p = jax.tree_util.tree_map(lambda a: a + 0.1 * jax.random.normal(jax.random.PRNGKey(2), a.shape), ref_p)
    ref, got = ref_mod.apply(p, x), new_mod.apply(p, x)
    assert got.shape == ref.shape == (shape[0] * size, shape[1] * size, features)
    np.testing.assert_allclose(np.asarray(got), np.asarray(ref), rtol=0, atol=1e-6)


def test_patch_conv_bfloat16_compute():
    x = jax.random.normal(jax.random.PRNGKey(0), (8, 8, 16))
    p = PatchConv(8, 1).init(jax.random.PRNGKey(1), x)
    y = PatchConv(8, 1, dtype=jnp.bfloat16).apply(p, x)
    assert y.dtype == jnp.bfloat16
    ref = nn.Conv(8, (1, 1), dtype=jnp.bfloat16).apply(p, x)
    np.testing.assert_allclose(np.asarray(y, np.float32), np.asarray(ref, np.float32), rtol=2e-2, atol=2e-2)
