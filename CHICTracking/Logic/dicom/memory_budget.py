"""The memory budget of DICOM intake: bytes of pixels (raw and decoded) in flight and queued.

Every instance the intake takes reserves, before it copies or decodes its pixel data, what
accepting it allocates at most (``intake.intake_cost``); once it is stored, the reservation shrinks
to its decoded frames, which the tracking worker keeps until it has tracked them (``TrackingWorker``'s
cache). A reservation that does not fit waits until other instances are done or the worker's cache
gives room back (``reclaim``: cached frames are dropped, and read back from their files when their
turn comes); after ``wait_s`` it is refused, and the intake answers 0xA700 (out of resources): an
image is refused before it is acknowledged, never lost after. Thread-safe.
"""
from __future__ import annotations

import threading
import time
from collections.abc import Callable

MIB = 1 << 20
DEFAULT_BUDGET_BYTES = 1024 * MIB   # `dicom-serve --memory-budget-mb`: room for a 2^26-pixel image


class Reservation:
    """Bytes held in a `MemoryBudget`; `release(nbytes)` gives back part (or, without an argument,
    all) of them. Releasing more than is held gives back what is held."""

    def __init__(self, budget: MemoryBudget, nbytes: int):
        self._budget = budget
        self.nbytes = nbytes

    def release(self, nbytes: int | None = None) -> None:
        self._budget._give_back(self, self.nbytes if nbytes is None else nbytes)


class MemoryBudget:
    """At most ``limit_bytes`` reserved at once. ``reclaim(nbytes)``, when set, is asked to release
    about ``nbytes`` of reservations it holds (the worker's cached frames) before a reservation
    waits; it is called without the budget's lock held. ``peak_bytes``: the most reserved at once;
    ``waiting``: reservations waiting for room now; ``refused``: those that found none in time."""

    def __init__(self, limit_bytes: int, reclaim: Callable[[int], None] | None = None):
        if limit_bytes <= 0:
            raise ValueError("a memory budget must be positive")
        self.limit_bytes = limit_bytes
        self.reclaim = reclaim
        self.in_use = 0
        self.peak_bytes = 0
        self.waiting = 0
        self.refused = 0
        self._cond = threading.Condition()

    def reserve(self, nbytes: int, wait_s: float) -> Reservation | None:
        """A reservation of ``nbytes``, waiting up to ``wait_s`` seconds for room; None when there
        is none by then, and at once when ``nbytes`` exceeds the whole budget."""
        nbytes = max(int(nbytes), 0)
        deadline = time.monotonic() + wait_s
        while True:
            if self.reclaim is not None:
                with self._cond:
                    shortfall = self.in_use + nbytes - self.limit_bytes
                if 0 < shortfall and nbytes <= self.limit_bytes:
                    self.reclaim(shortfall)   # its releases take the lock: not held here
            with self._cond:
                if self.in_use + nbytes <= self.limit_bytes:
                    self.in_use += nbytes
                    self.peak_bytes = max(self.peak_bytes, self.in_use)
                    return Reservation(self, nbytes)
                remaining = deadline - time.monotonic()
                if nbytes > self.limit_bytes or remaining <= 0:
                    self.refused += 1
                    return None
                # woken by any release; the worker may have cached more meanwhile, so reclaim again
                self.waiting += 1
                try:
                    self._cond.wait(remaining)
                finally:
                    self.waiting -= 1

    def _give_back(self, reservation: Reservation, nbytes: int) -> None:
        with self._cond:
            nbytes = min(max(nbytes, 0), reservation.nbytes)
            reservation.nbytes -= nbytes
            self.in_use -= nbytes
            self._cond.notify_all()
