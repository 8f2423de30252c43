"""The Slicer logic's BRP robot connection: the same session as `serve`, driven by registrations in
the scene, against robot-sim; the panel as the operator (operator pace: nothing that moves the robot
before its button, every press in the audit trail); the CHICRobotLink node."""
import itertools
import json
import subprocess

import numpy as np
import pytest
import slicer
from support import WAIT_S, chic_track, rigid_about, wait_for

from CHICTracking.Logic.core.transforms import pose_difference
from CHICTracking.Logic.igtl.brp_procedure import Pace
from CHICTracking.Logic.mrml.logic import CHICTrackingLogic
from CHICTracking.Logic.mrml.volume import update_volume_from_slice, vtk_matrix_from_array
from CHICTracking.Logic.sim.robot_sim import RobotSim, RobotSimConfig
from CHICTracking.Logic.sim.sample_data import simulated_slice


@pytest.fixture
def brp():
    scene = slicer.vtkMRMLScene()
    truth = simulated_slice(seed=1).fiducial_to_scanner
    robot = RobotSim(truth, port=0, config=RobotSimConfig(protocol="brp", ack_delay_s=0.02, completion_delay_s=0.05,
                                                          move_s=0.2, travel_s=0.3))
    robot.start()
    logic = CHICTrackingLogic(scene)
    yield scene, logic, robot, truth
    logic.cleanup()
    robot.stop()
    scene.Clear(1)


def register_fresh(logic, volume, seed):
    """A new image of the still frame (new noise: a new acquisition), registered and applied."""
    update_volume_from_slice(volume, simulated_slice(seed=seed).image)
    result = logic.register(volume)
    assert result.ok, result.reason
    logic.processEvents()
    return result


def scene_with_target(scene, logic, truth):
    volume = scene.AddNewNodeByClass("vtkMRMLScalarVolumeNode", "Slice")
    target_node = scene.AddNewNodeByClass("vtkMRMLLinearTransformNode", "TargetToScanner")
    target = truth @ rigid_about([0, 0, 1], 1.0, [1.0, 0.5, 0.0])
    target_node.SetMatrixTransformToParent(vtk_matrix_from_array(target))
    logic.setCorrectionNodes(targetNode=target_node)
    return volume, target


def test_brp_session_runs_from_the_scene(brp):
    scene, logic, robot, truth = brp
    volume, target = scene_with_target(scene, logic, truth)
    logic.brpPace = Pace.AUTO   # a test: nobody presses the buttons
    logic.connect("robot", "127.0.0.1", robot.port, protocol="brp")
    seed = itertools.count(100)
    # Each registration is offered to the session: the first gated pose goes out as CLB.
    assert wait_for(lambda: register_fresh(logic, volume, next(seed)) and robot.calibration is not None, 2 * WAIT_S)
    clb = pose_difference(truth, robot.calibration)
    assert clb.distance_mm < 0.3 and clb.angle_deg < 1.0     # a tracked pose (noise: hundredths)
    # Then the target node's matrix as TGT, MOVE_TO_TARGET, and NPOS for fresh images.
    assert wait_for(lambda: register_fresh(logic, volume, next(seed)) and robot.events_of("npos-ack"), 2 * WAIT_S)
    np.testing.assert_allclose(robot.target, target, atol=1e-4)
    # the robot's ACK reaches the link after the robot logged it
    assert wait_for(lambda: (logic.processEvents() or True) and "acked 0" not in logic.robotLinkInfo().statistics)
    info = logic.robotLinkInfo()
    assert info.phase == "MOVE_TO_TARGET" and not info.faults and info.pace == "auto"
    assert "NPOS sent" in info.statistics
    link_node = scene.GetFirstNodeByName("CHICRobotLink")
    assert link_node is not None and link_node.GetAttribute("CHICTracking.StatusName") == "MOVE_TO_TARGET"
    assert scene.GetFirstNodeByName("CURRENT_POSITION") is not None

    # The operator's STOP: the robot halts and no NPOS follows.
    assert logic.robotCommand("STOP") == "STOP sent"
    assert wait_for(lambda: robot.phase == "STOP")
    sent = robot.events_of("recv")
    npos_before = len([e for e in sent if "NPOS_" in e.detail])
    for _ in range(3):
        register_fresh(logic, volume, next(seed))
    assert len([e for e in robot.events_of("recv") if "NPOS_" in e.detail]) == npos_before
    assert wait_for(lambda: (logic.processEvents() or True) and logic.robotLinkInfo().phase == "STOP")


def test_brp_is_for_the_robot_and_a_plain_robot_has_no_brp_panel(brp):
    scene, logic, robot, _ = brp
    with pytest.raises(ValueError):
        logic.connect("scanner", "127.0.0.1", robot.port, protocol="brp")
    assert logic.robotLinkInfo() is None
    assert logic.robotCommand("START_UP") == "the robot connection is not BRP"


def test_in_operator_pace_the_panel_approves_each_motion_phase_and_each_press_is_audited(brp, tmp_path):
    """The default pace: START_UP, TARGETING and MOVE_TO_TARGET reach the robot only after their
    button (robotCommand); CALIBRATION and PLANNING follow on their own; CHICRobotLink and the
    panel say what awaits approval; `history --audit` lists each approval with the target and pose."""
    from CHICTracking.Widget.panel_text import robot_panel_texts

    scene, logic, robot, truth = brp
    volume, target = scene_with_target(scene, logic, truth)
    db = tmp_path / "audit.sqlite"
    logic.setAuditDatabase(db)
    logic.connect("robot", "127.0.0.1", robot.port, protocol="brp")
    seed = itertools.count(500)

    def awaiting(phase):
        logic.processEvents()
        view = logic.robotLinkInfo()
        return view is not None and view.awaiting == phase

    def robot_phases():
        return [e.detail for e in robot.events_of("phase")]

    assert wait_for(lambda: awaiting("START_UP"))
    register_fresh(logic, volume, next(seed))
    assert robot_phases() == []                     # nothing reached the robot before the approval
    node = scene.GetFirstNodeByName("CHICRobotLink")
    assert node.GetAttribute("CHICTracking.StatusName") == "AWAITING_OPERATOR"
    assert "awaiting operator: START_UP" in node.GetText()
    texts = robot_panel_texts(logic.robotLinkInfo())
    assert texts.highlighted == "brpStartUpButton" and "AWAITING YOUR APPROVAL: START_UP" in texts.awaiting
    assert logic.robotCommand("MOVE_TO_TARGET").startswith("not awaiting MOVE_TO_TARGET")   # not this one

    assert logic.robotCommand("START_UP") == "START_UP sent: the robot initialises"
    # CALIBRATION (a pose passed the gates) and PLANNING on their own, then TARGETING waits
    assert wait_for(lambda: register_fresh(logic, volume, next(seed)) and awaiting("TARGETING"), 2 * WAIT_S)
    # the robot logs a phase just after it tells us: its log may trail what we heard
    assert wait_for(lambda: robot_phases() == ["START_UP", "CALIBRATION", "PLANNING"]), robot_phases()
    assert robot.calibration is not None and robot.target is None
    texts = robot_panel_texts(logic.robotLinkInfo())
    button = dict(texts.buttons)["brpTargetingButton"]
    assert texts.highlighted == "brpTargetingButton" and f"R {target[0, 3]:.1f} A {target[1, 3]:.1f}" in button

    assert logic.robotCommand("TARGETING") == "TARGETING approved"
    assert wait_for(lambda: register_fresh(logic, volume, next(seed)) and awaiting("MOVE_TO_TARGET"), 2 * WAIT_S)
    np.testing.assert_allclose(robot.target, target, atol=1e-4)
    assert "MOVE_TO_TARGET" not in robot_phases()   # the robot travelled; the insertion waits
    for _ in range(3):
        register_fresh(logic, volume, next(seed))
    assert "MOVE_TO_TARGET" not in robot_phases() and not robot.events_of("npos-ack")

    assert logic.robotCommand("MOVE_TO_TARGET") == "MOVE_TO_TARGET approved"
    assert wait_for(lambda: register_fresh(logic, volume, next(seed)) and robot.events_of("npos-ack"), 2 * WAIT_S)
    assert robot.start_ups == 1

    logic.setAuditDatabase(None)   # writes what is queued
    out = subprocess.run(chic_track("history", "--db", str(db), "--audit", "--json"), capture_output=True,
                         text=True, timeout=60, check=True).stdout
    rows = [json.loads(line) for line in out.splitlines()]
    approvals = [r for r in rows if r["action"] == "operator" and r["outcome"] == "approved"]
    assert [r["identity"] for r in approvals] == ["START_UP", "TARGETING", "MOVE_TO_TARGET"]
    assert all(r["peer"].startswith("Slicer panel (") and "approved " + r["identity"] in r["reason"]
               for r in approvals)
    assert f"{target[0, 3]:.4f}" in approvals[1]["reason"] and "pose [[" in approvals[2]["reason"]
    refused = [r for r in rows if r["action"] == "operator" and r["outcome"] == "refused"]
    assert [r["identity"] for r in refused] == ["MOVE_TO_TARGET"]   # pressed too early
