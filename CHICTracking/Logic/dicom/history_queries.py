"""What ``history``, ``replay`` and the Slicer session loader read from a tracking database
(``schema``; written by ``database.TrackingDB``): the rows of a session's images and results, its
audit trail, accuracy samples and refusals, opened read-only.

For the Slicer module ("load session"):

    from CHICTracking.Logic.dicom.history_queries import load_session_poses
    rows = load_session_poses("tracking.sqlite")          # latest session; or session_id=3
    # each row: the `chic-track history --json` object (see ``history_rows``)

Only the standard library is used here, so it imports anywhere (Slicer's Python included).
"""

from __future__ import annotations

import json
import sqlite3
from dataclasses import dataclass
from pathlib import Path

from .schema import SCHEMA_VERSION, DatabaseError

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
    return [dict(zip(AUDIT_FIELDS, tuple(r), strict=True)) for r in rows]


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
        what = ("not a tracking database" if version == 0
                else f"schema version {version}, newer than this program's {SCHEMA_VERSION}")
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
