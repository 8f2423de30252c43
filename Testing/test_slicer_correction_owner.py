"""The correction and target ownership on a real vtkMRMLScene: Correction = inv(pose) · target for a
gated pose, a non-rigid target refused (BAD_TARGET) and given to nobody, the robot told the target and
a written Correction counted as sent only while the robot takes it, the precision judged where the
target puts the tool's tip, a remote target refused while the operator's is set."""
import numpy as np
import pytest
import slicer
from support import rigid_about
from support.waiting import WAIT_S

from CHICTracking.Logic.mrml.correction_owner import OPERATOR, CorrectionOwner
from CHICTracking.Logic.mrml.live_tracker import LiveTracker
from CHICTracking.Logic.mrml.robot_connection import PlainRobotConnection
from CHICTracking.Logic.mrml.volume import set_world_matrix, update_volume_from_slice, world_matrix
from CHICTracking.Logic.sim.sample_data import simulated_slice
from CHICTracking.Logic.tracking.pipeline import PipelineConfig
from CHICTracking.Logic.tracking.status import Verdict


class TargetsSeen(PlainRobotConnection):
    """A plain robot connection (disconnected) that keeps the targets it is told."""

    def __init__(self, scene):
        super().__init__(scene, "CHICRobot")
        self.targets = []

    def on_target(self, target):
        self.targets.append(target)


@pytest.fixture
def owned():
    scene = slicer.vtkMRMLScene()
    # the image-age gate at its waiting bound: the correction is judged again when the target is set,
    # which a loaded machine may reach more than the default 1 s after the fixture's registration
    tracker = LiveTracker(scene, PipelineConfig(max_image_age_s=WAIT_S), lambda: False, lambda *args: None)
    robot = TargetsSeen(scene)
    owner = CorrectionOwner(tracker, lambda: robot)
    volume = scene.AddNewNodeByClass("vtkMRMLScalarVolumeNode", "Slice")
    update_volume_from_slice(volume, simulated_slice(seed=6).image)
    track = tracker.output_node()
    assert tracker.register(volume, track, "chic", "model").ok
    target = tracker.output_node("TargetToScanner")
    correction = tracker.output_node("Correction")
    yield scene, tracker, owner, robot, track, target, correction
    owner.clear()
    scene.Clear(1)


def test_the_correction_follows_the_target(owned):
    scene, tracker, owner, robot, track, target, correction = owned
    wanted = world_matrix(track) @ rigid_about([0, 0, 1], 1.0, [1.0, 0.5, 0.0])
    set_world_matrix(target, wanted)
    owner.set_nodes(track, target, correction)
    assert owner.status.ok, owner.status.reason
    np.testing.assert_allclose(world_matrix(track) @ world_matrix(correction), wanted, atol=1e-5)
    np.testing.assert_allclose(robot.targets[-1], wanted, atol=1e-9)
    assert owner.target_owner == OPERATOR
    assert not robot.correction_written(wanted, np.eye(4), None)   # disconnected: the Correction went to no robot


def test_a_target_that_is_not_rigid_is_refused_and_given_to_nobody(owned):
    scene, tracker, owner, robot, track, target, correction = owned
    sheared = world_matrix(track)
    sheared[0, 1] += 0.2
    set_world_matrix(target, sheared)
    owner.set_nodes(track, target, correction)
    assert not owner.status.ok and f"({Verdict.BAD_TARGET})" in owner.status.reason
    assert owner.target is None and robot.targets[-1] is None


def test_the_precision_is_judged_where_the_target_puts_the_tools_tip(owned):
    scene, tracker, _, robot, track, target, correction = owned
    tip_mm = (0.0, 5.0, 80.0)   # a tool whose tip is not F's origin
    owner = CorrectionOwner(tracker, lambda: robot, lambda: tip_mm)
    wanted = world_matrix(track) @ rigid_about([0, 0, 1], 1.0, [1.0, 0.5, 0.0])
    set_world_matrix(target, wanted)
    owner.set_nodes(track, target, correction)
    point = tracker.pipeline("chic", "model").target_point()
    np.testing.assert_allclose(point.position_mm, (wanted @ np.r_[tip_mm, 1.0])[:3], atol=1e-9)
    owner.clear()


def test_a_remote_target_is_refused_while_the_operators_is_set(owned):
    scene, tracker, owner, robot, track, target, correction = owned
    owner.set_nodes(track, target, correction)
    set_world_matrix(target, world_matrix(track))
    assert owner.accept_remote_transform("robot", "TargetToScanner", "10.0.0.2:18944") is None
    assert "10.0.0.2:18944 (robot connection) refused" in owner.remote_target_refusal
    owner.allow_remote_target = True
    assert owner.accept_remote_transform("robot", "TargetToScanner", "10.0.0.2:18944") == \
        "10.0.0.2:18944 (robot connection)"
