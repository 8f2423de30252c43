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

The DICOM session loader (issue 5) appends rows through the same `append()`.
"""
from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass

import numpy as np
import vtk

from CHICTracking.Logic.mrml_volume import vtk_matrix_from_array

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
    """One row. Unknown numbers are NaN; matrices are 4x4 arrays or None."""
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


def _matrix_text(matrix) -> str:
    if matrix is None:
        return ""
    return " ".join(f"{v:.9g}" for v in np.asarray(matrix, dtype=float).reshape(16))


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
            "time_utc": _dt.datetime.fromtimestamp(entry.time_s, _dt.timezone.utc).isoformat(timespec="milliseconds"),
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
