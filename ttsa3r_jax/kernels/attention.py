"""A fused float32 softmax attention for XLA's CPU backend (``attention_cpu.cc``, an XLA FFI custom call).

XLA has no fused attention on CPU: its explicit softmax attention runs the two batched products with a 64-wide
side at a third of its GEMM rate (``benchmarks/RESULTS.md``). This kernel does the same arithmetic (logits times
the scale, ``exp(l - max) / sum``, probabilities times values) per (batch, head) pair with the logits of six
queries at a time in L1, on XLA's intra-op thread pool.

It is compiled once per machine, on first use, with the system's C++ compiler (``$CXX`` or ``c++``, ``-O3
-march=native``) into ``$TTSA3R_KERNEL_CACHE`` (default ``~/.cache/ttsa3r_jax/kernels``), keyed on the source, the
compiler, its flags, the CPU, jaxlib's version and the XLA FFI API version of the headers it was built against (both
also in the file's name): a library built for another jaxlib is never loaded after jax is upgraded or downgraded in
the same environment (a handler of a newer FFI API than the runtime's fails to register). :func:`available` is
False (and the model keeps XLA's attention) when there is no compiler, the build fails, the library does not load or
register, jaxlib has no FFI, or ``TTSA3R_CPU_ATTENTION=0``; the reason is in :func:`unavailable_reason` (and in a
run's ``run_info.json``, ``provenance.device_info``).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import platform
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

import jax
import numpy as np

TARGET = "ttsa3r_attention_f32"
SOURCE = Path(__file__).with_name("attention_cpu.cc")
FLAGS = ("-O3", "-march=native", "-std=c++17", "-shared", "-fPIC", "-fno-math-errno")

_reason: str | None = None


def cache_dir() -> Path:
    return Path(os.environ.get("TTSA3R_KERNEL_CACHE", Path.home() / ".cache" / "ttsa3r_jax" / "kernels"))


def _cpu_signature() -> str:
    try:
        text = Path("/proc/cpuinfo").read_text()
        first = text.split("\n\n")[0]
        return "\n".join(line for line in first.splitlines() if line.startswith(("model name", "flags")))
    except OSError:
        return platform.processor() or platform.machine()


def jaxlib_version() -> str:
    try:
        import jaxlib

        return str(jaxlib.__version__)
    except (ImportError, AttributeError):
        return jax.__version__


def ffi_api_version(include: str) -> str:
    """``MAJOR.MINOR`` of the XLA FFI API the headers under ``include`` declare (``c_api.h``), "unknown" where they
    do not say."""
    try:
        text = (Path(include) / "xla" / "ffi" / "api" / "c_api.h").read_text()
    except OSError:
        return "unknown"
    found = [re.search(rf"#define\s+XLA_FFI_API_{part}\s+(\d+)", text) for part in ("MAJOR", "MINOR")]
    return ".".join(m.group(1) for m in found) if all(found) else "unknown"


def library_path(compiler: str) -> Path:
    """Where the library built by ``compiler`` for this source, CPU, jaxlib and FFI API lives in the cache."""
    include = jax.ffi.include_dir()
    version = subprocess.run([compiler, "--version"], capture_output=True, text=True, check=True).stdout
    jaxlib, ffi = jaxlib_version(), ffi_api_version(include)
    parts = [SOURCE.read_text(), compiler, version, " ".join(FLAGS), include, _cpu_signature(), jaxlib, ffi]
    key = hashlib.sha256("\0".join(parts).encode()).hexdigest()[:16]
    tag = re.sub(r"[^0-9A-Za-z.]", "_", f"jaxlib{jaxlib}_ffi{ffi}")
    return cache_dir() / f"attention_cpu_{tag}_{key}.so"


def _build(compiler: str) -> Path:
    include = jax.ffi.include_dir()
    lib = library_path(compiler)
    if lib.is_file():
        return lib
    lib.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=lib.parent) as tmp:  # built aside, then moved: no half-written library
        out = Path(tmp) / lib.name
        proc = subprocess.run(
            [compiler, *FLAGS, f"-I{include}", str(SOURCE), "-o", str(out)], capture_output=True, text=True
        )
        if proc.returncode != 0:
            raise RuntimeError(f"{compiler} failed: {proc.stderr.strip()[-800:]}")
        os.replace(out, lib)
    return lib


def _compiler() -> str | None:
    return os.environ.get("CXX") or shutil.which("c++") or shutil.which("g++") or shutil.which("clang++")


@functools.cache
def _register() -> bool:
    global _reason
    if os.environ.get("TTSA3R_CPU_ATTENTION", "1") == "0":
        _reason = "switched off by TTSA3R_CPU_ATTENTION=0"
        return False
    if not hasattr(jax, "ffi") or not hasattr(jax.ffi, "include_dir"):
        _reason = "this jax has no jax.ffi"
        return False
    compiler = _compiler()
    if not compiler:
        _reason = "no C++ compiler found (set $CXX)"
        return False
    path = None
    try:
        # The CPU backend first: a target registered before it exists is registered inside its setup, where a
        # failure (a handler of another FFI API version) takes the backend down for the process; registered after,
        # the failure is raised here.
        jax.devices("cpu")
        path = _build(compiler)
        lib = ctypes.cdll.LoadLibrary(str(path))
        jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(lib.Ttsa3rAttentionF32), platform="cpu")
    except Exception as err:  # a failed build, load or registration leaves XLA's attention in place
        where = f" (library {path}; delete it to rebuild)" if path is not None else ""
        _reason = f"{type(err).__name__}: {str(err).strip()[:600]}{where}"
        return False
    return True


def available() -> bool:
    """Whether the kernel is built and registered (builds it on the first call)."""
    return _register()


def unavailable_reason() -> str | None:
    _register()
    return _reason


def supports(q_shape, k_shape, dtype) -> bool:
    """Shapes and dtype the kernel takes: float32, ``D`` a multiple of 8, at least one key."""
    return np.dtype(dtype) == np.float32 and q_shape[-1] % 8 == 0 and k_shape[-3] >= 1


def attention(q, k, v, scale: float):
    """``q (..., Nq, H, D)``, ``k/v (..., Nk, H, D)`` float32 -> ``(..., Nq, H, D)``. Call only where
    :func:`available` and :func:`supports` hold, on the CPU backend. No gradient of its own (``layers.attention``
    gives it XLA's explicit attention's)."""
    call = jax.ffi.ffi_call(TARGET, jax.ShapeDtypeStruct(q.shape, q.dtype), vmap_method="broadcast_all")
    return call(q, k, v, scale=np.float32(scale))
