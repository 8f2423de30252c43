"""The module's connections without OpenIGTLinkIF (the slicer-core wheel has none): the project's
own OpenIGTLink layer bridged to MRML nodes, over real TCP (``igtl.transport``).

The module listens for the scanner (as `chic-track scanner-sim` expects) and is a client of the
robot (the robot is the server). Scanner client -> IMAGE -> a volume node (geometry and pixels as
sent) -> live tracking -> FiducialToScanner (stamped with the image time) and CHICStatus to the
robot server; the robot's TargetToScanner -> a transform node -> Correction sent back.
TRANSFORM and IMAGE carry float32, hence the 1e-4 tolerances.
"""
import time

import numpy as np
import pytest
import slicer
from support import WAIT_S
from support.slicer_scene import pump

from CHICTracking.Logic.igtl.messages import StatusMessage, TransformMessage, image_message_from_slice
from CHICTracking.Logic.igtl.transport import IGTLClient, IGTLServer
from CHICTracking.Logic.mrml.connections import openigtlinkif_available
from CHICTracking.Logic.mrml.logic import CHICTrackingLogic
from CHICTracking.Logic.mrml.volume import slice_from_volume_node, world_matrix
from CHICTracking.Logic.sim.sample_data import simulated_slice
from CHICTracking.Logic.tracking.pipeline import PipelineConfig


class Robot:
    """A server playing the robot controller; records what it receives."""

    def __init__(self):
        self.received = []
        self.server = IGTLServer("127.0.0.1", 0, on_message=lambda conn, r: self.received.append(r.message))
        self.port = self.server.start()

    def messages(self, kind, name):
        return [m for m in list(self.received) if isinstance(m, kind) and m.device_name == name]


@pytest.fixture(scope="module")
def setup():
    assert not openigtlinkif_available()
    scene = slicer.vtkMRMLScene()
    robot = Robot()
    # the image-age gate allows the seconds a loaded machine takes between one test's slice and the
    # next test's target (the gate has its own tests)
    logic = CHICTrackingLogic(scene, PipelineConfig(max_image_age_s=WAIT_S))
    listening = logic.connect("scanner", "127.0.0.1", 0, server=True)
    scanner = IGTLClient()
    scanner.connect("127.0.0.1", listening.port)
    logic.connect("robot", "127.0.0.1", robot.port)
    assert pump(logic, lambda: "1 client" in logic.connectionState("scanner") and robot.server.client_count() == 1)
    yield scene, logic, scanner, robot
    logic.cleanup()
    scanner.close()
    robot.server.stop()
    scene.Clear(1)


def test_states(setup):
    _, logic, _, _ = setup
    assert logic.connectionState("scanner").startswith("listening on port")
    assert logic.connectionState("robot") == "connected"


def scanner_volume(scene, logic, scanner, image):
    """The volume node the scanner's IMAGE `ScannerImage` becomes (sent now)."""
    scanner.send(image_message_from_slice(image, device_name="ScannerImage"))
    assert pump(logic, lambda: scene.GetFirstNodeByName("ScannerImage") is not None)
    return scene.GetFirstNodeByName("ScannerImage")


def test_incoming_image_becomes_a_volume_with_its_geometry(setup):
    scene, logic, scanner, _ = setup
    image = simulated_slice(seed=31).image
    received = slice_from_volume_node(scanner_volume(scene, logic, scanner, image))
    np.testing.assert_allclose(received.ijk_to_ras, image.ijk_to_ras, atol=1e-4)
    np.testing.assert_allclose(received.pixels, image.pixels.astype(np.float32), rtol=0, atol=1e-3)


def test_live_images_are_tracked_and_the_pose_goes_to_the_robot(setup):
    scene, logic, scanner, robot = setup
    sample = simulated_slice(seed=32, depth_mm=2.0)
    image, truth = sample.image, sample.fiducial_to_scanner
    volume = scene.GetFirstNodeByName("ScannerImage") or scanner_volume(scene, logic, scanner, image)
    output = logic.outputTransformNode()
    logic.startTracking(volume, output)
    acquired = time.time() - 0.25
    scanner.send(image_message_from_slice(image, device_name="ScannerImage", timestamp=acquired))
    assert pump(logic, lambda: robot.messages(TransformMessage, "FiducialToScanner"))
    assert logic.lastResult.ok, logic.lastResult.reason
    sent = robot.messages(TransformMessage, "FiducialToScanner")[-1]
    np.testing.assert_allclose(np.asarray(sent.matrix, float), world_matrix(output), atol=1e-4)
    # The pose carries the image's acquisition time (OpenIGTLink 32.32 fixed point), not the send time.
    assert abs(logic.lastResult.time_s - acquired) < 1e-6
    assert abs(sent.timestamp - acquired) < 1e-6
    assert np.linalg.norm(world_matrix(output)[:3, 3] - truth[:3, 3]) < 0.2
    assert pump(logic, lambda: robot.messages(StatusMessage, "CHICStatus"))
    status = robot.messages(StatusMessage, "CHICStatus")[-1]
    assert status.code == 1 and "spots" in status.status_string


def test_target_from_the_robot_gives_a_correction_back(setup):
    scene, logic, _, robot = setup
    assert robot.messages(TransformMessage, "Correction") == []
    track = logic.outputTransformNode()
    delta = np.eye(4)
    delta[:3, 3] = [1.5, -2.0, 0.5]
    target = world_matrix(track) @ delta
    robot.server.broadcast(TransformMessage(target, device_name="TargetToScanner"))
    assert pump(logic, lambda: scene.GetFirstNodeByName("TargetToScanner") is not None)
    logic.setCorrectionNodes(track, scene.GetFirstNodeByName("TargetToScanner"),
                             logic.outputTransformNode("Correction"))
    assert logic.correctionStatus.ok, logic.correctionStatus.reason
    assert pump(logic, lambda: robot.messages(TransformMessage, "Correction"))
    np.testing.assert_allclose(np.asarray(robot.messages(TransformMessage, "Correction")[-1].matrix, float),
                               delta, atol=1e-4)


def test_refused_slice_sends_a_refusal_status_and_no_pose(setup):
    scene, logic, scanner, robot = setup
    image = simulated_slice(seed=33).image
    poses_before = len(robot.messages(TransformMessage, "FiducialToScanner"))
    blank = type(image)(np.full_like(image.pixels, 40.0), image.ijk_to_ras)
    scanner.send(image_message_from_slice(blank, device_name="ScannerImage"))
    assert pump(logic, lambda: any(m.code != 1 for m in robot.messages(StatusMessage, "CHICStatus")))
    assert not logic.lastResult.ok
    assert len(robot.messages(TransformMessage, "FiducialToScanner")) == poses_before


def test_disconnect(setup):
    _, logic, _, robot = setup
    logic.disconnect("robot")
    assert logic.connectionState("robot") == "disconnected"
    assert pump(logic, lambda: robot.server.client_count() == 0)
