"""The tracking database's schema: one SQLite file (WAL) holding every received image and its result.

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

Durability: ``connect`` opens the file in WAL with ``synchronous=FULL``, so a transaction is on disk
when ``commit`` returns (``database.TrackingDB`` acknowledges a C-STORE only after that).

Migrations: ``MIGRATIONS[v]`` takes a database from version ``v`` to ``v + 1``.  Opening a database
runs the missing ones in one transaction each; a database newer than this code is refused.

The writes are ``database.TrackingDB``; what ``history``, ``replay`` and the Slicer session loader
read is ``history_queries``.  Only the standard library is used here, so it imports anywhere
(Slicer's Python included).
"""

from __future__ import annotations

import sqlite3
from collections.abc import Callable
from pathlib import Path

from ..core.errors import CHICTrackingError

SCHEMA_VERSION = 6


class DatabaseError(CHICTrackingError, RuntimeError):
    """The database cannot be used (newer schema than this code, not a tracking DB, I/O failure)."""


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
