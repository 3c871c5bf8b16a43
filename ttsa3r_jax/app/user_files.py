"""Bounded readers of the user's text and JSON files (camera trajectories, intrinsics, a run's saved state): every
failure is one :class:`~ttsa3r_jax.errors.UserError` naming the file (and the line or the JSON field).

Text is UTF-8 (a byte-order mark is accepted) without NUL or other control bytes, at most :data:`MAX_FILE_BYTES`;
numbers are ASCII decimals and finite; JSON nests at most :data:`MAX_JSON_DEPTH` deep, its integers have at most
:data:`MAX_INT_DIGITS` digits, and every field's type is checked where it is read.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np

from ..errors import UserError

__all__ = [
    "read_text",
    "read_json",
    "content_lines",
    "line_tokens",
    "type_name",
    "parse_float",
    "parse_int",
    "json_field",
    "json_value",
    "json_matrix",
    "FLOAT_RE",
    "INT_RE",
    "MAX_FILE_BYTES",
    "MAX_JSON_DEPTH",
    "MAX_INT_DIGITS",
]

MAX_FILE_BYTES = 256 << 20  # a camera file of 10^6 frames is ~100 MB; anything larger is not a camera file
MAX_JSON_DEPTH = 16  # transforms.json nests 4 deep (frames -> frame -> matrix -> row)
MAX_INT_DIGITS = 19  # |n| < 10^19: every id, size and count of these formats
FLOAT_RE = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")  # ASCII digits only
INT_RE = re.compile(r"[+-]?[0-9]+")
_SPACE = " \t\v\f\r"  # what COLMAP's StringTrim and stream extraction treat as blanks (the C locale's isspace)
_SPLIT = re.compile(r"[ \t\v\f\r]+")
_CONTROL = re.compile(r"[\x00-\x08\x0e-\x1f\x7f]")  # in a text file: binary data (tab, newlines, \v \f allowed)


def read_text(path, what: str = "a text file") -> str:
    """The UTF-8 text of ``path`` (a leading byte-order mark dropped); one :class:`UserError` naming the file for a
    missing file, a directory, a file over :data:`MAX_FILE_BYTES`, bytes that are not UTF-8, or binary data (NUL or
    other control bytes)."""
    p = Path(path)
    if not p.is_file():
        raise UserError(f"{p}: no such file (expected {what})")
    try:
        size = p.stat().st_size
        if size > MAX_FILE_BYTES:
            raise UserError(f"{p}: {size} bytes, too large for {what} (at most {MAX_FILE_BYTES >> 20} MiB)")
        data = p.read_bytes()
    except OSError as err:
        raise UserError(f"{p}: cannot read it ({err.strerror or err})") from None
    if data.startswith(b"\xef\xbb\xbf"):
        data = data[3:]
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise UserError(
            f"{p}: not UTF-8 text (byte 0x{data[err.start]:02x} at offset {err.start}); expected {what}"
        ) from None
    bad = _CONTROL.search(text)
    if bad:
        raise UserError(
            f"{p}: binary data, not text (control byte 0x{ord(bad.group()):02x} at character {bad.start()}); "
            f"expected {what}"
        )
    return text


def content_lines(text: str) -> list[str]:
    """Lines split at '\\n' only and trimmed of ASCII blanks (as COLMAP's getline + StringTrim)."""
    return [ln.strip(_SPACE) for ln in text.split("\n")]


def line_tokens(line: str) -> list[str]:
    return [t for t in _SPLIT.split(line) if t]


def parse_float(token: str, where: str) -> float:
    """A finite number written as an ASCII decimal (``1``, ``-2.5``, ``3e-4``), else one error naming ``where``."""
    if not FLOAT_RE.fullmatch(token):
        raise UserError(f"{where}: {token[:40]!r} is not a number")
    value = float(token)
    if not math.isfinite(value):
        raise UserError(f"{where}: {token[:40]!r} is out of range")
    return value


def parse_int(token: str, where: str, low: int | None = None, high: int | None = None) -> int:
    """An integer of at most :data:`MAX_INT_DIGITS` digits in ``[low, high]``."""
    if not INT_RE.fullmatch(token) or len(token.lstrip("+-")) > MAX_INT_DIGITS:
        raise UserError(f"{where}: {token[:40]!r} is not an integer")
    value = int(token)
    if (low is not None and value < low) or (high is not None and value > high):
        raise UserError(f"{where}: {value} is out of range ({low} to {high})")
    return value


def _json_int(text: str) -> int | float:
    if len(text.lstrip("-")) > MAX_INT_DIGITS:
        return math.inf  # refused as out of range where a number is read
    return int(text)


def _json_depth(value, limit: int) -> int:
    stack, deepest = [(value, 1)], 0
    while stack:
        v, d = stack.pop()
        if isinstance(v, (dict, list)):
            deepest = max(deepest, d)
            if deepest > limit:
                return deepest
            stack.extend((c, d + 1) for c in (v.values() if isinstance(v, dict) else v))
    return deepest


def read_json(path, what: str = "a JSON file"):
    """The parsed JSON of ``path`` (:func:`read_text`); bounded: nesting deeper than :data:`MAX_JSON_DEPTH`, integers
    of more than :data:`MAX_INT_DIGITS` digits (read as out of range) and duplicate keys are refused."""
    p = Path(path)
    text = read_text(p, what)

    def pairs(items):
        out = {}
        for k, v in items:
            if k in out:
                raise UserError(f"{p}: the key {k[:40]!r} appears twice in one object")
            out[k] = v
        return out

    try:
        value = json.loads(text, parse_int=_json_int, object_pairs_hook=pairs)
    except RecursionError:
        raise UserError(f"{p}: JSON nested too deeply (at most {MAX_JSON_DEPTH} levels); expected {what}") from None
    except json.JSONDecodeError as err:
        raise UserError(f"{p}: not JSON ({err.msg} at line {err.lineno} column {err.colno}); expected {what}") from None
    except ValueError as err:  # a number json cannot convert
        raise UserError(f"{p}: not JSON ({err}); expected {what}") from None
    if _json_depth(value, MAX_JSON_DEPTH) > MAX_JSON_DEPTH:
        raise UserError(f"{p}: JSON nested too deeply (at most {MAX_JSON_DEPTH} levels); expected {what}")
    return value


def type_name(value) -> str:
    return {dict: "an object", list: "a list", str: "a string", bool: "true/false", type(None): "null"}.get(
        type(value), "a number"
    )


def json_field(obj, key: str, where: str, kind, required: bool = True):
    """``obj[key]`` of JSON type ``kind`` (``dict``, ``list``, ``str``, ``bool``, ``float`` (any finite number),
    ``int``); ``where``: the file and the path of ``obj`` (e.g. ``transforms.json: frames[3]``). None when absent and
    not ``required``."""
    if not isinstance(obj, dict):
        raise UserError(f"{where}: expected an object, got {type_name(obj)}")
    if key not in obj:
        if required:
            raise UserError(f"{where}: no field {key!r}")
        return None
    return json_value(obj[key], f"{where}.{key}" if where and not where.endswith(":") else f"{where} {key}", kind)


def json_value(value, where: str, kind):
    """``value`` checked to be of JSON type ``kind`` (see :func:`json_field`)."""
    if kind is float or kind is int:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise UserError(f"{where}: expected a number, got {type_name(value)}")
        if not math.isfinite(value):
            raise UserError(f"{where}: {value} is not a finite number")
        if kind is int:
            if value != int(value):
                raise UserError(f"{where}: expected an integer, got {value}")
            return int(value)
        return float(value)
    if not isinstance(value, kind) or (kind is not bool and isinstance(value, bool)):
        raise UserError(f"{where}: expected {type_name(kind())}, got {type_name(value)}")
    return value


def json_matrix(value, where: str, rows: int, cols: int) -> np.ndarray:
    """A ``rows x cols`` list of lists of finite numbers -> float64 array."""
    if not isinstance(value, list) or len(value) != rows:
        got = f"{len(value)} rows" if isinstance(value, list) else type_name(value)
        raise UserError(f"{where}: expected a {rows}x{cols} matrix (a list of {rows} rows), got {got}")
    out = np.empty((rows, cols), np.float64)
    for i, row in enumerate(value):
        if not isinstance(row, list) or len(row) != cols:
            got = f"{len(row)} values" if isinstance(row, list) else type_name(row)
            raise UserError(f"{where}[{i}]: expected a row of {cols} numbers, got {got}")
        for j, v in enumerate(row):
            out[i, j] = json_value(v, f"{where}[{i}][{j}]", float)
    return out
