"""A log line per key per minute for what a peer can make happen many times a second.

Dropped messages, refused connections and messages, audit rows: each happens per peer and kind, at
whatever rate the peer chooses. One shared "first and every 100th" counter lets one peer's flood
hide another peer's first event; `LogThrottle` keeps a window per key instead::

    throttle = LogThrottle(window_s=60.0)
    if throttle.should_log(("refused", host)):     # counts the event
        log.warning("refused %s (%d so far)", host, throttle.count(("refused", host)))

`should_log(key)` is True for the first event of `key` and then for the first one `window_s`
seconds (or more) after the last True; `count(key)` is how many events of `key` there were so far.
`log(logger, key, message, *args)` is the usual use of both: the line at INFO when it opens a window,
at DEBUG otherwise, with the count so far.
At most `max_keys` keys are kept (the least recently seen is forgotten first, and starts again at
its first event), so a peer inventing keys cannot grow it without bound. Thread-safe.
"""
from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass


@dataclass
class _Key:
    count: int = 0
    logged_at: float = 0.0


class LogThrottle:
    """One True per key per `window_s` seconds (see the module docstring)."""

    def __init__(self, window_s: float = 60.0, max_keys: int = 4096, clock=time.monotonic):
        self.window_s = window_s
        self.max_keys = max_keys
        self._clock = clock
        self._keys: collections.OrderedDict = collections.OrderedDict()
        self._lock = threading.Lock()

    def should_log(self, key) -> bool:
        """Count one event of `key`; True when it opens a window (its first, or `window_s` after
        the last True)."""
        now = self._clock()
        with self._lock:
            entry = self._keys.get(key)
            if entry is None:
                entry = self._keys[key] = _Key()
                if len(self._keys) > self.max_keys:
                    self._keys.popitem(last=False)
                first = True
            else:
                self._keys.move_to_end(key)
                first = now - entry.logged_at >= self.window_s
            entry.count += 1
            if first:
                entry.logged_at = now
            return first

    def count(self, key) -> int:
        """Events of `key` so far (0 for a key never seen or forgotten)."""
        with self._lock:
            entry = self._keys.get(key)
            return entry.count if entry is not None else 0

    def log(self, logger: logging.Logger, key, message: str, *args, level: int = logging.INFO) -> None:
        """Count one event of `key` and log `message % args` with " (N so far)": at `level` when it
        opens a window, else at DEBUG (every event stays in a debug log)."""
        opened = self.should_log(key)
        logger.log(level if opened else logging.DEBUG, message + " (%d so far)", *args, self.count(key))
