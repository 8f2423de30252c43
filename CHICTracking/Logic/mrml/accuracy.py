"""Requested against reached in the Slicer scene (the *Robot accuracy* section; docs/robot-accuracy.md).

`AccuracyTable` keeps a vtkMRMLTableNode `TABLE_NAME` with one row per
``tracking.robot_accuracy.AccuracySample`` -- the columns of `chic-track history --accuracy --csv`
(``session_id`` and ``ACCURACY_COLUMNS``): numbers as doubles (NaN where unknown), the protocol,
the move and the matrices (row-major JSON, RAS mm) as text -- and the vtkMRMLPlotChartNode
`CHART_NAME` with a line per distance against the sample's number: tracked against requested,
reported against requested (mm at F's origin) and tracked against requested at the target point
(mm). Only the last `max_rows` samples are kept. The nodes are made on demand and found again by
name; `show()` puts the chart in the layout's plot view when Slicer's Plots module is there.
"""
from __future__ import annotations

import collections
import math

import slicer

from ..tracking.robot_accuracy import ACCURACY_COLUMNS, AccuracySample, sample_record, table_cells
from .chart_nodes import ChartedTable, ChartLayout, ChartTitles, add_row

TABLE_NAME = "CHICRobotAccuracy"
CHART_NAME = "CHICRobotAccuracy plot"
COLUMNS = ("session_id",) + ACCURACY_COLUMNS
# kept as text: words and the matrices' JSON; every other column is a number
TEXT_COLUMNS = frozenset({"protocol", "move", "target_ras", "requested", "tracked", "reported", "commanded", "start"})
# (column, series name, colour): the distances plotted per sample
SERIES = (
    ("tracked_distance_mm", "tracked vs requested (mm)", (0.2, 0.5, 0.9)),
    ("reported_distance_mm", "reported vs requested (mm)", (0.85, 0.2, 0.2)),
    ("tracked_target_mm", "tracked vs requested at the target (mm)", (0.2, 0.7, 0.3)),
)
MAX_ROWS = 1000


TITLES = ChartTitles("CHIC robot accuracy: requested against reached", "move", "distance (mm)")


def _cell(name: str, value):
    if name in TEXT_COLUMNS:
        return "" if value is None else str(value)
    return math.nan if value is None else float(value)


def _row(cells: dict) -> dict:
    """A sample's cells as the table's columns hold them (text, or a double: NaN where unknown)."""
    return {name: _cell(name, cells[name]) for name in COLUMNS}


def _style(series, column: str) -> None:
    """A line plot's x is the row: the sample's number."""
    series.SetPlotType(slicer.vtkMRMLPlotSeriesNode.PlotTypeLine)
    series.SetMarkerStyle(slicer.vtkMRMLPlotSeriesNode.MarkerStyleCircle)


LAYOUT = ChartLayout(TABLE_NAME, CHART_NAME, COLUMNS, SERIES, TITLES, _style, TEXT_COLUMNS)


class AccuracyTable(ChartedTable):
    """The accuracy table and its chart on `scene` (module docstring)."""

    def __init__(self, scene, max_rows: int = MAX_ROWS):
        # the rows shown, kept so that a table made again after the scene was closed shows them too
        self._rows: collections.deque[dict] = collections.deque(maxlen=int(max_rows))
        super().__init__(scene, LAYOUT, max_rows)

    def _made(self) -> None:
        for cells in self._rows:
            add_row(self._table, _row(cells), COLUMNS, self.max_rows)

    def append(self, sample: AccuracySample, session_id: int | None = None) -> None:
        """One row for `sample` (of tracking database session `session_id`, None: none); the oldest
        goes beyond `max_rows`."""
        cells = table_cells({"session_id": session_id, **sample_record(sample)})
        _ = self.tableNode   # made again (with the rows kept) before this row joins them
        self._rows.append(cells)
        self._add(_row(cells))

    def replace(self, samples, session_id: int | None = None) -> None:
        """Exactly the rows of `samples` (the last `max_rows`)."""
        self.clear()
        for sample in samples:
            self.append(sample, session_id)

    def clear(self) -> None:
        """Empty the table (the nodes stay)."""
        self._rows.clear()
        super().clear()
