"""The tracking database: schema, migrations, WAL durability settings, history rows."""

import sqlite3
import threading

import numpy as np
import pytest

from CHICTracking.Logic.dicom import database as tdb
from CHICTracking.Logic.dicom import history_queries as queries
from CHICTracking.Logic.dicom.database import FrameRecord, TrackingDB
from CHICTracking.Logic.dicom.history_queries import history_rows, load_session_poses
from CHICTracking.Logic.dicom.schema import SCHEMA_VERSION, DatabaseError, connect
from CHICTracking.Logic.igtl.audit import AuditEvent


def _instance(db, session, uid, frames=1, digest="d" * 64, series="1.2.3"):
    return db.add_instance(
        session_id=session, sop_instance_uid=uid, sop_class_uid="1.2.840.10008.5.1.4.1.1.4",
        series_instance_uid=series, study_instance_uid="1.2", transfer_syntax_uid="1.2.840.10008.1.2.1",
        sender="TEST", received=tdb.utc_now(), acquisition_time=None, file_path=f"/x/{uid}.dcm",
        content_sha256=digest,
        frames=[FrameRecord(k, 4, 5, np.eye(4) * 0.5 + np.diag([0, 0, 0, 0.5])) for k in range(frames)])


def test_new_database_is_wal_full_sync_current_version(tmp_path):
    conn = connect(tmp_path / "t.sqlite")
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert conn.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
    assert conn.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
    tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    assert {"sessions", "images", "results", "corrections", "refusals"} <= tables
    conn.close()


def test_migrations_run_in_order_once_and_newer_schema_is_refused(tmp_path):
    path = tmp_path / "m.sqlite"
    calls = []

    def step(v, sql):
        def run(conn):
            calls.append(v)
            conn.execute(sql)
        return run
    migrations = {0: step(0, "CREATE TABLE a(x)"), 1: step(1, "ALTER TABLE a ADD COLUMN y")}
    connect(path, migrations, target_version=1).close()
    assert calls == [0]
    conn = connect(path, migrations, target_version=2)
    assert calls == [0, 1]
    assert [r[1] for r in conn.execute("PRAGMA table_info(a)")] == ["x", "y"]
    conn.close()
    connect(path, migrations, target_version=2).close()
    assert calls == [0, 1]
    with pytest.raises(DatabaseError, match="newer than this program"):
        connect(path, migrations, target_version=1)


def test_failed_migration_leaves_previous_version(tmp_path):
    path = tmp_path / "f.sqlite"

    def broken(conn):
        conn.execute("CREATE TABLE b(x)")
        raise sqlite3.OperationalError("boom")
    connect(path, {0: lambda c: c.execute("CREATE TABLE a(x)")}, target_version=1).close()
    with pytest.raises(DatabaseError, match="boom"):
        connect(path, {0: None, 1: broken}, target_version=2)
    conn = sqlite3.connect(path)
    assert conn.execute("PRAGMA user_version").fetchone()[0] == 1
    assert not conn.execute("SELECT name FROM sqlite_master WHERE name='b'").fetchall()
    conn.close()


def test_audit_counts_migrate_from_version_2_and_version_2_reads_as_one_each(tmp_path):
    path = tmp_path / "v2.sqlite"
    conn = connect(path, target_version=2)   # as an older CHICTracking left it
    conn.execute("INSERT INTO sessions(started, source) VALUES ('2026-01-01T00:00:00+00:00', 'serve')")
    conn.execute("INSERT INTO audit(session_id, time, time_unix, peer, identity, action, outcome, reason)"
                 " VALUES (1, '2026-01-01T00:00:01+00:00', 1.0, '10.0.0.5:4000', '', 'connection', 'refused', 'x')")
    conn.close()
    read = queries.connect_readonly(path)      # read as it is: no count column, each row one event
    assert [r["count"] for r in queries.audit_rows(read)] == [1]
    read.close()
    with TrackingDB(path) as db:            # migrated to the current version
        assert db.query("PRAGMA user_version")[0][0] == SCHEMA_VERSION
        later = AuditEvent("connection", "refused", "10.0.0.5:4001", "", "y", tdb.utc_now().unix)
        (row_id,) = db.write_audit(1, [(later, 3)])
        db.write_audit(1, [], [(row_id, 40)])
    read = queries.connect_readonly(path)
    assert ([(r["peer"], r["count"]) for r in queries.audit_rows(read, 1)]
            == [("10.0.0.5:4000", 1), ("10.0.0.5:4001", 40)])
    read.close()


def test_target_error_columns_migrate_from_version_3(tmp_path):
    """Version 4 adds the predicted error at the target to ``results``: a version-3 file reads as it
    is (no error at the target), migrates on open keeping its rows (NULL there), then stores it."""
    path = tmp_path / "v3.sqlite"
    conn = connect(path, target_version=3)   # as an older CHICTracking left it
    conn.execute("INSERT INTO sessions(started, source) VALUES ('2026-01-01T00:00:00+00:00', 'dicom-serve')")
    conn.execute("INSERT INTO images(session_id, sop_instance_uid, frame, n_frames, sop_class_uid, received,"
                 " received_unix, rows, columns, ijk_to_ras, file_path, content_sha256)"
                 " VALUES (1, '1.2.3.1', 0, 1, '1.2.840.10008.5.1.4.1.1.4', '2026-01-01T00:00:01+00:00', 1.0,"
                 " 4, 5, '[]', '/x/1.dcm', 'd')")
    conn.execute("INSERT INTO results(image_id, ok, matrix, committed, committed_unix)"
                 " VALUES (1, 1, '[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]', '2026-01-01T00:00:02+00:00', 2.0)")
    conn.close()
    read = queries.connect_readonly(path)        # read as it is
    (row,) = history_rows(read, 1)
    assert row["ok"] is True and row["target_error_mm"] is None and row["target_error_axes_mm"] is None
    read.close()
    with TrackingDB(path) as db:             # migrated to the current version
        assert db.query("PRAGMA user_version")[0][0] == SCHEMA_VERSION
        columns = [r[1] for r in db.query("PRAGMA table_info(results)")]
        assert {"target_error_mm", "target_error_axes_mm"} <= set(columns)
        (image,) = _instance(db, 1, "1.2.3.2")
        db.add_result(image, {"ok": True, "matrix": np.eye(4).tolist(), "target_error_mm": 0.4321,
                              "target_error_axes_mm": [0.4, 0.15, 0.05]})
    rows = load_session_poses(path, 1)
    assert [(r["target_error_mm"], r["target_error_axes_mm"]) for r in rows] == [(None, None),
                                                                               (0.4321, [0.4, 0.15, 0.05])]


def test_records_migrate_from_version_4(tmp_path):
    """Version 5 keeps what `register --json` says of a slice and what `serve --db` receives: a
    version-4 file written as the code of version 4 wrote it reads as it is, migrates on open
    keeping every row and id (its results still point at their images, NULL in the new columns),
    then takes an image with no DICOM identity (an OpenIGTLink IMAGE) -- but not one with neither."""
    path = tmp_path / "v4.sqlite"
    conn = connect(path, target_version=4)   # as CHICTracking of schema 4 left it
    conn.execute("INSERT INTO sessions(started, source) VALUES ('2026-01-01T00:00:00+00:00', 'dicom-serve')")
    for k in (1, 2):
        conn.execute("INSERT INTO images(session_id, sop_instance_uid, frame, n_frames, sop_class_uid,"
                     " series_instance_uid, received, received_unix, rows, columns, ijk_to_ras, file_path,"
                     " content_sha256)"
                     f" VALUES (1, '1.2.3.{k}', 0, 1, '1.2.840.10008.5.1.4.1.1.4', '1.2.3',"
                     f" '2026-01-01T00:00:0{k}+00:00',"
                     f" {k}.0, 4, 5, '[]', '/x/{k}.dcm', 'd{k}')")
    conn.execute("INSERT INTO results(image_id, ok, matrix, status, committed, committed_unix, target_error_mm)"
                 " VALUES (2, 1, '[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]',"
                 " '{\"code\": 1, \"text\": \"spots 9, hint image normal\"}', '2026-01-01T00:00:03+00:00', 3.0, 0.25)")
    conn.execute("INSERT INTO corrections(result_id, recipient, device_name, matrix, sent, delivered)"
                 " VALUES (1, 'igtl-clients', 'Correction', '[]', '2026-01-01T00:00:03+00:00', 1)")
    conn.execute("INSERT INTO refusals(session_id, received, status, reason) VALUES (1, '2026-01-01T00:00:04+00:00',"
                 " 43264, 'no pixel data')")
    conn.close()
    read = queries.connect_readonly(path)        # read as it is
    before = history_rows(read, 1)
    assert [(r["ok"], r["target_error_mm"], r["hint"], r["standard_errors"]) for r in before] == [
        (None, None, None, None), (True, 0.25, None, None)]
    read.close()

    with TrackingDB(path) as db:             # migrated to the current version
        assert db.query("PRAGMA user_version")[0][0] == SCHEMA_VERSION >= 5
        assert db.query("PRAGMA foreign_keys")[0][0] == 1 and db.query("PRAGMA integrity_check")[0][0] == "ok"
        images = [r[1] for r in db.query("PRAGMA table_info(images)")]
        assert {"series_number", "series_description", "device_name"} <= set(images)
        assert {"standard_errors", "hint", "reacquired"} <= {r[1] for r in db.query("PRAGMA table_info(results)")}
        assert [tuple(r) for r in db.query("SELECT id, sop_instance_uid, file_path FROM images ORDER BY id")] == [
            (1, "1.2.3.1", "/x/1.dcm"), (2, "1.2.3.2", "/x/2.dcm")]
        assert [tuple(r) for r in db.query("SELECT image_id, hint, reacquired, standard_errors FROM results")] == [
            (2, None, None, None)]
        assert [p.image_id for p in db.pending_images()] == [1]   # still to be tracked
        assert db.query("SELECT COUNT(*) FROM corrections")[0][0] == 1
        assert db.query("SELECT COUNT(*) FROM refusals")[0][0] == 1
        served = tdb.ServedSlice("ScannerSlice", "127.0.0.1:5000", tdb.utc_now(), None,
                                 FrameRecord(0, 4, 5, np.eye(4)),
                                 {"ok": True, "matrix": np.eye(4).tolist(), "hint": "continuity",
                                  "standard_errors": {"depth_mm": 0.01}}, None, {"code": 1, "text": "ok"})
        db.add_served_slices(1, [served])
        with pytest.raises(sqlite3.IntegrityError, match="CHECK"):   # neither a DICOM image nor a device's
            db.query("INSERT INTO images(session_id, frame, n_frames, received, received_unix, rows, columns,"
                     " ijk_to_ras) VALUES (1, 0, 1, 'x', 0, 4, 5, '[]')")
    after = load_session_poses(path, 1)
    assert after[:2] == before
    assert [(r["device_name"], r["hint"], r["standard_errors"]) for r in after[2:]] == [
        ("ScannerSlice", "continuity", {"depth_mm": 0.01})]


def test_accuracy_table_migrates_from_version_5(tmp_path):
    """Version 6 adds the accuracy samples (requested against reached): a version-5 file reads as
    it is (none), migrates on open keeping its rows, then stores samples and gives them back by session."""
    from CHICTracking.Logic.tracking.robot_accuracy import AccuracySample, MoveKind, sample_record
    from CHICTracking.Logic.tracking.robot_protocol import RobotProtocol

    path = tmp_path / "v5.sqlite"
    conn = connect(path, target_version=5)   # as CHICTracking of schema 5 left it
    conn.execute("INSERT INTO sessions(started, source) VALUES ('2026-01-01T00:00:00+00:00', 'serve')")
    conn.close()
    read = queries.connect_readonly(path)        # read as it is
    assert queries.accuracy_rows(read) == []
    read.close()
    reached = np.eye(4)
    reached[:3, 3] = [0.3, 0.0, 0.4]
    sample = AccuracySample(1767225601.5, 1767225601.4, RobotProtocol.PLAIN, MoveKind.CORRECTION, np.eye(4),
                            reached, reported=np.eye(4))
    with TrackingDB(path) as db:             # migrated to the current version
        assert db.query("PRAGMA user_version")[0][0] == SCHEMA_VERSION == 6
        assert db.query("SELECT COUNT(*) FROM sessions")[0][0] == 1
        s2 = db.start_session("serve", "chic", "model")
        db.add_accuracy(1, [sample_record(sample)])
        db.add_accuracy(s2, [sample_record(sample), sample_record(sample)])
        (row,) = db.query("SELECT time, tracked_distance_mm, reported_distance_mm, reported_target_mm FROM accuracy"
                          " WHERE session_id = 1")
        assert tuple(row) == ("2026-01-01T00:00:01.500000+00:00", pytest.approx(0.5), 0.0, None)
    read = queries.connect_readonly(path)
    assert len(queries.accuracy_rows(read)) == 2 and len(queries.accuracy_rows(read, all_sessions=True)) == 3
    (first,) = queries.accuracy_rows(read, 1)
    read.close()
    assert first == {"session_id": 1, **sample_record(sample)}


def test_not_a_database_is_a_clear_error(tmp_path):
    path = tmp_path / "junk.sqlite"
    path.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(DatabaseError, match="junk.sqlite"):
        TrackingDB(path)


def test_instances_results_history_and_session_loading(tmp_path):
    path = tmp_path / "h.sqlite"
    with TrackingDB(path) as db:
        s1 = db.start_session("test one", "chic", "model")
        _instance(db, s1, "1.2.3.1")
        s2 = db.start_session("test two", "chic", "model")
        ids = _instance(db, s2, "1.2.3.2", frames=3)
        assert len(ids) == 3
        assert db.instance_digest("1.2.3.2") == "d" * 64
        assert db.instance_digest("1.2.3.99") is None
        with pytest.raises(sqlite3.IntegrityError):
            _instance(db, s2, "1.2.3.2")
        assert [p.image_id for p in db.pending_images()] == [1] + ids
        matrix = np.eye(4).tolist()
        db.add_result(ids[0], {"ok": True, "matrix": matrix, "spots": 9, "rms_residual_mm": 0.1,
                               "depth_mm": 1.5, "centre_mm": [2.0, 3.0], "elevation_deg": 4.0,
                               "direction_deg": 5.0, "twist_deg": 6.0, "method": "model",
                               "fiducial": "chic"}, crop=(1, 2, 3, 4),
                      status={"code": 1, "text": "tracked", "published": True})
        db.add_result(ids[1], {"ok": False, "error": "too few spots"})
        assert [p.image_id for p in db.pending_images()] == [1, ids[2]]
        db.add_correction(1, tdb.CorrectionRecord("robot x", "Correction", np.eye(4), False, "robot link connecting"))
        db.end_session(s2)

    rows = load_session_poses(path)
    assert [r["session_id"] for r in rows] == [s2] * 3
    first, second, third = rows
    assert first["ok"] is True and first["matrix"] == matrix and first["spots"] == 9
    assert first["centre_mm"] == [2.0, 3.0] and first["crop"] == [1, 2, 3, 4]
    assert first["slice"] == 0 and first["latency_ms"] >= 0
    assert (first["status_code"], first["status"], first["published"]) == (1, "tracked", True)
    assert second["ok"] is False and second["error"] == "too few spots" and second["matrix"] is None
    assert third["ok"] is None and third["error"] == "not tracked yet"
    assert [r["sop_instance_uid"] for r in load_session_poses(path, s1)] == ["1.2.3.1"]
    conn = connect(path)
    assert len(history_rows(conn, all_sessions=True)) == 4
    assert tuple(conn.execute("SELECT delivered, reason, acknowledged FROM corrections").fetchone()) == \
        (0, "robot link connecting", 0)
    conn.close()


def test_load_session_poses_missing_file(tmp_path):
    with pytest.raises(DatabaseError, match="no such database"):
        load_session_poses(tmp_path / "none.sqlite")


def test_concurrent_writers_lose_nothing(tmp_path):
    with TrackingDB(tmp_path / "c.sqlite") as db:
        session = db.start_session("threads")

        def writer(k):
            for n in range(25):
                _instance(db, session, f"1.2.{k}.{n + 1}")
        threads = [threading.Thread(target=writer, args=(k,)) for k in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert db.query("SELECT COUNT(*) FROM images")[0][0] == 100
        assert db.query("PRAGMA integrity_check")[0][0] == "ok"
