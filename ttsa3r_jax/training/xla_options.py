"""XLA compile options of the training programs (the training step, its validation forward and loss).

On CPU, XLA hands some operations to the YNNPACK library instead of compiling them itself
(``xla_cpu_experimental_ynn_fusion_type``). For the small matrices of the trainable models (64-128 channels, 64
tokens per view) XLA's own kernels are faster: the ``small`` recipe's step (batch 2 x 4 views) took 0.27-0.34 s
without YNNPACK against 0.33-0.39 s with XLA's default, 1.15-1.21x in three A/B pairs (``benchmarks/RESULTS.md``,
"Training step without YNNPACK"). Inference keeps XLA's default: for the released model at 512x144 no YNNPACK was
0.97x, and YNNPACK for products only 1.05-1.09x in one A/B and 0.89x in the next (512x384: 0.97x), so no setting
is a measured gain there. Accelerator backends get no options.
"""

from __future__ import annotations

import functools

import jax

# None: XLA's default. Otherwise a comma-separated list of ``LIBRARY_FUSION_TYPE_*`` values ("": nothing to
# YNNPACK).
TRAINING_CPU_YNN_FUSION: str | None = ""


def compiler_options(backend: str | None = None) -> dict | None:
    """The options of a training program compiled for ``backend`` (default: JAX's default backend); None: none
    (also where this jax / jaxlib does not know the option: older ones have no YNNPACK)."""
    backend = backend or jax.default_backend()
    if backend != "cpu" or TRAINING_CPU_YNN_FUSION is None:
        return None
    options = {"xla_cpu_experimental_ynn_fusion_type": TRAINING_CPU_YNN_FUSION}
    return options if _accepted(tuple(options.items())) else None


@functools.cache
def _accepted(options: tuple) -> bool:
    """Whether this jax / jaxlib compiles a trivial program with ``options`` (once per process and setting)."""
    try:
        jax.jit(lambda x: x + 1, compiler_options=dict(options)).lower(1.0).compile()
    except Exception:  # an unknown option, or a jax.jit without compiler_options
        return False
    return True


def settings() -> tuple:
    """What :func:`jit` reads, with the backend (a cache key: a changed setting gets its own program)."""
    return TRAINING_CPU_YNN_FUSION, jax.default_backend()


def jit(fn, **kwargs):
    """``jax.jit(fn, **kwargs)`` with :func:`compiler_options`."""
    options = compiler_options()
    return jax.jit(fn, **kwargs) if options is None else jax.jit(fn, compiler_options=options, **kwargs)


def lazy_jit(fn, **kwargs):
    """:func:`jit` built at the first call under each :func:`settings` (for programs defined at module level:
    importing the module does not start JAX's backend, and a changed setting gets its own program)."""
    programs = {}

    @functools.wraps(fn)
    def call(*args, **kw):
        key = settings()
        if key not in programs:
            programs[key] = jit(fn, **kwargs)
        return programs[key](*args, **kw)

    return call
