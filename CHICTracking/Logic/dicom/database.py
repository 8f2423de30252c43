"""The tracking database's records and its writer, ``TrackingDB`` (the schema is ``schema``).

Durability: a C-STORE is acknowledged only after its transaction committed (``schema.connect``:
WAL, ``synchronous=FULL``), which is what makes ``kill -9`` (and power loss) lose nothing that was
acknowledged.  One ``TrackingDB`` object is shared by the association threads and the tracking
worker; writes are serialised by its lock (SQLite allows one writer anyway).

Only the standard library is used here, so it imports anywhere (Slicer's Python included).
"""

from __future__ import annotations

import datetime as _dt
import json
import sqlite3
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np

from .schema import connect


@dataclass(frozen=True)
class Instant:
    """One instant as stored: ``iso`` (ISO-8601 UTC with microseconds) and ``unix`` (seconds)."""
    iso: str
    unix: float

    @classmethod
    def at(cls, unix: float) -> Instant:
        """The instant `unix` seconds after the epoch."""
        return cls(_iso(unix), unix)


@dataclass(frozen=True)
class StoredResult:
    """A committed result row: its ``result_id`` and ``committed_unix``, when the commit returned."""
    result_id: int
    committed_unix: float


def utc_now() -> Instant:
    """This instant."""
    t = time.time()
    return Instant(_iso(t), t)


def _iso(unix: float) -> str:
    return _dt.datetime.fromtimestamp(unix, _dt.UTC).isoformat(timespec="microseconds")


def _json(value: Any) -> str | None:
    if value is None:
        return None
    if hasattr(value, "tolist"):
        value = value.tolist()
    return json.dumps(value)


@dataclass(frozen=True)
class FrameRecord:
    """What ``TrackingDB.add_instance`` stores for one frame of a received instance."""
    frame: int
    rows: int
    columns: int
    ijk_to_ras: np.ndarray | Sequence[Sequence[float]]   # 4x4, mm, scanner RAS


@dataclass(frozen=True)
class CorrectionRecord:
    """What went, or was held back, for one result: to ``recipient`` (``publish.CLIENTS``, or the
    robot), under ``device_name``, the 4x4 ``matrix`` (mm, RAS), ``delivered`` or held back by a
    gate (``reason``)."""
    recipient: str
    device_name: str
    matrix: np.ndarray | Sequence[Sequence[float]]
    delivered: bool
    reason: str = ""


@dataclass(frozen=True)
class ServedSlice:
    """One OpenIGTLink IMAGE that `serve --db` tracked, as it is stored: the IMAGE's
    ``device_name`` and its ``sender`` (``IP:port``), when it was received and acquired (ISO-8601,
    None when the sender left its timestamp 0), its ``frame`` geometry, the ``register --json``
    ``result`` line, the ``crop`` used (pixel bounds, None for the full image), the CHICStatus sent
    (``status``, as ``TrackingDB.add_result`` takes it) and the ``corrections`` offered."""
    device_name: str
    sender: str
    received: Instant
    acquisition_time: str | None
    frame: FrameRecord
    result: dict
    crop: Sequence[int] | None
    status: dict
    corrections: Sequence[CorrectionRecord] = ()


@dataclass(frozen=True)
class PendingImage:
    """An image row that has no result yet (the tracking worker's queue)."""
    image_id: int
    session_id: int
    sop_instance_uid: str
    frame: int
    n_frames: int
    file_path: str
    received_unix: float
    acquisition_time: str | None   # ISO-8601 with time zone, None if the data set had none
    series_instance_uid: str | None = None
    sender: str | None = None


class TrackingDB:
    """Thread-safe writer/reader over one tracking database file."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._conn = connect(self.path)
        self._lock = threading.Lock()

    def close(self) -> None:
        with self._lock:
            self._conn.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _write(self, fn: Callable[[sqlite3.Connection], Any]) -> Any:
        with self._lock:
            self._conn.execute("BEGIN IMMEDIATE")
            try:
                out = fn(self._conn)
                self._conn.execute("COMMIT")
            except BaseException:
                self._conn.execute("ROLLBACK")
                raise
            return out

    def query(self, sql: str, params: Sequence = ()) -> list[sqlite3.Row]:
        with self._lock:
            return self._conn.execute(sql, params).fetchall()

    # --- sessions ---------------------------------------------------------------------------
    def start_session(self, source: str, fiducial: str | None = None, method: str | None = None) -> int:
        started = utc_now().iso
        return self._write(lambda c: c.execute(
            "INSERT INTO sessions(started, source, fiducial, method) VALUES (?,?,?,?)",
            (started, source, fiducial, method)).lastrowid)

    def end_session(self, session_id: int) -> None:
        ended = utc_now().iso
        self._write(lambda c: c.execute("UPDATE sessions SET ended=? WHERE id=?", (ended, session_id)))

    # --- intake -----------------------------------------------------------------------------
    def instance_digest(self, sop_instance_uid: str) -> str | None:
        """SHA-256 stored for an instance already received, None if it is new."""
        rows = self.query("SELECT content_sha256 FROM images WHERE sop_instance_uid=? LIMIT 1",
                          (sop_instance_uid,))
        return rows[0][0] if rows else None

    def add_instance(self, *, session_id: int, sop_instance_uid: str, sop_class_uid: str,
                     series_instance_uid: str | None, study_instance_uid: str | None,
                     transfer_syntax_uid: str | None, sender: str | None,
                     received: Instant, acquisition_time: str | None,
                     file_path: str, content_sha256: str,
                     frames: Iterable[FrameRecord], series_number: int | None = None,
                     series_description: str | None = None) -> list[int]:
        """Insert all frames of one instance in one committed transaction; returns the image ids.

        Raises ``sqlite3.IntegrityError`` if the instance is already there (a concurrent resend).
        """
        frames = list(frames)

        def insert(c):
            ids = []
            for fr in frames:
                ids.append(c.execute(
                    "INSERT INTO images(session_id, sop_instance_uid, frame, n_frames, sop_class_uid,"
                    " series_instance_uid, study_instance_uid, transfer_syntax_uid, sender, received,"
                    " received_unix, acquisition_time, rows, columns, ijk_to_ras, file_path,"
                    " content_sha256, series_number, series_description)"
                    " VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)",
                    (session_id, sop_instance_uid, fr.frame, len(frames), sop_class_uid,
                     series_instance_uid, study_instance_uid, transfer_syntax_uid, sender,
                     received.iso, received.unix, acquisition_time, fr.rows, fr.columns,
                     _geometry(fr), file_path, content_sha256, series_number, series_description)).lastrowid)
            return ids
        return self._write(insert)

    def add_served_slices(self, session_id: int, slices: Sequence[ServedSlice]) -> list[StoredResult]:
        """Store slices `serve --db` tracked -- each its image, result and corrections -- in one
        committed transaction; returns their results, in order."""
        def insert(c):
            stored = []
            for sl in slices:
                fr = sl.frame
                image_id = c.execute(
                    "INSERT INTO images(session_id, frame, n_frames, sender, received, received_unix,"
                    " acquisition_time, rows, columns, ijk_to_ras, device_name) VALUES (?,?,?,?,?,?,?,?,?,?,?)",
                    (session_id, fr.frame, 1, sl.sender, sl.received.iso, sl.received.unix, sl.acquisition_time,
                     fr.rows, fr.columns, _geometry(fr), sl.device_name)).lastrowid
                result_id = _insert_result(c, image_id, sl.result, sl.crop, sl.status)
                for correction in sl.corrections:
                    _insert_correction(c, result_id, correction)
                stored.append(result_id)
            return stored
        ids = self._write(insert)
        committed = time.time()
        return [StoredResult(rid, committed) for rid in ids]

    def add_accuracy(self, session_id: int, records: Sequence[dict]) -> list[int]:
        """Store accuracy samples of session `session_id` in one transaction: each a
        ``tracking.robot_accuracy.sample_record`` row (its keys ``ACCURACY_COLUMNS``). Returns their ids."""
        def insert(c):
            return [c.execute(
                "INSERT INTO accuracy(session_id, time, time_unix, done_unix, protocol, move, tracked_distance_mm,"
                " tracked_angle_deg, tracked_target_mm, reported_distance_mm, reported_angle_deg, reported_target_mm,"
                " record) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?)",
                (session_id, _iso(r["time_s"]), r["time_s"], r["done_s"], r["protocol"], r["move"],
                 r["tracked_distance_mm"], r["tracked_angle_deg"], r["tracked_target_mm"], r["reported_distance_mm"],
                 r["reported_angle_deg"], r["reported_target_mm"], json.dumps(r))).lastrowid for r in records]
        return self._write(insert)

    def add_refusal(self, session_id: int | None, refusal) -> None:
        """Store a data set refused on receipt: ``refusal`` is an ``intake.IntakeRefusal`` (any
        object with its fields: ``received`` Unix seconds, ``sender``, ``sop_instance_uid``,
        ``sop_class_uid``, ``status`` the C-STORE status, ``reason``)."""
        self._write(lambda c: c.execute(
            "INSERT INTO refusals(session_id, received, sender, sop_instance_uid, sop_class_uid,"
            " status, reason) VALUES (?,?,?,?,?,?,?)",
            (session_id, _iso(refusal.received), refusal.sender, refusal.sop_instance_uid, refusal.sop_class_uid,
             int(refusal.status), refusal.reason)))

    # --- tracking ---------------------------------------------------------------------------
    def pending_images(self, after_id: int = 0, limit: int = 1000) -> list[PendingImage]:
        """Images without a result, oldest first (received order is the tracking order); only a
        stored file can be tracked later (`serve --db` stores each image with its result)."""
        rows = self.query(
            "SELECT i.id, i.session_id, i.sop_instance_uid, i.frame, i.n_frames, i.file_path,"
            " i.received_unix, i.acquisition_time, i.series_instance_uid, i.sender"
            " FROM images i LEFT JOIN results r ON r.image_id = i.id"
            " WHERE r.id IS NULL AND i.file_path IS NOT NULL AND i.id > ? ORDER BY i.id LIMIT ?", (after_id, limit))
        return [PendingImage(*tuple(r)) for r in rows]

    def add_result(self, image_id: int, result: dict, crop: Sequence[int] | None = None,
                   status: dict | None = None) -> StoredResult:
        """Store one result; ``result`` is a ``RegistrationResult.as_dict`` object (the
        `register --json` record of docs/design.md), ``status`` the CHICStatus and the gates'
        verdicts (``result_record.ResultRecord.status``)."""
        rid = self._write(lambda c: _insert_result(c, image_id, result, crop, status))
        # Commit time is taken after the commit returns: that is when the result is durable.
        return StoredResult(rid, time.time())

    def add_correction(self, result_id: int | None, correction: CorrectionRecord) -> int:
        """Record a correction (or pose) offered to its recipient: ``delivered`` says whether it
        went out or a gate held it back (``reason``)."""
        return self._write(lambda c: _insert_correction(c, result_id, correction))

    def write_audit(self, session_id: int | None, new: Sequence[tuple[Any, int]],
                    counts: Sequence[tuple[int, int]] = ()) -> list[int]:
        """In one transaction: store `new` rows, each an `igtl.audit.AuditEvent` (any object with
        its fields) and the count of events it stands for, and set the count of rows already stored
        (``counts``: (row id, count) pairs). Returns the new rows' ids, in order."""
        def write(c):
            ids = [c.execute("INSERT INTO audit(session_id, time, time_unix, peer, identity, action, outcome, reason,"
                             " count) VALUES (?,?,?,?,?,?,?,?,?)",
                             (session_id, _iso(e.time_unix), e.time_unix, e.peer, e.identity, e.action, e.outcome,
                              e.reason, count)).lastrowid for e, count in new]
            c.executemany("UPDATE audit SET count=? WHERE id=?", [(count, row_id) for row_id, count in counts])
            return ids
        return self._write(write)


def _geometry(frame: FrameRecord) -> str | None:
    return _json([list(map(float, r)) for r in frame.ijk_to_ras])


def _inserted_id(cursor: sqlite3.Cursor) -> int:
    """The id of the row an INSERT just wrote (typed Optional by sqlite3: None before any INSERT)."""
    row_id = cursor.lastrowid
    assert row_id is not None
    return row_id


def _insert_result(c: sqlite3.Connection, image_id: int, result: dict, crop, status) -> int:
    committed = utc_now()
    return _inserted_id(c.execute(
        "INSERT INTO results(image_id, ok, reason, matrix, rms_residual_mm, spots,"
        " spot_positions_ras, depth_mm, centre_mm, elevation_deg, direction_deg, twist_deg,"
        " method, fiducial, timings_ms, crop, status, committed, committed_unix,"
        " target_error_mm, target_error_axes_mm, standard_errors, hint, reacquired)"
        " VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)",
        (image_id, int(bool(result.get("ok"))), result.get("error") or result.get("reason"),
         _json(result.get("matrix")), result.get("rms_residual_mm"),
         _spot_count(result.get("spots")), _json(result.get("spot_positions_ras")),
         result.get("depth_mm"), _json(result.get("centre_mm")), result.get("elevation_deg"),
         result.get("direction_deg"), result.get("twist_deg"), result.get("method"),
         result.get("fiducial"), _json(result.get("timings_ms")),
         _json(list(crop) if crop is not None else None), _json(status),
         committed.iso, committed.unix, result.get("target_error_mm"),
         _json(result.get("target_error_axes_mm")), _json(result.get("standard_errors")),
         _text(result.get("hint")), _text(result.get("reacquired")))))


def _insert_correction(c: sqlite3.Connection, result_id: int | None, correction: CorrectionRecord) -> int:
    return _inserted_id(c.execute(
        "INSERT INTO corrections(result_id, recipient, device_name, matrix, sent, delivered, reason)"
        " VALUES (?,?,?,?,?,?,?)",
        (result_id, correction.recipient, correction.device_name, _json(correction.matrix), utc_now().iso,
         int(correction.delivered), correction.reason)))


def _text(value) -> str | None:
    # an enum's value (a StrEnum is a str), or None for "" (nothing to say)
    return str(value) if value else None


def _spot_count(spots) -> int | None:
    if spots is None:
        return None
    if isinstance(spots, (int, float)):
        return int(spots)
    return len(spots)
