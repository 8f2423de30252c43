"""The live tracker on a real vtkMRMLScene: a gated pose into the output node and CHICStatus, a refusal
leaves the pose and is remembered beside it, live images go through the worker, and each result is
handed on (`on_result`) after it is in the scene."""
import numpy as np
import pytest
import slicer
from support import WAIT_S, rigid_about

from CHICTracking.Logic.mrml.live_tracker import STATUS_NODE_NAME, LiveTracker
from CHICTracking.Logic.mrml.volume import set_world_matrix, update_volume_from_slice, world_matrix
from CHICTracking.Logic.sim.sample_data import simulated_slice
from CHICTracking.Logic.tracking.pipeline import PipelineConfig
from CHICTracking.Logic.tracking.status import Verdict


@pytest.fixture
def tracked():
    scene = slicer.vtkMRMLScene()
    handed_on = []
    tracker = LiveTracker(scene, PipelineConfig(), lambda: False,
                          lambda result, node, live: handed_on.append((result, node.GetName(), live)))
    volume = scene.AddNewNodeByClass("vtkMRMLScalarVolumeNode", "Slice")
    yield scene, tracker, volume, handed_on
    tracker.stop()
    scene.Clear(1)


def test_a_gated_pose_goes_to_the_output_node_and_the_status(tracked):
    scene, tracker, volume, handed_on = tracked
    truth = simulated_slice(seed=3)
    update_volume_from_slice(volume, truth.image)
    output = tracker.output_node()
    result = tracker.register(volume, output, "chic", "model")
    assert result.ok and result.status_name is Verdict.OK, result.reason
    np.testing.assert_allclose(world_matrix(output), result.matrix, atol=1e-6)
    assert np.linalg.norm(result.matrix[:3, 3] - truth.fiducial_to_scanner[:3, 3]) < 0.5   # noise: tenths of a mm
    status = scene.GetFirstNodeByName(STATUS_NODE_NAME)
    assert status.GetAttribute("CHICTracking.StatusName") == Verdict.OK
    assert handed_on == [(result, output.GetName(), False)]
    assert tracker.holds_written_pose(output) and tracker.tracked_covariance(output).shape == (6, 6)

    set_world_matrix(output, result.matrix @ rigid_about([0, 0, 1], 2.0, [0, 0, 0]))   # changed by hand
    assert not tracker.holds_written_pose(output) and tracker.tracked_covariance(output) is None


def test_a_refused_slice_keeps_the_pose_and_is_remembered(tracked):
    scene, tracker, volume, handed_on = tracked
    image = simulated_slice(seed=4).image
    update_volume_from_slice(volume, image)
    output = tracker.output_node()
    good = tracker.register(volume, output, "chic", "model")
    update_volume_from_slice(volume, type(image)(np.full_like(image.pixels, 40.0), image.ijk_to_ras))
    refused = tracker.register(volume, output, "chic", "model")
    assert good.ok and not refused.ok and refused.status_name is Verdict.NOT_FOUND
    np.testing.assert_allclose(world_matrix(output), good.matrix, atol=1e-6)
    written = tracker.written(output)
    assert written.result is good and written.refusal == refused.reason
    assert scene.GetFirstNodeByName(STATUS_NODE_NAME).GetAttribute("CHICTracking.StatusName") == Verdict.NOT_FOUND


def test_live_images_are_tracked_on_the_worker_and_handed_on_as_live(tracked):
    scene, tracker, volume, handed_on = tracked
    output = tracker.output_node()
    tracker.start(volume, output, "chic", "model")
    assert tracker.is_tracking and tracker.live_volume is volume
    update_volume_from_slice(volume, simulated_slice(seed=5).image)
    assert tracker.wait(WAIT_S)
    assert len(handed_on) == 1 and handed_on[0][0].ok and handed_on[0][2] is True
    assert tracker.statistics()["processed"] == 1
    tracker.stop()
    assert not tracker.is_tracking
