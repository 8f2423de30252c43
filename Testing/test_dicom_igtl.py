"""dicom-serve publishing over OpenIGTLink: clients get poses/corrections/CHICStatus of DICOM
images, a plain robot gets corrections through the gates, and the database records who got what."""

import json
import time

import numpy as np
import pydicom
import pytest
from support import wait_for

from CHICTracking.Logic.bench.dicom_intake import dcmtk_tool, simulated_slices, storescu, write_series
from CHICTracking.Logic.core.image_io import slices_from_dataset
from CHICTracking.Logic.core.registration import Registrar
from CHICTracking.Logic.dicom.server import DicomServer
from CHICTracking.Logic.igtl.messages import TransformMessage
from CHICTracking.Logic.igtl.robot_link import RobotLinkSpec
from CHICTracking.Logic.igtl.transport import IGTLClient
from CHICTracking.Logic.sim.robot_sim import RobotSim
from CHICTracking.Logic.tracking.pipeline import PipelineConfig, TrackingPipeline

pytestmark = pytest.mark.skipif(not dcmtk_tool("storescu"), reason="dcmtk storescu not installed")
N = 3




def _drain(client):
    out = []
    while (item := client.receive(timeout=0)) is not None:
        out.append(item.message)
    return out


@pytest.fixture()
def setup(tmp_path):
    """Series acquired 'now' (a fresh AcquisitionDateTime) and one acquired an hour ago."""
    slices = simulated_slices(2 * N, seed=21)
    fresh = write_series(slices[:N], tmp_path / "fresh")
    old = write_series(slices[N:], tmp_path / "old")
    for path in fresh + old:
        ds = pydicom.dcmread(path)
        when = time.time() - (3600.0 if path in old else 0.0)
        ds.AcquisitionDateTime = time.strftime("%Y%m%d%H%M%S", time.localtime(when)) + f"{when % 1:.6f}"[1:]
        ds.save_as(path)
    robot = RobotSim(np.eye(4), port=0)
    robot.start()
    # "fresh" is minutes at most before it is tracked, however loaded the machine; "old" is an hour
    pipeline = TrackingPipeline(PipelineConfig(max_image_age_s=300.0, crop=False))
    server = DicomServer(tmp_path / "db.sqlite", tmp_path / "store", port=0, pipeline=pipeline,
                         igtl_listen=("127.0.0.1", 0), robot=RobotLinkSpec("plain", "127.0.0.1", robot.port))
    link = server.tracking_server.robot
    server.start()
    client = IGTLClient(queue_size=4096)
    client.connect("127.0.0.1", server.tracking_server.port)
    assert wait_for(lambda: link.connected)
    yield server, client, robot, fresh, old
    client.close()
    server.stop(drain_s=10)
    robot.stop()


def test_dicom_results_reach_clients_and_robot_through_the_gates(setup):
    server, client, robot, fresh, old = setup
    # The robot is asked to move the fiducial 1 mm along x of where the first image shows it.
    target = Registrar("chic").register(slices_from_dataset(pydicom.dcmread(fresh[0]))[0]).fiducial_to_scanner
    target = target @ np.array([[1, 0, 0, 1.0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    # The target travels from the client into the shared pipeline, as with `serve`.
    client.send(TransformMessage(target, device_name="TargetToScanner"))
    assert wait_for(lambda: server.pipeline.target is not None)

    assert storescu("127.0.0.1", server.port, fresh).returncode == 0
    assert server.worker.wait_idle(60)
    assert wait_for(lambda: len(robot.events_of("recv")) >= 1)
    messages = []
    assert wait_for(lambda: messages.extend(_drain(client)) or
                 sum(m.device_name == "CHICStatus" for m in messages) >= N)
    names = [m.device_name for m in messages]
    assert names.count("FiducialToScanner") == N and names.count("Correction") == N
    statuses = [m for m in messages if m.device_name == "CHICStatus"]
    assert [s.code for s in statuses] == [1] * N
    # The series was acquired at once: the first image's correction goes to the robot; the others
    # show the frame before it acted, and another correction from them would move the robot twice.
    assert "robot: Correction sent" in statuses[0].status_string
    assert all(s.error_name == "HELD" and "before the last correction acted" in s.status_string
               for s in statuses[1:])
    rows = server.db.query("SELECT r.matrix, i.acquisition_time FROM results r JOIN images i"
                           " ON i.id = r.image_id ORDER BY i.id")
    poses = [m for m in messages if m.device_name == "FiducialToScanner"]
    for pose, row in zip(poses, rows):
        np.testing.assert_allclose(pose.matrix, json.loads(row["matrix"]), atol=1e-5)
    corrections = server.db.query("SELECT recipient, device_name, delivered FROM corrections ORDER BY id")
    assert [tuple(r) for r in corrections] == \
        [("igtl-clients", "Correction", 1), (f"robot 127.0.0.1:{robot.port} (plain)", "Correction", 1)] + \
        [("igtl-clients", "Correction", 1)] * (N - 1)

    # Images an hour old: tracked and stored, but the image-age gate keeps them from the robot.
    sent_before = len(robot.events_of("recv"))
    assert storescu("127.0.0.1", server.port, old).returncode == 0
    assert server.worker.wait_idle(60)
    later = []
    assert wait_for(lambda: later.extend(_drain(client)) or
                 sum(m.device_name == "CHICStatus" for m in later) >= N)
    assert [m.code for m in later if m.device_name == "CHICStatus"] == [7] * N  # TIME_OUT
    assert len(robot.events_of("recv")) == sent_before
    assert server.db.query("SELECT COUNT(*) FROM corrections WHERE recipient LIKE 'robot%'")[0][0] == 1


def test_dicom_serve_records_each_move_the_robot_carried_out(setup, tmp_path):
    """Requested against reached (tracking.robot_accuracy): the robot moves on the first image's
    correction and says so (CURRENT_STATUS OK); an image acquired after that settled completes the
    move's sample, stored in the session's accuracy table."""
    server, client, robot, fresh, old = setup
    target = Registrar("chic").register(slices_from_dataset(pydicom.dcmread(fresh[0]))[0]).fiducial_to_scanner
    target = target @ np.array([[1, 0, 0, 1.0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    client.send(TransformMessage(target, device_name="TargetToScanner"))
    assert wait_for(lambda: server.pipeline.target is not None)
    link = server.tracking_server.robot
    assert storescu("127.0.0.1", server.port, fresh[:1]).returncode == 0
    assert wait_for(lambda: link.robot_status is not None)   # the robot's CURRENT_STATUS after its move
    done = time.time()
    # acquired once the move settled (the pipeline's settle time after the robot said it was done)
    assert wait_for(lambda: time.time() > done + 2 * server.pipeline.config.settle_s)
    after = write_series([simulated_slices(2 * N, seed=21)[1]], tmp_path / "after")
    ds = pydicom.dcmread(after[0])
    when = time.time()
    ds.AcquisitionDateTime = time.strftime("%Y%m%d%H%M%S", time.localtime(when)) + f"{when % 1:.6f}"[1:]
    ds.save_as(after[0])
    assert storescu("127.0.0.1", server.port, after).returncode == 0
    assert server.worker.wait_idle(60)
    stored = lambda: server.db.query("SELECT session_id, protocol, move, reported_distance_mm FROM accuracy")  # noqa: E731
    assert wait_for(lambda: len(stored()) == 1), stored()
    (row,) = stored()
    assert tuple(row)[:3] == (server.session_id, "plain", "correction") and row["reported_distance_mm"] is not None
