"""The module's scan plane through its scanner connection (issue 13 B), over real TCP.

The module listens for the scanner (built-in connection: the slicer-core wheel has no
OpenIGTLinkIF); a client plays the scanner bridge: it sends IMAGEs and reads what comes back.
Off by default; with ``transverse`` a tracked slice sends TRANSFORM PLANE_0 (the plane across the
frame's axis through its axis point at the follower's depth) and STATUS CHICScanPlane FOLLOWED; a
refused slice sends HELD and no plane. The true pose is known: sigma = 50 gives pose errors of
hundredths of a mm and degree (test_slicer_register), so 0.2 mm and 0.5 deg as in test_slicer_live;
TRANSFORM carries float32.
"""
import numpy as np
import pytest
import slicer
from support.slicer_scene import pump

from CHICTracking.Logic.core.fiducial_model import FiducialModel
from CHICTracking.Logic.igtl.messages import StatusMessage, TransformMessage, image_message_from_slice
from CHICTracking.Logic.igtl.transport import IGTLClient
from CHICTracking.Logic.mrml.logic import CHICTrackingLogic
from CHICTracking.Logic.mrml.volume import world_matrix
from CHICTracking.Logic.sim.sample_data import simulated_slice
from CHICTracking.Logic.tracking.scan_plane import ScanPlaneFollower, transverse_plane

CENTRE_TOL_MM = 0.2
ANGLE_TOL_DEG = 0.5
DEPTH_MM = 2.0
PLANE_DEPTH_MM = ScanPlaneFollower("transverse", FiducialModel.load("chic")).depth_mm   # F-z of the plane


class Scanner:
    """The scanner bridge: a client of the module's scanner connection, keeping what it receives."""

    def __init__(self, port):
        self.client = IGTLClient()
        self.client.connect("127.0.0.1", port)
        self.received = []

    def messages(self, kind, name):
        while (received := self.client.receive(0)) is not None:
            self.received.append(received.message)
        return [m for m in self.received if isinstance(m, kind) and m.device_name == name]

    def send(self, image):
        self.client.send(image_message_from_slice(image, device_name="ScannerImage"))


@pytest.fixture(scope="module")
def live():
    scene = slicer.vtkMRMLScene()
    logic = CHICTrackingLogic(scene)
    scanner = Scanner(logic.connect("scanner", "127.0.0.1", 0, server=True).port)
    assert pump(logic, lambda: "1 client" in logic.connectionState("scanner"))
    first = simulated_slice(seed=51, depth_mm=DEPTH_MM)
    scanner.send(first.image)
    assert pump(logic, lambda: scene.GetFirstNodeByName("ScannerImage") is not None)
    logic.startTracking(scene.GetFirstNodeByName("ScannerImage"), logic.outputTransformNode())
    yield scene, logic, scanner
    logic.cleanup()
    scanner.client.close()
    scene.Clear(1)


def track(logic, scanner, image):
    """Send one image and pump until its CHICStatus is back at the scanner."""
    statuses = len(scanner.messages(StatusMessage, "CHICStatus"))
    scanner.send(image)
    assert pump(logic, lambda: len(scanner.messages(StatusMessage, "CHICStatus")) > statuses)
    return logic.lastResult


def angle_deg(a, b):
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b), -1.0, 1.0))))


def test_off_by_default_sends_no_plane(live):
    _, logic, scanner = live
    assert logic.scanPlaneState.text == "off"
    assert track(logic, scanner, simulated_slice(seed=52, depth_mm=DEPTH_MM).image).ok
    assert scanner.messages(TransformMessage, "PLANE_0") == []
    assert scanner.messages(StatusMessage, "CHICScanPlane") == []


def test_transverse_plane_goes_to_the_scanner_after_a_tracked_slice(live):
    scene, logic, scanner = live
    logic.setScanPlaneMode("transverse", "chic")
    sample = simulated_slice(seed=53, depth_mm=DEPTH_MM)
    assert track(logic, scanner, sample.image).ok, logic.lastResult.reason
    assert pump(logic, lambda: scanner.messages(StatusMessage, "CHICScanPlane"))
    planes = scanner.messages(TransformMessage, "PLANE_0")
    assert len(planes) == 1
    sent = np.asarray(planes[0].matrix, float)
    expected = transverse_plane(sample.fiducial_to_scanner, PLANE_DEPTH_MM)
    assert np.linalg.norm(sent[:3, 3] - expected[:3, 3]) < CENTRE_TOL_MM
    assert angle_deg(sent[:3, 2], expected[:3, 2]) < ANGLE_TOL_DEG
    assert angle_deg(sent[:3, 0], expected[:3, 0]) < ANGLE_TOL_DEG
    # the plane as the pose the module acts on puts it (the still frame's slices fused), and the node
    # the connector pushed
    acting = world_matrix(scene.GetFirstNodeByName("FiducialToScannerFused"))
    np.testing.assert_allclose(sent, transverse_plane(acting, PLANE_DEPTH_MM), atol=1e-4)
    np.testing.assert_allclose(sent, world_matrix(scene.GetFirstNodeByName("PLANE_0")), atol=1e-4)
    assert abs(planes[0].timestamp - logic.lastResult.time_s) < 1e-6
    status = scanner.messages(StatusMessage, "CHICScanPlane")[-1]
    assert (status.code, status.error_name) == (1, "FOLLOWED")
    assert logic.scanPlaneState.state == "FOLLOWED" and logic.scanPlaneState.text.startswith("FOLLOWED: ")


def test_refused_slice_holds_the_plane(live):
    scene, logic, scanner = live
    before = len(scanner.messages(TransformMessage, "PLANE_0"))
    held_plane = world_matrix(scene.GetFirstNodeByName("PLANE_0"))
    image = simulated_slice(seed=54).image
    assert not track(logic, scanner, type(image)(np.full_like(image.pixels, 40.0), image.ijk_to_ras)).ok
    assert pump(logic, lambda: scanner.messages(StatusMessage, "CHICScanPlane")[-1].error_name == "HELD")
    status = scanner.messages(StatusMessage, "CHICScanPlane")[-1]
    assert status.code == 13 and status.status_string.startswith("scan plane held: ")
    assert len(scanner.messages(TransformMessage, "PLANE_0")) == before
    assert np.array_equal(world_matrix(scene.GetFirstNodeByName("PLANE_0")), held_plane)
    state = logic.scanPlaneState
    assert state.state == "HELD" and state.reason == status.status_string
    np.testing.assert_allclose(state.plane, held_plane, atol=1e-6)
