"""Batches assembled on a background thread, so the training step does not wait for them.

`CacheLoader` reads large features on its own reader threads but stacks each batch (and turns it
into tensors) inside `next()`, on the training thread: at the tiny preset that was ~7 % of the
step time. Here one thread calls `next(loader)` ahead of the loop. Batch content and order are
unchanged (the loader's order is a pure function of seed and position), and `state_dict()`
reports the loader's position after the last batch *handed out*, not after the ones queued
ahead, so checkpoints resume exactly.
"""

from __future__ import annotations

import queue
import threading
from typing import Any

_END = object()


class BackgroundBatches:
    """Wraps an iterator with `state_dict()` / `load_state_dict()`; `depth` batches are kept ready."""

    def __init__(self, loader: Any, depth: int = 2) -> None:
        self.loader = loader
        self.depth = max(1, depth)
        self._queue: queue.Queue | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._state: dict | None = None  # loader state after the last batch handed out

    def __iter__(self) -> BackgroundBatches:
        return self

    def _start(self) -> None:
        self._state = self.loader.state_dict() if hasattr(self.loader, "state_dict") else None
        self._queue = queue.Queue(maxsize=self.depth)
        self._thread = threading.Thread(target=self._fill, name="batch-prefetch", daemon=True)
        self._thread.start()

    def _put(self, item) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _fill(self) -> None:
        iterator = iter(self.loader)
        while not self._stop.is_set():
            try:
                batch = next(iterator)
                state = self.loader.state_dict() if hasattr(self.loader, "state_dict") else None
            except StopIteration:
                self._put((_END, None))
                return
            except BaseException as err:  # surfaced on the training thread by __next__
                self._put((err, None))
                return
            if not self._put((batch, state)):
                return

    def __next__(self) -> dict:
        if self._thread is None:
            self._start()
        item, state = self._queue.get()
        if item is _END:
            raise StopIteration
        if isinstance(item, BaseException):
            raise item
        self._state = state
        return item

    def state_dict(self) -> dict | None:
        if self._thread is None:
            return self.loader.state_dict() if hasattr(self.loader, "state_dict") else None
        return self._state

    def load_state_dict(self, state: dict) -> None:
        if self._thread is not None:
            raise RuntimeError("BackgroundBatches.load_state_dict: call it before the first batch")
        self.loader.load_state_dict(state)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        if hasattr(self.loader, "close"):
            self.loader.close()
