"""How the videos of a batch and the settings of a sweep share one program: :class:`Stacking`, resolved for the
backend by :func:`resolve_stacking`, and :func:`over_axis`, the one place that chooses between ``vmap`` and
``lax.map``."""

from __future__ import annotations

import enum
from collections.abc import Sequence

import jax


class Stacking(enum.Enum):
    """How the videos of a batch and the settings of a sweep share one program."""

    AUTO = "auto"  # MAP on CPU, VMAP on accelerators and over a mesh (resolve_stacking)
    MAP = "map"  # one after the other (lax.map): each slice equals its own single run bit for bit
    VMAP = "vmap"  # batched arithmetic: equal to single runs up to float32 summation order


def resolve_stacking(stacking: Stacking, *, mesh: bool = False, backend: str | None = None) -> Stacking:
    """MAP or VMAP for ``stacking`` (AUTO: MAP on CPU, where batching gains little: B = 4 videos ran at 1.07x the
    frames/s of one at the released size, and each slice then equals its own single run bit for bit; VMAP on
    accelerators and over a mesh, where batching is the point)."""
    if stacking is not Stacking.AUTO:
        return stacking
    if mesh:
        return Stacking.VMAP
    return Stacking.MAP if (backend or jax.default_backend()) == "cpu" else Stacking.VMAP


def over_axis(fn, size: int, stacking: Stacking, in_axes: Sequence[int | None]):
    """``fn`` mapped over a leading axis of ``size`` (the arguments whose ``in_axes`` entry is 0; the others are
    passed whole): the one place that chooses between ``vmap`` and ``lax.map``. An axis of size 1 is squeezed and
    restored around one call, so a single video or setting runs exactly the unstacked computation."""
    mapped = [i for i, a in enumerate(in_axes) if a == 0]

    def call(xs, args):
        full = list(args)
        for i, x in zip(mapped, xs):
            full[i] = x
        return fn(*full)

    def run(*args):
        xs = tuple(args[i] for i in mapped)
        if size == 1:
            out = call(jax.tree_util.tree_map(lambda x: x[0], xs), args)
            return jax.tree_util.tree_map(lambda y: y[None], out)
        if stacking is Stacking.VMAP:
            return jax.vmap(lambda *m: call(m, args))(*xs)
        return jax.lax.map(lambda m: call(m, args), xs)

    return run
