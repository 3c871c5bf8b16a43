"""The live loop's second thread and its bounded records.

:class:`ChunkWorker` takes each chunk's predictions from the model loop and hands them, in order, to the run
writer and the sinks on its own thread, so that a chunk's files and viewer updates overlap the next chunk's model
call (the model runs in XLA's threads, outside the GIL). At most ``depth`` chunks wait (bounded memory: the model
loop waits when they are full); the first error of the worker is raised in the model loop at its next call, and
the chunks after it are not handled. :meth:`ChunkWorker.drain` hands the rest and waits for them (the stream's
end); :meth:`ChunkWorker.abort` (leaving the ``with`` block on an exception) lets the chunk being handled finish
and drops the others, so the writer's staging folder can be removed with nothing writing into it.

:class:`LatencySample` keeps the capture-to-display latencies of a stream of any length in bounded memory: their
count and maximum exactly, and a uniform sample of at most ``cap`` of them (exact reservoir sampling) for the
median and the 95th percentile (exact while the stream has at most ``cap`` frames).
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable

import numpy as np

__all__ = ["ChunkWorker", "LatencySample"]

_END = object()


class ChunkWorker:
    """Calls ``handle(item)`` on one thread for each item :meth:`put`, in order (see the module docstring)."""

    def __init__(self, handle: Callable[[object], None], depth: int = 2, name: str = "ttsa3r-live-writer"):
        self._handle = handle
        self._queue: queue.Queue = queue.Queue(maxsize=max(1, int(depth)))
        self._error: BaseException | None = None
        self._abort = threading.Event()
        self.busy_s = 0.0  # seconds spent handling items
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is _END:
                return
            if self._error is None and not self._abort.is_set():
                t0 = time.perf_counter()
                try:
                    self._handle(item)
                except BaseException as err:  # raised in the model loop (check)
                    self._error = err
                self.busy_s += time.perf_counter() - t0

    @property
    def running(self) -> bool:
        """The thread has not stopped."""
        return self._thread.is_alive()

    def check(self) -> None:
        """Raise the worker's error, if it had one."""
        if self._error is not None:
            raise self._error

    def put(self, item) -> None:
        """Queue ``item`` (waiting while ``depth`` items wait); raises the worker's error."""
        while True:
            self.check()
            try:
                self._queue.put(item, timeout=0.1)
                return
            except queue.Full:
                continue

    def _join(self, interruptible: bool) -> None:
        while self._thread.is_alive():
            try:
                self._thread.join(0.1)
            except KeyboardInterrupt:
                if interruptible:
                    raise

    def drain(self) -> None:
        """Hand every queued item, wait for the last, stop the thread; raises the worker's error."""
        self.put(_END)
        self._join(interruptible=True)  # a second Ctrl-C while the last chunks are written: abort
        self.check()

    def abort(self) -> None:
        """Finish the item being handled, drop the others, stop the thread (nothing is handled after)."""
        self._abort.set()
        while True:
            try:
                self._queue.put_nowait(_END)
                break
            except queue.Full:
                try:
                    self._queue.get_nowait()
                except queue.Empty:
                    pass
        self._join(interruptible=False)

    def __enter__(self) -> ChunkWorker:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self.running:
            self.abort()


class LatencySample:
    """Latencies in bounded memory (see the module docstring)."""

    def __init__(self, cap: int = 10_000, seed: int = 0):
        self.cap = int(cap)
        self.values = np.zeros(self.cap, np.float64)
        self.count = 0
        self.max = float("-inf")
        self._rng = np.random.default_rng(seed)

    def add(self, value: float) -> None:
        value = float(value)
        self.max = max(self.max, value)
        if self.count < self.cap:
            self.values[self.count] = value
        else:  # Algorithm R: the new value replaces a random one with probability cap / (count + 1)
            j = int(self._rng.integers(0, self.count + 1))
            if j < self.cap:
                self.values[j] = value
        self.count += 1

    def summary(self) -> dict:
        """``median``, ``p95``, ``max`` (seconds, rounded to 0.1 ms) and ``count``."""
        if not self.count:
            return {"median": None, "p95": None, "max": None, "count": 0}
        a = self.values[: min(self.count, self.cap)]
        return {
            "median": round(float(np.median(a)), 4),
            "p95": round(float(np.percentile(a, 95)), 4),
            "max": round(self.max, 4),
            "count": self.count,
        }
