"""Reslice driving and the gated Correction node on a real vtkMRMLScene.

Reslice: for each mode the slice node's SliceToRAS must hold the pose's axes as SlicerIGT's
Volume Reslice Driver places them (transverse: F's x, y, z; in-plane: -y, -z, x; in-plane 90:
x, -z, y; origin at F's centre), XYToRAS must have been recomputed from it, and the view must
follow later changes of the transform.
Correction: inv(FiducialToScanner) · TargetToScanner, written only for a gated pose written by
the logic and within the step limits; otherwise the node keeps its last value.
"""
import time

import numpy as np
import pytest
import slicer
import vtk
from support import WAIT_S, rigid_about

from CHICTracking.Logic.mrml.logic import CHICTrackingLogic
from CHICTracking.Logic.mrml.reslice import MODES
from CHICTracking.Logic.mrml.volume import array_from_vtk_matrix, update_volume_from_slice, vtk_matrix_from_array
from CHICTracking.Logic.sim.sample_data import simulated_slice
from CHICTracking.Logic.tracking.pipeline import PipelineConfig


def world(node):
    m = vtk.vtkMatrix4x4()
    node.GetMatrixTransformToWorld(m)
    return array_from_vtk_matrix(m)


EXPECTED_AXES = {  # columns of SliceToRAS as (sign, pose column)
    "transverse": ((1, 0), (1, 1), (1, 2)),
    "inplane": ((-1, 1), (-1, 2), (1, 0)),
    "inplane90": ((1, 0), (-1, 2), (1, 1)),
}


@pytest.fixture
def scene():
    s = slicer.vtkMRMLScene()
    yield s
    s.Clear(1)


@pytest.fixture
def red(scene):
    slice_node = scene.AddNewNodeByClass("vtkMRMLSliceNode", "Red")
    slice_node.SetLayoutName("Red")
    slice_node.SetDimensions(256, 256, 1)
    slice_node.SetFieldOfView(120, 120, 1)
    composite = scene.AddNewNodeByClass("vtkMRMLSliceCompositeNode")
    composite.SetLayoutName("Red")
    return slice_node, composite


@pytest.mark.parametrize("mode", ["transverse", "inplane", "inplane90"])
def test_slice_to_ras_matches_the_pose_in_each_mode(scene, red, mode):
    slice_node, composite = red
    logic = CHICTrackingLogic(scene)
    transform = logic.outputTransformNode()
    pose = rigid_about([0.3, -0.5, 0.8], 37, [12.0, -4.0, 20.0])
    transform.SetMatrixTransformToParent(vtk_matrix_from_array(pose))
    live = scene.AddNewNodeByClass("vtkMRMLScalarVolumeNode", "Live")
    logic.setResliceDriver(slice_node, transform, mode, live)

    def check(expected_pose):
        slice_to_ras = array_from_vtk_matrix(slice_node.GetSliceToRAS())
        for column, (sign, pose_column) in enumerate(EXPECTED_AXES[mode]):
            np.testing.assert_allclose(slice_to_ras[:3, column], sign * expected_pose[:3, pose_column], atol=1e-9)
        np.testing.assert_allclose(slice_to_ras[:3, 3], expected_pose[:3, 3], atol=1e-9)
        xy_to_ras = array_from_vtk_matrix(slice_node.GetXYToRAS())
        xy_to_slice = array_from_vtk_matrix(slice_node.GetXYToSlice())
        np.testing.assert_allclose(xy_to_ras, slice_to_ras @ xy_to_slice, atol=1e-9)

    check(pose)
    assert composite.GetBackgroundVolumeID() == live.GetID()
    moved = rigid_about([1, 0.2, 0], -20, [-3.0, 8.0, 1.0]) @ pose
    transform.SetMatrixTransformToParent(vtk_matrix_from_array(moved))
    check(moved)
    assert logic.resliceMode(slice_node) == mode
    logic.cleanup()


def test_reslice_follows_the_world_pose_of_a_parented_transform(scene, red):
    slice_node, _ = red
    logic = CHICTrackingLogic(scene)
    parent = scene.AddNewNodeByClass("vtkMRMLLinearTransformNode", "Parent")
    parent.SetMatrixTransformToParent(vtk_matrix_from_array(rigid_about([0, 0, 1], 90, [50.0, 0, 0])))
    transform = logic.outputTransformNode()
    transform.SetAndObserveTransformNodeID(parent.GetID())
    transform.SetMatrixTransformToParent(vtk_matrix_from_array(rigid_about([1, 0, 0], 10, [0, 5.0, 0])))
    logic.setResliceDriver(slice_node, transform, "transverse")
    np.testing.assert_allclose(array_from_vtk_matrix(slice_node.GetSliceToRAS()), world(transform), atol=1e-9)
    # Moving the parent moves the fiducial in world: the view follows.
    parent.SetMatrixTransformToParent(vtk_matrix_from_array(rigid_about([0, 0, 1], 45, [0, 20.0, 0])))
    np.testing.assert_allclose(array_from_vtk_matrix(slice_node.GetSliceToRAS()), world(transform), atol=1e-9)
    logic.cleanup()


def test_off_releases_the_view(scene, red):
    slice_node, _ = red
    logic = CHICTrackingLogic(scene)
    transform = logic.outputTransformNode()
    logic.setResliceDriver(slice_node, transform, "inplane")
    logic.setResliceDriver(slice_node, transform, "off")
    before = array_from_vtk_matrix(slice_node.GetSliceToRAS())
    transform.SetMatrixTransformToParent(vtk_matrix_from_array(rigid_about([0, 1, 0], 30, [9.0, 9.0, 9.0])))
    np.testing.assert_array_equal(array_from_vtk_matrix(slice_node.GetSliceToRAS()), before)
    assert logic.resliceMode(slice_node) == "off"
    with pytest.raises(ValueError):
        logic.setResliceDriver(slice_node, transform, "sideways")
    assert set(MODES) == {"off", "transverse", "inplane", "inplane90"}


# ------------------------------------------------------------------------------- correction
@pytest.fixture
def tracked(scene):
    """A logic with a gated FiducialToScanner from a simulated slice, and its correction nodes. Its
    image-age gate allows what a loaded machine takes between the registration and a test's last
    target (seconds); an image older than that is test_an_old_image_gives_no_correction's."""
    logic = CHICTrackingLogic(scene, PipelineConfig(max_image_age_s=WAIT_S))
    image = simulated_slice(seed=7).image
    volume = scene.AddNewNodeByClass("vtkMRMLScalarVolumeNode", "Slice")
    update_volume_from_slice(volume, image)
    track = logic.outputTransformNode()
    assert logic.register(volume, track).ok
    target = logic.outputTransformNode("TargetToScanner")
    correction = logic.outputTransformNode("Correction")
    logic.setCorrectionNodes(track, target, correction)
    yield logic, volume, image, track, target, correction
    logic.cleanup()


def set_target(target, track, delta):
    target.SetMatrixTransformToParent(vtk_matrix_from_array(world(track) @ delta))


def test_correction_is_the_step_from_track_to_target_and_follows_the_target(tracked):
    logic, _, _, track, target, correction = tracked
    for delta in (rigid_about([0, 0, 1], 3.0, [2.0, -1.0, 0.5]), rigid_about([1, 1, 0], -4.0, [0.0, 3.0, -2.0])):
        set_target(target, track, delta)
        assert logic.correctionStatus.ok, logic.correctionStatus.reason
        # inv(T) · (T · delta) = delta, up to float rounding and re-orthonormalization.
        np.testing.assert_allclose(array_from_vtk_matrix(correction.GetMatrixTransformToParent()), delta, atol=1e-9)


def test_correction_follows_a_new_pose(tracked, scene):
    logic, volume, _, track, target, correction = tracked
    set_target(target, track, np.eye(4))
    image = simulated_slice(seed=8, depth_mm=3.0).image
    update_volume_from_slice(volume, image)
    assert logic.register(volume, track).ok
    # the frame moved 3 mm: the χ² test starts the fusion again but keeps the rotation of the first
    # slice (tracking.pose_fusion), and the correction is computed from that fused pose
    fused = world(scene.GetFirstNodeByName("FiducialToScannerFused"))
    assert "fusion reset: chi2" in logic.lastResult.status_text, logic.lastResult.status_text
    expected = np.linalg.inv(fused) @ world(target)
    assert logic.correctionStatus.ok
    np.testing.assert_allclose(array_from_vtk_matrix(correction.GetMatrixTransformToParent()), expected, atol=1e-6)
    table = logic.session.tableNode
    last = table.GetNumberOfRows() - 1
    assert table.GetCellText(last, table.GetColumnIndex("correction_sent")) == "1"


def test_a_step_beyond_the_limits_is_held_back(tracked):
    logic, _, _, track, target, correction = tracked
    set_target(target, track, rigid_about([0, 0, 1], 2.0, [1.0, 0, 0]))
    kept = array_from_vtk_matrix(correction.GetMatrixTransformToParent())
    far = logic.config.max_translation_mm * 3
    set_target(target, track, rigid_about([0, 0, 1], 2.0, [far, 0, 0]))
    assert not logic.correctionStatus.ok
    assert "held back" in logic.correctionStatus.reason
    np.testing.assert_array_equal(array_from_vtk_matrix(correction.GetMatrixTransformToParent()), kept)
    turned = logic.config.max_rotation_deg * 2
    set_target(target, track, rigid_about([1, 0, 0], turned, [0, 0, 0]))
    assert not logic.correctionStatus.ok
    np.testing.assert_array_equal(array_from_vtk_matrix(correction.GetMatrixTransformToParent()), kept)


def test_after_a_refused_slice_the_target_does_not_move_the_correction(tracked):
    logic, volume, image, track, target, correction = tracked
    set_target(target, track, rigid_about([0, 0, 1], 1.0, [1.0, 0, 0]))
    kept = array_from_vtk_matrix(correction.GetMatrixTransformToParent())
    update_volume_from_slice(volume, type(image)(np.full_like(image.pixels, 40.0), image.ijk_to_ras))
    assert not logic.register(volume, track).ok
    set_target(target, track, rigid_about([0, 0, 1], 2.0, [2.0, 0, 0]))
    assert not logic.correctionStatus.ok and "refused" in logic.correctionStatus.reason
    np.testing.assert_array_equal(array_from_vtk_matrix(correction.GetMatrixTransformToParent()), kept)


def test_a_pose_not_written_by_tracking_gives_no_correction(tracked):
    logic, _, _, track, target, correction = tracked
    set_target(target, track, np.eye(4))
    kept = array_from_vtk_matrix(correction.GetMatrixTransformToParent())
    track.SetMatrixTransformToParent(vtk_matrix_from_array(rigid_about([0, 1, 0], 1.0, [0.5, 0, 0]) @ world(track)))
    assert not logic.correctionStatus.ok and "outside tracking" in logic.correctionStatus.reason
    np.testing.assert_array_equal(array_from_vtk_matrix(correction.GetMatrixTransformToParent()), kept)


def test_no_gated_pose_yet(scene):
    logic = CHICTrackingLogic(scene)
    logic.setCorrectionNodes()
    assert not logic.correctionStatus.ok and "no pose" in logic.correctionStatus.reason
    names = {scene.GetNthNodeByClass(i, "vtkMRMLLinearTransformNode").GetName()
             for i in range(scene.GetNumberOfNodesByClass("vtkMRMLLinearTransformNode"))}
    assert {"FiducialToScanner", "TargetToScanner", "Correction"} <= names
    logic.cleanup()


def test_an_old_image_gives_no_correction(tracked):
    """The image-age gate of the pipeline: an image stamped twice the gate's age ago (as
    OpenIGTLinkIF records an IMAGE timestamp) is tracked, but its correction is held back."""
    from CHICTracking.Logic.mrml.connections import IMAGE_TIME_ATTRIBUTE
    logic, volume, image, track, target, correction = tracked
    set_target(target, track, rigid_about([0, 0, 1], 1.0, [1.0, 0, 0]))
    kept = array_from_vtk_matrix(correction.GetMatrixTransformToParent())
    volume.SetAttribute(IMAGE_TIME_ATTRIBUTE, repr(time.time() - 2 * logic.config.max_image_age_s))
    assert logic.register(volume, track).ok
    assert not logic.correctionStatus.ok and "old" in logic.correctionStatus.reason
    np.testing.assert_array_equal(array_from_vtk_matrix(correction.GetMatrixTransformToParent()), kept)


def test_a_target_that_is_not_rigid_is_refused(tracked):
    logic, _, _, track, target, correction = tracked
    set_target(target, track, rigid_about([0, 0, 1], 1.0, [1.0, 0, 0]))
    kept = array_from_vtk_matrix(correction.GetMatrixTransformToParent())
    set_target(target, track, np.diag([1.01, 1.0, 1.0, 1.0]))
    assert not logic.correctionStatus.ok and "BAD_TARGET" in logic.correctionStatus.reason
    np.testing.assert_array_equal(array_from_vtk_matrix(correction.GetMatrixTransformToParent()), kept)
