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
import vtk

from ..tracking.robot_accuracy import ACCURACY_COLUMNS, AccuracySample, sample_record, table_cells
from .volume import node_named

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


def _cell(name: str, value):
    if name in TEXT_COLUMNS:
        return "" if value is None else str(value)
    return math.nan if value is None else float(value)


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
        if self._table is None or self.scene.GetNodeByID(self._table.GetID()) is None:
            self._table = node_named(self.scene, TABLE_NAME, "vtkMRMLTableNode")
            table = self._table.GetTable()
            table.Initialize()
            for name in COLUMNS:
                array = vtk.vtkStringArray() if name in TEXT_COLUMNS else vtk.vtkDoubleArray()
                array.SetName(name)
                table.AddColumn(array)
            for cells in self._rows:
                self._insert(table, cells)
            self._chart = None
        return self._table

    @property
    def chartNode(self):
        table = self.tableNode
        if self._chart is not None and self.scene.GetNodeByID(self._chart.GetID()) is not None:
            return self._chart
        chart = node_named(self.scene, CHART_NAME, "vtkMRMLPlotChartNode")
        chart.RemoveAllPlotSeriesNodeIDs()
        for column, name, colour in SERIES:
            series = node_named(self.scene, name, "vtkMRMLPlotSeriesNode")
            series.SetAndObserveTableNodeID(table.GetID())
            series.SetYColumnName(column)
            # a line plot's x is the row: the sample's number
            series.SetPlotType(slicer.vtkMRMLPlotSeriesNode.PlotTypeLine)
            series.SetMarkerStyle(slicer.vtkMRMLPlotSeriesNode.MarkerStyleCircle)
            series.SetColor(*colour)
            chart.AddAndObservePlotSeriesNodeID(series.GetID())
        chart.SetTitle("CHIC robot accuracy: requested against reached")
        chart.SetXAxisTitle("move")
        chart.SetYAxisTitle("distance (mm)")
        self._chart = chart
        return chart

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
        table = node.GetTable()
        self._insert(table, cells)
        while table.GetNumberOfRows() > self.max_rows:
            table.RemoveRow(0)
        table.Modified()
        node.Modified()

    def replace(self, samples, session_id: int | None = None) -> None:
        """Exactly the rows of `samples` (the last `max_rows`)."""
        self.clear()
        for sample in samples:
            self.append(sample, session_id)

    @staticmethod
    def _insert(table, cells: dict) -> None:
        for name in COLUMNS:
            table.GetColumnByName(name).InsertNextValue(_cell(name, cells[name]))

    def clear(self) -> None:
        """Empty the table (the nodes stay)."""
        self._rows.clear()
        node = self._table
        if node is None:
            return
        table = node.GetTable()
        for name in COLUMNS:
            table.GetColumnByName(name).SetNumberOfValues(0)
        table.Modified()
        node.Modified()

    def show(self) -> bool:
        """Show the chart in the layout's plot view; False without a Slicer application (no Plots
        module): the nodes are there all the same."""
        chart = self.chartNode
        plots = getattr(getattr(slicer, "modules", None), "plots", None)
        if plots is None:
            return False
        plots.logic().ShowChartInLayout(chart)
        return True
