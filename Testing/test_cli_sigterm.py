"""SIGTERM (what systemd and container runtimes send) and SIGINT stop `chic-track serve` and
`chic-track dicom-serve` the same orderly way: statistics line, exit 0, database closed; and the
stop they trigger sends the robot nothing new."""
import signal
import sqlite3
import subprocess
import threading
import time

import numpy as np
import pytest
from support import WAIT_S, chic_listening, stop, wait_for

from CHICTracking.Logic.bench.dicom_intake import dcmtk_tool, simulated_slices, storescu, write_series
from CHICTracking.Logic.core.registration import Registrar
from CHICTracking.Logic.core.simulate import SimulationOptions, simulate_slice, standard_geometry
from CHICTracking.Logic.igtl.messages import TransformMessage, image_message_from_slice
from CHICTracking.Logic.igtl.robot_link import RobotLinkSpec
from CHICTracking.Logic.igtl.tracking_server import TrackingServer
from CHICTracking.Logic.igtl.transport import IGTLClient
from CHICTracking.Logic.sim.demo import demo_poses
from CHICTracking.Logic.sim.robot_sim import RobotSim
from CHICTracking.Logic.tracking.pipeline import TrackingPipeline

GEOMETRY = standard_geometry()
_POSES = demo_poses(GEOMETRY)
TARGET, START = _POSES.target, _POSES.start
STOP_SIGNALS = [signal.SIGTERM, signal.SIGINT]


def chic(*args):
    """A command that listens, started: (process, its ports from --port-file)."""
    return chic_listening(*args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def stopped(proc, sig):
    """Send ``sig``; the exit code, stdout and stderr after it."""
    out, err = stop(proc, sig)
    return proc.returncode, out, err


@pytest.mark.parametrize("sig", STOP_SIGNALS, ids=lambda s: s.name)
def test_serve_stops_in_order(sig):
    proc, ports = chic("serve", "--listen", "127.0.0.1:0", "--log-level", "info")
    client = IGTLClient(queue_size=64)
    try:
        client.connect("127.0.0.1", ports["igtl"])
        image = simulate_slice("chic", START, GEOMETRY, SimulationOptions(), np.random.default_rng(0))
        client.send(image_message_from_slice(image, device_name="Slice"))
        end = time.monotonic() + 30.0
        while time.monotonic() < end:
            received = client.receive(timeout=0.2)
            if received is not None and received.message.device_name == "CHICStatus":
                break
        else:
            pytest.fail("no CHICStatus from serve")
        code, out, err = stopped(proc, sig)
        assert code == 0, err
        # the banner users read says where it listened (the port file for scripts, the same port)
        assert out.splitlines()[0] == f"serving on 127.0.0.1:{ports['igtl']}", out
        assert "images 1, tracked 1, skipped 0, refused 0, poses sent 1" in out
        assert f"{sig.name}: stopping" in err
        assert wait_for(lambda: client.state != "connected")   # closed by the server's stop
    finally:
        client.close()
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


@pytest.mark.skipif(not dcmtk_tool("storescu"), reason="dcmtk storescu not installed")
@pytest.mark.parametrize("sig", STOP_SIGNALS, ids=lambda s: s.name)
def test_dicom_serve_stops_in_order_and_closes_its_database(tmp_path, sig):
    files = write_series(simulated_slices(2, seed=1), tmp_path / "in")
    db = tmp_path / "db.sqlite"
    proc, ports = chic("dicom-serve", "--listen", "127.0.0.1:0", "--db", str(db), "--store", str(tmp_path / "store"),
                       "--no-crop", "--log-level", "info")
    try:
        sent = storescu("127.0.0.1", ports["dicom"], files)
        assert sent.returncode == 0, sent.stderr

        def results():
            conn = sqlite3.connect(db)
            try:
                return conn.execute("SELECT COUNT(*) FROM results").fetchone()[0]
            finally:
                conn.close()

        assert wait_for(lambda: results() == 2, timeout=60)
        code, out, err = stopped(proc, sig)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert code == 0, err
    assert out.splitlines()[0] == (f"dicom-serve listening on 127.0.0.1:{ports['dicom']} aet CHICTRACK session 1 "
                                   f"store {tmp_path / 'store'}"), out
    assert "session 1: images 2, tracked 2, refused 0, poses published 2, untracked 0" in out
    assert f"{sig.name}: stopping" in err
    # closed: the last connection checkpointed the WAL into the file and removed it
    assert not db.with_name(db.name + "-wal").exists()
    conn = sqlite3.connect(db)
    try:
        assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        assert conn.execute("SELECT ended FROM sessions WHERE id = 1").fetchone()[0] is not None
    finally:
        conn.close()


class HeldRegistrar:
    """A real registrar whose `register` waits, once started, until the test lets it go."""

    def __init__(self):
        self._registrar = Registrar("chic")
        self.started, self.release = threading.Event(), threading.Event()

    def __getattr__(self, name):
        return getattr(self._registrar, name)

    def register(self, *args, **kwargs):
        self.started.set()
        assert self.release.wait(2 * WAIT_S)
        return self._registrar.register(*args, **kwargs)


def test_stop_sends_the_robot_nothing_new_while_the_slice_in_hand_finishes():
    robot = RobotSim(START, port=0)
    robot.start()
    registrar = HeldRegistrar()
    server = TrackingServer(TrackingPipeline(registrar=registrar), port=0, robot=RobotLinkSpec("plain", "127.0.0.1",
                                                                                             robot.port))
    link = server.robot
    server.start()
    client = IGTLClient(queue_size=64)
    try:
        client.connect("127.0.0.1", server.port)
        client.send(TransformMessage(TARGET, device_name="TargetToScanner"))
        assert wait_for(lambda: server.pipeline.target is not None)
        image = simulate_slice("chic", START, GEOMETRY, SimulationOptions(), np.random.default_rng(0))
        client.send(image_message_from_slice(image, device_name="Slice"))
        assert registrar.started.wait(WAIT_S)
        stopping = threading.Thread(target=server.stop)
        stopping.start()
        # the robot link goes first, while the tracker still holds its slice
        assert wait_for(lambda: link.client.state == "closed")
        registrar.release.set()
        stopping.join(WAIT_S)
        assert not stopping.is_alive()
        statuses = []

        def status_arrived():   # flushed by the server; the client's reader may still be at it
            while (received := client.receive(timeout=0)) is not None:
                if received.message.device_name == "CHICStatus":
                    statuses.append(received.message)
            return bool(statuses)
        assert wait_for(status_arrived)
        # the slice in hand was published to the clients (the queue was flushed), not to the robot
        assert statuses and "robot refused: robot link stopping" in statuses[-1].status_string
        assert robot.moves == 0 and not robot.events_of("recv")
    finally:
        registrar.release.set()
        client.close()
        server.stop()
        robot.stop()
