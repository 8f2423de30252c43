"""CHICTrackingLogic.register on a real vtkMRMLScene (slicer-core wheel), no Slicer GUI.

Volumes are made from simulated slices (docs/design.md §4, sigma = 50 at 0.5 mm pixels) in three ways:
written into a volume node's image data, written as DICOM by the core and read back by Slicer's
own archetype storage node, and the module's sample series as NRRD read the same way.
Tolerances: at this noise the core's pose error is a few hundredths of a mm and degree; 0.2 mm
and 0.5 deg leave room for the spread across seeds while catching any frame or axis mistake
(a swapped axis or a missed LPS flip is off by millimetres).
"""
import csv
from pathlib import Path

import numpy as np
import pytest
import slicer
import vtk
from support import rigid_about

from CHICTracking.Logic.core.fiducial_model import FiducialModel
from CHICTracking.Logic.core.image_io import SliceImage, write_dicom_series
from CHICTracking.Logic.core.simulate import SimulationOptions, simulate_slice, standard_geometry
from CHICTracking.Logic.core.thesis_parameters import pose_from_thesis_parameters
from CHICTracking.Logic.mrml.display import SPOTS_NODE_PREFIX
from CHICTracking.Logic.mrml.logic import CHICTrackingLogic
from CHICTracking.Logic.mrml.volume import array_from_vtk_matrix, update_volume_from_slice, vtk_matrix_from_array
from CHICTracking.Logic.sim.sample_data import simulated_series, simulated_slice, write_simulated_series

TRANSLATION_TOL_MM = 0.2
ROTATION_TOL_DEG = 0.5


def rotation_angle_deg(a, b):
    r = a[:3, :3].T @ b[:3, :3]
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))))


def assert_pose_close(actual, truth):
    assert np.linalg.norm(actual[:3, 3] - truth[:3, 3]) < TRANSLATION_TOL_MM, (actual, truth)
    assert rotation_angle_deg(actual, truth) < ROTATION_TOL_DEG, (actual, truth)


def world(node):
    m = vtk.vtkMatrix4x4()
    node.GetMatrixTransformToWorld(m)
    return array_from_vtk_matrix(m)




def read_volume(scene, path, name):
    """A scalar volume node read by Slicer's archetype storage node (ITK readers; DICOM via GDCM)."""
    volume = scene.AddNewNodeByClass("vtkMRMLScalarVolumeNode", name)
    storage = scene.AddNewNodeByClass("vtkMRMLVolumeArchetypeStorageNode")
    storage.SetFileName(str(path))
    volume.SetAndObserveStorageNodeID(storage.GetID())
    assert storage.ReadData(volume), f"Slicer could not read {path}"
    return volume


@pytest.fixture(scope="module")
def scene():
    s = slicer.vtkMRMLScene()
    yield s
    s.Clear(1)


@pytest.fixture(scope="module")
def logic(scene):
    lg = CHICTrackingLogic(scene)
    yield lg
    lg.cleanup()


@pytest.fixture(scope="module")
def axial(scene):
    sample = simulated_slice(seed=11)
    image, truth = sample.image, sample.fiducial_to_scanner
    volume = scene.AddNewNodeByClass("vtkMRMLScalarVolumeNode", "axial")
    update_volume_from_slice(volume, image)
    return volume, image, truth


@pytest.fixture(scope="module")
def axial_registered(logic, axial):
    volume, image, truth = axial
    output = logic.outputTransformNode()
    return logic.register(volume, output), output


def test_axial_slice_sets_the_true_pose(axial_registered, axial):
    result, output = axial_registered
    assert result.ok, result.reason
    assert output.GetName() == "FiducialToScanner"
    assert_pose_close(world(output), axial[2])
    np.testing.assert_allclose(result.matrix, world(output), atol=1e-9)
    assert result.spots == 9
    assert result.rms_residual_mm < 0.2
    assert result.thesis is not None and abs(result.thesis.elevation_deg - 12.0) < ROTATION_TOL_DEG


def test_spots_are_point_lists_labelled_by_tube_and_coloured_by_role(scene, axial_registered):
    result, _ = axial_registered
    model = FiducialModel.load("chic")
    roles = {tube.name: tube.role for tube in model.tubes}
    labels = {}
    colours = {}
    for role in ("cruciate", "helix", "twist"):
        node = scene.GetFirstNodeByName(f"{SPOTS_NODE_PREFIX} ({role})")
        assert node is not None and node.IsA("vtkMRMLMarkupsFiducialNode"), role
        labels[role] = {node.GetNthControlPointLabel(i) for i in range(node.GetNumberOfControlPoints())}
        colours[role] = tuple(node.GetDisplayNode().GetSelectedColor())
        for i in range(node.GetNumberOfControlPoints()):
            position = np.array(node.GetNthControlPointPositionWorld(i))
            index = result.spot_tubes.index(node.GetNthControlPointLabel(i))
            np.testing.assert_allclose(position, result.spot_positions_ras[index], atol=1e-6)
    assert labels["cruciate"] == {n for n, r in roles.items() if r == "cruciate"}
    assert labels["helix"] == {n for n, r in roles.items() if r == "helix"}
    assert labels["twist"] == {n for n, r in roles.items() if r == "twist"}
    assert len(set(colours.values())) == 3


def test_tube_model_follows_the_pose_and_lies_on_the_spots(scene, axial_registered):
    result, output = axial_registered
    model = FiducialModel.load("chic")
    node = scene.GetFirstNodeByName(f"{model.name} tubes")
    assert node is not None and node.GetParentTransformNode() is output
    points = vtk.util.numpy_support.vtk_to_numpy(node.GetPolyData().GetPoints().GetData())
    to_world = world(output)
    surface = (to_world[:3, :3] @ points.T).T + to_world[:3, 3]
    radius = model.tube_diameter_mm / 2
    for spot in result.spot_positions_ras:
        nearest = np.min(np.linalg.norm(surface - spot, axis=1))
        # The spot is the tube's centreline crossing: the surface is one radius away.
        assert abs(nearest - radius) < 0.35, nearest


def test_oblique_plane(logic, scene):
    tilt = rigid_about([1, 1, 0], 35, [0, 0, 0])[:3, :3]
    geometry = standard_geometry((160, 160), 0.5, 2.0, centre_ras=(12.0, -7.0, 30.0), rotation=tilt)
    truth = pose_from_thesis_parameters(-6.0, 20.0, 140.0, 75.0, (41.0, 38.0), geometry)
    image = simulate_slice(FiducialModel.load("chic"), truth, geometry, SimulationOptions(sigma=50),
                           np.random.default_rng(5))
    volume = scene.AddNewNodeByClass("vtkMRMLScalarVolumeNode", "oblique")
    update_volume_from_slice(volume, image)
    output = logic.outputTransformNode("ObliquePose")
    result = logic.register(volume, output)
    assert result.ok, result.reason
    assert_pose_close(world(output), truth)


def test_dicom_read_by_a_slicer_storage_node(logic, scene, tmp_path):
    tilt = rigid_about([0.3, 1, 0.2], 25, [0, 0, 0])[:3, :3]
    geometry = standard_geometry((160, 160), 0.5, 2.0, centre_ras=(-20.0, 15.0, -40.0), rotation=tilt)
    truth = pose_from_thesis_parameters(4.0, 15.0, 250.0, 10.0, (40.0, 39.0), geometry)
    image = simulate_slice(FiducialModel.load("chic"), truth, geometry, SimulationOptions(sigma=50),
                           np.random.default_rng(9))
    files = write_dicom_series([image], tmp_path / "dicom")
    volume = read_volume(scene, files[0], "dicom")
    output = logic.outputTransformNode("DicomPose")
    result = logic.register(volume, output)
    assert result.ok, result.reason
    assert_pose_close(world(output), truth)


def test_sample_series_nrrd_every_slice_gives_the_one_pose(logic, scene, tmp_path):
    path = write_simulated_series(tmp_path / "series.nrrd", num_slices=3, seed=2)
    truth = simulated_series(num_slices=3, seed=2).fiducial_to_scanner
    volume = read_volume(scene, path, "series")
    output = logic.outputTransformNode("SeriesPose")
    for k in range(3):
        result = logic.register(volume, output, sliceIndex=k)
        assert result.ok, (k, result.reason)
        assert_pose_close(world(output), truth)


def test_volume_and_output_under_parent_transforms(logic, scene):
    sample = simulated_slice(seed=21)
    image, truth = sample.image, sample.fiducial_to_scanner
    parent = scene.AddNewNodeByClass("vtkMRMLLinearTransformNode", "VolumeParent")
    to_world = rigid_about([0.2, -1, 0.5], 30, [15.0, -40.0, 25.0])
    parent.SetMatrixTransformToParent(vtk_matrix_from_array(to_world))
    volume = scene.AddNewNodeByClass("vtkMRMLScalarVolumeNode", "under_parent")
    volume.SetAndObserveTransformNodeID(parent.GetID())
    # Local geometry such that the slice sits where the simulator put it in world.
    update_volume_from_slice(volume, SliceImage(image.pixels, np.linalg.inv(to_world) @ image.ijk_to_ras))
    output_parent = scene.AddNewNodeByClass("vtkMRMLLinearTransformNode", "OutputParent")
    output_parent.SetMatrixTransformToParent(vtk_matrix_from_array(rigid_about([1, 0, 0], -50, [5.0, 6.0, 7.0])))
    output = logic.outputTransformNode("ParentedPose")
    output.SetAndObserveTransformNodeID(output_parent.GetID())
    result = logic.register(volume, output)
    assert result.ok, result.reason
    assert_pose_close(world(output), truth)
    np.testing.assert_allclose(world(output), result.matrix, atol=1e-9)


@pytest.fixture
def refusal_setup(logic, scene, axial):
    volume, _, truth = axial
    output = logic.outputTransformNode("RefusalPose")
    assert logic.register(volume, output).ok
    return output, world(output)


def _assert_refused_and_untouched(result, output, before, reason_part):
    assert not result.ok
    assert result.matrix is None
    assert reason_part in result.reason, result.reason
    assert np.array_equal(world(output), before)


def test_refusal_empty_volume_leaves_the_pose(logic, scene, refusal_setup):
    output, before = refusal_setup
    empty = scene.AddNewNodeByClass("vtkMRMLScalarVolumeNode", "empty")
    _assert_refused_and_untouched(logic.register(empty, output), output, before, "no image data")


def test_refusal_slice_index_out_of_range_leaves_the_pose(logic, scene, refusal_setup):
    output, before = refusal_setup
    stack = scene.GetFirstNodeByName("series") or scene.AddNewNodeByClass("vtkMRMLScalarVolumeNode", "stack")
    if stack.GetImageData() is None:
        image = simulated_slice(seed=3).image
        update_volume_from_slice(stack, image)
    nk = stack.GetImageData().GetDimensions()[2]
    _assert_refused_and_untouched(logic.register(stack, output, sliceIndex=nk + 5), output, before, "out of range")


def test_refusal_stack_without_slice_index(logic, scene, refusal_setup, tmp_path):
    output, before = refusal_setup
    volume = read_volume(scene, write_simulated_series(tmp_path / "s.nrrd", num_slices=2), "two_slices")
    _assert_refused_and_untouched(logic.register(volume, output), output, before, "choose a slice index")


def test_refusal_no_fiducial_in_the_image_leaves_the_pose(logic, scene, refusal_setup, axial):
    output, before = refusal_setup
    _, image, _ = axial
    rng = np.random.default_rng(4)
    noise = np.hypot(40 + 50 * rng.standard_normal(image.pixels.shape), 50 * rng.standard_normal(image.pixels.shape))
    blank = scene.AddNewNodeByClass("vtkMRMLScalarVolumeNode", "no_fiducial")
    update_volume_from_slice(blank, SliceImage(noise, image.ijk_to_ras))
    result = logic.register(blank, output)
    assert not result.ok and result.reason
    assert np.array_equal(world(output), before)
    status = logic.statusNode()
    assert status.GetAttribute("CHICTracking.StatusCode") != "1"
    assert result.reason in status.GetText()


def test_unknown_fiducial_is_a_refusal(logic, axial, refusal_setup):
    output, before = refusal_setup
    volume, _, _ = axial
    result = logic.register(volume, output, fiducial="no-such-frame")
    _assert_refused_and_untouched(result, output, before, "no-such-frame")


def test_session_table_rows_sequence_and_csv(logic, scene, tmp_path, axial):
    volume, _, _ = axial
    before = logic.session.rowCount
    output = logic.outputTransformNode("SessionPose")
    ok = logic.register(volume, output)
    refused = logic.register(scene.AddNewNodeByClass("vtkMRMLScalarVolumeNode", "empty2"), output)
    assert ok.ok and not refused.ok
    table = logic.session.tableNode
    assert table.GetNumberOfRows() == before + 2
    assert table.GetCellText(before, table.GetColumnIndex("ok")) == "1"
    assert table.GetCellText(before + 1, table.GetColumnIndex("ok")) == "0"
    assert "no image data" in table.GetCellText(before + 1, table.GetColumnIndex("reason"))
    pose_text = table.GetCellText(before, table.GetColumnIndex("pose"))
    np.testing.assert_allclose(np.array(pose_text.split(), float).reshape(4, 4), ok.matrix, atol=1e-7)
    sequence = logic.session.sequenceNode
    # One pose per image time: the same unchanged volume registered again is the same image.
    times = table.GetTable().GetColumnByName("time_s")
    accepted = {f"{times.GetValue(r):.3f}" for r in range(table.GetNumberOfRows())
                if table.GetCellText(r, table.GetColumnIndex("ok")) == "1"}
    assert sequence.GetNumberOfDataNodes() == len(accepted)
    latest = sequence.GetDataNodeAtValue(f"{ok.time_s:.3f}")
    np.testing.assert_allclose(array_from_vtk_matrix(latest.GetMatrixTransformToParent()), ok.matrix, atol=1e-9)
    path = tmp_path / "session.csv"
    logic.session.exportCsv(path)
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == table.GetNumberOfRows()
    assert rows[before]["ok"] == "1" and float(rows[before]["spots"]) == ok.spots


def test_zframe_sample_agrees_with_the_zframe_registration_baseline(logic, scene):
    """The module's Z-frame sample (real MR, 7 rods), each slice on its own, against what Slicer's
    ZFrameRegistration test wrote for slices 6-11 together. The baseline is read by Slicer's own
    transform storage node (ITK LPS, from-parent -> RAS to-parent). It is another algorithm on
    six slices at once, not a truth: single slices differ from it by 0.5-0.7 mm and 0.4-0.9 deg,
    so 1 mm / 1.5 deg catches a wrong model, frame or LPS flip (those are off by tens of mm)."""
    sample = Path(__file__).resolve().parents[1] / "CHICTracking" / "Resources" / "SampleData"
    volume = read_volume(scene, sample / "CoverTemplateMasked.nrrd", "ZFrameCoverTemplate")
    baseline = scene.AddNewNodeByClass("vtkMRMLLinearTransformNode", "ZFrameBaseline")
    storage = scene.AddNewNodeByClass("vtkMRMLTransformStorageNode")
    storage.SetFileName(str(sample / "CoverTemplateMasked-ZFrameRegistration-baseline.tfm"))
    assert storage.ReadData(baseline)
    truth = world(baseline)
    output = logic.outputTransformNode("ZFramePose")
    for k in (7, 9):
        result = logic.register(volume, output, fiducial="zframe", sliceIndex=k)
        assert result.ok and result.spots == 7, (k, result.reason)
        assert np.linalg.norm(world(output)[:3, 3] - truth[:3, 3]) < 1.0
        assert rotation_angle_deg(world(output), truth) < 1.5


def test_roi_limits_the_search_and_keeps_the_geometry(logic, scene, axial):
    volume, _, truth = axial
    roi = scene.AddNewNodeByClass("vtkMRMLMarkupsROINode", "FrameROI")
    roi.SetCenter(*truth[:3, 3])
    roi.SetSize(40.0, 40.0, 40.0)

    output = logic.outputTransformNode("RoiPose")
    logic.roiNode = roi
    try:
        result = logic.register(volume, output)
        assert result.ok, result.reason
        assert_pose_close(world(output), truth)
        roi.SetCenter(500.0, 500.0, 0.0)
        before = world(output)
        _assert_refused_and_untouched(logic.register(volume, output), output, before, "does not overlap")
    finally:
        logic.roiNode = None


def test_display_visibility_switches_spots_and_model(logic, scene, axial_registered):
    spots = scene.GetFirstNodeByName(f"{SPOTS_NODE_PREFIX} (cruciate)")
    model = scene.GetFirstNodeByName(f"{FiducialModel.load('chic').name} tubes")
    logic.setDisplayVisibility(False, True)
    assert not spots.GetDisplayNode().GetVisibility() and model.GetDisplayNode().GetVisibility()
    logic.setDisplayVisibility(True, False)
    assert spots.GetDisplayNode().GetVisibility() and not model.GetDisplayNode().GetVisibility()
    logic.setDisplayVisibility(True, True)
