"""The tracking database: one SQLite file (WAL) holding every received image and its result.

What is stored (schema version ``SCHEMA_VERSION``, kept in ``PRAGMA user_version``):

- ``sessions``    one row per run of ``dicom-serve`` / the folder watcher (start/end time, what
                  listened, fiducial and method).
- ``images``      one row per *frame* received: SOP Instance / Series / Study UIDs, SOP class,
                  transfer syntax, frame index (0 for single-frame objects), received time (ISO-8601
                  UTC and Unix seconds), acquisition time, rows/columns, ``ijk_to_ras`` (4x4, mm,
                  scanner RAS, docs/design.md §1), the stored file path and the SHA-256 of the dataset bytes.
- ``results``     one row per tracked image: verdict, refusal reason, ``FiducialToScanner`` (4x4,
                  row-major, mm), residual (mm), spot count and RAS positions (mm), thesis parameters
                  (mm, degrees), method, fiducial, timings (ms), the crop used (valid tracking area,
                  pixel index bounds) and the commit time.
- ``corrections`` what was offered to whom (OpenIGTLink clients, the robot), when, whether it went
                  out or a robot-side gate held it back (and why), and whether the recipient
                  acknowledged it (plain OpenIGTLink and BRP NPOS have no per-message ACK: 0).
- ``refusals``    datasets answered with a failure status, with the status and the reason.
- ``audit``       (version 2) who steered: every target taken or refused, every release of the
                  target, every correction sent to a robot, every association or connection
                  refused -- time, peer address, AE title or device name, action, outcome, reason
                  (``igtl.audit.AuditEvent``; docs/security.md); (version 3) ``count``: how many
                  like it the row stands for (refusals and evictions: one row per peer host, action
                  and outcome a minute, ``dicom.audit_store``; 1 for everything else).

Since version 4, ``results`` also holds ``target_error_mm`` and ``target_error_axes_mm``: the
predicted 1σ error at the target point the precision was judged at (mm; the 1σ ellipsoid's
semi-axes, largest first, JSON), NULL when there was no point.

Version 5 keeps what ``register --json`` says of a slice and what ``serve --db`` receives:
``results`` gains ``standard_errors`` (JSON object, 1σ, mm and degrees,
``core.thesis_parameters.STANDARD_ERROR_KEYS``), ``hint`` (what chose between the symmetric poses,
``core.registration.SymmetryHint``) and ``reacquired`` (why a previous pose did not count); ``images``
gains ``series_number`` and ``series_description`` (DICOM SeriesNumber, SeriesDescription) and
``device_name`` (the OpenIGTLink IMAGE's device name), and an image received over OpenIGTLink (``serve
--db``: a device name, no DICOM identity, no file) has NULL ``sop_instance_uid``, ``sop_class_uid``,
``file_path`` and ``content_sha256`` -- a DICOM image has all four (a CHECK says so). Rows stored
before version 5 have NULL in the new columns.

Version 6 adds ``accuracy``: one row per move a robot carried out, requested against reached
(``tracking.robot_accuracy``; docs/robot-accuracy.md): the session, the acquisition time of the
image tracked after the move (ISO-8601 UTC and Unix seconds) and when the robot said it was done,
the protocol and the move, the main figures as columns for queries (tracked and reported against
requested: mm at F's origin, degrees, mm at the target point; NULL where unknown) and ``record``,
the whole row (``robot_accuracy.sample_record``: the matrices, the differences, the prediction) as
JSON.

Durability: WAL with ``synchronous=FULL`` so a transaction is on disk when ``commit`` returns; a
C-STORE is acknowledged only after that, which is what makes ``kill -9`` (and power loss) lose
nothing that was acknowledged.  One ``TrackingDB`` object is shared by the association threads and
the tracking worker; writes are serialised by its lock (SQLite allows one writer anyway).

Migrations: ``MIGRATIONS[v]`` takes a database from version ``v`` to ``v + 1``.  Opening a database
runs the missing ones in one transaction each; a database newer than this code is refused.

For the Slicer module ("load session"):

    from CHICTracking.Logic.dicom.database import load_session_poses
    rows = load_session_poses("tracking.sqlite")          # latest session; or session_id=3
    # each row: the `chic-track history --json` object (see ``history_rows``)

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
from typing import Any

from ..core.errors import CHICTrackingError

SCHEMA_VERSION = 6

_SCHEMA_V1 = """
CREATE TABLE sessions (
    id          INTEGER PRIMARY KEY,
    started     TEXT NOT NULL,
    ended       TEXT,
    source      TEXT NOT NULL,
    fiducial    TEXT,
    method      TEXT
);
CREATE TABLE images (
    id                  INTEGER PRIMARY KEY,
    session_id          INTEGER NOT NULL REFERENCES sessions(id),
    sop_instance_uid    TEXT NOT NULL,
    frame               INTEGER NOT NULL,
    n_frames            INTEGER NOT NULL,
    sop_class_uid       TEXT NOT NULL,
    series_instance_uid TEXT,
    study_instance_uid  TEXT,
    transfer_syntax_uid TEXT,
    sender              TEXT,
    received            TEXT NOT NULL,
    received_unix       REAL NOT NULL,
    acquisition_time    TEXT,
    rows                INTEGER NOT NULL,
    columns             INTEGER NOT NULL,
    ijk_to_ras          TEXT NOT NULL,
    file_path           TEXT NOT NULL,
    content_sha256      TEXT NOT NULL,
    UNIQUE (sop_instance_uid, frame)
);
CREATE INDEX images_session ON images(session_id, id);
CREATE TABLE results (
    id                  INTEGER PRIMARY KEY,
    image_id            INTEGER NOT NULL UNIQUE REFERENCES images(id),
    ok                  INTEGER NOT NULL,
    reason              TEXT,
    matrix              TEXT,
    rms_residual_mm     REAL,
    spots               INTEGER,
    spot_positions_ras  TEXT,
    depth_mm            REAL,
    centre_mm           TEXT,
    elevation_deg       REAL,
    direction_deg       REAL,
    twist_deg           REAL,
    method              TEXT,
    fiducial            TEXT,
    timings_ms          TEXT,
    crop                TEXT,
    status              TEXT,
    committed           TEXT NOT NULL,
    committed_unix      REAL NOT NULL
);
CREATE TABLE corrections (
    id              INTEGER PRIMARY KEY,
    result_id       INTEGER REFERENCES results(id),
    recipient       TEXT NOT NULL,
    device_name     TEXT NOT NULL,
    matrix          TEXT NOT NULL,
    sent            TEXT NOT NULL,
    delivered       INTEGER NOT NULL,
    reason          TEXT,
    acknowledged    INTEGER NOT NULL DEFAULT 0,
    acknowledged_at TEXT
);
CREATE TABLE refusals (
    id               INTEGER PRIMARY KEY,
    session_id       INTEGER REFERENCES sessions(id),
    received         TEXT NOT NULL,
    sender           TEXT,
    sop_instance_uid TEXT,
    sop_class_uid    TEXT,
    status           INTEGER NOT NULL,
    reason           TEXT NOT NULL
);
"""


def _run_script(conn: sqlite3.Connection, script: str) -> None:
    # Statement by statement: executescript() would COMMIT the migration's transaction first.
    for statement in script.split(";"):
        if statement.strip():
            conn.execute(statement)


_AUDIT_V2 = """
CREATE TABLE audit (
    id          INTEGER PRIMARY KEY,
    session_id  INTEGER REFERENCES sessions(id),
    time        TEXT NOT NULL,
    time_unix   REAL NOT NULL,
    peer        TEXT NOT NULL,
    identity    TEXT,
    action      TEXT NOT NULL,
    outcome     TEXT NOT NULL,
    reason      TEXT
);
CREATE INDEX audit_session ON audit(session_id, id);
"""


def _migrate_0_to_1(conn: sqlite3.Connection) -> None:
    _run_script(conn, _SCHEMA_V1)


def _migrate_1_to_2(conn: sqlite3.Connection) -> None:
    _run_script(conn, _AUDIT_V2)


def _migrate_2_to_3(conn: sqlite3.Connection) -> None:
    # the rows already there each stand for one event
    conn.execute("ALTER TABLE audit ADD COLUMN count INTEGER NOT NULL DEFAULT 1")


def _migrate_3_to_4_target_error(conn: sqlite3.Connection) -> None:
    # the predicted error at the target point (issue 24); results stored before have none: NULL
    conn.execute("ALTER TABLE results ADD COLUMN target_error_mm REAL")
    conn.execute("ALTER TABLE results ADD COLUMN target_error_axes_mm TEXT")


# the images of version 5: the DICOM identity and the file only for a DICOM image; series number and
# description; the OpenIGTLink device name of an image `serve --db` received
_IMAGES_V5 = """
CREATE TABLE images_v5 (
    id                  INTEGER PRIMARY KEY,
    session_id          INTEGER NOT NULL REFERENCES sessions(id),
    sop_instance_uid    TEXT,
    frame               INTEGER NOT NULL,
    n_frames            INTEGER NOT NULL,
    sop_class_uid       TEXT,
    series_instance_uid TEXT,
    study_instance_uid  TEXT,
    transfer_syntax_uid TEXT,
    sender              TEXT,
    received            TEXT NOT NULL,
    received_unix       REAL NOT NULL,
    acquisition_time    TEXT,
    rows                INTEGER NOT NULL,
    columns             INTEGER NOT NULL,
    ijk_to_ras          TEXT NOT NULL,
    file_path           TEXT,
    content_sha256      TEXT,
    series_number       INTEGER,
    series_description  TEXT,
    device_name         TEXT,
    UNIQUE (sop_instance_uid, frame),
    CHECK ((sop_instance_uid IS NOT NULL AND sop_class_uid IS NOT NULL AND file_path IS NOT NULL
            AND content_sha256 IS NOT NULL) OR device_name IS NOT NULL)
)
"""
_IMAGES_V4_COLUMNS = ("id, session_id, sop_instance_uid, frame, n_frames, sop_class_uid, series_instance_uid,"
                      " study_instance_uid, transfer_syntax_uid, sender, received, received_unix, acquisition_time,"
                      " rows, columns, ijk_to_ras, file_path, content_sha256")


def _migrate_4_to_5_records(conn: sqlite3.Connection) -> None:
    # SQLite cannot drop a NOT NULL: the images table is rebuilt (its ids kept, so results still
    # point at their images), with foreign keys off while it is (`connect` turns them on after
    # the migrations), then checked
    conn.execute(_IMAGES_V5)
    conn.execute(f"INSERT INTO images_v5({_IMAGES_V4_COLUMNS}) SELECT {_IMAGES_V4_COLUMNS} FROM images")
    conn.execute("DROP TABLE images")
    conn.execute("ALTER TABLE images_v5 RENAME TO images")
    conn.execute("CREATE INDEX images_session ON images(session_id, id)")
    for column in ("standard_errors TEXT", "hint TEXT", "reacquired TEXT"):
        conn.execute(f"ALTER TABLE results ADD COLUMN {column}")
    broken = conn.execute("PRAGMA foreign_key_check").fetchall()
    if broken:
        raise DatabaseError(f"{len(broken)} row(s) point at rows that are not there (first: table "
                            f"{broken[0][0]}, row {broken[0][1]})")


_ACCURACY_V6 = """
CREATE TABLE accuracy (
    id                   INTEGER PRIMARY KEY,
    session_id           INTEGER NOT NULL REFERENCES sessions(id),
    time                 TEXT NOT NULL,
    time_unix            REAL NOT NULL,
    done_unix            REAL NOT NULL,
    protocol             TEXT NOT NULL,
    move                 TEXT NOT NULL,
    tracked_distance_mm  REAL NOT NULL,
    tracked_angle_deg    REAL NOT NULL,
    tracked_target_mm    REAL,
    reported_distance_mm REAL,
    reported_angle_deg   REAL,
    reported_target_mm   REAL,
    record               TEXT NOT NULL
);
CREATE INDEX accuracy_session ON accuracy(session_id, id);
"""


def _migrate_5_to_6_accuracy(conn: sqlite3.Connection) -> None:
    # requested against reached (issue 24): sessions stored before have no rows
    _run_script(conn, _ACCURACY_V6)


MIGRATIONS: dict[int, Callable[[sqlite3.Connection], None]] = {0: _migrate_0_to_1, 1: _migrate_1_to_2,
                                                               2: _migrate_2_to_3, 3: _migrate_3_to_4_target_error,
                                                               4: _migrate_4_to_5_records,
                                                               5: _migrate_5_to_6_accuracy}


class DatabaseError(CHICTrackingError, RuntimeError):
    """The database cannot be used (newer schema than this code, not a tracking DB, I/O failure)."""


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


def connect(path: str | Path, migrations: dict[int, Callable] | None = None,
            target_version: int = SCHEMA_VERSION) -> sqlite3.Connection:
    """Open (creating if needed) a tracking database, switch it to WAL and bring its schema up to date.

    ``migrations``/``target_version`` exist so the migration runner can be tested with a made-up
    history; normal callers leave them alone.
    """
    migrations = MIGRATIONS if migrations is None else migrations
    try:
        conn = sqlite3.connect(str(path), timeout=30.0, isolation_level=None, check_same_thread=False)
    except sqlite3.Error as exc:    # e.g. its folder does not exist
        raise DatabaseError(f"{path}: cannot open: {exc}") from exc
    try:
        conn.row_factory = sqlite3.Row
        mode = conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]
        if mode.lower() != "wal":
            raise DatabaseError(f"{path}: cannot switch to WAL journal (got {mode!r})")
        conn.execute("PRAGMA synchronous=FULL")
        # foreign keys on only once the schema is current: a migration may rebuild a table others point at
        _migrate(conn, migrations, target_version, path)
        conn.execute("PRAGMA foreign_keys=ON")
    except sqlite3.DatabaseError as exc:
        conn.close()
        raise DatabaseError(f"{path}: {exc}") from exc
    except DatabaseError:
        conn.close()
        raise
    return conn


def _migrate(conn, migrations, target_version, path) -> None:
    # BEGIN IMMEDIATE so two processes opening a fresh file do not both run migration 0.
    while True:
        version = conn.execute("PRAGMA user_version").fetchone()[0]
        if version > target_version:
            raise DatabaseError(f"{path}: schema version {version} is newer than this program "
                                f"({target_version}); upgrade CHICTracking")
        if version == target_version:
            return
        conn.execute("BEGIN IMMEDIATE")
        try:
            if conn.execute("PRAGMA user_version").fetchone()[0] != version:
                conn.execute("ROLLBACK")
                continue
            migrations[version](conn)
            conn.execute(f"PRAGMA user_version={version + 1}")
            conn.execute("COMMIT")
        except BaseException:
            conn.execute("ROLLBACK")
            raise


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
    ijk_to_ras: Sequence[Sequence[float]]   # 4x4, mm, scanner RAS


@dataclass(frozen=True)
class CorrectionRecord:
    """What went, or was held back, for one result: to ``recipient`` (``publish.CLIENTS``, or the
    robot), under ``device_name``, the 4x4 ``matrix`` (mm, RAS), ``delivered`` or held back by a
    gate (``reason``)."""
    recipient: str
    device_name: str
    matrix: Sequence[Sequence[float]]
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


def _geometry(frame: FrameRecord) -> str:
    return _json([list(map(float, r)) for r in frame.ijk_to_ras])


def _insert_result(c: sqlite3.Connection, image_id: int, result: dict, crop, status) -> int:
    committed = utc_now()
    return c.execute(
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
         _text(result.get("hint")), _text(result.get("reacquired")))).lastrowid


def _insert_correction(c: sqlite3.Connection, result_id: int | None, correction: CorrectionRecord) -> int:
    return c.execute(
        "INSERT INTO corrections(result_id, recipient, device_name, matrix, sent, delivered, reason)"
        " VALUES (?,?,?,?,?,?,?)",
        (result_id, correction.recipient, correction.device_name, _json(correction.matrix), utc_now().iso,
         int(correction.delivered), correction.reason)).lastrowid


def _text(value) -> str | None:
    # an enum's value (a StrEnum is a str), or None for "" (nothing to say)
    return str(value) if value else None


def _spot_count(spots) -> int | None:
    if spots is None:
        return None
    if isinstance(spots, (int, float)):
        return int(spots)
    return len(spots)


HISTORY_FIELDS = ("session_id", "sop_instance_uid", "series_instance_uid", "series_number", "series_description",
                  "frame", "source", "device_name", "sender", "slice", "received", "acquisition_time", "ok", "error",
                  "matrix", "spots", "rms_residual_mm", "depth_mm", "centre_mm", "elevation_deg", "direction_deg",
                  "twist_deg", "method", "fiducial", "standard_errors", "hint", "reacquired", "target_error_mm",
                  "target_error_axes_mm", "crop", "status_code", "status", "published", "committed", "latency_ms")


@dataclass(frozen=True)
class SessionFilter:
    """The WHERE clause (``sql``, maybe empty) and its ``params`` that select a session's rows."""
    sql: str
    params: tuple


def session_filter(conn: sqlite3.Connection, session_id: int | None, all_sessions: bool,
                   column: str = "session_id") -> SessionFilter | None:
    """Rows of session `session_id` (None: the latest) or of every session; None when there is
    no session at all."""
    if all_sessions:
        return SessionFilter("", ())
    sid = session_id if session_id is not None else latest_session_id(conn)
    return None if sid is None else SessionFilter(f"WHERE {column} = ?", (sid,))


def latest_session_id(conn: sqlite3.Connection) -> int | None:
    row = conn.execute("SELECT MAX(id) FROM sessions").fetchone()
    return row[0]


# columns added after version 1, by table, read as NULL from a database opened as it is
_LATER_COLUMNS = {"images": ("series_number", "series_description", "device_name"),
                  "results": ("target_error_mm", "target_error_axes_mm", "standard_errors", "hint", "reacquired")}


def _selected(conn: sqlite3.Connection, table: str, alias: str) -> str:
    there = {r[1] for r in conn.execute(f"PRAGMA table_info({table})")}
    return ", ".join(f"{alias}.{c}" if c in there else f"NULL AS {c}" for c in _LATER_COLUMNS[table])


def _loads(text: str | None):
    return json.loads(text) if text else None


def history_rows(conn: sqlite3.Connection, session_id: int | None = None,
                 all_sessions: bool = False) -> list[dict]:
    """One dict per received image (in received order), with its result if it has one.

    Keys are ``HISTORY_FIELDS``: the ``register --json`` fields (``standard_errors``, ``hint``,
    ``reacquired`` and the series' number and description included) plus where the image came from:
    a DICOM image's UIDs and ``source`` (its stored file), an OpenIGTLink IMAGE's ``device_name``
    (`serve --db`; no UIDs, no file), and the ``sender`` of either.  ``ok`` is the registration's
    verdict (as ``register`` gives it), None for an image not yet tracked; ``status_code``/``status``
    are the pipeline's OpenIGTLink STATUS and ``published`` whether the pose passed the gates and
    went out; ``latency_ms`` is receipt → result commit.  ``session_id=None`` means the latest
    session, ``all_sessions=True`` every session.  Results are tied to images, so an image received
    in one run and tracked after a restart is reported under the session that received it.  A
    database of an older schema (read as it is) gives None for what it does not hold.
    """
    where = session_filter(conn, session_id, all_sessions, "i.session_id")
    if where is None:
        return []
    rows = conn.execute(
        "SELECT i.session_id, i.sop_instance_uid, i.series_instance_uid, i.frame, i.n_frames,"
        f" i.file_path, i.sender, i.received, i.received_unix, i.acquisition_time, {_selected(conn, 'images', 'i')},"
        " r.ok, r.reason, r.matrix, r.spots, r.rms_residual_mm, r.depth_mm, r.centre_mm, r.elevation_deg,"
        f" r.direction_deg, r.twist_deg, r.method, r.fiducial, {_selected(conn, 'results', 'r')}, r.crop, r.status,"
        " r.committed, r.committed_unix, r.id AS rid"
        f" FROM images i LEFT JOIN results r ON r.image_id = i.id {where.sql} ORDER BY i.id",
        where.params).fetchall()
    out = []
    for r in rows:
        tracked = r["rid"] is not None
        status = _loads(r["status"]) or {}
        out.append({
            "session_id": r["session_id"],
            "sop_instance_uid": r["sop_instance_uid"],
            "series_instance_uid": r["series_instance_uid"],
            "series_number": r["series_number"],
            "series_description": r["series_description"],
            "frame": r["frame"],
            "source": r["file_path"],
            "device_name": r["device_name"],
            "sender": r["sender"],
            "slice": r["frame"] if r["n_frames"] > 1 else None,
            "received": r["received"],
            "acquisition_time": r["acquisition_time"],
            "ok": bool(r["ok"]) if tracked else None,
            "error": (r["reason"] if tracked and not r["ok"] else
                      (None if tracked else "not tracked yet")),
            "matrix": _loads(r["matrix"]),
            "spots": r["spots"],
            "rms_residual_mm": r["rms_residual_mm"],
            "depth_mm": r["depth_mm"],
            "centre_mm": _loads(r["centre_mm"]),
            "elevation_deg": r["elevation_deg"],
            "direction_deg": r["direction_deg"],
            "twist_deg": r["twist_deg"],
            "method": r["method"],
            "fiducial": r["fiducial"],
            "standard_errors": _loads(r["standard_errors"]),
            "hint": r["hint"],
            "reacquired": r["reacquired"],
            "target_error_mm": r["target_error_mm"],
            "target_error_axes_mm": _loads(r["target_error_axes_mm"]),
            "crop": _loads(r["crop"]),
            "status_code": status.get("code"),
            "status": status.get("text"),
            "published": status.get("published"),
            "committed": r["committed"],
            "latency_ms": ((r["committed_unix"] - r["received_unix"]) * 1000.0) if tracked else None,
        })
    return out


AUDIT_FIELDS = ("session_id", "time", "peer", "identity", "action", "outcome", "reason", "count")


def audit_rows(conn: sqlite3.Connection, session_id: int | None = None, all_sessions: bool = False) -> list[dict]:
    """The audit trail (``AUDIT_FIELDS``, oldest first) of one session (None: the latest) or every
    session; a database of schema version 1 has none (empty list), one of version 2 counts 1 a row."""
    if not conn.execute("SELECT 1 FROM sqlite_master WHERE type='table' AND name='audit'").fetchone():
        return []
    where = session_filter(conn, session_id, all_sessions)
    if where is None:
        return []
    columns = {r[1] for r in conn.execute("PRAGMA table_info(audit)")}
    selected = [f if f in columns else "1" for f in AUDIT_FIELDS]
    rows = conn.execute(f"SELECT {', '.join(selected)} FROM audit {where.sql} ORDER BY id",
                        where.params).fetchall()
    return [dict(zip(AUDIT_FIELDS, tuple(r))) for r in rows]


def accuracy_rows(conn: sqlite3.Connection, session_id: int | None = None, all_sessions: bool = False) -> list[dict]:
    """The accuracy samples (oldest first) of one session (None: the latest) or every session: each
    its ``session_id`` and the stored ``robot_accuracy.sample_record`` row. A database older than
    version 6 has none (empty list)."""
    if not conn.execute("SELECT 1 FROM sqlite_master WHERE type='table' AND name='accuracy'").fetchone():
        return []
    where = session_filter(conn, session_id, all_sessions)
    if where is None:
        return []
    rows = conn.execute(f"SELECT session_id, record FROM accuracy {where.sql} ORDER BY id", where.params).fetchall()
    return [{"session_id": r["session_id"], **json.loads(r["record"])} for r in rows]


REFUSAL_FIELDS = ("session_id", "received", "sender", "sop_instance_uid", "sop_class_uid", "status_code",
                  "status", "reason")


def refusal_rows(conn: sqlite3.Connection, session_id: int | None = None, all_sessions: bool = False) -> list[dict]:
    """The data sets refused on receipt (``REFUSAL_FIELDS``, oldest first) of one session (None:
    the latest) or every session: ``status_code`` the C-STORE failure status, ``status`` the same
    as ``0xA900``, ``reason`` the whole reason (the ErrorComment sent was its short form)."""
    where = session_filter(conn, session_id, all_sessions)
    if where is None:
        return []
    rows = conn.execute("SELECT session_id, received, sender, sop_instance_uid, sop_class_uid, status, reason"
                        f" FROM refusals {where.sql} ORDER BY id", where.params).fetchall()
    return [{"session_id": r["session_id"], "received": r["received"], "sender": r["sender"],
             "sop_instance_uid": r["sop_instance_uid"], "sop_class_uid": r["sop_class_uid"],
             "status_code": r["status"], "status": f"0x{r['status']:04X}", "reason": r["reason"]} for r in rows]


@dataclass(frozen=True)
class RefusalCount:
    """How many data sets of a session were refused on receipt with one C-STORE ``status``."""
    status: int
    count: int

    @property
    def hex(self) -> str:
        return f"0x{self.status:04X}"


def refusal_counts(conn: sqlite3.Connection, session_id: int) -> list[RefusalCount]:
    """The refusals of session `session_id` counted by status, the status first refused first."""
    rows = conn.execute("SELECT status, COUNT(*) FROM refusals WHERE session_id = ? GROUP BY status"
                        " ORDER BY MIN(id)", (session_id,)).fetchall()
    return [RefusalCount(status, count) for status, count in rows]


def connect_readonly(path: str | Path) -> sqlite3.Connection:
    """Open an existing tracking database for reading only: nothing is created, migrated or
    written, so choosing some other program's SQLite file cannot change it. Older schema versions
    are read as they are (version 1 has no ``audit`` table)."""
    if not Path(path).exists():
        raise DatabaseError(f"{path}: no such database")
    try:
        conn = sqlite3.connect(f"{Path(path).resolve().as_uri()}?mode=ro", uri=True, timeout=30.0,
                               check_same_thread=False)
        conn.row_factory = sqlite3.Row
        version = conn.execute("PRAGMA user_version").fetchone()[0]
    except sqlite3.DatabaseError as exc:
        raise DatabaseError(f"{path}: {exc}") from exc
    if not 1 <= version <= SCHEMA_VERSION:
        conn.close()
        what = "not a tracking database" if version == 0 else f"schema version {version}, newer than this program's {SCHEMA_VERSION}"
        raise DatabaseError(f"{path}: {what}")
    return conn


def load_session_poses(db_path: str | Path, session_id: int | None = None) -> list[dict]:
    """Rows of one session (default: the latest) for the Slicer pose table; see ``history_rows``.
    The file is opened read-only (:func:`connect_readonly`)."""
    conn = connect_readonly(db_path)
    try:
        return history_rows(conn, session_id)
    finally:
        conn.close()
