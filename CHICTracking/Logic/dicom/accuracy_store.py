"""The accuracy samples of a session (requested against reached, ``tracking.robot_accuracy``) into
its tracking database: what `serve --db` and `dicom-serve` record of each move the robot made.

`AccuracyStore` is one of ``TrackingServer.accuracy_observers``: called on the tracker thread,
which must not wait for the disk (a commit does, ``synchronous=FULL``), it only queues the sample's
row; one thread writes what is queued in one transaction (``TrackingDB.add_accuracy``). A robot
moves a few times a second at most, so the queue stays short; ``close`` writes what is left.
"""
from __future__ import annotations

import logging
import threading

from ..tracking.robot_accuracy import AccuracySample, sample_record
from .database import TrackingDB

log = logging.getLogger(__name__)


class AccuracyStore:
    """Queues each sample it is called with for session `session_id` of `db`; `stored` counts those
    written."""

    def __init__(self, db: TrackingDB, session_id: int):
        self.db, self.session_id = db, session_id
        self.stored = 0
        self._queue: list[dict] = []
        self._cond = threading.Condition()
        self._closing = False
        self._thread = threading.Thread(target=self._run, name="accuracy-writer", daemon=True)
        self._thread.start()

    def __call__(self, sample: AccuracySample) -> None:
        record = sample_record(sample)
        with self._cond:
            if self._closing:
                log.warning("accuracy sample after close, not stored")
                return
            self._queue.append(record)
            self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._queue and not self._closing:
                    self._cond.wait()
                if not self._queue:
                    return
                batch, self._queue = self._queue, []
            try:
                self.db.add_accuracy(self.session_id, batch)
            except Exception:   # the robot link goes on; the samples were the record's only
                log.exception("cannot store %d accuracy sample(s)", len(batch))
                continue
            self.stored += len(batch)

    def close(self, timeout_s: float = 10.0) -> None:
        """Write what is queued (up to `timeout_s` s) and stop; later samples are not stored."""
        with self._cond:
            self._closing = True
            self._cond.notify()
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            log.warning("accuracy samples still being written after %.0f s", timeout_s)
