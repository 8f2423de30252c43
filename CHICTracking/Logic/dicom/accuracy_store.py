"""The accuracy samples of a session (requested against reached, ``tracking.robot_accuracy``) into
its tracking database: what `serve --db` and `dicom-serve` record of each move the robot made.

`AccuracyStore` is one of ``TrackingServer.accuracy_observers``: called on the tracker thread, which
must not wait for the disk, it only queues the sample's row (``batch_writer``); the writer stores
what is queued in one transaction (``TrackingDB.add_accuracy``). A robot moves a few times a second
at most, so the queue needs no bound; ``close`` writes what is left.
"""
from __future__ import annotations

from ..tracking.robot_accuracy import AccuracySample, sample_record
from .batch_writer import BatchWriter, unchanged
from .database import TrackingDB


class AccuracyStore:
    """Queues each sample it is called with for session `session_id` of `db`; `stored` counts those
    written."""

    def __init__(self, db: TrackingDB, session_id: int):
        self.db, self.session_id = db, session_id
        self._writer: BatchWriter[dict, dict] = BatchWriter(
            "accuracy-writer", "accuracy sample(s)", lambda batch: db.add_accuracy(session_id, batch), unchanged)

    @property
    def stored(self) -> int:
        return self._writer.written

    def __call__(self, sample: AccuracySample) -> None:
        self._writer.put(sample_record(sample))

    def close(self, timeout_s: float = 10.0) -> None:
        """Write what is queued (up to `timeout_s` s) and stop; later samples are not stored."""
        self._writer.close(timeout_s)
