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
from .chart_nodes import ChartTitles, add_row, clear_rows, column_table, in_scene, series_chart, show_chart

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


class AccuracyTable:
    """The accuracy table and its chart on `scene` (module docstring)."""

    def __init__(self, scene, max_rows: int = MAX_ROWS):
        self.scene = scene
        self.max_rows = int(max_rows)
        self._table: slicer.vtkMRMLTableNode | None = None
        self._chart: slicer.vtkMRMLPlotChartNode | None = None
        # the rows shown, kept so that a table made again after the scene was closed shows them too
        self._rows: collections.deque[dict] = collections.deque(maxlen=self.max_rows)

    @property
    def tableNode(self):
        if not in_scene(self.scene, self._table):
            self._table = column_table(self.scene, TABLE_NAME, COLUMNS, TEXT_COLUMNS)
            for cells in self._rows:
                add_row(self._table, _row(cells), COLUMNS, self.max_rows)
            self._chart = None
        return self._table

    @property
    def chartNode(self):
        table = self.tableNode
        if not in_scene(self.scene, self._chart):
            self._chart = series_chart(self.scene, CHART_NAME, table, SERIES, TITLES, _style)
        return self._chart

    @property
    def rowCount(self) -> int:
        return 0 if self._table is None else self._table.GetTable().GetNumberOfRows()

    def append(self, sample: AccuracySample, session_id: int | None = None) -> None:
        """One row for `sample` (of tracking database session `session_id`, None: none); the oldest
        goes beyond `max_rows`."""
        node = self.tableNode
        _ = self.chartNode   # the series exist from the first row, so the chart can be shown at once
        cells = table_cells({"session_id": session_id, **sample_record(sample)})
        self._rows.append(cells)
        add_row(node, _row(cells), COLUMNS, self.max_rows)

    def replace(self, samples, session_id: int | None = None) -> None:
        """Exactly the rows of `samples` (the last `max_rows`)."""
        self.clear()
        for sample in samples:
            self.append(sample, session_id)

    def clear(self) -> None:
        """Empty the table (the nodes stay)."""
        self._rows.clear()
        clear_rows(self._table, COLUMNS)

    def show(self) -> bool:
        """Show the chart in the layout's plot view; False without a Slicer application (no Plots
        module): the nodes are there all the same."""
        return show_chart(self.chartNode)
