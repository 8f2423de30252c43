"""What `chic-track history` reads back (issue 26): every database the project writes -- `serve
--db`'s as well as `dicom-serve`'s -- and in each record what `register --json` says of the slice:
its standard errors, the symmetry hint, why a previous pose did not count, the series' number and
description. Two slices of unrelated poses in one stream: the second is re-acquired."""
import csv
import io
import json
import sqlite3
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from support import chic_listening, chic_track, intake_and_track, stop
from support.peers import Peer

from CHICTracking.Logic.bench.dicom_intake import simulated_slices
from CHICTracking.Logic.core.image_io import write_dicom_series
from CHICTracking.Logic.core.thesis_parameters import STANDARD_ERROR_KEYS
from CHICTracking.Logic.core.transforms import pose_difference
from CHICTracking.Logic.dicom.history_queries import HISTORY_FIELDS
from CHICTracking.Logic.igtl.messages import image_message_from_slice
from CHICTracking.Logic.sim.streams import unrelated_slices


@pytest.fixture(scope="module")
def stream():
    """Two slices of unrelated poses (the frame re-placed between them), then one of noise only."""
    return unrelated_slices(2, seed=4), simulated_slices(1, fiducial=None)[0]


def history(db, *flags) -> list[dict]:
    out = subprocess.run(chic_track("history", "--db", str(db), *flags), capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return out.stdout


def check_records(rows, slices):
    """The two tracked slices: poses near the truth, the standard errors of `register --json`, the
    hint, and the second re-acquired (its previous pose not continuous); the noise image refused."""
    assert [r["ok"] for r in rows] == [True, True, False]
    for row, truth in zip(rows, slices, strict=False):
        error = pose_difference(truth.fiducial_to_scanner, np.asarray(row["matrix"]))
        assert error.distance_mm < 1.0 and error.angle_deg < 2.0, error
        assert list(row["standard_errors"]) == list(STANDARD_ERROR_KEYS)
        assert 0 < row["standard_errors"]["depth_mm"] < 0.3 and 0 < row["standard_errors"]["axis_deg"] < 0.6
        assert row["hint"] == "image normal"
    assert rows[0]["reacquired"] is None
    assert rows[1]["reacquired"].startswith("previous pose not continuous"), rows[1]["reacquired"]
    assert rows[2]["error"] and rows[2]["standard_errors"] is None and rows[2]["hint"] is None


def test_history_reads_what_serve_db_recorded(tmp_path, stream):
    """`serve --db` as a user runs it: each IMAGE tracked is a record of `history` (JSON and CSV),
    with its device name and sender instead of a DICOM identity."""
    slices, noise = stream
    db = tmp_path / "serve.sqlite"
    serve, ports = chic_listening("serve", "--listen", "127.0.0.1:0", "--db", str(db),
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    scanner = Peer(ports["igtl"])
    try:
        for count, image in enumerate([s.image for s in slices] + [noise], 1):
            # one at a time, each answered before the next: latest-wins skips none
            scanner.send(image_message_from_slice(image, device_name="ScannerSlice", timestamp=time.time()))
            scanner.wait("CHICStatus", count=count)
        statuses = [m.error_name for m in scanner.named("CHICStatus")]
        out, err = stop(serve)
    finally:
        scanner.close()
        if serve.poll() is None:
            serve.kill()
            serve.communicate()
    assert serve.returncode == 0, err
    assert "images 3, tracked 3, skipped 0" in out

    rows = [json.loads(line) for line in history(db, "--json").splitlines()]
    assert len(rows) == 3 and all(list(r) == list(HISTORY_FIELDS) for r in rows)
    check_records(rows, slices)
    for row, status in zip(rows, statuses, strict=True):
        assert row["device_name"] == "ScannerSlice" and row["sender"] == scanner.address
        assert row["sop_instance_uid"] is None and row["source"] is None and row["series_number"] is None
        assert row["status"] and (row["status_code"] == 1) == (status == "OK") and row["committed"]
    assert rows[0]["published"] is True and rows[2]["status_code"] == 4   # NOT_FOUND

    records = list(csv.DictReader(io.StringIO(history(db, "--csv"))))
    assert [r["device_name"] for r in records] == ["ScannerSlice"] * 3
    assert float(records[0]["standard_error_axis_deg"]) == rows[0]["standard_errors"]["axis_deg"]
    assert records[1]["reacquired"] == rows[1]["reacquired"] and records[2]["standard_error_depth_mm"] == ""


def test_dicom_serve_records_keep_the_series_and_what_decided(tmp_path, stream):
    """The same stream as one DICOM series through dicom-serve's intake and worker: the columns
    are in the database, filled, and `history` carries them."""
    slices, noise = stream
    files = write_dicom_series([s.image for s in slices] + [noise], tmp_path / "in", description="history check")
    db, _ = intake_and_track(tmp_path / "d.sqlite", tmp_path / "store", [Path(f) for f in files])
    db.close()
    conn = sqlite3.connect(tmp_path / "d.sqlite")
    try:
        stored = conn.execute("SELECT i.series_number, i.series_description, r.hint, r.reacquired, r.standard_errors"
                              " FROM images i JOIN results r ON r.image_id = i.id ORDER BY i.id").fetchall()
    finally:
        conn.close()
    assert [(number, description) for number, description, *_ in stored] == [(1, "history check")] * 3
    assert [hint for _, _, hint, _, _ in stored] == ["image normal", "image normal", None]
    assert stored[0][3] is None and stored[1][3].startswith("previous pose not continuous")
    assert set(json.loads(stored[0][4])) == set(STANDARD_ERROR_KEYS) and stored[2][4] is None

    rows = [json.loads(line) for line in history(tmp_path / "d.sqlite").splitlines()]
    check_records(rows, slices)
    assert [(r["series_number"], r["series_description"]) for r in rows] == [(1, "history check")] * 3
    assert all(r["device_name"] is None and r["sender"] == "test" for r in rows)
