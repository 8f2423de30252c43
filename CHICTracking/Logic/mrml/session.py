"""The record of a tracking session: one table row per tracked slice, and the poses as a Sequence.

Columns (mm, degrees, seconds since the epoch; `pose` and `correction` are 16 numbers, row-major,
world RAS, empty when there is none):

    time_s, time_utc, frame, source, ok, reason, spots, rms_residual_mm, processing_ms,
    depth_mm, centre_x_mm, centre_y_mm, elevation_deg, direction_deg, twist_deg,
    pose, correction_sent, correction, correction_distance_mm, correction_angle_deg

`correction_sent` is 1 when the row's correction was written to the Correction node (so an
OpenIGTLink connector sent it), 0 when a gate held it back. When the Sequences classes are in the
scene (always in Slicer >= 5), every accepted pose is also added to a `vtkMRMLSequenceNode`
indexed by time, so it can be replayed with a sequence browser. The table exports to CSV.

A session stored in the tracking database (`dicom-serve`, the folder watcher) is read back by
`read_session_entries()` and appended through the same `append()` (the Session panel's **Load session…**).
"""
from __future__ import annotations

import datetime as _dt
import sqlite3
from dataclasses import dataclass

import numpy as np
import vtk

from ..core.errors import PoseError
from ..core.thesis_parameters import ThesisParameters
from ..dicom.history_queries import latest_session_id, load_session_poses
from ..dicom.schema import DatabaseError, connect
from .volume import vtk_matrix_from_array

TABLE_NAME = "CHICTracking session"
SEQUENCE_NAME = "CHICTracking poses"

_COLUMNS = (
    ("time_s", "double"), ("time_utc", "string"), ("frame", "int"), ("source", "string"),
    ("ok", "int"), ("reason", "string"), ("spots", "int"), ("rms_residual_mm", "double"),
    ("processing_ms", "double"), ("depth_mm", "double"), ("centre_x_mm", "double"),
    ("centre_y_mm", "double"), ("elevation_deg", "double"), ("direction_deg", "double"),
    ("twist_deg", "double"), ("pose", "string"), ("correction_sent", "int"),
    ("correction", "string"), ("correction_distance_mm", "double"), ("correction_angle_deg", "double"),
)
COLUMN_NAMES = tuple(name for name, _ in _COLUMNS)


@dataclass
class SessionEntry:
    """One row. Unknown numbers are NaN; matrices are 4x4 arrays or None; `standard_errors` the
    registration's (``core.thesis_parameters.SE_KEYS``), None when unknown; `fused_thesis` the
    thesis parameters of the still frame's fused pose (``tracking.loop``) for the plot, None when
    nothing was fused (neither is a column of the table)."""
    time_s: float
    frame: int
    source: str
    ok: bool
    reason: str = ""
    spots: int = 0
    rms_residual_mm: float = float("nan")
    processing_ms: float = float("nan")
    thesis: object = None
    pose: np.ndarray | None = None
    correction_sent: bool = False
    correction: np.ndarray | None = None
    correction_distance_mm: float = float("nan")
    correction_angle_deg: float = float("nan")
    standard_errors: dict | None = None
    fused_thesis: object = None


def _matrix_text(matrix) -> str:
    if matrix is None:
        return ""
    return " ".join(f"{v:.9g}" for v in np.asarray(matrix, dtype=float).reshape(16))


def _time_s(iso: str | None) -> float | None:
    """Seconds since the epoch of an ISO-8601 time with zone (as the database stores them)."""
    return _dt.datetime.fromisoformat(iso).timestamp() if iso else None


def _nan_if_none(value) -> float:
    return float("nan") if value is None else float(value)


def entry_from_history(row: dict) -> SessionEntry:
    """One `dicom.history_queries.history_rows` record as a session row, with the live session's meaning.

    `time_s` is the image's acquisition time, else its receipt time (seconds since the epoch).
    `ok` means what it means live: the pose passed registration *and* the quality gates. The
    database keeps the registration verdict (`ok`) and the gates' outcome (`published`) apart, so
    a registered pose the gates refused becomes a refused row whose reason is the pipeline's status
    text, and `pose` is filled only for accepted rows (live rows carry no pose when refused).
    `published` is None for results stored without a pipeline status; the verdict alone decides.
    The database does not return the correction sent per image, so those columns stay empty.
    `processing_ms` is unknown (NaN): `latency_ms` (receipt to commit) is a different quantity.
    Raises ValueError when a stored matrix is not a finite 4x4.
    """
    registered = bool(row.get("ok"))
    accepted = registered and row.get("published") is not False
    if accepted:
        reason = ""
    elif registered:
        reason = row.get("status") or "pose not published by the pipeline"
    else:
        reason = row.get("error") or "registration refused"
    pose = None
    if accepted and row.get("matrix") is not None:
        pose = np.asarray(row["matrix"], dtype=float)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            raise PoseError(f"image {row.get('sop_instance_uid')}: stored pose is not a finite 4x4 matrix")
    thesis = None
    if row.get("depth_mm") is not None and row.get("centre_mm") is not None:
        thesis = ThesisParameters(depth_mm=row["depth_mm"], centre_mm=tuple(row["centre_mm"]),
                                  elevation_deg=_nan_if_none(row.get("elevation_deg")),
                                  direction_deg=_nan_if_none(row.get("direction_deg")),
                                  twist_deg=_nan_if_none(row.get("twist_deg")))
    time_s = _time_s(row.get("acquisition_time"))
    if time_s is None:
        time_s = _time_s(row["received"])
    assert time_s is not None   # every row has the time it was received
    return SessionEntry(
        time_s=time_s,
        frame=int(row["frame"]), source=row.get("source") or "", ok=accepted, reason=reason,
        spots=int(row.get("spots") or 0), rms_residual_mm=_nan_if_none(row.get("rms_residual_mm")),
        thesis=thesis, pose=pose, standard_errors=row.get("standard_errors"))


def entry_from_result(result, correction=None) -> SessionEntry:
    """The row of one tracked slice (``tracking_result.TrackingResult``); `correction`: the
    ``core.correction.Correction`` sent for it (None: none sent)."""
    return SessionEntry(
        time_s=result.time_s, frame=result.frame if result.frame is not None else -1, source=result.source,
        ok=result.ok, reason=result.reason, spots=result.spots, rms_residual_mm=result.rms_residual_mm,
        processing_ms=result.processing_ms, thesis=result.thesis, pose=result.matrix,
        correction_sent=correction is not None, correction=None if correction is None else correction.matrix,
        correction_distance_mm=float("nan") if correction is None else correction.distance_mm,
        correction_angle_deg=float("nan") if correction is None else correction.angle_deg,
        standard_errors=result.standard_errors, fused_thesis=result.fused_thesis)


def read_session_entries(db_path, session_id: int | None = None) -> list[SessionEntry]:
    """The rows of one stored session (default: the latest), in received order.

    Every failure is a `dicom.schema.DatabaseError` with a one-line reason naming the file: no such
    file, not a tracking database, no session recorded, unknown session id, unreadable record.
    An existing session without images gives an empty list.
    """
    try:
        rows = load_session_poses(db_path, session_id)
        if not rows:
            _require_session(db_path, session_id)
        return [entry_from_history(row) for row in rows]
    except DatabaseError:
        raise
    except (sqlite3.Error, KeyError, TypeError, ValueError) as exc:
        # A foreign SQLite file or a hand-edited record: say so instead of half a table.
        raise DatabaseError(f"{db_path}: unreadable tracking record ({exc})") from exc


def _require_session(db_path, session_id) -> None:
    # load_session_poses answers [] both for an empty session and for one that does not exist.
    conn = connect(db_path)
    try:
        latest = latest_session_id(conn)
        if latest is None:
            raise DatabaseError(f"{db_path}: no tracking session recorded")
        if session_id is not None and conn.execute("SELECT 1 FROM sessions WHERE id=?",
                                                   (session_id,)).fetchone() is None:
            raise DatabaseError(f"{db_path}: no session {session_id} (latest is {latest})")
    finally:
        conn.close()


def _new_array(kind):
    return {"double": vtk.vtkDoubleArray, "int": vtk.vtkIntArray, "string": vtk.vtkStringArray}[kind]()


class SessionRecord:
    """Owns the session table node (created on demand) and the pose sequence."""

    def __init__(self, scene):
        self.scene = scene
        self._table = None
        self._sequence = None
        self._pose_scratch = None

    @property
    def tableNode(self):
        if self._table is None or self.scene.GetNodeByID(self._table.GetID()) is None:
            self._table = self.scene.AddNewNodeByClass("vtkMRMLTableNode", TABLE_NAME)
            table = self._table.GetTable()
            for name, kind in _COLUMNS:
                array = _new_array(kind)
                array.SetName(name)
                table.AddColumn(array)
        return self._table

    @property
    def sequenceNode(self):
        """The pose sequence, or None when the scene has no Sequences classes."""
        if not self.scene.IsNodeClassRegistered("vtkMRMLSequenceNode"):
            return None
        if self._sequence is None or self.scene.GetNodeByID(self._sequence.GetID()) is None:
            self._sequence = self.scene.AddNewNodeByClass("vtkMRMLSequenceNode", SEQUENCE_NAME)
            self._sequence.SetIndexName("time")
            self._sequence.SetIndexUnit("s")
            self._sequence.SetIndexType(self._sequence.NumericIndex)
        return self._sequence

    @property
    def rowCount(self) -> int:
        return 0 if self._table is None else self._table.GetNumberOfRows()

    def append(self, entry: SessionEntry) -> int:
        """Add one row (and the pose to the sequence when ok); returns the row index."""
        thesis = entry.thesis
        centre = getattr(thesis, "centre_mm", None)
        values = {
            "time_s": entry.time_s,
            "time_utc": _dt.datetime.fromtimestamp(entry.time_s, _dt.UTC).isoformat(timespec="milliseconds"),
            "frame": entry.frame, "source": entry.source or "", "ok": int(bool(entry.ok)),
            "reason": entry.reason or "", "spots": int(entry.spots),
            "rms_residual_mm": entry.rms_residual_mm, "processing_ms": entry.processing_ms,
            "depth_mm": getattr(thesis, "depth_mm", float("nan")),
            "centre_x_mm": float(centre[0]) if centre is not None else float("nan"),
            "centre_y_mm": float(centre[1]) if centre is not None else float("nan"),
            "elevation_deg": getattr(thesis, "elevation_deg", float("nan")),
            "direction_deg": getattr(thesis, "direction_deg", float("nan")),
            "twist_deg": getattr(thesis, "twist_deg", float("nan")),
            "pose": _matrix_text(entry.pose), "correction_sent": int(bool(entry.correction_sent)),
            "correction": _matrix_text(entry.correction),
            "correction_distance_mm": entry.correction_distance_mm,
            "correction_angle_deg": entry.correction_angle_deg,
        }
        node = self.tableNode
        table = node.GetTable()
        for name, kind in _COLUMNS:
            column = table.GetColumnByName(name)
            value = values[name]
            if kind == "string":
                column.InsertNextValue(str(value))
            elif kind == "int":
                column.InsertNextValue(int(value))
            else:
                column.InsertNextValue(float(value) if value is not None else float("nan"))
        table.Modified()
        node.Modified()
        if entry.ok and entry.pose is not None:
            self._add_pose(entry.time_s, entry.pose)
        return table.GetNumberOfRows() - 1

    def _add_pose(self, time_s, pose):
        sequence = self.sequenceNode
        if sequence is None:
            return
        if self._pose_scratch is None:
            # The sequence copies the node it is given; one unattached node serves every row.
            self._pose_scratch = self.scene.CreateNodeByClass("vtkMRMLLinearTransformNode")
            self._pose_scratch.UnRegister(None)
            self._pose_scratch.SetName("FiducialToScanner")
        self._pose_scratch.SetMatrixTransformToParent(vtk_matrix_from_array(pose))
        sequence.SetDataNodeAtValue(self._pose_scratch, f"{time_s:.3f}")

    def replace(self, entries) -> int:
        """Make the session exactly `entries` (table rows, accepted poses in the sequence); returns
        the row count. Entries are built before this is called, so a failed read changes nothing."""
        self.clear()
        for entry in entries:
            self.append(entry)
        return self.rowCount

    def clear(self) -> None:
        """Start a new session: empty the table and the sequence (nodes stay in the scene)."""
        if self._table is not None:
            table = self._table.GetTable()
            for name, _ in _COLUMNS:
                table.GetColumnByName(name).SetNumberOfValues(0)
            table.Modified()
            self._table.Modified()
        if self._sequence is not None:
            self._sequence.RemoveAllDataNodes()

    def exportCsv(self, path: str) -> None:
        """Write the table to `path` as CSV (Slicer's table storage node; a .csv name gives commas)."""
        storage = self.scene.CreateNodeByClass("vtkMRMLTableStorageNode")
        storage.UnRegister(None)
        storage.SetFileName(str(path))
        if not storage.WriteData(self.tableNode):
            raise OSError(f"could not write the session table to {path}")
