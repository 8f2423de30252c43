"""One writer thread between the threads that must not wait for the disk and the tracking database.

A commit waits for the disk (``synchronous=FULL``); the OpenIGTLink I/O thread, the tracker and the
association threads must not. So each record (``audit_store``, ``serve_record``, ``accuracy_store``)
`put`s what it keeps into a `BatchWriter`, a few microseconds, and its one thread hands everything
queued since the last write to `write` at once (one transaction).

The queue holds at most ``max_queued`` items (None: no bound, for what arrives a few times a second
at most): beyond that (a disk slower than the peers) the oldest is dropped, counted in ``dropped``
and logged once a minute. A batch that cannot be written is logged and counted in ``failed``; the
caller keeps serving. ``close`` writes what is left.
"""
from __future__ import annotations

import collections
import logging
import threading
from collections.abc import Callable
from typing import Generic, TypeVar

from ..igtl.throttle import LogThrottle

log = logging.getLogger(__name__)

Item = TypeVar("Item")
Taken = TypeVar("Taken")


def unchanged(item: Item) -> Item:
    """A batch holds the queued item itself."""
    return item


class BatchWriter(Generic[Item, Taken]):
    """Queues items; one thread named `name` writes them in batches (module docstring).

    `take(item)` is called under ``lock`` as the item leaves the queue: what the batch holds of it
    (`unchanged`: the item itself); `write(batch)` outside the lock. `on_drop(item)` is told of an item dropped
    for a full queue. `what` names the items in the log ("audit row(s)"). ``lock`` is reentrant: an
    owner that changes queued items in place holds it around its change and its `put`.
    """

    def __init__(self, name: str, what: str, write: Callable[[list[Taken]], object],
                 take: Callable[[Item], Taken], max_queued: int | None = None,
                 on_drop: Callable[[Item], None] | None = None):
        self.what = what
        self.written = 0
        self.dropped = 0
        self.failed = 0
        self.lock = threading.Condition()
        self._write = write   # what it returns is not used
        self._take = take
        self._on_drop = on_drop
        self._queue: collections.deque[Item] = collections.deque()
        self._max = max_queued
        self._drops = LogThrottle()
        self._closing = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    @property
    def closing(self) -> bool:
        return self._closing

    def put(self, item: Item) -> bool:
        """Queue `item`; False (and a warning) once the writer is closing: it is not stored."""
        with self.lock:
            if self._closing:
                log.warning("%s after close, not stored", self.what)
                return False
            if self._max is not None and len(self._queue) >= self._max:
                oldest = self._queue.popleft()
                if self._on_drop is not None:
                    self._on_drop(oldest)
                self.dropped += 1
                if self._drops.should_log("full"):
                    log.warning("%s not stored: %d dropped so far (the database is slower than what comes in)",
                                self.what, self.dropped)
            self._queue.append(item)
            self.lock.notify()
            return True

    def _run(self) -> None:
        while True:
            with self.lock:
                while not self._queue and not self._closing:
                    self.lock.wait()
                if not self._queue:
                    return
                batch = [self._take(i) for i in self._queue]
                self._queue.clear()
            try:
                self._write(batch)
            except Exception:   # the log has the failure; the caller keeps serving
                log.exception("cannot store %d %s", len(batch), self.what)
                with self.lock:
                    self.failed += len(batch)
                continue
            self.written += len(batch)

    def close(self, timeout_s: float = 10.0) -> None:
        """Write what is queued (up to `timeout_s` s) and stop; later items are not stored."""
        with self.lock:
            self._closing = True
            self.lock.notify()
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            log.warning("%s still being written after %.0f s", self.what, timeout_s)
