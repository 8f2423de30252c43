"""Latest-frame-wins processing on one background thread (pure Python, no MRML, no Qt).

A scanner can send slices faster than they register. Queueing them would make the pose lag
further behind with every frame, so only the newest waiting frame is kept: `submit()` replaces
a frame that has not started yet (counted in `skipped`), and the worker thread always takes the
newest one when it becomes free. Results are collected, in processing order, for the caller's
thread to apply with `take_results()` -- MRML nodes must only be touched from the thread that
owns the scene.

`LatestWinsMailbox` is the one slot underneath, for a caller that keeps its own thread (the
OpenIGTLink server's tracker): `put()` replaces what waits and hands the replaced item back (the
server answers it SKIPPED), `take()` waits for the newest, `close()` ends the waiting.
"""
from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any, Generic, TypeVar

T = TypeVar("T")


class LatestWinsMailbox(Generic[T]):
    """One slot holding the newest item not yet taken; items are never None (None means "nothing")."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: T | None = None
        self._closed = False

    def put(self, item: T) -> T | None:
        """Leave `item` for the taker; returns the item it replaced (never taken), else None."""
        if item is None:
            raise ValueError("a mailbox item must not be None")
        with self._cond:
            replaced, self._item = self._item, item
            self._cond.notify()
        return replaced

    def take_nowait(self) -> T | None:
        """The waiting item (emptying the slot), or None when there is none."""
        with self._cond:
            item, self._item = self._item, None
        return item

    def take(self) -> T | None:
        """Wait for an item and take it; None once `close()` was called (a waiting item is dropped:
        after a stop nothing more is processed)."""
        with self._cond:
            while self._item is None and not self._closed:
                self._cond.wait()
            if self._closed:
                return None
            item, self._item = self._item, None
        return item

    def close(self) -> None:
        """Wake `take()` for good: it returns None from now on."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()


class LatestWinsWorker:
    """Runs `process(frame)` for the newest submitted frame; at most one at a time.

    `process` runs on a worker thread and must not touch the MRML scene; what it returns is queued
    for `take_results()`, and so is an exception it raises (as the exception object), because a
    bad frame must not stop the stream."""

    def __init__(self, process: Callable[[Any], Any]) -> None:
        self._process = process
        # held around the mailbox's put and take so that "nothing waits" and "not busy" change
        # together: a frame submitted as the thread finds the slot empty still gets a thread
        self._lock = threading.Lock()
        self._idle = threading.Condition(self._lock)
        self._mailbox: LatestWinsMailbox[Any] = LatestWinsMailbox()
        self._busy = False
        self._results: list[Any] = []
        self.submitted = 0
        self.processed = 0
        self.skipped = 0

    def submit(self, frame: Any) -> None:
        """Offer a frame (not None); it replaces a waiting one, never one being processed."""
        with self._lock:
            self.submitted += 1
            if self._mailbox.put(frame) is not None:
                self.skipped += 1
            if not self._busy:
                self._busy = True
                threading.Thread(target=self._run, name="CHICTracking-live", daemon=True).start()

    def _run(self) -> None:
        while True:
            with self._lock:
                frame = self._mailbox.take_nowait()
                if frame is None:
                    self._busy = False
                    self._idle.notify_all()
                    return
            try:
                result = self._process(frame)
            except Exception as exc:
                result = exc
            with self._lock:
                self._results.append(result)
                self.processed += 1

    def take_results(self) -> list[Any]:
        """Everything finished since the last call, oldest first."""
        with self._lock:
            results, self._results = self._results, []
        return results

    @property
    def busy(self) -> bool:
        with self._lock:
            return self._busy

    def wait_idle(self, timeout_s: float = 30.0) -> bool:
        """Block until no frame is waiting or running; False if `timeout_s` passed first."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while self._busy:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._idle.wait(remaining)
        return True
