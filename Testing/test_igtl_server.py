"""The tracking pipeline's gates and `chic-track serve` end to end on loopback (real registration
of simulated slices)."""
import time

import numpy as np
import pytest
from support import WAIT_S, wait_for

from CHICTracking.Logic.core.simulate import SimulationOptions, simulate_slice, standard_geometry
from CHICTracking.Logic.core.transforms import exp_so3, pose_difference
from CHICTracking.Logic.igtl.messages import ImageMessage, RawMessage, TransformMessage, image_message_from_slice
from CHICTracking.Logic.igtl.tracking_server import TrackingServer
from CHICTracking.Logic.igtl.transport import IGTLClient
from CHICTracking.Logic.sim.demo import demo_poses
from CHICTracking.Logic.tracking.pipeline import PipelineConfig, TrackingPipeline

GEOMETRY = standard_geometry()
_POSES = demo_poses(GEOMETRY)
TARGET, START = _POSES.target, _POSES.start


def slice_at(pose, seed=0):
    return simulate_slice("chic", pose, GEOMETRY, SimulationOptions(), np.random.default_rng(seed))


def moved(pose, mm=0.0, deg=0.0):
    d = np.eye(4)
    d[:3, :3] = exp_so3(np.radians([0.0, deg, 0.0]))
    d[:3, 3] = [mm, 0.0, 0.0]
    return pose @ d


@pytest.fixture(scope="module")
def start_slice():
    return slice_at(START)


# -- pipeline gates ---------------------------------------------------------------------------

def test_pose_without_target(start_slice):
    out = TrackingPipeline().process(start_slice)
    assert out.status_code == 1 and out.correction is None and not out.robot_ok
    assert out.verdict("target").ok is False
    difference = pose_difference(out.pose, START)
    err_mm, err_deg = difference.distance_mm, difference.angle_deg
    assert err_mm < 0.3 and err_deg < 0.5
    np.testing.assert_allclose(out.pose[:3, :3].T @ out.pose[:3, :3], np.eye(3), atol=1e-9)


def test_correction_passes_gates(start_slice):
    pipeline = TrackingPipeline()
    pipeline.set_target(TARGET)
    out = pipeline.process(start_slice)
    assert out.status_code == 1 and out.robot_ok
    expected = np.linalg.inv(START) @ TARGET
    np.testing.assert_allclose(out.correction.matrix[:3, 3], expected[:3, 3], atol=0.3)
    assert [v.name for v in out.verdicts] == ["registration", "quality", "target", "step", "image_age", "deadband"]


def test_step_limit_refuses_robot(start_slice):
    pipeline = TrackingPipeline(PipelineConfig(max_translation_mm=1.0))
    pipeline.set_target(TARGET)   # 3 mm away
    out = pipeline.process(start_slice)
    assert out.status_code == 8 and out.status_name == "STEP_LIMIT"
    assert out.pose is not None and out.correction is not None and not out.robot_ok
    assert not out.verdict("step").ok


def test_old_image_refuses_robot(start_slice):
    pipeline = TrackingPipeline(PipelineConfig(max_image_age_s=0.5))
    pipeline.set_target(TARGET)
    out = pipeline.process(start_slice, acquired_time=time.time() - 2.0)
    assert out.status_code == 7 and not out.robot_ok and "old" in out.verdict("image_age").reason
    out = pipeline.process(start_slice, acquired_time=time.time() + 2.0)
    assert out.status_code == 7 and "future" in out.verdict("image_age").reason


def test_quality_gate_refuses_pose(start_slice):
    out = TrackingPipeline(PipelineConfig(max_rms_residual_mm=1e-6)).process(start_slice)
    assert out.status_code == 5 and out.pose is None and out.correction is None


def test_no_fiducial_and_registrar_error():
    blank = simulate_slice("chic", moved(START, mm=200.0), GEOMETRY, SimulationOptions(), np.random.default_rng(0))
    out = TrackingPipeline().process(blank)
    assert out.status_code == 4 and out.pose is None and out.status_text.startswith("not tracked")

    class Broken:
        def register(self, image, previous=None, target=None):
            raise RuntimeError("detector exploded")

    out = TrackingPipeline(registrar=Broken()).process(blank)
    assert out.status_code == 2 and "detector exploded" in out.status_text


def test_min_spots_capped_at_the_model():
    assert TrackingPipeline(PipelineConfig(fiducial="zframe")).pose_gates.min_spots == 7
    assert TrackingPipeline(PipelineConfig(min_spots=6)).pose_gates.min_spots == 6


def test_bad_target_refused():
    with pytest.raises(ValueError):
        TrackingPipeline().set_target(np.full((4, 4), np.nan))


# -- the server ------------------------------------------------------------------------------

@pytest.fixture
def served():
    server = TrackingServer(TrackingPipeline(), port=0)
    server.start()
    client = IGTLClient(queue_size=1024)
    client.connect("127.0.0.1", server.port)
    yield server, client
    client.close()
    server.stop()


def collect(client, until, timeout=WAIT_S):
    got, end = [], time.monotonic() + timeout
    while time.monotonic() < end and not until(got):
        r = client.receive(timeout=0.1)
        if r is not None:
            got.append(r.message)
    return got


def named(messages, name):
    return [m for m in messages if m.device_name == name]


def test_image_in_pose_and_status_out(served, start_slice):
    server, client = served
    stamp = time.time()
    client.send(image_message_from_slice(start_slice, device_name="Anything", timestamp=stamp))
    got = collect(client, lambda g: named(g, "CHICStatus"))
    (pose,) = named(got, "FiducialToScanner")
    (status,) = named(got, "CHICStatus")
    assert status.code == 1 and "spots 9" in status.status_string
    assert pose.timestamp == pytest.approx(stamp, abs=1e-6)
    assert pose_difference(pose.matrix, START).distance_mm < 0.3
    assert not named(got, "Correction")


def test_target_then_correction_to_every_client(served, start_slice):
    server, client = served
    other = IGTLClient()
    other.connect("127.0.0.1", server.port)
    assert other.wait_connected(WAIT_S)
    other.send(TransformMessage(TARGET, device_name="TargetToScanner"))
    assert wait_for(lambda: server.pipeline.target is not None)   # the target before the image
    client.send(image_message_from_slice(start_slice, device_name="Slice"))
    for c in (client, other):
        got = collect(c, lambda g: named(g, "CHICStatus"))
        (corr,) = named(got, "Correction")
        np.testing.assert_allclose(corr.matrix[:3, 3], (np.linalg.inv(START) @ TARGET)[:3, 3], atol=0.3)
    other.close()


def test_unusable_image_answered_and_server_keeps_serving(served, start_slice):
    server, client = served
    client.send(ImageMessage(np.zeros((3, 8, 8), np.float32), np.eye(4), device_name="Volume"))
    got = collect(client, lambda g: named(g, "CHICStatus"))
    assert named(got, "CHICStatus")[0].code == 10 and "slices" in named(got, "CHICStatus")[0].status_string
    client.send(image_message_from_slice(start_slice, device_name="Slice"))
    got = collect(client, lambda g: named(g, "FiducialToScanner"))
    assert named(got, "FiducialToScanner")
    assert server.stats.bad_images == 1


def test_nan_image_refused_with_reason(served, start_slice):
    server, client = served
    pixels = np.full((160, 160), np.nan, np.float32)
    client.send(ImageMessage(pixels, GEOMETRY, device_name="Broken"))
    got = collect(client, lambda g: named(g, "CHICStatus"))
    status = named(got, "CHICStatus")[0]
    assert status.code == 4 and "NaN" in status.status_string
    client.send(image_message_from_slice(start_slice, device_name="Slice"))
    assert named(collect(client, lambda g: named(g, "FiducialToScanner")), "FiducialToScanner")


def test_pyigtl_two_d_image_gets_a_helpful_refusal(served):
    import pyigtl

    server, client = served
    theirs = pyigtl.ImageMessage(np.zeros((8, 6), np.float32), device_name="Pyigtl")
    client.send(RawMessage("IMAGE", theirs._pack_content(), device_name="Pyigtl"))
    got = collect(client, lambda g: named(g, "CHICStatus"))
    status = named(got, "CHICStatus")[0]
    assert status.code == 10 and "pyigtl 0.3.4" in status.status_string


def test_latest_wins_and_every_image_answered(served, start_slice):
    server, client = served
    n = 12
    for _ in range(n):
        client.send(image_message_from_slice(start_slice, device_name="Slice"))
    got = collect(client, lambda g: len(named(g, "CHICStatus")) == n)
    statuses = named(got, "CHICStatus")
    assert len(statuses) == n
    skipped = [s for s in statuses if s.code == 6]
    assert len(skipped) == server.stats.skipped > 0
    assert len(named(got, "FiducialToScanner")) == n - len(skipped) == server.stats.tracked
