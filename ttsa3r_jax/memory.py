"""Returning freed heap to the OS: glibc keeps what conversion and XLA's compiler free, and that retained heap
adds to the peak of the next execution. Measured on the released model at 512x384 (ttsa3r, 4 frames): the
compiler leaves ~0.7 GiB of freed heap behind; trimming it lowers the next call's peak by ~0.35 GiB.
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import threading

import jax

_BACKEND_COMPILE = "/jax/core/compile/backend_compile_duration"
_MIN_COMPILE_S = 1.0  # only programs big enough for their compiler to leave a large heap behind
_scope = threading.local()


def return_freed_memory(collect: bool = True) -> None:
    """``malloc_trim(0)``: hand the freed heap back to the OS (no-op where the C library is not glibc)."""
    if collect:
        gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def _on_event(event: str, duration: float, **_) -> None:
    if event == _BACKEND_COMPILE and duration >= _MIN_COMPILE_S and getattr(_scope, "depth", 0):
        _scope.compiled = True
        return_freed_memory(collect=False)  # between compiling and running: the run's buffers reuse the pages


jax.monitoring.register_event_duration_secs_listener(_on_event)


@contextlib.contextmanager
def trim_after_compile():
    """Within this block (our own entry points only), every large compile is followed by a trim before its
    program runs, and the block ends with one more trim if anything was compiled (the run's freed buffers)."""
    _scope.depth = getattr(_scope, "depth", 0) + 1
    outer = getattr(_scope, "compiled", False)
    _scope.compiled = False
    try:
        yield
    finally:
        _scope.depth -= 1
        if _scope.compiled:
            return_freed_memory(collect=False)
        _scope.compiled = outer or _scope.compiled
