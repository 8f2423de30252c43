"""What `serve --db` records: its audit trail and every slice it tracks, in one session of a tracking database.

`serve` tracks tens of slices a second, and a commit waits for the disk (``synchronous=FULL``),
which its tracker must not do. So `SliceStore`, one of ``TrackingServer.slice_observers``, only
queues what the tracker hands it (the output, what was published, the slice's geometry: no pixels),
a few microseconds (``batch_writer``); its writer turns what is queued into ``database.ServedSlice``
rows and writes them in one transaction (``TrackingDB.add_served_slices``). Stored of each slice:
the IMAGE's device name and sender (``IP:port``), when it was received and acquired (the IMAGE's
timestamp; its received time when the sender left it 0), its geometry (rows, columns,
``ijk_to_ras``; not its pixels -- `serve` keeps no image files, so `replay` has nothing to send of
such a session), the ``results`` row as `dicom-serve` stores one (``result_record``, the CHICStatus
as sent) and the corrections offered (``publish.corrections_of``). IMAGEs answered without being
tracked (SKIPPED for a newer one, BAD_IMAGE) are counted in `serve`'s statistics line, not stored.
Each move the robot carried out goes to the ``accuracy`` table (``accuracy_store``).

The queue holds at most ``max_queued`` slices: beyond that (a disk slower than the scanner) the
oldest is dropped, counted in ``dropped`` and logged once a minute. ``close`` writes what is left.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING, cast

import numpy as np

from .accuracy_store import AccuracyStore
from .audit_store import AuditSession
from .batch_writer import BatchWriter, unchanged
from .database import FrameRecord, Instant, ServedSlice, TrackingDB
from .publish import corrections_of
from .result_record import result_record

if TYPE_CHECKING:
    from ..igtl.tracking_server import ImageStream, Published
    from ..tracking.pipeline import TrackingOutput

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class _Tracked:
    """One slice as the tracker handed it over: its `TrackingOutput`, the `Published`, its geometry."""
    output: TrackingOutput
    published: Published
    frame: FrameRecord


class SliceStore:
    """Called with each slice `serve` tracked (``TrackingServer.slice_observers``): queues it for
    session ``session_id`` of ``db``. ``robot`` is the server's robot link (None without one): what
    it was offered is recorded in ``corrections``."""

    def __init__(self, db: TrackingDB, session_id: int, robot=None, max_queued: int = 10000):
        self.db, self.session_id, self.robot = db, session_id, robot
        self._writer: BatchWriter[_Tracked, _Tracked] = BatchWriter(
            "slice-writer", "tracked slice(s)", self._write, unchanged, max_queued)

    @property
    def stored(self) -> int:
        return self._writer.written

    @property
    def dropped(self) -> int:
        """Slices not stored: dropped for a full queue or in a batch that could not be written."""
        return self._writer.dropped + self._writer.failed

    def __call__(self, image, output, published, plane=None) -> None:
        rows, columns = image.pixels.shape
        self._writer.put(_Tracked(output, published, FrameRecord(0, rows, columns, np.array(image.ijk_to_ras, float))))

    def _write(self, batch: list[_Tracked]) -> None:
        self.db.add_served_slices(self.session_id, [self._served(t) for t in batch])

    def _served(self, tracked: _Tracked) -> ServedSlice:
        output, published = tracked.output, tracked.published
        stream = cast("ImageStream", output.stream)   # the key TrackingServer tracks a slice under
        record = result_record(output, None, None, published)
        return ServedSlice(stream.device_name, stream.peer, Instant.at(output.received_time),
                           Instant.at(output.acquired_time).iso, tracked.frame, record.line, record.crop,
                           record.status, corrections_of(output, published, self.robot))

    def close(self, timeout_s: float = 10.0) -> None:
        """Write what is queued (up to `timeout_s` s) and stop; later slices are not stored."""
        self._writer.close(timeout_s)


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
