"""The tracking worker: takes stored images in received order, tracks them, commits the results.

The database is the queue.  Intake commits an image row, acknowledges the C-STORE and wakes this
worker; the worker tracks every image that has no result yet (``TrackingDB.pending_images``), so
images acknowledged before a crash are tracked after the restart.  One thread, in received order,
because a pose may be evidence for the next slice of its series (`series_stream`: the pipeline's
stream key, so a pose of one series is never evidence for another).

Each image goes through ``TrackingPipeline.process`` (registration, pose gates, correction, robot
gates, STATUS, and the valid tracking area with its full-image retry — the same code the
OpenIGTLink server runs).

Stored per image (``results``): ``result_record.result_record`` -- the ``register --json`` line,
the crop used, and the pipeline's STATUS and gate verdicts.  ``publish(output,
image, result_id)`` — when given — then sends the verdict out (OpenIGTLink clients, robot); the
result is committed first, so whatever reached a client or the robot is in the database.
Times: ``received``/``acquired`` are Unix seconds; the latency hook gets the commit time.
"""

from __future__ import annotations

import datetime as _dt
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import pydicom

from ..core.image_io import SliceImage, slices_from_dataset
from ..tracking.pipeline import TrackingOutput, TrackingPipeline
from ..tracking.status import Verdict
from .database import PendingImage, TrackingDB
from .intake import IntakeOutcome
from .memory_budget import DEFAULT_BUDGET_BYTES, MemoryBudget, Reservation
from .result_record import result_record

log = logging.getLogger(__name__)


class TrackingWorker:
    """Background thread draining untracked images from ``db`` through ``pipeline``.

    ``on_result(pending, result_id, committed_unix)`` is called after each commit (benchmarks,
    tests); ``on_slice(image, output, published)`` (an attribute, None by default) after each
    tracked image, with what ``publish`` returned (None without it) -- the supervision page
    (``web``) follows the session through it; ``submitted`` and ``tracked`` count frames handed
    over by intake and tracked during this run.  The frames decoded at intake are kept in memory
    so the worker does not read them back from disk, each holding its bytes in ``budget`` (the
    intake's ``MemoryBudget``; default: one of its own) until it is tracked: the backlog in memory
    is bounded by bytes. When intake needs room, the frames to be tracked last are dropped
    (``budget.reclaim``, which this worker sets) and read back from their files when their turn comes.
    The frame being tracked stays reserved until it is done; not in the budget: a frame read back
    from its file, and what the registration allocates (about 20 bytes a pixel), for the one frame
    the worker tracks at a time.
    """

    def __init__(self, db: TrackingDB, pipeline: TrackingPipeline,
                 publish: Callable[[TrackingOutput, SliceImage, int], object] | None = None,
                 on_result: Callable[[PendingImage, int, float], None] | None = None,
                 budget: MemoryBudget | None = None):
        self.db = db
        self.pipeline = pipeline
        self.publish = publish
        self.on_result = on_result
        self.on_slice = None
        self.submitted = 0
        self.tracked = 0
        self.budget = budget or MemoryBudget(DEFAULT_BUDGET_BYTES)
        self.budget.reclaim = self._reclaim
        self._cache: OrderedDict[int, _Cached] = OrderedDict()
        self._cache_lock = threading.Lock()
        self._wake = threading.Event()
        self._idle = threading.Event()
        self._stop = threading.Event()
        self._last_id = 0
        self._thread = threading.Thread(target=self._run, name="tracking-worker", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread.ident is not None:  # started
            self._thread.join(timeout)

    def submit(self, outcome: IntakeOutcome) -> None:
        """Hand over the freshly committed frames of a stored instance (``Intake``'s ``on_stored``),
        with their ``reservation``, which is released once each frame is tracked or dropped."""
        reservation = outcome.reservation
        assert reservation is not None   # Intake reserves a stored instance's frames before on_stored
        self.submitted += len(outcome.image_ids)
        with self._cache_lock:
            for image_id, image in zip(outcome.image_ids, outcome.slices, strict=True):
                self._cache[image_id] = _Cached(image, outcome.acquired_unix, reservation, image.pixels.nbytes)
        self._idle.clear()
        self._wake.set()

    def _reclaim(self, nbytes: int) -> None:
        """Drop cached frames, the last to be tracked first, until ``nbytes`` are given back (or
        the cache is empty)."""
        freed = 0
        with self._cache_lock:
            while self._cache and freed < nbytes:
                _, cached = self._cache.popitem(last=True)
                cached.release()
                freed += cached.nbytes
        if freed:
            log.debug("gave %d bytes of cached frames back to intake", freed)

    def wait_idle(self, timeout: float) -> bool:
        """Block until no image is waiting (True) or ``timeout`` seconds pass (False)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self._idle.wait(min(0.2, max(0.0, deadline - time.monotonic()))):
                if not self.db.pending_images(limit=1):
                    return True
                self._wake.set()
        return False

    # ------------------------------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.clear()
            try:
                batch = self.db.pending_images(after_id=self._last_id, limit=64)
            except Exception:
                log.exception("cannot read the image queue")
                batch = []
            if not batch:
                self._idle.set()
                self._wake.wait(0.5)
                continue
            for pending in batch:
                if self._stop.is_set():
                    return
                self._track(pending)
                self._last_id = pending.image_id

    def _take_cached(self, image_id: int) -> _Cached | None:
        with self._cache_lock:
            cached = self._cache.pop(image_id, None)
            # Frames handed over after the worker had already read them from disk are stale.
            while self._cache and next(iter(self._cache)) < image_id:
                self._cache.popitem(last=False)[1].release()
        return cached

    @staticmethod
    def _load(pending: PendingImage) -> tuple[SliceImage, float | None]:
        ds = pydicom.dcmread(pending.file_path)
        image = slices_from_dataset(ds)[pending.frame]
        acquired = None
        if pending.acquisition_time:
            acquired = _dt.datetime.fromisoformat(pending.acquisition_time).timestamp()
        return image, acquired

    def _track(self, pending: PendingImage) -> None:
        cached = self._take_cached(pending.image_id)
        try:
            self._track_frame(pending, cached)
        finally:
            if cached is not None:
                cached.release()

    def _track_frame(self, pending: PendingImage, cached: _Cached | None) -> None:
        try:
            image, acquired = (cached.image, cached.acquired_unix) if cached is not None else self._load(pending)
        except Exception as exc:
            log.exception("cannot reload image %d", pending.image_id)
            self._store(pending, {"ok": False, "error": f"cannot reload stored image: {exc}"}, None,
                        {"code": Verdict.ERROR.code, "name": Verdict.ERROR, "text": str(exc)}, None, None)
            return
        # this worker's own line names the image and says why it was refused: the pipeline's is not needed
        output = self.pipeline.process(image, received_time=pending.received_unix, acquired_time=acquired,
                                       stream=series_stream(pending), log_refusal=False)
        record = result_record(output, pending.file_path, pending.frame if pending.n_frames > 1 else None)
        self._store(pending, record.line, record.crop, record.status, output, image)

    def _store(self, pending, line, bounds, status, output, image) -> None:
        try:
            stored = self.db.add_result(pending.image_id, line, bounds, status)
        except Exception:
            # The row stays pending; it is retried after a restart rather than lost.
            log.exception("cannot commit the result of image %d", pending.image_id)
            return
        log.info("%s %s frame %d: %s", "tracked" if status["code"] == Verdict.OK.code else "refused",
                 pending.sop_instance_uid, pending.frame, describe_result(status))
        published = None
        if self.publish is not None and output is not None:
            try:
                published = self.publish(output, image, stored.result_id)
            except Exception:
                log.exception("publishing the result of image %d failed", pending.image_id)
        if output is not None:
            self.tracked += 1
            if self.on_slice is not None:
                try:
                    self.on_slice(image, output, published)
                except Exception:
                    log.exception("the observer of image %d failed", pending.image_id)
        if self.on_result is not None:
            self.on_result(pending, stored.result_id, stored.committed_unix)


@dataclass
class _Cached:
    """A frame decoded at intake, waiting to be tracked: ``nbytes`` of its instance's
    ``reservation`` are its own."""
    image: SliceImage
    acquired_unix: float | None
    reservation: Reservation
    nbytes: int

    def release(self) -> None:
        self.reservation.release(self.nbytes)


def describe_result(status: dict) -> str:
    """The log line's account of one tracked image: its STATUS (with a pose, the STATUS text gives
    its spots and RMS residual, once), the time it took, whether the pose was published."""
    text = f"{status['name']} {status['text']}"
    if status.get("processing_ms") is not None:
        text += f", {status['processing_ms']:.1f} ms"
    return text + (", published" if status.get("published") else ", not published")


def series_stream(pending: PendingImage):
    """The stream an image belongs to: its series from its sender, in this session. A series has
    one frame of reference (DICOM PS3.3 C.7.4.1), so the previous pose of the same series is in
    the same coordinates; an image without a SeriesInstanceUID is a lone slice (None)."""
    if not pending.series_instance_uid:
        return None
    return ("series", pending.session_id, pending.sender, pending.series_instance_uid)
