"""The session as a Slicer plot chart: depth, elevation, direction, twist and the correction's size
against time, to look at rather than read; beside each thesis parameter of the slice, the same of
the still frame's fused pose (``tracking.loop``; dashed, NaN where nothing was fused).

`SessionPlot` keeps a vtkMRMLTableNode (`TABLE_NAME`) with one row per tracked slice (a pose that
passed the gates) -- only the last `max_rows`, so that a long live session does not grow the scene
without bound --, one vtkMRMLPlotSeriesNode per quantity on the table's columns, and the
vtkMRMLPlotChartNode `CHART_NAME` holding them. Time is seconds since the first row plotted
(`Clear` starts again at 0); a correction not sent is NaN, a gap in its line, and so is the
direction where it is undefined (the elevation within 2σ of 0, ``core.direction_rule.direction_defined``).
Units: mm and degrees
on one axis. `show()` puts the chart into the layout's plot view when Slicer's Plots module is
there (the application); headless, the nodes alone are kept.
"""
from __future__ import annotations

from typing import Any

import slicer
import vtk

from ..core.direction_rule import direction_defined
from .volume import node_named

TABLE_NAME = "CHICTracking plot data"
CHART_NAME = "CHICTracking plot"   # the session table is "CHICTracking session"
MAX_ROWS = 600   # 2.5 minutes at 4 images a second
TIME_COLUMN = "time_s"
# (column, series name, colour): what each line shows
SERIES: tuple[tuple[str, str, tuple[float, float, float]], ...] = (
    ("depth_mm", "depth (mm)", (0.85, 0.2, 0.2)),
    ("elevation_deg", "elevation (deg)", (0.2, 0.5, 0.9)),
    ("direction_deg", "direction (deg)", (0.2, 0.7, 0.3)),
    ("twist_deg", "twist (deg)", (0.6, 0.3, 0.8)),
    ("correction_mm", "correction (mm)", (0.95, 0.6, 0.1)),
    ("correction_deg", "correction (deg)", (0.4, 0.4, 0.4)),
)
# the fused pose's, dashed (FUSED_PREFIX + the slice's column)
FUSED_PREFIX = "fused_"
FUSED_SERIES = tuple((FUSED_PREFIX + column, f"fused {name}", colour) for column, name, colour in SERIES[:4])
SERIES = SERIES + FUSED_SERIES
COLUMNS = (TIME_COLUMN,) + tuple(column for column, _, _ in SERIES)


def _fused_values(entry) -> dict:
    """The fused pose's columns of a row: its thesis parameters, NaN where nothing was fused."""
    fused = getattr(entry, "fused_thesis", None)
    return {column: float("nan") if fused is None else float(getattr(fused, column[len(FUSED_PREFIX):]))
            for column, _, _ in FUSED_SERIES}


class SessionPlot:
    """The plot's table, series and chart on `scene` (created on demand, found again by name)."""

    def __init__(self, scene, max_rows: int = MAX_ROWS):
        self.scene = scene
        self.max_rows = int(max_rows)
        self._table: Any = None   # vtkMRMLTableNode, vtkMRMLPlotChartNode (VTK has no type information)
        self._chart: Any = None
        self._start_s = None   # time of the first row plotted (s since the epoch)

    @property
    def tableNode(self):
        if self._table is None or self.scene.GetNodeByID(self._table.GetID()) is None:
            self._table = node_named(self.scene, TABLE_NAME, "vtkMRMLTableNode")
            table = self._table.GetTable()
            table.Initialize()
            for name in COLUMNS:
                array = vtk.vtkDoubleArray()
                array.SetName(name)
                table.AddColumn(array)
            self._chart, self._start_s = None, None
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
            series.SetXColumnName(TIME_COLUMN)
            series.SetYColumnName(column)
            series.SetPlotType(slicer.vtkMRMLPlotSeriesNode.PlotTypeScatter)
            series.SetMarkerStyle(slicer.vtkMRMLPlotSeriesNode.MarkerStyleNone)
            series.SetColor(*colour)
            if column.startswith(FUSED_PREFIX):
                series.SetLineStyle(slicer.vtkMRMLPlotSeriesNode.LineStyleDash)
            chart.AddAndObservePlotSeriesNodeID(series.GetID())
        chart.SetTitle("CHIC Tracking session")
        chart.SetXAxisTitle("time (s)")
        chart.SetYAxisTitle("mm, degrees")
        self._chart = chart
        return chart

    @property
    def rowCount(self) -> int:
        return 0 if self._table is None else self._table.GetTable().GetNumberOfRows()

    def append(self, entry) -> None:
        """Plot one session row (`session.SessionEntry`) if its pose was accepted; the oldest row
        goes beyond `max_rows`."""
        if not entry.ok or entry.thesis is None:
            return
        node = self.tableNode
        _ = self.chartNode   # the series exist from the first row, so the chart can be shown at once
        if self._start_s is None:
            self._start_s = entry.time_s
        thesis = entry.thesis
        direction = (thesis.direction_deg if direction_defined(thesis.elevation_deg, entry.standard_errors)
                     else float("nan"))
        values = {TIME_COLUMN: entry.time_s - self._start_s, "depth_mm": thesis.depth_mm,
                  "elevation_deg": thesis.elevation_deg, "direction_deg": direction,
                  "twist_deg": thesis.twist_deg, "correction_mm": entry.correction_distance_mm,
                  "correction_deg": entry.correction_angle_deg, **_fused_values(entry)}
        table = node.GetTable()
        for name in COLUMNS:
            table.GetColumnByName(name).InsertNextValue(float(values[name]))
        while table.GetNumberOfRows() > self.max_rows:
            table.RemoveRow(0)
        table.Modified()
        node.Modified()

    def replace(self, entries) -> None:
        """Plot exactly the accepted rows of `entries` (the last `max_rows`)."""
        self.clear()
        for entry in entries:
            self.append(entry)

    def clear(self) -> None:
        """Empty the table (the nodes stay, the chart stays shown)."""
        self._start_s = None
        node = self._table
        if node is None:
            return
        table = node.GetTable()
        for name in COLUMNS:
            table.GetColumnByName(name).SetNumberOfValues(0)
        table.Modified()
        node.Modified()

    def show(self) -> bool:
        """Show the chart in the layout's plot view (switching to a layout with one if needed).
        False when there is no Slicer application (no Plots module): the nodes are there all the same."""
        chart = self.chartNode
        plots = getattr(getattr(slicer, "modules", None), "plots", None)
        if plots is None:
            return False
        plots.logic().ShowChartInLayout(chart)
        return True
