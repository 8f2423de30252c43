"""What `serve --db` records: its audit trail and every slice it tracks, in one session of a tracking database.

`serve` tracks tens of slices a second, and a commit waits for the disk (``synchronous=FULL``),
which its tracker must not do. So `SliceStore`, one of ``TrackingServer.slice_observers``, only
queues what the tracker hands it (the output, what was published, the slice's geometry: no pixels),
a few microseconds; one thread turns what is queued into ``database.ServedSlice`` rows and writes
them in one transaction (``TrackingDB.add_served_slices``). Stored of each slice: the IMAGE's device name and sender
(``IP:port``), when it was received and acquired (the IMAGE's timestamp; its received time when
the sender left it 0), its geometry (rows, columns, ``ijk_to_ras``; not its pixels -- `serve` keeps
no image files, so `replay` has nothing to send of such a session), the ``results`` row as
`dicom-serve` stores one (``result_record``, the CHICStatus as sent) and the corrections offered
(``publish.corrections_of``). IMAGEs answered without being tracked (SKIPPED for a newer one,
BAD_IMAGE) are counted in `serve`'s statistics line, not stored. Each move the robot carried out
goes to the ``accuracy`` table (``accuracy_store``).

The queue holds at most ``max_queued`` slices: beyond that (a disk slower than the scanner) the
oldest is dropped, counted in ``dropped`` and logged once a minute. ``close`` writes what is left.
"""
from __future__ import annotations

import collections
import logging
import threading
from dataclasses import dataclass

import numpy as np

from ..igtl.throttle import LogThrottle
from .accuracy_store import AccuracyStore
from .audit_store import AuditSession
from .database import FrameRecord, Instant, ServedSlice, TrackingDB
from .publish import corrections_of
from .result_record import result_record

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class _Tracked:
    """One slice as the tracker handed it over: its `TrackingOutput`, the `Published`, its geometry."""
    output: object
    published: object
    frame: FrameRecord


class SliceStore:
    """Called with each slice `serve` tracked (``TrackingServer.slice_observers``): queues it for
    session ``session_id`` of ``db``. ``robot`` is the server's robot link (None without one): what
    it was offered is recorded in ``corrections``."""

    def __init__(self, db: TrackingDB, session_id: int, robot=None, max_queued: int = 10000):
        self.db, self.session_id, self.robot = db, session_id, robot
        self.stored = 0
        self.dropped = 0
        self._max = max_queued
        self._queue: collections.deque[_Tracked] = collections.deque()
        self._drops = LogThrottle()
        self._cond = threading.Condition()
        self._closing = False
        self._thread = threading.Thread(target=self._run, name="slice-writer", daemon=True)
        self._thread.start()

    def __call__(self, image, output, published, plane=None) -> None:
        rows, columns = image.pixels.shape
        tracked = _Tracked(output, published, FrameRecord(0, rows, columns, np.array(image.ijk_to_ras, float)))
        with self._cond:
            if self._closing:
                log.warning("tracked slice after close, not stored")
                return
            if len(self._queue) >= self._max:
                self._queue.popleft()
                self._dropped(1)
            self._queue.append(tracked)
            self._cond.notify()

    def _served(self, tracked: _Tracked) -> ServedSlice:
        output, published = tracked.output, tracked.published
        stream = output.stream   # an igtl.tracking_server.ImageStream
        record = result_record(output, None, None, published)
        return ServedSlice(stream.device_name, stream.peer, Instant.at(output.received_time),
                           Instant.at(output.acquired_time).iso, tracked.frame, record.line, record.crop,
                           record.status, corrections_of(output, published, self.robot))

    def _dropped(self, count: int) -> None:
        self.dropped += count
        if self._drops.should_log("dropped"):
            log.warning("tracked slices not stored: %d so far (the database is slower than the scanner)",
                        self.dropped)

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._queue and not self._closing:
                    self._cond.wait()
                if not self._queue:
                    return
                batch = list(self._queue)
                self._queue.clear()
            try:
                self.db.add_served_slices(self.session_id, [self._served(t) for t in batch])
            except Exception:   # the server keeps serving; the clients had every answer
                log.exception("cannot store %d tracked slice(s)", len(batch))
                with self._cond:
                    self._dropped(len(batch))
                continue
            self.stored += len(batch)

    def close(self, timeout_s: float = 10.0) -> None:
        """Write what is queued (up to `timeout_s` s) and stop; later slices are not stored."""
        with self._cond:
            self._closing = True
            self._cond.notify()
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            log.warning("tracked slices still being written after %.0f s", timeout_s)


class ServeRecord:
    """The tracking database session of `serve --db`: ``trail`` is the ``AuditTrail`` to give the
    server, `follow(server)` records each slice it tracks and each accuracy sample of its robot
    link (``accuracy_store.AccuracyStore``), ``close()`` writes what is queued and ends the session."""

    def __init__(self, db_path, source: str, fiducial: str | None = None, method: str | None = None):
        self._audit = AuditSession(db_path, source, fiducial, method)
        self.db, self.session_id, self.trail = self._audit.db, self._audit.session_id, self._audit.trail
        self.slices = SliceStore(self.db, self.session_id)
        self.accuracy = AccuracyStore(self.db, self.session_id)

    def follow(self, server) -> None:
        """Record every slice the ``TrackingServer`` `server` tracks, what its robot link was
        offered and what each move the robot made reached."""
        self.slices.robot = server.robot
        server.slice_observers.append(self.slices)
        server.accuracy_observers.append(self.accuracy)

    def close(self) -> None:
        self.slices.close()
        self.accuracy.close()
        self._audit.close()
