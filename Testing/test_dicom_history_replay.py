"""`chic-track history` exports and `chic-track replay` streaming a stored session over OpenIGTLink."""

import argparse
import csv
import datetime
import io
import json
import threading
import time

import numpy as np
import pydicom
import pytest
from support import intake_and_track, wait_for

from CHICTracking.Logic.bench.dicom_intake import simulated_slices, write_series
from CHICTracking.Logic.cli import dicom as dicom_commands
from CHICTracking.Logic.core.image_io import slices_from_dataset
from CHICTracking.Logic.core.target_error import PointFrame, TargetPoint
from CHICTracking.Logic.dicom import replay
from CHICTracking.Logic.dicom.history_queries import load_session_poses
from CHICTracking.Logic.igtl.messages import slice_from_image_message
from CHICTracking.Logic.igtl.tracking_server import TrackingServer
from CHICTracking.Logic.igtl.transport import IGTLServer
from CHICTracking.Logic.tracking.pipeline import PipelineConfig, TrackingPipeline

REGISTER_FIELDS = {"source", "slice", "ok", "matrix", "spots", "rms_residual_mm", "depth_mm",
                   "centre_mm", "elevation_deg", "direction_deg", "twist_deg", "method", "fiducial"}


@pytest.fixture(scope="module")
def session_db(tmp_path_factory):
    """A database with one session: 3 tracked images, then one noise image (refused)."""
    root = tmp_path_factory.mktemp("history")
    files = write_series(simulated_slices(3, seed=5), root / "in")
    files += write_series(simulated_slices(1, shape=(64, 64), fiducial=None), root / "noise")
    for k, path in enumerate(files):  # acquired 200 ms apart: what replay's pacing follows
        ds = pydicom.dcmread(path)
        ds.AcquisitionDateTime = f"20261212101500.{200000 * k:06d}"
        ds.save_as(path)
    db, session = intake_and_track(root / "h.sqlite", root / "store", files)
    db.end_session(session)
    db.close()
    return root / "h.sqlite", files


def _history(db, *flags):
    parser = argparse.ArgumentParser()
    dicom_commands.add_subcommand(parser.add_subparsers())
    args = parser.parse_args(["history", "--db", str(db), *flags])
    out = io.StringIO()
    return args.func(args, out=out), out.getvalue()


def test_history_json_lines(session_db):
    db, files = session_db
    code, text = _history(db, "--json")
    assert code == 0
    rows = [json.loads(line) for line in text.splitlines()]
    assert len(rows) == len(files)
    assert all({"sop_instance_uid", "series_instance_uid", "received"} | REGISTER_FIELDS <= set(r)
               for r in rows)
    assert [r["ok"] for r in rows] == [True, True, True, False]
    assert rows[-1]["error"] and rows[-1]["matrix"] is None
    uids = [str(pydicom.dcmread(p, stop_before_pixels=True).SOPInstanceUID) for p in files]
    assert [r["sop_instance_uid"] for r in rows] == uids
    assert np.asarray(rows[0]["matrix"]).shape == (4, 4)
    assert rows == load_session_poses(db)


def test_history_csv_and_errors(session_db, tmp_path, capsys):
    db, files = session_db
    code, text = _history(db, "--csv")
    assert code == 0
    records = list(csv.DictReader(io.StringIO(text)))
    assert len(records) == len(files)
    assert {"m00", "m33", "centre_x_mm", "sop_instance_uid", "rms_residual_mm"} <= set(records[0])
    assert float(records[0]["m33"]) == 1.0 and records[-1]["m00"] == ""
    assert _history(db, "--session", "99")[0] == 2
    assert "no session 99" in capsys.readouterr().err
    assert _history(tmp_path / "missing.sqlite")[0] == 2


def test_history_carries_the_predicted_error_at_the_tool_tip(tmp_path):
    """dicom-serve with a tool tip: each tracked image's predicted error there is stored and comes
    back from `history` (JSON as `register --json` gives it, CSV with the axes in columns); an
    image with no pose has none."""
    files = write_series(simulated_slices(2, seed=6), tmp_path / "in")
    files += write_series(simulated_slices(1, shape=(64, 64), fiducial=None), tmp_path / "noise")
    tip = TargetPoint((0.0, 0.0, 80.0), PointFrame.FIDUCIAL)
    db, _ = intake_and_track(tmp_path / "t.sqlite", tmp_path / "store", files,
                             config=PipelineConfig(crop=False, target_point=tip))
    db.close()
    code, text = _history(tmp_path / "t.sqlite", "--json")
    assert code == 0
    rows = [json.loads(line) for line in text.splitlines()]
    assert [r["ok"] for r in rows] == [True, True, False]
    for r in rows[:2]:
        assert 0 < r["target_error_mm"] < 1.0 and len(r["target_error_axes_mm"]) == 3
        assert np.hypot.reduce(r["target_error_axes_mm"]) == pytest.approx(r["target_error_mm"], abs=2e-4)
    assert rows[2]["target_error_mm"] is None and rows[2]["target_error_axes_mm"] is None
    records = list(csv.DictReader(io.StringIO(_history(tmp_path / "t.sqlite", "--csv")[1])))
    assert float(records[0]["target_error_axis1_mm"]) == rows[0]["target_error_axes_mm"][0]
    assert float(records[0]["target_error_mm"]) == rows[0]["target_error_mm"]
    assert records[2]["target_error_axis3_mm"] == ""


def test_replay_streams_every_image_and_the_poses(session_db):
    db, files = session_db
    got, lock = [], threading.Lock()

    def on_message(conn, received):
        with lock:
            got.append(received.message)
    server = IGTLServer("127.0.0.1", 0, on_message=on_message)
    port = server.start()
    try:
        t0 = time.monotonic()
        # a server that answers nothing (as Slicer): answers not waited for
        report = replay.replay(db, "127.0.0.1", port,
                               options=replay.ReplayOptions(speed=2.0, poses=True, answer_timeout_s=0))
        elapsed = time.monotonic() - t0
        assert wait_for(lambda: len(got) >= len(files) + 3)
    finally:
        server.stop()
    assert [image.outcome for image in report.images] == [replay.Outcome.SENT] * 4
    assert report.sent == 4 and not report.lost and not report.silent
    images = [m for m in got if m.message_type == "IMAGE"]
    transforms = [m for m in got if m.message_type == "TRANSFORM"]
    assert len(images) == 4 and len(transforms) == 3
    assert {m.device_name for m in transforms} == {"FiducialToScanner"}
    rows = load_session_poses(db)
    for message, path in zip(images, files, strict=True):
        original = slices_from_dataset(pydicom.dcmread(path))[0]
        received = slice_from_image_message(message)
        np.testing.assert_allclose(received.pixels, original.pixels, rtol=1e-6, atol=1e-3)
        np.testing.assert_allclose(received.ijk_to_ras, original.ijk_to_ras, atol=1e-5)
        assert message.timestamp == pytest.approx(_t(rows[files.index(path)]), abs=1e-3)
    np.testing.assert_allclose(transforms[0].matrix, rows[0]["matrix"], atol=1e-5)
    # acquired over 600 ms; at speed 2 the replay takes at least 300 ms
    assert _t(rows[-1]) - _t(rows[0]) == pytest.approx(0.6, abs=1e-3)
    assert elapsed >= 0.3 * 0.95


def _t(row):
    return datetime.datetime.fromisoformat(row["acquisition_time"]).timestamp()


def test_replay_without_a_peer_is_a_clear_error(session_db, capsys):
    db, _ = session_db
    parser = argparse.ArgumentParser()
    dicom_commands.add_subcommand(parser.add_subparsers())
    args = parser.parse_args(["replay", "--db", str(db), "--to", "127.0.0.1:1"])
    assert args.func(args) == 2
    assert "cannot connect" in capsys.readouterr().err


def test_replay_to_a_server_that_never_answers_stops_waiting_after_the_first_image(session_db):
    """Nothing at all from the server (serve greets every client) when the first answer times out:
    the rest are sent without waiting, not an answer timeout each."""
    got = []
    server = IGTLServer("127.0.0.1", 0, on_message=lambda conn, received: got.append(received.message))
    port = server.start()
    try:
        report = replay.replay(session_db[0], "127.0.0.1", port,
                               options=replay.ReplayOptions(speed=0, answer_timeout_s=3.0))
        assert wait_for(lambda: len(got) == 4)
    finally:
        server.stop()
    Outcome = replay.Outcome
    assert report.silent and not report.lost
    assert [image.outcome for image in report.images] == [Outcome.UNANSWERED] + [Outcome.SENT] * 3


def test_replay_into_serve_reproduces_the_stored_poses(session_db):
    """Replayed into `serve`'s TrackingServer, the images are tracked again to the stored poses, and
    the report has serve's answers: the poses it sent back, the noise image refused."""
    db, files = session_db
    server = TrackingServer(TrackingPipeline(), port=0)
    port = server.start()
    try:
        report = replay.replay(db, "127.0.0.1", port, options=replay.ReplayOptions(speed=0))
    finally:
        server.stop()
    assert server.stats.skipped == 0 and not report.lost
    assert [image.answer.code for image in report.images] == [1, 1, 1, 4]
    assert report.refusals() == {("NOT_FOUND", 4): 1}
    rows = load_session_poses(db)
    for image, row in zip(report.images[:3], rows, strict=False):
        assert image.timestamp == pytest.approx(_t(row), abs=1e-3)
        np.testing.assert_allclose(image.answer.pose, row["matrix"], atol=1e-3)
        np.testing.assert_allclose(image.stored_pose, row["matrix"])
    assert report.images[3].answer.pose is None
