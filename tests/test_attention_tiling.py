"""Long attentions on CPU run one query tile after the other (``query_tile``, ``ModelConfig.attention_query_tile``):
the same arithmetic per query as the whole attention, so the same outputs (measured bit-identical on the released-size
step).

The tiny test models never reach the tile size, so this is where the tiled path is checked, at released-model
shapes (768 state tokens, 16 heads of 64) and at a token count that is not a multiple of the tile.
"""

import jax
import numpy as np
import pytest

from ttsa3r_jax.model import layers


@pytest.mark.parametrize(
    "n, n_keys, tile, expected",
    [
        (768, 768, 256, 3),
        (768, 288, 256, 1),
        (288, 768, 256, 1),
        (511, 1024, 256, 1),
        (1024, 512, 256, 4),
        (600, 600, 256, 3),
        (1536, 768, 256, 6),
        (768, 768, 0, 1),
        (96, 96, 16, 6),
        (97, 96, 16, 1),
        (769, 769, 256, 1),
    ],
)
def test_query_tiles(n, n_keys, tile, expected):
    got = layers._query_tiles(n, n_keys, tile)
    assert got == expected
    assert n % got == 0 and (got == 1 or tile // 2 <= n // got <= tile)


@pytest.mark.parametrize("n, n_keys, heads", [(768, 768, 16), (600, 520, 12)])
def test_tiled_attention_equals_the_whole(n, n_keys, heads):
    assert jax.default_backend() == "cpu"
    keys = jax.random.split(jax.random.PRNGKey(n), 3)
    q = jax.random.normal(keys[0], (n, heads, 64))
    k = jax.random.normal(keys[1], (n_keys, heads, 64))
    v = jax.random.normal(keys[2], (n_keys, heads, 64))
    # XLA's attention (the kernel's own tests: elsewhere)
    run = lambda tile: jax.jit(
        lambda q, k, v: layers.attention(q, k, v, 0.125, need_logits=False, impl="xla", query_tile=tile)
    )(q, k, v)
    assert layers._query_tiles(n, n_keys, 256) > 1
    tiled, none = run(256)
    assert none is None
    whole, _ = run(0)
    # the logits' path (what the gates read) is never tiled: the whole attention with its logits, same output
    with_logits, logits = jax.jit(lambda q, k, v: layers.attention(q, k, v, 0.125, need_logits=True))(q, k, v)
    assert tiled.shape == whole.shape == (n, heads * 64) and logits.shape == (heads, n, n_keys)
    tiled, whole, with_logits = (np.asarray(a, np.float64) for a in (tiled, whole, with_logits))
    scale = np.abs(whole).max()
    assert np.abs(tiled - whole).max() <= 1e-6 * scale
    assert np.abs(with_logits - whole).max() <= 1e-6 * scale
    assert np.abs(whole).max() > 0.1  # not a degenerate case
