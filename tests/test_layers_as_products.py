"""The convolutions written as matrix products (``layers.PatchConv``, ``layers.PatchConvTranspose``) against the
flax modules they replace: the same parameter trees from the same key, and the same values up to float32 summation
order. XLA's convolution and its product are different operations whose accumulation order the XLA build chooses
(bit for bit at the model's shapes with jaxlib 0.10 on CPU, up to 4.8e-6 apart with 0.12.1), so the bar is what float32
promises for any two orders of the same sums (``_summation_bar``), not what one build gave."""

import functools

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ttsa3r_jax.model.layers import PatchConv, PatchConvTranspose


def _summation_bar(x, kernel, n: int):
    """Per output: 2 * gamma_n * sum_i |x_i * w_i| (gamma_n = n u / (1 - n u), u = 2^-24), the worst-case float32
    rounding error of an n-term dot product in any summation order, with or without FMA (Higham, Accuracy and
    Stability of Numerical Algorithms, 3.1), for each of the two results; plus an ulp of the bias sum. ``x`` the
    patches (..., n), ``kernel`` (n, features). A misplaced tap or bias moves an output by O(sum |x_i w_i|), about
    1e4 times more."""
    u = 2.0**-24
    gamma = n * u / (1 - n * u)
    terms = np.abs(np.asarray(x, np.float64)) @ np.abs(np.asarray(kernel, np.float64))
    return 2 * gamma * terms + 1e-7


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
    h, w, c = shape
    n = size * size * c
    patches = np.asarray(x).reshape(h // size, size, w // size, size, c).transpose(0, 2, 1, 3, 4).reshape(-1, n)
    bar = _summation_bar(patches, np.asarray(p["params"]["kernel"]).reshape(n, features), n).reshape(ref.shape)
    err = np.abs(np.asarray(got, np.float64) - np.asarray(ref, np.float64))
    assert (err <= bar).all(), f"max err {err.max():.3g}, worst err / bar {(err / bar).max():.3g}"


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
    # each output is a dot product over the C_in input channels of one pixel (stride = kernel: no overlaps)
    c = shape[2]
    bar = _summation_bar(np.asarray(x).reshape(-1, c), np.abs(np.asarray(p["params"]["kernel"])).max((0, 1)), c)
    bar = np.repeat(np.repeat(bar.reshape(shape[0], shape[1], features), size, 0), size, 1)
    err = np.abs(np.asarray(got, np.float64) - np.asarray(ref, np.float64))
    assert (err <= bar).all(), f"max err {err.max():.3g}, worst err / bar {(err / bar).max():.3g}"


def test_patch_conv_bfloat16_compute():
    x = jax.random.normal(jax.random.PRNGKey(0), (8, 8, 16))
    p = PatchConv(8, 1).init(jax.random.PRNGKey(1), x)
    y = PatchConv(8, 1, dtype=jnp.bfloat16).apply(p, x)
    assert y.dtype == jnp.bfloat16
    ref = nn.Conv(8, (1, 1), dtype=jnp.bfloat16).apply(p, x)
    np.testing.assert_allclose(np.asarray(y, np.float32), np.asarray(ref, np.float32), rtol=2e-2, atol=2e-2)
