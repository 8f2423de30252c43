"""The Plan panel's scene part (mrml.plan) on a real vtkMRMLScene with markups point lists.

- Target and entry point lists give a TargetToScanner that puts the tool's tip on the target
  (< 0.01 mm) with the tool's axis along the entry→target line (< 1e-6 rad), the roll kept from the
  track node's pose (the turn has no component about the needle); moving a point (also through
  a parent transform) writes the new target; a drag writes it once, when released, while the line
  follows; too short a line or a missing point leaves the target node alone and says why.
- The 3σ ellipsoid model: every vertex on the 3σ surface of the predicted covariance at the target,
  its bounds the 3σ extents; doubling σ (the covariance times 4) doubles its bounds and the panel's
  figures; it follows each new pose and each move of the target.
- Through the logic with a registered simulated slice: a plan made before any pose takes its roll
  from the first tracked pose; the panel's error is core.target_error's at the target for the
  tracked pose's covariance; the Correction node is inv(track)·planned target and turns the frame
  about an axis perpendicular to the needle only.
"""
import numpy as np
import pytest
import slicer
import vtk
from support import WAIT_S, rigid_about

from CHICTracking.Logic.core.target_error import PointFrame, TargetPoint, point_error
from CHICTracking.Logic.core.tool_model import NeedleTool
from CHICTracking.Logic.core.transforms import exp_so3, log_so3
from CHICTracking.Logic.mrml.logic import CHICTrackingLogic
from CHICTracking.Logic.mrml.plan import ELLIPSOID_MODEL_NAME, TRAJECTORY_MODEL_NAME, TrajectoryPlanner
from CHICTracking.Logic.mrml.volume import (
    array_from_vtk_matrix,
    set_world_matrix,
    update_volume_from_slice,
    vtk_matrix_from_array,
    world_matrix,
)
from CHICTracking.Logic.sim.sample_data import simulated_slice
from CHICTracking.Logic.tracking.pipeline import PipelineConfig

TOOL = NeedleTool.load()
TRACKED = rigid_about([0.3, -0.4, 0.8], 25, [10.0, -20.0, 5.0])


@pytest.fixture
def scene():
    s = slicer.vtkMRMLScene()
    yield s
    s.Clear(1)


def _points(scene, name, position):
    node = scene.AddNewNodeByClass("vtkMRMLMarkupsFiducialNode", name)
    node.AddControlPoint(vtk.vtkVector3d(*position))
    return node


def _transform(scene, name, matrix=None):
    node = scene.AddNewNodeByClass("vtkMRMLLinearTransformNode", name)
    if matrix is not None:
        node.SetMatrixTransformToParent(vtk_matrix_from_array(matrix))
    return node


def _angle(u, v) -> float:
    return float(np.arctan2(np.linalg.norm(np.cross(u, v)), np.dot(u, v)))


def _check_plan(target_node, track, target, entry):
    t = world_matrix(target_node)
    assert np.linalg.norm(t[:3, :3] @ np.asarray(TOOL.tip_mm) + t[:3, 3] - target) < 0.01
    assert _angle(t[:3, :3] @ np.asarray(TOOL.axis), np.subtract(target, entry)) < 1e-6
    # the roll rule: from the track node's pose the frame turns about an axis perpendicular to the needle
    turn = log_so3(world_matrix(track)[:3, :3].T @ t[:3, :3])
    assert abs(np.dot(turn, TOOL.axis)) < 1e-9


def _bounds(model_name, scene) -> np.ndarray:
    bounds = [0.0] * 6
    scene.GetFirstNodeByName(model_name).GetPolyData().GetBounds(bounds)
    return np.array(bounds)


def _vertices(model_name, scene) -> np.ndarray:
    points = scene.GetFirstNodeByName(model_name).GetPolyData().GetPoints()
    return np.array([points.GetPoint(i) for i in range(points.GetNumberOfPoints())])


def _check_line_model(scene, target, entry):
    """The trajectory model is the 1 mm tube from `entry` to `target`: every vertex 0.5 mm from
    that line (caps: within), spanning it from end to end."""
    direction = np.subtract(target, entry) / np.linalg.norm(np.subtract(target, entry))
    offsets = _vertices(TRAJECTORY_MODEL_NAME, scene) - entry
    along = offsets @ direction
    across = np.linalg.norm(offsets - np.outer(along, direction), axis=1)
    assert across.max() == pytest.approx(0.5, abs=1e-4)
    np.testing.assert_allclose([along.min(), along.max()], [0.0, np.linalg.norm(np.subtract(target, entry))],
                               atol=1e-4)


def _visible(model_name, scene) -> bool:
    return bool(scene.GetFirstNodeByName(model_name).GetDisplayNode().GetVisibility())


def test_points_give_the_target_pose_and_moving_them_writes_the_new_one(scene):
    logic = CHICTrackingLogic(scene)
    track, target_node = _transform(scene, "FiducialToScanner", TRACKED), _transform(scene, "TargetToScanner")
    target, entry = np.array([30.0, 10.0, -40.0]), np.array([60.0, 70.0, 20.0])
    target_points, entry_points = _points(scene, "Target", target), _points(scene, "Entry", entry)
    logic.plan.setNodes(target_points, entry_points, track, target_node)
    _check_plan(target_node, track, target, entry)
    state = logic.plan.state
    assert state.written and state.length_text == f"{np.linalg.norm(target - entry):.1f} mm"
    # the pose was set outside tracking: no covariance, no prediction, no ellipsoid
    assert state.error is None and "no tracked pose" in state.error_text
    assert scene.GetFirstNodeByName(ELLIPSOID_MODEL_NAME) is None and _visible(TRAJECTORY_MODEL_NAME, scene)

    moved = np.array([25.0, 5.0, -45.0])
    target_points.SetNthControlPointPosition(0, *moved)
    _check_plan(target_node, track, moved, entry)
    # an entry list under a parent transform counts where it is shown (world)
    parent = _transform(scene, "Parent", rigid_about([0, 0, 1], 10, [0.0, 0.0, 15.0]))
    entry_points.SetAndObserveTransformNodeID(parent.GetID())
    shown = np.array(parent.GetTransformToParent().TransformPoint(entry))
    _check_plan(target_node, track, moved, shown)
    _check_line_model(scene, moved, shown)

    # too short a line, then a removed point: the target node stays, the state says why
    kept = world_matrix(target_node)
    target_points.SetNthControlPointPosition(0, *(shown + 0.3))
    assert logic.plan.state.planned is None and "0.52 mm apart" in logic.plan.state.status
    entry_points.RemoveAllControlPoints()
    assert "place a point in Entry" in logic.plan.state.status and not _visible(TRAJECTORY_MODEL_NAME, scene)
    np.testing.assert_array_equal(world_matrix(target_node), kept)
    logic.cleanup()


def test_a_drag_writes_the_target_once_released_while_the_line_follows(scene):
    planner = TrajectoryPlanner(scene, lambda node: None)
    track, target_node = _transform(scene, "FiducialToScanner", TRACKED), _transform(scene, "TargetToScanner")
    target, entry = np.array([0.0, 0.0, 0.0]), np.array([0.0, 30.0, 80.0])
    target_points = _points(scene, "Target", target)
    planner.setNodes(target_points, _points(scene, "Entry", entry), track, target_node)
    written = world_matrix(target_node)
    target_points.InvokeEvent(slicer.vtkMRMLMarkupsNode.PointStartInteractionEvent)
    for z in (-2.0, -4.0, -6.0):
        target_points.SetNthControlPointPosition(0, 0.0, 0.0, z)
        assert not planner.state.written and "released" in planner.state.status
        _check_line_model(scene, [0.0, 0.0, z], entry)
    np.testing.assert_array_equal(world_matrix(target_node), written)
    target_points.InvokeEvent(slicer.vtkMRMLMarkupsNode.PointEndInteractionEvent)
    assert planner.state.written
    _check_plan(target_node, track, [0.0, 0.0, -6.0], entry)
    planner.clear()


def test_the_ellipsoid_is_the_3_sigma_surface_and_doubles_with_sigma(scene):
    rng = np.random.default_rng(24)
    root = rng.normal(size=(6, 6)) * np.r_[[1e-3] * 3, [0.1] * 3]   # rad and mm: a fit's magnitudes
    covariance = [root @ root.T]
    planner = TrajectoryPlanner(scene, lambda node: covariance[0])
    track, target_node = _transform(scene, "FiducialToScanner", TRACKED), _transform(scene, "TargetToScanner")
    target = np.array([40.0, -10.0, 30.0])
    target_points = _points(scene, "Target", target)
    planner.setNodes(target_points, _points(scene, "Entry", [90.0, 0.0, 60.0]), track, target_node)

    def expected():
        return point_error(TRACKED, covariance[0], TargetPoint(tuple(target), PointFrame.SCANNER))

    error = expected()
    assert planner.state.error.rms_mm == pytest.approx(error.rms_mm, rel=1e-12)
    offsets = _vertices(ELLIPSOID_MODEL_NAME, scene) - target
    mahalanobis = np.sqrt(np.einsum("ni,ij,nj->n", offsets, np.linalg.inv(error.covariance_ras_mm2), offsets))
    # float32 vertices some 50 mm from the origin: micrometre rounding against sub-millimetre axes
    np.testing.assert_allclose(mahalanobis, 3.0, rtol=1e-3)
    bounds = _bounds(ELLIPSOID_MODEL_NAME, scene)
    extents = 3 * np.sqrt(np.diag(error.covariance_ras_mm2))  # half-widths of the 3σ ellipsoid's box
    np.testing.assert_allclose((bounds[1::2] - bounds[::2]) / 2, extents, rtol=0.02)
    np.testing.assert_allclose((bounds[1::2] + bounds[::2]) / 2, target, atol=1e-4)
    text = planner.state.error_text
    assert f"1σ {error.rms_mm:.2f} mm, 3σ {3 * error.rms_mm:.2f} mm" in text

    covariance[0] = covariance[0] * 4          # σ doubled; a new pose event brings it
    track.SetMatrixTransformToParent(vtk_matrix_from_array(TRACKED))
    assert planner.state.error.rms_mm == pytest.approx(2 * error.rms_mm, rel=1e-12)
    doubled = _bounds(ELLIPSOID_MODEL_NAME, scene)
    np.testing.assert_allclose(doubled[1::2] - doubled[::2], 2 * (bounds[1::2] - bounds[::2]), rtol=1e-5)

    # it follows the target point and the pose
    moved_pose = rigid_about([1, 0, 0], 8, [0.0, 4.0, 0.0]) @ TRACKED
    track.SetMatrixTransformToParent(vtk_matrix_from_array(moved_pose))
    target = np.array([35.0, -12.0, 28.0])
    target_points.SetNthControlPointPosition(0, *target)
    bounds = _bounds(ELLIPSOID_MODEL_NAME, scene)
    np.testing.assert_allclose((bounds[1::2] + bounds[::2]) / 2, target, atol=1e-4)
    moved = point_error(moved_pose, covariance[0], TargetPoint(tuple(target), PointFrame.SCANNER))
    assert planner.state.error.rms_mm == pytest.approx(moved.rms_mm, rel=1e-12)
    planner.clear()
    assert not _visible(ELLIPSOID_MODEL_NAME, scene) and not _visible(TRAJECTORY_MODEL_NAME, scene)


def test_through_the_logic_the_first_tracked_pose_sets_the_roll_and_the_correction_follows(scene):
    # the image-age gate allows what a loaded machine takes between registration and the last check
    logic = CHICTrackingLogic(scene, PipelineConfig(max_image_age_s=WAIT_S))
    truth = simulated_slice(seed=7)
    volume = scene.AddNewNodeByClass("vtkMRMLScalarVolumeNode", "Slice")
    update_volume_from_slice(volume, truth.image)
    track, target_node = logic.outputTransformNode(), logic.outputTransformNode("TargetToScanner")
    correction = logic.outputTransformNode("Correction")
    logic.setCorrectionNodes(track, target_node, correction)
    # a target 2 mm off the frame's tip, the line 2° off its axis: a correction within the step limits
    tip = truth.fiducial_to_scanner[:3, :3] @ np.asarray(TOOL.tip_mm) + truth.fiducial_to_scanner[:3, 3]
    target = tip + np.array([1.2, -1.0, 1.2])
    axis = exp_so3(np.radians([2.0, 0.0, 0.0])) @ truth.fiducial_to_scanner[:3, :3] @ np.asarray(TOOL.axis)
    entry = target - 70.0 * axis
    logic.plan.setNodes(_points(scene, "Target", target), _points(scene, "Entry", entry), track, target_node)
    assert "scanner's axes" in logic.plan.state.status and logic.plan.state.error is None

    result = logic.register(volume, track)
    assert result.ok, result.reason
    _check_plan(target_node, track, target, entry)
    assert "from the tracked pose" in logic.plan.state.status
    expected = point_error(result.matrix, result.covariance, TargetPoint(tuple(target), PointFrame.SCANNER))
    assert logic.plan.state.error.rms_mm == pytest.approx(expected.rms_mm, rel=1e-9)
    assert 0 < expected.rms_mm < logic.config.max_target_error_mm
    assert _visible(ELLIPSOID_MODEL_NAME, scene)

    assert logic.correctionStatus.ok, logic.correctionStatus.reason
    step = array_from_vtk_matrix(correction.GetMatrixTransformToParent())
    np.testing.assert_allclose(step, np.linalg.inv(world_matrix(track)) @ world_matrix(target_node), atol=1e-6)
    assert abs(np.dot(log_so3(step[:3, :3]), TOOL.axis)) < 1e-6     # no spin about the needle
    assert logic.targetOwner == "operator"

    # a pose moved outside tracking has no covariance: the prediction and the ellipsoid go
    set_world_matrix(track, rigid_about([0, 0, 1], 1, [0.5, 0, 0]) @ world_matrix(track))
    assert logic.plan.state.error is None and not _visible(ELLIPSOID_MODEL_NAME, scene)
    logic.cleanup()


def test_with_the_fused_pose_as_the_track_node_the_ellipsoid_is_the_fused_prediction(scene):
    logic = CHICTrackingLogic(scene)
    volume = scene.AddNewNodeByClass("vtkMRMLScalarVolumeNode", "Slice")
    track = logic.outputTransformNode()
    for seed in (31, 32, 33):   # slices of a still frame: fused
        update_volume_from_slice(volume, simulated_slice(seed=seed).image)
        result = logic.register(volume, track)
        assert result.ok, result.reason
    fused_node = logic.outputTransformNode("FiducialToScannerFused")
    fused = result.output.fused
    assert fused is not None and fused.slices == 3
    target = world_matrix(fused_node)[:3, 3] + [1.0, 0.5, 0.0]
    logic.plan.setNodes(_points(scene, "Target", target), _points(scene, "Entry", target - [0.0, 0.0, 70.0]),
                        fused_node, logic.outputTransformNode("TargetToScanner"))
    expected = point_error(world_matrix(fused_node), fused.covariance, TargetPoint(tuple(target), PointFrame.SCANNER))
    assert logic.plan.state.error.rms_mm == pytest.approx(expected.rms_mm, rel=1e-6)
    single = point_error(result.matrix, result.covariance, TargetPoint(tuple(target), PointFrame.SCANNER))
    assert expected.rms_mm < single.rms_mm   # three slices' evidence, not one's
    assert _visible(ELLIPSOID_MODEL_NAME, scene)
    logic.cleanup()
