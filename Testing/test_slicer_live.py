"""Live tracking on a real vtkMRMLScene: every image-data change of the volume is registered.

The volume node is updated the way OpenIGTLinkIF updates it for each IMAGE message (new image
data -> ImageDataModifiedEvent). The pose moves between frames (along the axis and about it), so
a stale pose would be caught. Tolerances as in test_slicer_register (sigma = 50 -> hundredths).
"""
import threading

import numpy as np
import pytest
import slicer
from support import WAIT_S

from CHICTracking.Logic.core.fiducial_model import FiducialModel
from CHICTracking.Logic.core.simulate import SimulationOptions, simulate_slice, standard_geometry
from CHICTracking.Logic.core.thesis_parameters import pose_from_thesis_parameters
from CHICTracking.Logic.mrml.logic import CHICTrackingLogic
from CHICTracking.Logic.mrml.volume import update_volume_from_slice, world_matrix
from CHICTracking.Logic.tracking.latest_wins import LatestWinsWorker

FRAMES = 20
TRANSLATION_TOL_MM = 0.2
ROTATION_TOL_DEG = 0.5


def rotation_angle_deg(a, b):
    r = a[:3, :3].T @ b[:3, :3]
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))))


@pytest.fixture(scope="module")
def frames():
    """20 (slice, true pose): depth -8..+8 mm, elevation 8..18 deg, twist 0..38 deg."""
    geometry = standard_geometry((160, 160), 0.5, 2.0)
    model = FiducialModel.load("chic")
    rng = np.random.default_rng(42)
    out = []
    for n in range(FRAMES):
        f = n / (FRAMES - 1)
        pose = pose_from_thesis_parameters(-8 + 16 * f, 8 + 10 * f, 30.0, 2 * n, (39.75, 39.75), geometry)
        out.append((simulate_slice(model, pose, geometry, SimulationOptions(sigma=50), rng), pose))
    return out


@pytest.fixture
def scene():
    s = slicer.vtkMRMLScene()
    yield s
    s.Clear(1)


def test_twenty_updates_each_tracked_on_a_moving_pose(scene, frames):
    logic = CHICTrackingLogic(scene)
    volume = scene.AddNewNodeByClass("vtkMRMLScalarVolumeNode", "LiveImage")
    output = logic.outputTransformNode()
    logic.startTracking(volume, output)
    errors = []
    for n, (image, truth) in enumerate(frames, start=1):
        update_volume_from_slice(volume, image)
        assert logic.waitForTracking(30)
        result = logic.lastResult
        assert result.ok and result.frame == n, (n, result.reason)
        pose = world_matrix(output)
        errors.append((np.linalg.norm(pose[:3, 3] - truth[:3, 3]), rotation_angle_deg(pose, truth)))
    stats = logic.trackingStatistics()
    assert stats == {"frames": FRAMES, "submitted": FRAMES, "processed": FRAMES, "skipped": 0}
    errors = np.array(errors)
    assert errors[:, 0].max() < TRANSLATION_TOL_MM and errors[:, 1].max() < ROTATION_TOL_DEG, errors
    assert logic.session.rowCount == FRAMES
    logic.stopTracking()
    update_volume_from_slice(volume, frames[0][0])
    assert logic.lastResult.frame == FRAMES and logic.session.rowCount == FRAMES
    logic.cleanup()


def test_images_faster_than_registration_latest_wins(scene, frames):
    logic = CHICTrackingLogic(scene)
    volume = scene.AddNewNodeByClass("vtkMRMLScalarVolumeNode", "LiveImage")
    output = logic.outputTransformNode()
    # Hold the worker on its first frame so that the other 19 arrive while it is busy: once it
    # has started it (the worker takes a frame when it gets to it, which may be after the next one
    # arrived on a loaded machine).
    started, release = threading.Event(), threading.Event()
    register = logic.tracker.track_image

    def slow_register(*args, **kwargs):
        started.set()
        release.wait(2 * WAIT_S)
        return register(*args, **kwargs)

    logic.tracker.track_image = slow_register
    logic.startTracking(volume, output)
    (first, _), *others = frames
    update_volume_from_slice(volume, first)
    assert started.wait(WAIT_S)
    for image, _ in others:
        update_volume_from_slice(volume, image)
    release.set()
    assert logic.waitForTracking(60)
    stats = logic.trackingStatistics()
    # Frame 1 was running, frames 2..19 were each replaced by the next, frame 20 ran last.
    assert stats == {"frames": FRAMES, "submitted": FRAMES, "processed": 2, "skipped": FRAMES - 2}
    assert logic.lastResult.ok and logic.lastResult.frame == FRAMES
    truth = frames[-1][1]
    pose = world_matrix(output)
    assert np.linalg.norm(pose[:3, 3] - truth[:3, 3]) < TRANSLATION_TOL_MM
    assert rotation_angle_deg(pose, truth) < ROTATION_TOL_DEG
    logic.cleanup()


def test_a_bad_frame_in_the_stream_is_refused_and_tracking_goes_on(scene, frames):
    logic = CHICTrackingLogic(scene)
    volume = scene.AddNewNodeByClass("vtkMRMLScalarVolumeNode", "LiveImage")
    output = logic.outputTransformNode()
    logic.startTracking(volume, output)
    image, _ = frames[3]
    update_volume_from_slice(volume, image)
    assert logic.waitForTracking(30) and logic.lastResult.ok
    good = world_matrix(output)
    blank = type(image)(np.full_like(image.pixels, 40.0), image.ijk_to_ras)
    update_volume_from_slice(volume, blank)
    assert logic.waitForTracking(30)
    assert not logic.lastResult.ok and logic.lastResult.reason
    assert np.array_equal(world_matrix(output), good)
    image, truth = frames[4]
    update_volume_from_slice(volume, image)
    assert logic.waitForTracking(30) and logic.lastResult.ok
    assert np.linalg.norm(world_matrix(output)[:3, 3] - truth[:3, 3]) < TRANSLATION_TOL_MM
    logic.cleanup()


def test_worker_keeps_only_the_newest_waiting_frame():
    started, release = threading.Event(), threading.Event()
    seen = []

    def process(frame):
        seen.append(frame)
        started.set()
        release.wait(WAIT_S)
        return frame * 10

    worker = LatestWinsWorker(process)
    worker.submit(1)
    assert started.wait(WAIT_S)
    for frame in (2, 3, 4):
        worker.submit(frame)
    release.set()
    assert worker.wait_idle(10)
    assert seen == [1, 4]
    assert worker.take_results() == [10, 40]
    assert (worker.submitted, worker.processed, worker.skipped) == (4, 2, 2)
    assert worker.take_results() == []


def test_worker_reports_an_exception_as_a_result_and_keeps_going():
    def process(frame):
        if frame == "bad":
            raise RuntimeError("broken frame")
        return frame

    worker = LatestWinsWorker(process)
    worker.submit("bad")
    assert worker.wait_idle(10)
    worker.submit("good")
    assert worker.wait_idle(10)
    results = worker.take_results()
    assert isinstance(results[0], RuntimeError) and results[1] == "good"
