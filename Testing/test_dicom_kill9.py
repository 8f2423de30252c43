"""kill -9 of `chic-track dicom-serve` in the middle of a 200-image intake loses nothing acknowledged.

The images are small noise-only MR slices (real DICOM intake; tracking refuses them quickly).
storescu's own log says which C-STOREs were acknowledged; after the kill the database must pass
`PRAGMA integrity_check` and hold every acknowledged image with its file; after a restart every
one of them has a result, and a resend of the whole series completes it without duplicates.
"""

import itertools
import os
import signal
import sqlite3
import subprocess
import time

import numpy as np
import pydicom
import pytest
from support import chic_listening, stop

from CHICTracking.Logic.bench.dicom_intake import dcmtk_tool, simulated_slices, storescu, write_series

STORESCU = dcmtk_tool("storescu")
pytestmark = pytest.mark.skipif(not STORESCU, reason="dcmtk storescu not installed")
N_IMAGES = 200
KILL_AFTER = 60
_runs = itertools.count()


def _start_server(db, store):
    log = db.with_name(f"{db.stem}-{next(_runs)}.log")
    with open(log, "w") as err:
        proc, ports = chic_listening("dicom-serve", "--listen", "127.0.0.1:0", "--db", str(db), "--store", str(store),
                                     "--no-crop", "--log-level", "WARNING", log=log, stdout=subprocess.PIPE,
                                     stderr=err, text=True)
    return proc, ports["dicom"]


def _wait_tracked(db, count, timeout):
    deadline = time.time() + timeout
    while time.time() < deadline:
        conn = sqlite3.connect(db)
        try:
            done = conn.execute("SELECT COUNT(*) FROM results").fetchone()[0]
        finally:
            conn.close()
        if done >= count:
            return done
        time.sleep(0.2)
    return done


def test_kill9_during_intake_loses_nothing_acknowledged(tmp_path):
    files = write_series(simulated_slices(N_IMAGES, shape=(64, 64), fiducial=None), tmp_path / "in")
    uid_of = {str(p): str(pydicom.dcmread(p, stop_before_pixels=True).SOPInstanceUID) for p in files}
    db, store = tmp_path / "db.sqlite", tmp_path / "store"
    server, port = _start_server(db, store)
    sender = subprocess.Popen([STORESCU, "-v", "-aec", "CHICTRACK", "127.0.0.1", str(port),
                               *map(str, files)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True, env={**os.environ, "TCP_NODELAY": "1"})
    acknowledged, current = [], None
    try:
        for line in sender.stdout:
            if "Sending file:" in line:
                current = line.split("Sending file:", 1)[1].strip()
            elif "Received Store Response (Success)" in line:
                acknowledged.append(current)
                if len(acknowledged) == KILL_AFTER:
                    os.kill(server.pid, signal.SIGKILL)
        sender.wait(30)
    finally:
        server.kill()
        server.wait(10)
    assert KILL_AFTER <= len(acknowledged) < N_IMAGES, "the kill must land in the middle of the intake"
    assert sender.returncode != 0

    conn = sqlite3.connect(db)
    try:
        assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        stored = dict(conn.execute("SELECT sop_instance_uid, file_path FROM images").fetchall())
    finally:
        conn.close()
    for path in acknowledged:
        uid = uid_of[path]
        assert uid in stored, f"acknowledged {path} lost"
        np.testing.assert_array_equal(pydicom.dcmread(stored[uid]).pixel_array,
                                      pydicom.dcmread(path).pixel_array)

    server, port = _start_server(db, store)
    try:
        assert _wait_tracked(db, len(stored), 60) >= len(stored)
        resend = storescu("127.0.0.1", port, files)  # the scanner retrying the whole series
        assert resend.returncode == 0, resend.stderr
        assert _wait_tracked(db, N_IMAGES, 60) == N_IMAGES
    finally:
        stop(server)
    assert server.returncode == 0
    conn = sqlite3.connect(db)
    try:
        assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        uids = [r[0] for r in conn.execute("SELECT sop_instance_uid FROM images")]
        assert sorted(uids) == sorted(uid_of.values())
        untracked = conn.execute("SELECT COUNT(*) FROM images i LEFT JOIN results r ON r.image_id = i.id"
                                 " WHERE r.id IS NULL").fetchone()[0]
        assert untracked == 0
        assert conn.execute("SELECT COUNT(*) FROM sessions WHERE ended IS NOT NULL").fetchone()[0] == 1
    finally:
        conn.close()
