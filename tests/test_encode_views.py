"""``ModelConfig.encode_views``: a chunk's views encoded in one batched call before the scan (as CUT3R's training
forward encodes all views first) give what per-view encoding inside the scan gives; a chunk with padding views
falls back to per-view encoding. "auto" resolves to per-view on CPU."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import max_rel_predictions

import ttsa3r_jax
from ttsa3r_jax.core.recurrent import resolve_encode_views
from ttsa3r_jax.loading import Model

# the same arithmetic (encoder, decoders, heads) compiled into two programs of other shapes: XLA may order float32
# sums differently, a few ulps of each output's magnitude, which the recurrence carries from view to view; the
# official encoder's float16 rounding of q and k around RoPE is switched off here, since it turns such ulps into
# flipped roundings (~1e-4, helpers.ENCODER_BAR). A skipped or misplaced view moves outputs by O(1).
SAME_ARITHMETIC = 1e-5


@pytest.fixture(scope="module")
def images():
    return np.random.default_rng(3).uniform(-1, 1, (11, 32, 32, 3)).astype(np.float32)


def test_auto_is_per_view_on_cpu_and_batched_on_accelerators(tiny_dpt):
    assert resolve_encode_views(tiny_dpt.cfg, backend="cpu") == "per_view"
    assert resolve_encode_views(tiny_dpt.cfg, backend="gpu") == "batched"
    assert resolve_encode_views(tiny_dpt.cfg.replace(encode_views="batched"), backend="cpu") == "batched"
    with pytest.raises(ValueError, match="encode_views"):
        tiny_dpt.cfg.replace(encode_views="sometimes").validate()


def test_batched_encoding_equals_per_view(tiny_dpt, images):
    """11 views: one full chunk (batched encoding) and one chunk of 3 views with padding (per-view fallback);
    every output and the state after every view agree, and so do a batch of videos and a reset."""
    cfg = tiny_dpt.cfg.replace(encoder_fp16_rope=False)
    per_view = Model(cfg.replace(encode_views="per_view"), tiny_dpt.params)
    batched = Model(cfg.replace(encode_views="batched"), tiny_dpt.params)
    kw = dict(return_states=True, reset_every=5)
    a = ttsa3r_jax.reconstruct(per_view, images, **kw)
    b = ttsa3r_jax.reconstruct(batched, images, **kw)
    assert sorted(a) == sorted(b)
    # every output and state, the ill-conditioned random-weight focal aside (helpers.max_rel_predictions)
    assert max_rel_predictions(b, a, check_focal=False) <= SAME_ARITHMETIC
    videos = np.stack([images, images[::-1]])
    a = ttsa3r_jax.reconstruct(per_view, videos, lengths=[11, 9], outputs=("depth",))
    b = ttsa3r_jax.reconstruct(batched, videos, lengths=[11, 9], outputs=("depth",))
    np.testing.assert_allclose(b["depth"], a["depth"], rtol=0, atol=SAME_ARITHMETIC * np.abs(a["depth"]).max())
