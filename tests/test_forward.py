"""``ttsa3r_jax.forward``: the one pure recurrence. It is a ``lax.scan`` (no while loop), reverse-differentiable
(checked against a finite difference), usable under ``jit`` and ``vmap`` (over tau), and equal to ``reconstruct``."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import golden

import ttsa3r_jax
from ttsa3r_jax.core.sequence import forward
from ttsa3r_jax.core.spec import RunSpec

# The same arithmetic compiled as two programs (one jit of forward against reconstruct's chunk programs; vmapped
# over tau against one tau at a time): XLA fuses, orders sums and contracts multiply-adds (FMA) differently in each,
# and differently in each XLA build, so every product and sum may round differently, an ulp or so each, compounded
# over the model's layers and frames. Relative to the output's largest value: within 1e-6 (vmap: 2e-6) with jaxlib
# 0.10.2, 1.07e-6 (9 ulps of the largest value) and 2.3e-6 (vmap) with 0.12.1. The bar, 1e-5 (84 ulps), is ~4x the
# worst measured; a wrong tau shows far above it (tau 0.5 vs 0.51 moves depth by 2e-4 relative).
SAME_ARITHMETIC = 1e-5


@pytest.fixture(scope="module")
def images():
    return golden("tiny_dpt_inputs.npz")["img"].transpose(0, 2, 3, 1)[:3]


def _primitives(jaxpr) -> set:
    """Every primitive name in a closed jaxpr, sub-jaxprs (scan/cond/pjit bodies) included."""
    names = set()

    def walk(j):
        for eqn in j.eqns:
            names.add(eqn.primitive.name)
            for v in eqn.params.values():
                for sub in v if isinstance(v, (tuple, list)) else (v,):
                    if isinstance(sub, jax.extend.core.ClosedJaxpr):
                        walk(sub.jaxpr)
                    elif isinstance(sub, jax.extend.core.Jaxpr):
                        walk(sub)

    walk(jaxpr.jaxpr)
    return names


def test_forward_is_a_scan_without_while(tiny_dpt, images):
    jaxpr = jax.make_jaxpr(lambda p, im: forward(p, tiny_dpt.cfg, im, RunSpec()))(tiny_dpt.params, images)
    prims = _primitives(jaxpr)
    assert "scan" in prims
    assert "while" not in prims, "a while loop cannot be reverse-differentiated"


def test_forward_equals_reconstruct(tiny_dpt, images):
    fn = jax.jit(functools.partial(forward, cfg=tiny_dpt.cfg, spec=RunSpec(reset_every=2)))
    state, out = fn(tiny_dpt.params, images=jnp.asarray(images))
    ref = ttsa3r_jax.reconstruct(tiny_dpt, images, "ttsa3r", reset_every=2, return_final_state=True)
    assert sorted(out) == sorted(ref)
    for key in ref:
        assert isinstance(out[key], jax.Array)
        np.testing.assert_allclose(
            np.asarray(out[key]), ref[key], rtol=0, atol=SAME_ARITHMETIC * max(1.0, np.abs(ref[key]).max()), err_msg=key
        )
    np.testing.assert_allclose(
        np.asarray(state.carry.state), np.asarray(ref.final_state.carry.state), atol=SAME_ARITHMETIC
    )


def test_vmap_over_tau(tiny_dpt, images):
    taus = jnp.asarray([0.5, 2.0])
    depth = jax.jit(
        jax.vmap(
            lambda t: forward(tiny_dpt.params, tiny_dpt.cfg, images, RunSpec(outputs=("depth",)), tau=t)[1]["depth"]
        )
    )(taus)
    for i, tau in enumerate((0.5, 2.0)):
        ref = ttsa3r_jax.reconstruct(tiny_dpt, images, "ttsa3r", tau=tau, outputs=("depth",))["depth"]
        np.testing.assert_allclose(np.asarray(depth[i]), ref, rtol=0, atol=SAME_ARITHMETIC * np.abs(ref).max())
    assert np.abs(np.asarray(depth[0] - depth[1])).max() > 0  # tau reaches the state update


@pytest.mark.slow  # a reverse pass through the tiny model (~30 s)
def test_grad_agrees_with_a_finite_difference(tiny_dpt, images):
    """d loss / d (one encoder weight scale), reverse mode through the scan, against a central difference in
    float64-safe steps; also d loss / d tau for ttsa3r (the gate's threshold)."""
    params = tiny_dpt.params
    cfg = tiny_dpt.cfg

    def loss(scale, tau):
        p = dict(params)
        p["enc_norm"] = dict(p["enc_norm"], scale=p["enc_norm"]["scale"] * scale)
        _, out = forward(p, cfg, images, RunSpec(outputs=("pts3d_in_self_view", "conf")), tau=tau)
        return jnp.mean(out["pts3d_in_self_view"] ** 2) + jnp.mean(jnp.log(out["conf"]))

    grad = jax.jit(jax.grad(loss, argnums=(0, 1)))(1.0, 1.5)
    f = jax.jit(loss)
    for i, (args_plus, args_minus, h) in enumerate(
        [((1.0 + 1e-2, 1.5), (1.0 - 1e-2, 1.5), 1e-2), ((1.0, 1.5 + 5e-2), (1.0, 1.5 - 5e-2), 5e-2)]
    ):
        fd = (float(f(*args_plus)) - float(f(*args_minus))) / (2 * h)
        assert np.isfinite(float(grad[i]))
        assert abs(float(grad[i]) - fd) <= 0.02 * abs(fd) + 1e-5, (i, float(grad[i]), fd)
    assert abs(float(grad[0])) > 1e-4 and abs(float(grad[1])) > 1e-7
