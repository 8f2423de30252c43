"""The audit trail into the tracking database: the sink of ``igtl.audit.AuditTrail``.

Events come from the OpenIGTLink I/O thread, the tracker and the association threads; a commit
waits for the disk (``synchronous=FULL``), which none of them may do. So `AuditStore` queues each
event (``batch_writer``) and its writer stores what is queued in one transaction
(``TrackingDB.write_audit``).

A flood cannot grow the table without bound: a refusal or an eviction (``audit.FLOODABLE``) opens
a row for its peer host, action and outcome, and every like one in the next `window_s` seconds
(60) adds to that row's ``count`` instead of a row of its own -- one row per peer host and kind a
minute, the first event's time, address, identity and reason, and how many there were. The first
is written at once, the count follows with the next write. Everything else (targets taken,
releases, corrections sent) is a row each.

The queue holds at most ``max_queued`` rows to write: beyond that (a disk slower than the peers)
the oldest is dropped, counted in ``dropped`` and logged (once a minute), as the transport drops
messages. ``close`` writes what is left.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

from ..igtl.audit import FLOODABLE, AuditEvent, AuditTrail, host_text
from ..igtl.throttle import LogThrottle
from .batch_writer import BatchWriter
from .database import TrackingDB

log = logging.getLogger(__name__)


@dataclass
class _Row:
    """One audit row: its first event, how many events it stands for, and once written its id."""
    event: AuditEvent
    count: int = 1
    row_id: int | None = None
    queued: bool = True   # waiting in the queue (a new row, or a count not yet written)


class AuditStore:
    """Called with each audit event: queues it for session ``session_id`` of ``db``."""

    def __init__(self, db: TrackingDB, session_id: int | None, max_queued: int = 10000, window_s: float = 60.0):
        self.db, self.session_id = db, session_id
        self._windows = LogThrottle(window_s)   # True: a new row for this peer host and kind
        self._open: dict[tuple, _Row] = {}      # the row each (host, action, outcome) adds to now
        self._writer: BatchWriter[_Row, tuple[_Row, int]] = BatchWriter(
            "audit-writer", "audit row(s)", self._write, self._take, max_queued, self._forget)

    @property
    def dropped(self) -> int:
        return self._writer.dropped

    def __call__(self, event) -> None:
        # under the writer's lock: a count added and the row's leaving the queue never interleave
        with self._writer.lock:
            if self._writer.closing:
                log.warning("audit event after close, not stored: %s %s from %s", event.action, event.outcome,
                            event.peer)
                return
            if event.outcome in FLOODABLE:
                key = (host_text(event.peer), event.action, event.outcome)
                opened = self._windows.should_log(key)
                row = self._open.get(key)
                if not opened and row is not None:
                    row.count += 1
                    if not row.queued:
                        row.queued = True
                        self._writer.put(row)
                    return
                row = self._open[key] = _Row(event)
                if len(self._open) > self._windows.max_keys:
                    del self._open[next(iter(self._open))]
            else:
                row = _Row(event)
            self._writer.put(row)

    @staticmethod
    def _take(row: _Row) -> tuple[_Row, int]:
        row.queued = False
        return row, row.count

    @staticmethod
    def _forget(row: _Row) -> None:
        row.queued = False

    def _write(self, batch: list[tuple[_Row, int]]) -> None:
        new = [(row, count) for row, count in batch if row.row_id is None]
        ids = self.db.write_audit(self.session_id, [(row.event, count) for row, count in new],
                                  [(row.row_id, count) for row, count in batch if row.row_id is not None])
        for (row, _), row_id in zip(new, ids, strict=True):
            row.row_id = row_id

    def close(self, timeout_s: float = 10.0) -> None:
        """Write what is queued (up to `timeout_s` s) and stop; later events are logged only."""
        self._writer.close(timeout_s)


class AuditSession:
    """A tracking database session that holds an audit trail (the Slicer module's; `serve --db`'s
    holds its slices too, ``serve_record``): ``trail`` is the ``AuditTrail`` to give the server;
    ``close()`` writes what is queued and ends the session."""

    def __init__(self, db_path, source: str, fiducial: str | None = None, method: str | None = None):
        self.db = TrackingDB(db_path)
        self.session_id = self.db.start_session(source, fiducial, method)
        self.store = AuditStore(self.db, self.session_id)
        self.trail = AuditTrail(self.store)

    def close(self) -> None:
        self.store.close()
        self.db.end_session(self.session_id)
        self.db.close()
