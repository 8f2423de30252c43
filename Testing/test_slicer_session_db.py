"""CHICTrackingLogic.loadSession: a session stored in the tracking database, read into the session
table and pose sequence of a real vtkMRMLScene (slicer-core wheel).

The database is written through the database's own writer (TrackingDB), the way dicom-serve and
the folder watcher write it: an accepted pose, a pose the registration refused, a registered pose
the quality gates refused, and an image not tracked yet, plus an older session that must not leak
in. Matrices are compared at 1e-9 (the table keeps 9 significant digits of values below 100).
"""
import datetime as dt
import sqlite3

import numpy as np
import pytest
import slicer

from CHICTracking.Logic.dicom import database as tdb
from CHICTracking.Logic.dicom.database import FrameRecord, TrackingDB
from CHICTracking.Logic.dicom.schema import DatabaseError
from CHICTracking.Logic.mrml.logic import CHICTrackingLogic
from CHICTracking.Logic.mrml.volume import array_from_vtk_matrix

POSE = np.array([[0.0, -1.0, 0.0, 12.5], [1.0, 0.0, 0.0, -3.25], [0.0, 0.0, 1.0, 40.125], [0, 0, 0, 1]])
ACQUIRED = dt.datetime(2026, 5, 4, 10, 30, 15, 250000, tzinfo=dt.UTC)


def _image(db, session, uid, acquired=None):
    return db.add_instance(
        session_id=session, sop_instance_uid=uid, sop_class_uid="1.2.840.10008.5.1.4.1.1.4",
        series_instance_uid="1.2.3", study_instance_uid="1.2", transfer_syntax_uid="1.2.840.10008.1.2.1",
        sender="TEST", received=tdb.utc_now(), acquisition_time=acquired.isoformat() if acquired else None,
        file_path=f"/store/{uid}.dcm", content_sha256="d" * 64,
        frames=[FrameRecord(0, 256, 256, np.diag([0.5, 0.5, 5.0, 1.0]))])[0]


def _result(ok, **extra):
    thesis = dict(depth_mm=31.5, centre_mm=[1.25, -2.5], elevation_deg=3.0, direction_deg=-40.0, twist_deg=7.5)
    return dict(ok=ok, spots=9, rms_residual_mm=0.125, method="model", fiducial="chic", **thesis, **extra)


@pytest.fixture
def database(tmp_path):
    path = tmp_path / "tracking.sqlite"
    with TrackingDB(path) as db:
        old = db.start_session("old run", "chic", "model")
        db.add_result(_image(db, old, "1.9.1"), _result(True, matrix=np.eye(4).tolist()),
                      status={"code": 1, "text": "tracked", "published": True})
        db.end_session(old)
        current = db.start_session("dicom-serve", "chic", "model")
        db.add_result(_image(db, current, "1.2.1", ACQUIRED), _result(True, matrix=POSE.tolist()),
                      status={"code": 1, "text": "tracked", "published": True})
        db.add_result(_image(db, current, "1.2.2"), {"ok": False, "error": "only 5 spots found", "spots": 5},
                      status={"code": 13, "text": "only 5 spots found", "published": False})
        db.add_result(_image(db, current, "1.2.3"), _result(True, matrix=(POSE + 0.5).tolist()),
                      status={"code": 8, "text": "pose refused: RMS residual 0.9 mm > 0.5 mm", "published": False})
        _image(db, current, "1.2.4")
    return path, old, current


@pytest.fixture
def logic():
    scene = slicer.vtkMRMLScene()
    lg = CHICTrackingLogic(scene)
    yield lg
    lg.cleanup()
    scene.Clear(1)


def cell(table, row, column):
    return table.GetCellText(row, table.GetColumnIndex(column))


def number(table, row, column):
    # The stored double: GetCellText rounds to 6 significant digits, too few for epoch seconds.
    return table.GetTable().GetColumnByName(column).GetValue(row)


def table_snapshot(logic):
    table = logic.session.tableNode
    return [[table.GetCellText(r, c) for c in range(table.GetNumberOfColumns())]
            for r in range(table.GetNumberOfRows())]


def test_latest_session_fills_the_table_and_the_pose_sequence(logic, database):
    path, _, _ = database
    assert logic.loadSession(str(path)) == 4
    table = logic.session.tableNode
    assert table.GetNumberOfRows() == 4
    assert [cell(table, r, "source") for r in range(4)] == [f"/store/1.2.{k}.dcm" for k in range(1, 5)]
    assert [cell(table, r, "ok") for r in range(4)] == ["1", "0", "0", "0"]
    np.testing.assert_allclose(np.array(cell(table, 0, "pose").split(), float).reshape(4, 4), POSE, atol=1e-9)
    assert number(table, 0, "time_s") == pytest.approx(ACQUIRED.timestamp(), abs=1e-3)
    assert cell(table, 0, "reason") == ""
    assert number(table, 0, "rms_residual_mm") == 0.125 and cell(table, 0, "spots") == "9"
    assert [number(table, 0, c) for c in ("depth_mm", "centre_x_mm", "centre_y_mm", "elevation_deg",
                                               "direction_deg", "twist_deg")] == [31.5, 1.25, -2.5, 3.0, -40.0, 7.5]
    assert cell(table, 1, "reason") == "only 5 spots found" and cell(table, 1, "spots") == "5"
    # Registered but refused by the gates: refused like a live row, no pose, the gate's reason.
    assert cell(table, 2, "reason") == "pose refused: RMS residual 0.9 mm > 0.5 mm"
    assert [cell(table, r, "pose") for r in (1, 2, 3)] == ["", "", ""]
    assert cell(table, 3, "reason") == "not tracked yet"
    sequence = logic.session.sequenceNode
    assert sequence.GetNumberOfDataNodes() == 1
    np.testing.assert_allclose(array_from_vtk_matrix(sequence.GetNthDataNode(0).GetMatrixTransformToParent()),
                               POSE, atol=1e-9)


def test_loading_replaces_the_session_and_picks_the_session_asked_for(logic, database):
    path, old, _ = database
    logic.loadSession(path)
    assert logic.loadSession(path, sessionId=old) == 1
    table = logic.session.tableNode
    assert table.GetNumberOfRows() == 1 and cell(table, 0, "source") == "/store/1.9.1.dcm"
    assert logic.session.sequenceNode.GetNumberOfDataNodes() == 1


def _junk(tmp_path):
    path = tmp_path / "junk.db"
    path.write_bytes(b"not sqlite at all " * 100)
    return path


def _foreign(tmp_path):
    # Another program's SQLite file that happens to claim our schema version.
    path = tmp_path / "other.sqlite"
    conn = sqlite3.connect(path)
    conn.execute("CREATE TABLE patients(id)")
    conn.execute("PRAGMA user_version=1")
    conn.commit()
    conn.close()
    return path


def _empty_tracking_db(tmp_path):
    path = tmp_path / "empty.sqlite"
    TrackingDB(path).close()
    return path


@pytest.mark.parametrize("make_path, session, reason", [
    (lambda tmp, db: tmp / "missing.sqlite", None, "no such database"),
    (lambda tmp, db: _junk(tmp), None, "not a database"),
    (lambda tmp, db: _foreign(tmp), None, "unreadable tracking record"),
    (lambda tmp, db: _empty_tracking_db(tmp), None, "no tracking session recorded"),
    (lambda tmp, db: db, 99, "no session 99"),
], ids=["missing", "junk", "foreign", "no-session", "unknown-session"])
def test_bad_source_raises_a_one_line_reason_and_leaves_the_session(logic, database, tmp_path, make_path,
                                                                    session, reason):
    good, _, _ = database
    logic.loadSession(good)
    before = table_snapshot(logic)
    path = make_path(tmp_path, good)
    with pytest.raises(DatabaseError, match=reason) as raised:
        logic.loadSession(path, sessionId=session)
    assert "\n" not in str(raised.value) and str(path) in str(raised.value)
    assert table_snapshot(logic) == before
    assert logic.session.sequenceNode.GetNumberOfDataNodes() == 1


def test_loading_is_refused_during_live_tracking(logic, database):
    path, _, _ = database
    volume = logic.scene.AddNewNodeByClass("vtkMRMLScalarVolumeNode", "live")
    logic.startTracking(volume)
    with pytest.raises(RuntimeError, match="stop live tracking"):
        logic.loadSession(path)
    logic.stopTracking()
    assert logic.session.rowCount == 0
