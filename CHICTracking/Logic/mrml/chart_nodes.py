"""A table of named columns plotted as a chart, in the Slicer scene: what the session plot
(``plot``) and the robot accuracy record (``accuracy``) both keep.

`ChartedTable` keeps one, as its `ChartLayout` describes it. The nodes are made on demand and
found again by name (``volume.node_named``); a node the scene lost
(closed, removed) is made again. `add_row` appends one row and keeps only the last `max_rows`, so a
long session does not grow the scene without bound. `show_chart` puts a chart in the layout's plot
view when Slicer's Plots module is there (the application); headless, the nodes alone are kept.
"""
from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import slicer
import vtk

from .volume import node_named

# (column, series name, colour): what one line of a chart shows
Series = tuple[str, str, tuple[float, float, float]]


@dataclass(frozen=True)
class ChartTitles:
    title: str
    x_axis: str
    y_axis: str


@dataclass(frozen=True)
class ChartLayout:
    """What a charted table is: its node names, columns (text ones apart), series, titles, and
    `style(series_node, column)`, what its series set beyond the column and colour."""
    table_name: str
    chart_name: str
    columns: tuple[str, ...]
    series: tuple[Series, ...]
    titles: ChartTitles
    style: Callable[[Any, str], None]
    text_columns: frozenset = frozenset()


class ChartedTable:
    """A table of `layout`'s columns on `scene` and its chart, made on demand and found again by
    name; `_made()` is told when the table was made (again). At most `max_rows` rows."""

    def __init__(self, scene, layout: ChartLayout, max_rows: int):
        self.scene = scene
        self.layout = layout
        self.max_rows = int(max_rows)
        self._table: Any = None   # vtkMRMLTableNode, vtkMRMLPlotChartNode (VTK has no type information)
        self._chart: Any = None

    def _made(self) -> None:
        """The table node was made (again): empty."""

    @property
    def tableNode(self):
        if not in_scene(self.scene, self._table):
            layout = self.layout
            self._table = column_table(self.scene, layout.table_name, layout.columns, layout.text_columns)
            self._chart = None
            self._made()
        return self._table

    @property
    def chartNode(self):
        table = self.tableNode
        if not in_scene(self.scene, self._chart):
            layout = self.layout
            self._chart = series_chart(self.scene, layout.chart_name, table, layout.series, layout.titles,
                                       layout.style)
        return self._chart

    @property
    def rowCount(self) -> int:
        return 0 if self._table is None else self._table.GetTable().GetNumberOfRows()

    def _add(self, values: Mapping[str, Any]) -> None:
        """Append one row (its chart made with the first, so it can be shown at once)."""
        node = self.tableNode
        _ = self.chartNode
        add_row(node, values, self.layout.columns, self.max_rows)

    def clear(self) -> None:
        """Empty the table (the nodes stay, the chart stays shown)."""
        clear_rows(self._table, self.layout.columns)

    def show(self) -> bool:
        """Show the chart in the layout's plot view; False without a Slicer application (no Plots
        module): the nodes are there all the same."""
        return show_chart(self.chartNode)


def in_scene(scene, node) -> bool:
    """`node` (None: none) is still in `scene`."""
    return node is not None and scene.GetNodeByID(node.GetID()) is not None


def column_table(scene, name: str, columns: Iterable[str], text_columns: frozenset = frozenset()) -> Any:
    """The vtkMRMLTableNode `name`, emptied, with `columns` in order: text for `text_columns`,
    doubles for the others."""
    node = node_named(scene, name, "vtkMRMLTableNode")
    table = node.GetTable()
    table.Initialize()
    for column in columns:
        array = vtk.vtkStringArray() if column in text_columns else vtk.vtkDoubleArray()
        array.SetName(column)
        table.AddColumn(array)
    return node


def series_chart(scene, name: str, table_node, series: Iterable[Series], titles: ChartTitles,
                 style: Callable[[Any, str], None]) -> Any:
    """The vtkMRMLPlotChartNode `name` with one series per `series` on `table_node`'s columns;
    `style(series_node, column)` sets what differs (x column, plot type, markers, line style)."""
    chart = node_named(scene, name, "vtkMRMLPlotChartNode")
    chart.RemoveAllPlotSeriesNodeIDs()
    for column, series_name, colour in series:
        node = node_named(scene, series_name, "vtkMRMLPlotSeriesNode")
        node.SetAndObserveTableNodeID(table_node.GetID())
        node.SetYColumnName(column)
        node.SetColor(*colour)
        style(node, column)
        chart.AddAndObservePlotSeriesNodeID(node.GetID())
    chart.SetTitle(titles.title)
    chart.SetXAxisTitle(titles.x_axis)
    chart.SetYAxisTitle(titles.y_axis)
    return chart


def add_row(table_node, values: Mapping[str, Any], columns: Iterable[str], max_rows: int) -> None:
    """Append the row `values` (one per column, in `columns`' order); the oldest go beyond `max_rows`."""
    table = table_node.GetTable()
    for column in columns:
        table.GetColumnByName(column).InsertNextValue(values[column])
    while table.GetNumberOfRows() > max_rows:
        table.RemoveRow(0)
    table.Modified()
    table_node.Modified()


def clear_rows(table_node, columns: Iterable[str]) -> None:
    """Empty the table (None: none yet); the node and its columns stay."""
    if table_node is None:
        return
    table = table_node.GetTable()
    for column in columns:
        table.GetColumnByName(column).SetNumberOfValues(0)
    table.Modified()
    table_node.Modified()


def show_chart(chart) -> bool:
    """Show `chart` in the layout's plot view (switching to a layout with one if needed); False
    without a Slicer application (no Plots module): the nodes are there all the same."""
    plots = getattr(getattr(slicer, "modules", None), "plots", None)
    if plots is None:
        return False
    plots.logic().ShowChartInLayout(chart)
    return True
