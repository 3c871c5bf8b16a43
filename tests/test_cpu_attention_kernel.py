"""The fused CPU attention kernel (``ttsa3r_jax.kernels.attention``): as accurate as XLA's explicit softmax
attention against a float64 reference, at every shape the models use and at awkward ones; batched under ``vmap``;
its gradient is the explicit attention's; it is what the model runs on CPU where it is built, and a machine that
cannot build it keeps XLA's attention with nothing half-written."""

import json
import os
import stat
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ttsa3r_jax.kernels import attention as kernel
from ttsa3r_jax.model import layers

needs_kernel = pytest.mark.skipif(not kernel.available(), reason=f"kernel not built: {kernel.unavailable_reason()}")


def _reference(q, k, v, scale):
    q, k, v = (np.asarray(a, np.float64) for a in (q, k, v))
    logits = np.einsum("...qhd,...khd->...hqk", q, k) * scale
    p = np.exp(logits - logits.max(-1, keepdims=True))
    p /= p.sum(-1, keepdims=True)
    return np.einsum("...hqk,...khd->...qhd", p, v)


def _inputs(shape_q, shape_k, seed=0, spread=1.0):
    rng = np.random.default_rng(seed)
    q = (spread * rng.normal(size=shape_q)).astype(np.float32)
    k = rng.normal(size=shape_k).astype(np.float32)
    v = rng.normal(size=shape_k).astype(np.float32)
    return jnp.asarray(q), jnp.asarray(k), jnp.asarray(v)


@needs_kernel
@pytest.mark.parametrize(
    "nq, nk, heads, dh",
    [
        (768, 768, 16, 64),  # the released encoder at 512x384
        (288, 768, 12, 64),  # image tokens reading the released state
        (768, 289, 12, 64),  # state reading the image tokens and the pose token
        (37, 50, 3, 16),  # nothing a multiple of the blocks
        (1, 1, 1, 8),  # one query, one key
        (7, 17, 2, 24),  # 24 channels: two 8-wide tails
        (64, 64, 4, 32),  # the small default model's encoder
    ],
)
def test_kernel_as_accurate_as_xlas_attention(nq, nk, heads, dh):
    q, k, v = _inputs((nq, heads, dh), (nk, heads, dh), seed=nq + nk)
    scale = dh**-0.5
    ours = np.asarray(jax.jit(lambda q, k, v: kernel.attention(q, k, v, scale))(q, k, v))
    xla = np.asarray(jax.jit(lambda q, k, v: layers._explicit_attention(q, k, v, scale))(q, k, v))
    truth = _reference(q, k, v, scale)
    assert ours.shape == (nq, heads, dh) and np.all(np.isfinite(ours))
    err_ours, err_xla = np.abs(ours - truth).max(), np.abs(xla - truth).max()
    assert err_ours <= max(2 * err_xla, 1e-6), (err_ours, err_xla)
    assert np.abs(ours - xla).max() <= 2e-6 * max(1.0, np.abs(truth).max())


@needs_kernel
def test_saturated_and_flat_softmax():
    """Logits of +-thousands (one key takes all the weight; the others underflow to 0) and all-equal logits."""
    q, k, v = _inputs((20, 2, 16), (33, 2, 16), seed=3, spread=300.0)
    ours = np.asarray(kernel.attention(q, k, v, 1.0))
    xla = np.asarray(layers._explicit_attention(q, k, v, 1.0))
    truth = _reference(q, k, v, 1.0)  # float32 logits of ~1e3 carry ~1e-4 of rounding: compare with XLA's error
    assert np.all(np.isfinite(ours)) and np.abs(ours - truth).max() <= 2 * np.abs(xla - truth).max() + 1e-6
    flat = np.asarray(kernel.attention(jnp.zeros_like(q), k, v, 1.0))
    np.testing.assert_allclose(flat, np.broadcast_to(np.asarray(v, np.float64).mean(0), flat.shape), atol=1e-6)


@needs_kernel
def test_batch_dims_and_vmap():
    q, k, v = _inputs((3, 2, 40, 4, 16), (3, 2, 24, 4, 16), seed=5)
    whole = np.asarray(kernel.attention(q, k, v, 0.25))
    one = np.asarray(kernel.attention(q[1, 0], k[1, 0], v[1, 0], 0.25))
    np.testing.assert_array_equal(whole[1, 0], one)  # batch items are computed exactly as alone
    mapped = np.asarray(jax.jit(jax.vmap(jax.vmap(lambda q, k, v: kernel.attention(q, k, v, 0.25))))(q, k, v))
    np.testing.assert_array_equal(mapped, whole)
    # vmap over the queries only (shared keys): broadcast, same numbers
    shared = np.asarray(jax.vmap(lambda q: kernel.attention(q, k[0, 0], v[0, 0], 0.25))(q[0]))
    np.testing.assert_array_equal(shared[0], np.asarray(kernel.attention(q[0, 0], k[0, 0], v[0, 0], 0.25)))
    assert np.abs(whole - _reference(q, k, v, 0.25)).max() <= 1e-6


@needs_kernel
def test_deterministic():
    q, k, v = _inputs((300, 8, 64), (300, 8, 64), seed=9)
    f = jax.jit(lambda q, k, v: kernel.attention(q, k, v, 0.125))
    np.testing.assert_array_equal(np.asarray(f(q, k, v)), np.asarray(f(q, k, v)))


@needs_kernel
def test_gradient_is_the_explicit_attentions():
    q, k, v = _inputs((12, 2, 8), (10, 2, 8), seed=11)
    loss = lambda f: lambda q, k, v: jnp.sum(jnp.sin(f(q, k, v)))
    fused = jax.grad(loss(lambda q, k, v: layers._kernel_attention(q, k, v, 0.3)), argnums=(0, 1, 2))(q, k, v)
    plain = jax.grad(loss(lambda q, k, v: layers._explicit_attention(q, k, v, 0.3)), argnums=(0, 1, 2))(q, k, v)
    for a, b in zip(fused, plain):
        assert np.abs(np.asarray(a) - np.asarray(b)).max() <= 1e-5 * max(1.0, np.abs(np.asarray(b)).max())


@needs_kernel
def test_the_model_uses_it_on_cpu_unless_switched_off(tiny_dpt):
    q, k, v = _inputs((20, 2, 8), (20, 2, 8))
    hlo = lambda impl: (
        jax.jit(lambda q, k, v: layers.attention(q, k, v, 0.3, need_logits=False, impl=impl)[0])
        .lower(q, k, v)
        .as_text()
    )
    assert kernel.TARGET in hlo("auto") and kernel.TARGET in hlo("cpu_kernel")
    # the logits' path (what the gates read) and the bfloat16 path stay XLA's
    assert kernel.TARGET not in jax.jit(lambda q, k, v: layers.attention(q, k, v, 0.3)[0]).lower(q, k, v).as_text()
    assert (
        kernel.TARGET
        not in jax.jit(lambda q, k, v: layers.attention(q, k, v, 0.3, need_logits=False, dtype=jnp.bfloat16)[0])
        .lower(q, k, v)
        .as_text()
    )
    q4 = q[..., :4]  # 4 channels per head: not a multiple of 8, XLA's attention
    assert (
        kernel.TARGET not in jax.jit(lambda q: layers.attention(q, q, q, 0.3, need_logits=False)[0]).lower(q4).as_text()
    )
    assert kernel.TARGET not in hlo("xla")
    # the model's config chooses it: the whole recurrence program with and without
    from ttsa3r_jax.core.sequence import forward

    img = np.zeros((1, 32, 32, 3), np.float32)
    text = lambda cfg: jax.jit(lambda p: forward(p, cfg, img)[1]["depth"]).lower(tiny_dpt.params).as_text()
    assert kernel.TARGET in text(tiny_dpt.cfg)
    assert kernel.TARGET not in text(tiny_dpt.cfg.replace(attention="xla"))


def test_a_machine_that_cannot_build_it(tmp_path, monkeypatch):
    """A compiler that fails leaves no library in the cache; the switch-off variable is honoured."""
    fake = tmp_path / "bad-c++"
    fake.write_text('#!/bin/sh\nif [ "$1" = --version ]; then echo fake 1.0; exit 0; fi\necho broken >&2\nexit 1\n')
    fake.chmod(fake.stat().st_mode | stat.S_IEXEC)
    monkeypatch.setenv("TTSA3R_KERNEL_CACHE", str(tmp_path / "cache"))
    with pytest.raises(RuntimeError, match="broken"):
        kernel._build(str(fake))
    assert not any(p.is_file() for p in (tmp_path / "cache").rglob("*"))
    monkeypatch.setenv("TTSA3R_CPU_ATTENTION", "0")
    assert kernel._register.__wrapped__() is False and "TTSA3R_CPU_ATTENTION=0" in kernel._reason
    monkeypatch.delenv("TTSA3R_CPU_ATTENTION")
    monkeypatch.setattr(kernel, "_reason", None)
    # where it is unavailable the model's attention is XLA's (what the other attention tests then check)
    with monkeypatch.context() as m:
        m.setattr(kernel, "available", lambda: False)
        q, k, v = _inputs((20, 2, 8), (20, 2, 8))
        f = lambda q, k, v: layers.attention(q, k, v, 0.3, need_logits=False)[0]
        assert kernel.TARGET not in jax.jit(f).lower(q, k, v).as_text()
        np.testing.assert_allclose(np.asarray(f(q, k, v)).reshape(20, 2, 8), _reference(q, k, v, 0.3), atol=1e-6)
    # a good build is cached under a key: the second build is the same file, not rebuilt
    compiler = kernel._compiler()
    if compiler is None:
        return
    first = kernel._build(compiler)
    mtime = first.stat().st_mtime_ns
    assert kernel._build(compiler) == first and first.stat().st_mtime_ns == mtime


def test_the_cache_is_keyed_on_jaxlib_and_the_ffi_api(monkeypatch, tmp_path):
    """Another jaxlib or FFI API version is another library: one built before jax was changed is never loaded."""
    compiler = kernel._compiler()
    if compiler is None:
        pytest.skip("no C++ compiler")
    monkeypatch.setenv("TTSA3R_KERNEL_CACHE", str(tmp_path))
    here = kernel.library_path(compiler)
    ffi = kernel.ffi_api_version(jax.ffi.include_dir())
    assert ffi != "unknown" and f"_ffi{ffi}_" in here.name and f"jaxlib{kernel.jaxlib_version()}" in here.name
    monkeypatch.setattr(kernel, "jaxlib_version", lambda: "0.0.1")
    assert kernel.library_path(compiler) != here
    monkeypatch.undo()
    monkeypatch.setenv("TTSA3R_KERNEL_CACHE", str(tmp_path))
    monkeypatch.setattr(kernel, "ffi_api_version", lambda include: "0.999")
    assert kernel.library_path(compiler) != here
    monkeypatch.undo()
    assert kernel.ffi_api_version(str(tmp_path)) == "unknown"  # headers that do not say


# Run in a fresh interpreter, so that a library that takes the CPU backend down cannot take this process with it:
# the kernel's registration comes first (before anything sets the backend up), then an attention, then what
# run_info.json records.
_CHILD = """
import json
import numpy as np
from ttsa3r_jax.kernels import attention as kernel
available = kernel.available()
from ttsa3r_jax import provenance
from ttsa3r_jax.model import layers
q = np.random.default_rng(0).normal(size=(20, 2, 8)).astype(np.float32)
out = np.asarray(layers.attention(q, q, q, 0.3, need_logits=False)[0])
print(json.dumps({"available": available, "reason": kernel.unavailable_reason(),
                  "attention": provenance.device_info()["attention"], "finite": bool(np.isfinite(out).all())}))
"""


@pytest.mark.parametrize("entry", ["newer_ffi_api", "garbage"])
def test_a_stale_library_in_the_cache_falls_back_to_xla(tmp_path, monkeypatch, entry):
    """A library at this jaxlib's key that cannot register (built against a newer FFI API than the runtime's: the
    failure a cache not keyed on jaxlib met after a downgrade) or cannot load (not a library) leaves XLA's attention,
    the reason named where run_info.json reads it; never a crash."""
    compiler = kernel._compiler()
    if compiler is None:
        pytest.skip("no C++ compiler")
    monkeypatch.setenv("TTSA3R_KERNEL_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("TTSA3R_CPU_ATTENTION", raising=False)
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    lib = kernel.library_path(compiler)  # the key the fresh interpreter computes too
    lib.parent.mkdir(parents=True)
    if entry == "garbage":
        lib.write_bytes(b"not a shared library\n" * 8)
        expect = "OSError"
    else:  # the same source, its handler declaring FFI API minor version 999
        shim = tmp_path / "newer_ffi.h"
        shim.write_text('#include "xla/ffi/api/c_api.h"\n#undef XLA_FFI_API_MINOR\n#define XLA_FFI_API_MINOR 999\n')
        cmd = [compiler, "-O0", "-w", "-std=c++17", "-shared", "-fPIC", f"-I{jax.ffi.include_dir()}"]
        subprocess.run([*cmd, "-include", str(shim), str(kernel.SOURCE), "-o", str(lib)], check=True)
        expect = "API version"
    proc = subprocess.run([sys.executable, "-c", _CHILD], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got["available"] is False and got["finite"], got
    assert expect in got["reason"] and str(lib) in got["reason"], got
    assert got["attention"].startswith("XLA (") and expect in got["attention"], got
