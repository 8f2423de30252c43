"""Requested against reached in the Slicer logic, on real MRML nodes with robot-sim over loopback
(plain and BRP): the frame imaged where the robot put it, each image registered in the scene; every
sample the robot's connection emitted is in the facade's record and is a row of the CHICRobotAccuracy
table, with the same cells as history's CSV row of it."""
import numpy as np
import pytest
import slicer
from support import WAIT_S, wait_for

from CHICTracking.Logic.core.fiducial_model import FiducialModel
from CHICTracking.Logic.core.simulate import SimulationOptions, simulate_slice, standard_geometry
from CHICTracking.Logic.igtl.brp_procedure import Pace
from CHICTracking.Logic.mrml.accuracy import COLUMNS, TEXT_COLUMNS
from CHICTracking.Logic.mrml.logic import CHICTrackingLogic
from CHICTracking.Logic.mrml.volume import set_world_matrix, update_volume_from_slice
from CHICTracking.Logic.sim.demo import demo_poses
from CHICTracking.Logic.sim.robot_sim import MotionModel, RobotSim, RobotSimConfig
from CHICTracking.Logic.tracking.pipeline import PipelineConfig
from CHICTracking.Logic.tracking.robot_accuracy import sample_record, table_cells

MOTION = MotionModel(gain_error=0.2, noise_mm=0.05, noise_deg=0.05)


def _rows(table_node) -> list[dict]:
    table = table_node.GetTable()
    return [{name: (table.GetColumnByName(name).GetValue(row)) for name in COLUMNS}
            for row in range(table.GetNumberOfRows())]


def _same(name, cell, value) -> bool:
    if name in TEXT_COLUMNS:
        return str(cell) == ("" if value is None else str(value))
    value = np.nan if value is None else float(value)
    return (np.isnan(cell) and np.isnan(value)) or cell == pytest.approx(value, rel=1e-12)


@pytest.mark.parametrize("protocol", ["plain", "brp"])
def test_the_table_shows_the_samples_the_robot_connection_emitted(protocol):
    scene = slicer.vtkMRMLScene()
    geometry = standard_geometry()
    poses = demo_poses(geometry)
    robot = RobotSim(poses.start, port=0, config=RobotSimConfig(protocol=protocol, motion=MOTION, seed=5,
                                                                ack_delay_s=0.02, completion_delay_s=0.05,
                                                                move_s=0.2, travel_s=0.0))
    robot.start()
    # the image-age gate allows what a loaded machine takes between an image and its last check
    logic = CHICTrackingLogic(scene, PipelineConfig(max_image_age_s=WAIT_S))
    logic.brpPace = Pace.AUTO   # a test: nobody presses the buttons
    model, rng = FiducialModel.load("chic"), np.random.default_rng(5)
    volume = scene.AddNewNodeByClass("vtkMRMLScalarVolumeNode", "ScannerSlice")
    target = logic.outputTransformNode("TargetToScanner")
    set_world_matrix(target, poses.target)
    logic.setCorrectionNodes(targetNode=target)
    try:
        logic.connect("robot", "127.0.0.1", robot.port, protocol=protocol)
        recorder = logic.links.robot.accuracy
        emitted, recorded = [], recorder.on_sample
        recorder.on_sample = lambda sample: (emitted.append(sample), recorded(sample))

        def image_where_the_robot_is() -> bool:
            update_volume_from_slice(volume, simulate_slice(model, robot.pose, geometry, SimulationOptions(), rng))
            logic.register(volume)
            logic.processEvents()
            return len(emitted) >= 2

        assert wait_for(image_where_the_robot_is, 3 * WAIT_S), (len(emitted), robot.moves)
    finally:
        logic.cleanup()
        robot.stop()
    assert logic.accuracySamples == emitted
    rows = _rows(logic.accuracyTable.tableNode)
    assert len(rows) == len(emitted)
    for row, sample in zip(rows, emitted, strict=True):
        expected = table_cells({"session_id": None, **sample_record(sample)})
        mismatched = {name: (row[name], expected[name]) for name in COLUMNS
                      if not _same(name, row[name], expected[name])}
        assert not mismatched, mismatched
        assert row["protocol"] == protocol
        assert np.isfinite(row["tracked_target_mm"])   # the tool's tip at the target: the plan's tool
    assert logic.accuracySummary().count == len(emitted)
    scene.Clear(1)


def test_a_tool_chosen_after_the_robot_connected_is_where_the_samples_are_measured(tmp_path):
    scene = slicer.vtkMRMLScene()
    poses = demo_poses(standard_geometry())
    robot = RobotSim(poses.start, port=0, config=RobotSimConfig(protocol="plain", seed=5))
    robot.start()
    logic = CHICTrackingLogic(scene)
    target = logic.outputTransformNode("TargetToScanner")
    set_world_matrix(target, poses.target)
    logic.setCorrectionNodes(targetNode=target)
    tool = tmp_path / "long_needle.json"
    tool.write_text('{"name": "long_needle", "tip_mm": [0.0, 0.0, 50.0], "axis": [0.0, 0.0, 1.0]}')
    try:
        logic.connect("robot", "127.0.0.1", robot.port, protocol="plain")
        recorder = logic.links.robot.accuracy
        assert tuple(recorder.target_point.position_mm) == (0.0, 0.0, 0.0)   # the frame's bore
        logic.plan.setTool(str(tool))
        set_world_matrix(target, poses.target)   # written again, as the plan writes it for the new tool
        assert tuple(recorder.target_point.position_mm) == (0.0, 0.0, 50.0)
    finally:
        logic.cleanup()
        robot.stop()
