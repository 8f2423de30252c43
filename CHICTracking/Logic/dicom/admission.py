"""Who gets a socket of the Storage SCP, decided as it is accepted: its host, and its host's share.

A connection from a host not on ``--allow-host`` is closed as it is accepted: it holds no thread,
no association slot and no ACSE timer, and no byte of it is read. A host on the list may hold
``max_per_host`` connections at once (from accept until its association ends); beyond that its new
connections are closed the same way. So every host's slots are its own: no number of idle sockets
from one host keeps another host's images out. (pynetdicom's own limit, ``maximum_associations``,
is one pool for every peer and is checked only once an association request has arrived, so idle
sockets from anyone, allowed or not, filled it.)

Each refused connection is passed to ``report(host, reason)``: the DICOM server audits it, and the
audit trail logs a flood and stores it once per host and kind a minute, with its count
(``igtl.audit``): a peer reconnecting in a loop makes one line and one row a minute, not one a socket.
"""
from __future__ import annotations

import threading
from collections.abc import Callable

from ..igtl.access import PeerSet


class HostAdmission:
    """The accept-time check of one Storage SCP (see the module docstring). ``refused``: every
    connection refused so far."""

    def __init__(self, hosts: PeerSet, max_per_host: int, report: Callable[[str, str], None]):
        if max_per_host < 1:
            raise ValueError("a host needs at least one association")
        self.hosts, self.max_per_host = hosts, max_per_host
        self.refused = 0
        self._report = report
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
        """Count one refused connection and report it."""
        with self._lock:
            self.refused += 1
        self._report(host, reason)
