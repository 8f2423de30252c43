"""Who gets a socket of the Storage SCP, decided as it is accepted: its host, and its host's share.

A connection from a host not on ``--allow-host`` is closed as it is accepted: it holds no thread,
no association slot and no ACSE timer, and no byte of it is read. A host on the list may hold
``max_per_host`` connections at once (from accept until its association ends); beyond that its new
connections are closed the same way. So every host's slots are its own: no number of idle sockets
from one host keeps another host's images out. (pynetdicom's own limit, ``maximum_associations``,
is one pool for every peer and is checked only once an association request has arrived, so idle
sockets from anyone, allowed or not, filled it.)

Refused connections are reported (``report(host, count, reason)``: the DICOM server logs and
audits) once per host per ``window_s`` with how many there were: a peer reconnecting in a loop
makes one line a minute, not one a socket. ``flush`` reports what is left (at shutdown).
"""
from __future__ import annotations

import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Callable

from ..igtl.access import PeerSet


@dataclass
class _Unreported:
    reason: str = ""
    count: int = 0
    reported_at: float | None = None


class HostAdmission:
    """The accept-time check of one Storage SCP (see the module docstring). ``refused``: every
    connection refused so far. At most ``max_hosts`` hosts' report state is kept (a host forgotten
    has its count reported first), so that a peer using many source addresses cannot grow it."""

    def __init__(self, hosts: PeerSet, max_per_host: int, report: Callable[[str, int, str], None],
                 window_s: float = 60.0, max_hosts: int = 4096, clock=time.monotonic):
        if max_per_host < 1:
            raise ValueError("a host needs at least one association")
        self.hosts, self.max_per_host = hosts, max_per_host
        self.refused = 0
        self._report, self._window_s, self._max_hosts, self._clock = report, window_s, max_hosts, clock
        self._state: OrderedDict[str, _Unreported] = OrderedDict()
        self._swept_at = -float("inf")
        self._lock = threading.Lock()

    def refusal(self, host: str, open_from_host: Callable[[], int]) -> str | None:
        """Why a new connection from ``host`` is refused, or None to take it; ``open_from_host()``
        counts the connections it holds (asked only for a host on the list)."""
        if host not in self.hosts:
            return f"host {host} not in --allow-host ({self.hosts})"
        held = open_from_host()
        if held >= self.max_per_host:
            return f"host {host} already holds {held} connections (--max-associations-per-host {self.max_per_host})"
        return None

    def refused_connection(self, host: str, reason: str) -> None:
        """Count one refused connection; report it if ``host`` has had no report for ``window_s``
        (and report any other host's count whose window has passed)."""
        now = self._clock()
        due = []
        with self._lock:
            self.refused += 1
            state = self._state.pop(host, None) or _Unreported()
            self._state[host] = state
            state.reason, state.count = reason, state.count + 1
            if len(self._state) > self._max_hosts:
                forgotten, old = self._state.popitem(last=False)
                if old.count:
                    due.append((forgotten, old.count, old.reason))
            # the other hosts' windows at most once a second: a flood must not cost a pass over all
            sweep = now - self._swept_at >= 1.0
            if sweep:
                self._swept_at = now
            for key, entry in (self._state.items() if sweep else [(host, state)]):
                if entry.count and (entry.reported_at is None or now - entry.reported_at >= self._window_s):
                    due.append((key, entry.count, entry.reason))
                    entry.count, entry.reported_at = 0, now
        for report in due:
            self._report(*report)

    def flush(self) -> None:
        """Report every count not reported yet."""
        with self._lock:
            due = [(key, entry.count, entry.reason) for key, entry in self._state.items() if entry.count]
            self._state.clear()
        for report in due:
            self._report(*report)
