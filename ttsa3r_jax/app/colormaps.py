"""Colour maps for previews and plots (matplotlib's, imported lazily). A leaf module: numpy only at import."""

from __future__ import annotations

import numpy as np

__all__ = ["colorize"]


def colorize(values, vmin: float | None = None, vmax: float | None = None, cmap: str = "turbo") -> np.ndarray:
    """Map a (H,W) array to uint8 RGB (H,W,3) with a matplotlib colormap; non-finite values become black.

    vmin/vmax default to the 2nd and 98th percentiles of the finite values (robust to outliers).
    """
    import matplotlib

    v = np.asarray(values)
    if v.ndim != 2:
        raise ValueError(f"values must have shape (H,W), got ({','.join(str(n) for n in v.shape)})")
    if v.dtype == object or not (np.issubdtype(v.dtype, np.number) or v.dtype == bool):
        raise ValueError(f"values must be a numeric array, got dtype {v.dtype}")
    v = v.astype(np.float64)
    try:
        cm = matplotlib.colormaps[cmap]
    except KeyError:
        raise ValueError(f"unknown matplotlib colormap {cmap!r}") from None
    finite = np.isfinite(v)
    if np.any(finite):
        lo = float(np.percentile(v[finite], 2)) if vmin is None else float(vmin)
        hi = float(np.percentile(v[finite], 98)) if vmax is None else float(vmax)
    else:
        lo, hi = 0.0, 1.0
    span = hi - lo if hi > lo else 1.0
    t = np.clip((np.where(finite, v, lo) - lo) / span, 0.0, 1.0)
    rgb = np.rint(cm(t)[..., :3] * 255.0).astype(np.uint8)
    rgb[~finite] = 0
    return rgb
