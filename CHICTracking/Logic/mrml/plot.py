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

import slicer

from ..core.direction_rule import direction_defined
from .chart_nodes import ChartedTable, ChartLayout, ChartTitles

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


TITLES = ChartTitles("CHIC Tracking session", "time (s)", "mm, degrees")


def _style(series, column: str) -> None:
    """Each quantity against time, a line without markers; the fused pose's dashed."""
    series.SetXColumnName(TIME_COLUMN)
    series.SetPlotType(slicer.vtkMRMLPlotSeriesNode.PlotTypeScatter)
    series.SetMarkerStyle(slicer.vtkMRMLPlotSeriesNode.MarkerStyleNone)
    if column.startswith(FUSED_PREFIX):
        series.SetLineStyle(slicer.vtkMRMLPlotSeriesNode.LineStyleDash)


LAYOUT = ChartLayout(TABLE_NAME, CHART_NAME, COLUMNS, SERIES, TITLES, _style)


def _fused_values(entry) -> dict:
    """The fused pose's columns of a row: its thesis parameters, NaN where nothing was fused."""
    fused = getattr(entry, "fused_thesis", None)
    return {column: float("nan") if fused is None else float(getattr(fused, column[len(FUSED_PREFIX):]))
            for column, _, _ in FUSED_SERIES}


class SessionPlot(ChartedTable):
    """The plot's table, series and chart on `scene` (created on demand, found again by name)."""

    def __init__(self, scene, max_rows: int = MAX_ROWS):
        self._start_s: float | None = None   # time of the first row plotted (s since the epoch)
        super().__init__(scene, LAYOUT, max_rows)

    def _made(self) -> None:
        self._start_s = None

    def append(self, entry) -> None:
        """Plot one session row (`session.SessionEntry`) if its pose was accepted; the oldest row
        goes beyond `max_rows`."""
        if not entry.ok or entry.thesis is None:
            return
        _ = self.tableNode   # made again if the scene lost it: time starts again
        if self._start_s is None:
            self._start_s = entry.time_s
        thesis = entry.thesis
        direction = (thesis.direction_deg if direction_defined(thesis.elevation_deg, entry.standard_errors)
                     else float("nan"))
        values = {TIME_COLUMN: entry.time_s - self._start_s, "depth_mm": thesis.depth_mm,
                  "elevation_deg": thesis.elevation_deg, "direction_deg": direction,
                  "twist_deg": thesis.twist_deg, "correction_mm": entry.correction_distance_mm,
                  "correction_deg": entry.correction_angle_deg, **_fused_values(entry)}
        self._add({name: float(values[name]) for name in COLUMNS})

    def replace(self, entries) -> None:
        """Plot exactly the accepted rows of `entries` (the last `max_rows`)."""
        self.clear()
        for entry in entries:
            self.append(entry)

    def clear(self) -> None:
        """Empty the table (the nodes stay, the chart stays shown)."""
        self._start_s = None
        super().clear()
