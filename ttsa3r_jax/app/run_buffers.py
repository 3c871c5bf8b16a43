"""The run writer's bounded-memory accumulators: per-frame prediction arrays streamed to raw files and assembled
into one ``.npz`` (:class:`NpzStream`), and the fused point cloud's samples (:class:`PointSample` for a stream,
:class:`PointsKept` for a result that arrives whole). The clouds carry each point's confidence beside its colour."""

from __future__ import annotations

import shutil
import zipfile
from pathlib import Path

import numpy as np

__all__ = ["NpzStream", "PointSample", "PointsKept"]


class NpzStream:
    """Append per-frame arrays key by key to raw files; :meth:`write` assembles an uncompressed ``.npz``
    (standard ``np.load`` format, the bytes ``np.savez`` writes) by streaming those files, so the arrays are never
    all in memory."""

    def __init__(self, folder: Path):
        self.folder = folder
        folder.mkdir()
        self.meta: dict[str, tuple[np.dtype, tuple, int]] = {}

    def append(self, key: str, array) -> None:
        a = np.ascontiguousarray(array)
        if key not in self.meta:
            self.meta[key] = (a.dtype, a.shape[1:], 0)
        dtype, tail, n = self.meta[key]
        if a.dtype != dtype or a.shape[1:] != tail:
            raise RuntimeError(f"prediction {key!r} changed from {dtype}{tail} to {a.dtype}{a.shape[1:]}")
        with open(self.folder / f"{key}.raw", "ab") as f:
            f.write(a.tobytes())
        self.meta[key] = (dtype, tail, n + a.shape[0])

    def memmap(self, key: str, mode: str = "r") -> np.ndarray:
        dtype, tail, n = self.meta[key]
        return np.memmap(self.folder / f"{key}.raw", dtype=dtype, mode=mode, shape=(n,) + tail)

    def write(self, path: Path) -> None:
        with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
            for key, (dtype, tail, n) in self.meta.items():
                with zf.open(f"{key}.npy", "w", force_zip64=True) as dst:
                    header = {
                        "descr": np.lib.format.dtype_to_descr(dtype),
                        "fortran_order": False,
                        "shape": (n,) + tail,
                    }
                    np.lib.format.write_array_header_1_0(dst, header)
                    with open(self.folder / f"{key}.raw", "rb") as src:
                        shutil.copyfileobj(src, dst, 16 << 20)

    def remove(self) -> None:
        shutil.rmtree(self.folder, ignore_errors=True)


class PointSample:
    """Uniform sample without replacement of at most ``cap`` points from a stream (each point gets a random key;
    the ``cap`` smallest keys are kept), pruned whenever the buffer exceeds twice the cap."""

    def __init__(self, cap: int, seed: int):
        self.cap = cap
        self.rng = np.random.default_rng(seed)
        self.parts: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self.count = 0
        self.seen = 0

    def add(self, pts: np.ndarray, col: np.ndarray, conf: np.ndarray) -> None:
        if not len(pts):
            return
        self.parts.append((pts, col, conf, self.rng.random(len(pts))))
        self.count += len(pts)
        self.seen += len(pts)
        if self.count > 2 * self.cap:
            self._prune()

    def _prune(self) -> None:
        pts, col, conf, keys = (np.concatenate(x) for x in zip(*self.parts))
        if len(keys) > self.cap:
            keep = np.sort(np.argpartition(keys, self.cap - 1)[: self.cap])
            pts, col, conf, keys = pts[keep], col[keep], conf[keep], keys[keep]
        self.parts, self.count = [(pts, col, conf, keys)], len(keys)

    def result(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(points (N,3), colours (N,3) uint8, confidences (N,))``."""
        if not self.parts:
            return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), np.zeros(0, np.float32)
        self._prune()
        return self.parts[0][:3]


class PointsKept:
    """Every point added, subsampled once at the end to at most ``cap`` (a sorted uniform choice): the cloud of a
    result that arrives whole (global alignment)."""

    def __init__(self, cap: int, seed: int):
        self.cap, self.seed = cap, seed
        self.parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.seen = 0

    def add(self, pts: np.ndarray, col: np.ndarray, conf: np.ndarray) -> None:
        self.parts.append((pts, col, conf))
        self.seen += len(pts)

    def result(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(points (N,3), colours (N,3) uint8, confidences (N,))``."""
        if not self.parts:
            return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), np.zeros(0, np.float32)
        pts, col, conf = self.parts[0] if len(self.parts) == 1 else (np.concatenate(x) for x in zip(*self.parts))
        if len(pts) > self.cap:
            keep = np.sort(np.random.default_rng(self.seed).choice(len(pts), self.cap, replace=False))
            pts, col, conf = pts[keep], col[keep], conf[keep]
        return pts, col, conf
