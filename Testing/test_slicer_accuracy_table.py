"""The Slicer scene's requested-against-reached table (mrml.accuracy) on real MRML nodes: one row per
sample with the columns and cells of `chic-track history --accuracy --csv` for the same samples
(stored in a tracking database and exported), only the last `max_rows`, and a chart whose series
plot the distances."""
import contextlib
import csv
import io
import math

import numpy as np
import pytest
import slicer

from CHICTracking.Logic.cli.main import main
from CHICTracking.Logic.core.transforms import exp_so3, rigid
from CHICTracking.Logic.dicom.database import TrackingDB
from CHICTracking.Logic.mrml.accuracy import CHART_NAME, COLUMNS, SERIES, TABLE_NAME, TEXT_COLUMNS, AccuracyTable
from CHICTracking.Logic.tracking.robot_accuracy import AccuracySample, MoveKind, sample_record
from CHICTracking.Logic.tracking.robot_protocol import RobotProtocol

TARGET = rigid(exp_so3([0.1, 0.2, -0.3]), [5.0, -10.0, 20.0])


def _samples():
    """Three moves: a plain one with a report and a target point, a BRP NPOS without a report, a
    BRP move to the target."""
    out = []
    for k, (protocol, move, reported) in enumerate(((RobotProtocol.PLAIN, MoveKind.CORRECTION, True),
                                                    (RobotProtocol.BRP, MoveKind.NPOS, False),
                                                    (RobotProtocol.BRP, MoveKind.MOVE_TO_TARGET, True))):
        tracked = TARGET.copy()
        tracked[:3, 3] += [0.1 * (k + 1), 0.0, 0.05]
        out.append(AccuracySample(1767225600.0 + k, 1767225599.9 + k, protocol, move, TARGET, tracked,
                                  reported=TARGET @ rigid(np.eye(3), [0.0, 0.02, 0.0]) if reported else None,
                                  commanded=rigid(np.eye(3), [1.0, 0.0, 0.0]) if k == 0 else None,
                                  target_ras=TARGET[:3, 3] + [0.0, 0.0, 30.0] if k == 0 else None,
                                  predicted_mm=0.04, start=TARGET if k == 0 else None))
    return out


def _cells(table, row):
    out = {}
    for name in COLUMNS:
        array = table.GetColumnByName(name)
        out[name] = array.GetValue(row)
    return out


@pytest.fixture
def scene():
    scene = slicer.vtkMRMLScene()
    yield scene
    scene.Clear(1)


def test_the_table_has_the_rows_history_exports(scene, tmp_path):
    samples = _samples()
    db_path = tmp_path / "t.sqlite"
    with TrackingDB(db_path) as db:
        session = db.start_session("serve", "chic", "model")
        db.add_accuracy(session, [sample_record(s) for s in samples])
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["history", "--db", str(db_path), "--accuracy", "--csv"]) == 0
    exported = list(csv.DictReader(io.StringIO(out.getvalue())))

    accuracy = AccuracyTable(scene)
    accuracy.replace(samples, session)
    node = scene.GetFirstNodeByName(TABLE_NAME)
    assert node is accuracy.tableNode and accuracy.rowCount == len(samples) == len(exported)
    table = node.GetTable()
    assert [table.GetColumnName(k) for k in range(table.GetNumberOfColumns())] == list(exported[0]) == list(COLUMNS)
    for row, line in enumerate(exported):
        cells = _cells(table, row)
        for name in COLUMNS:
            if name in TEXT_COLUMNS:
                assert cells[name] == line[name], (row, name)
            elif line[name] == "":
                assert math.isnan(cells[name]), (row, name)   # unknown: NaN in the table, empty in CSV
            else:
                assert cells[name] == pytest.approx(float(line[name]), rel=1e-12), (row, name)
    assert _cells(table, 0)["tracked_target_mm"] == pytest.approx(samples[0].tracked_error.target_mm)


def test_only_the_last_rows_and_a_chart_of_the_distances(scene):
    accuracy = AccuracyTable(scene, max_rows=2)
    samples = _samples()
    for sample in samples:
        accuracy.append(sample)
    table = accuracy.tableNode.GetTable()
    assert accuracy.rowCount == 2
    assert [table.GetColumnByName("move").GetValue(k) for k in range(2)] == [s.move.value for s in samples[1:]]
    assert math.isnan(table.GetColumnByName("session_id").GetValue(0))
    chart = scene.GetFirstNodeByName(CHART_NAME)
    assert chart is accuracy.chartNode and chart.GetNumberOfPlotSeriesNodes() == len(SERIES)
    for k, (column, name, _) in enumerate(SERIES):
        series = chart.GetNthPlotSeriesNode(k)
        assert series.GetName() == name and series.GetYColumnName() == column
        assert series.GetTableNode() is accuracy.tableNode
        assert table.GetColumnByName(column) is not None
    accuracy.clear()
    assert accuracy.rowCount == 0 and scene.GetFirstNodeByName(TABLE_NAME) is not None
    assert not accuracy.show()   # headless: no Plots module, the nodes all the same


def test_a_closed_scene_gets_the_rows_back(scene):
    """Closing the scene removes the table node; the next one made shows the same rows, so the table
    never disagrees with the record it shows."""
    accuracy = AccuracyTable(scene, max_rows=2)
    samples = _samples()
    for sample in samples[:2]:
        accuracy.append(sample)
    scene.Clear(0)
    assert scene.GetFirstNodeByName(TABLE_NAME) is None
    accuracy.append(samples[2])
    table = accuracy.tableNode.GetTable()
    assert scene.GetFirstNodeByName(TABLE_NAME) is accuracy.tableNode
    assert [table.GetColumnByName("move").GetValue(k) for k in range(table.GetNumberOfRows())] == \
        [s.move.value for s in samples[1:]]
