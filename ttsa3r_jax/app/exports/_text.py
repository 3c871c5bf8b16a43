"""Vectorised text formatting for large exports (COLMAP points3D.txt): byte-identical to Python's formatting.

Each column of a text table is a block of uint8 characters plus a keep mask, stored transposed -- (character
position, row) -- so that every step writes contiguous memory; `join_columns` transposes them chunk by chunk into
rows and keeps the kept characters. No Python-level loop over rows.
"""

from __future__ import annotations

import numpy as np

__all__ = ["format_int_column", "format_g9_column", "join_columns"]

_ZERO = ord("0")
_P = 9  # significant digits, as in f"{x:.9g}"


def format_int_column(values) -> tuple[np.ndarray, np.ndarray]:
    """Non-negative integers as decimal text (like str(int)): (chars (w,n) uint8, keep (w,n) bool)."""
    v = np.asarray(values, dtype=np.int64).reshape(-1)
    if v.size and v.min() < 0:
        raise ValueError("format_int_column handles non-negative integers only")
    width = max(1, len(str(int(v.max())))) if v.size else 1
    chars = np.empty((width, v.size), np.uint8)
    m = v
    for k in range(width - 1, -1, -1):
        m, chars[k] = np.divmod(m, 10)
    # keep from the first non-zero digit on; the last digit always (so 0 prints as "0")
    keep = np.logical_or.accumulate(chars != 0, axis=0)
    keep[-1] = True
    chars += _ZERO
    return chars, keep


def format_g9_column(values) -> tuple[np.ndarray, np.ndarray]:
    """Floats as f"{x:.9g}" text: (chars (28,n) uint8, keep (28,n) bool).

    The nine significant digits are found in float64 arithmetic; a value whose scaled mantissa lies within
    1e-5 of a rounding tie (where that arithmetic could round the wrong way), and any non-finite value, is
    formatted by Python instead, so the text is always exactly Python's.
    """
    x = np.asarray(values, dtype=np.float64).reshape(-1)
    n = x.size
    a = np.abs(x)
    finite = np.isfinite(x)
    nz = finite & (a > 0)
    safe = np.where(nz, a, 1.0)
    exp10 = np.floor(np.log10(safe)).astype(np.int64)
    for _ in range(3):  # log10 may be off by one near powers of ten: fix X until 1e8 <= D < 1e9
        scaled = _scale(safe, (_P - 1) - exp10)
        rounded = np.rint(scaled)  # half to even: right on an exact tie, and near ones go to Python below
        low = rounded < 10 ** (_P - 1)
        high = rounded >= 10**_P
        if not (low.any() or high.any()):
            break
        exp10 = exp10 - low + high
    ambiguous = ~finite | (nz & ((np.abs(scaled - np.floor(scaled) - 0.5) < 1e-5) | low | high))
    mant = np.where(nz & ~ambiguous, rounded, 0).astype(np.int64)
    exp10 = np.where(nz, exp10, 0)

    digits = np.empty((_P, n), np.uint8)  # most significant first
    m = mant
    for k in range(_P - 1, -1, -1):
        m, digits[k] = np.divmod(m, 10)
    # index of the last non-zero digit (-1 for zero)
    last = np.where(mant > 0, (_P - 1) - np.argmax(digits[::-1] != 0, axis=0), -1)
    use_exp = nz & ((exp10 < -4) | (exp10 >= _P))
    s = np.where(use_exp, 0, exp10)  # the decimal point follows digit s; s < 0: "0." and -s-1 zeros first

    # layout (one row per character position, one column per value, as everywhere in this module):
    # [sign]["0." + 3 zeros][digit, optional "." after it] x 9 [e][+/-][2 exponent digits] = 28 positions
    w = 1 + 5 + 2 * _P + 4
    chars = np.empty((w, n), np.uint8)
    keep = np.empty((w, n), bool)
    chars[0] = ord("-")
    keep[0] = np.signbit(x)
    chars[1:6] = np.frombuffer(b"0.000", np.uint8)[:, None]
    lead = s < 0
    keep[1] = lead
    keep[2] = lead
    for j in range(3):
        keep[3 + j] = j < -s - 1
    upto = np.maximum(s, last)
    more = last > s
    for k in range(_P):
        chars[6 + 2 * k] = digits[k] + _ZERO
        keep[6 + 2 * k] = k <= upto
        chars[7 + 2 * k] = ord(".")
        keep[7 + 2 * k] = (s == k) & more
    e = np.abs(exp10)
    chars[-4] = ord("e")
    chars[-3] = np.where(exp10 < 0, ord("-"), ord("+"))
    chars[-2] = (e // 10) % 10 + _ZERO
    chars[-1] = e % 10 + _ZERO
    keep[-4:] = use_exp

    for i in np.flatnonzero(ambiguous):  # rare: exact Python formatting
        text = f"{float(x[i]):.9g}".encode("ascii")
        if len(text) > w:
            raise ValueError(f"cannot format {x[i]!r} in {w} characters")
        chars[:, i] = ord(" ")
        chars[: len(text), i] = np.frombuffer(text, np.uint8)
        keep[:, i] = False
        keep[: len(text), i] = True
    return chars, keep


_EXACT_POW10 = 10.0 ** np.arange(23)  # 1e0 .. 1e22 are exact in float64


def _scale(a: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """a * 10**shift in float64 by exact powers of ten (1e22 at most each; float32's range needs <= 3)."""
    step = np.clip(shift, -22, 22)
    factor = _EXACT_POW10[np.abs(step)]
    out = np.where(step >= 0, a * factor, a / factor)
    rest = shift - step
    more = np.flatnonzero(rest)
    if more.size:  # tiny or huge values only
        out[more] = _scale(out[more], rest[more])
    return out


def join_columns(parts, chunk: int = 1 << 14) -> bytes:
    """Concatenate per-row pieces -- (chars, keep) pairs or constant bytes -- into text, row after row.

    Rows are handled `chunk` at a time: each piece's slice is transposed into a small row-major buffer (it stays
    in cache), whose kept characters, read row by row, are that chunk's text.
    """
    n = next(p[0].shape[1] for p in parts if isinstance(p, tuple))
    parts = [_used_columns(p) if isinstance(p, tuple) else p for p in parts]
    widths = [p[0].shape[0] if isinstance(p, tuple) else len(p) for p in parts]
    starts = np.cumsum([0] + widths)
    chars = np.empty((min(chunk, n), int(starts[-1])), np.uint8)
    keep = np.empty(chars.shape, bool)
    for p, a, b in zip(parts, starts[:-1], starts[1:]):
        if not isinstance(p, tuple):  # constant text: the same in every row
            chars[:, a:b] = np.frombuffer(p, np.uint8)
            keep[:, a:b] = True
    out = []
    for r0 in range(0, n, chunk):
        m = min(chunk, n - r0)
        for p, a, b in zip(parts, starts[:-1], starts[1:]):
            if isinstance(p, tuple):
                chars[:m, a:b] = p[0][:, r0 : r0 + m].T
                keep[:m, a:b] = p[1][:, r0 : r0 + m].T
        out.append(chars[:m][keep[:m]].tobytes())
    return b"".join(out)


def _used_columns(piece):
    """Drop the columns that no row keeps (the exponent or "0.000" columns of most point clouds)."""
    chars, keep = piece
    used = keep.any(axis=1)
    return piece if used.all() else (chars[used], keep[used])
