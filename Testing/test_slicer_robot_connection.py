"""The robot connections on a real vtkMRMLScene: the plain and the BRP robot behind one interface (what
the logic asks of either, disconnected), a plain robot connected takes the Correction node, and asking
for the other protocol replaces the robot's connection (real sockets, robot-sim for BRP)."""
import types

import numpy as np
import pytest
import slicer
from support import wait_for

from CHICTracking.Logic.core.errors import ConfigurationError
from CHICTracking.Logic.igtl.audit import AuditTrail
from CHICTracking.Logic.igtl.brp_procedure import OperatorCommand, Pace
from CHICTracking.Logic.igtl.robot_reports import RobotProtocol
from CHICTracking.Logic.igtl.transport import IGTLServer
from CHICTracking.Logic.mrml.brp_link import BRPConnection
from CHICTracking.Logic.mrml.robot_connection import Connections, PlainRobotConnection
from CHICTracking.Logic.mrml.status_node import write_status
from CHICTracking.Logic.sim.robot_sim import RobotSim, RobotSimConfig
from CHICTracking.Logic.sim.sample_data import simulated_slice


@pytest.fixture
def scene():
    s = slicer.vtkMRMLScene()
    yield s
    s.Clear(1)


def connections(scene):
    return Connections(scene, lambda *status: write_status(scene, *status), AuditTrail(),
                       lambda role, name, peer: peer)


@pytest.mark.parametrize("make", [lambda scene: PlainRobotConnection(scene, "CHICRobot"),
                                  lambda scene: BRPConnection(scene, lambda *status: None)],
                         ids=["plain", "brp"])
def test_either_robot_answers_the_same_questions_when_disconnected(scene, make):
    robot = make(scene)
    assert robot.state == "disconnected" and not robot.travelling
    assert not robot.correction_written(np.eye(4), np.eye(4), None)
    assert robot.offer_slice(None, lambda: None) is False
    robot.on_target(None)
    decision = robot.command(OperatorCommand.STOP)
    assert not decision.accepted and decision.text
    view = robot.view()
    assert (view is None) if robot.protocol is RobotProtocol.PLAIN else (view.phase == "DISCONNECTED")


def test_a_connected_plain_robot_takes_the_correction_and_brp_replaces_it(scene):
    links = connections(scene)
    plain_robot = IGTLServer("127.0.0.1", 0)
    port = plain_robot.start()
    truth = simulated_slice(seed=1).fiducial_to_scanner
    brp_robot = RobotSim(truth, port=0, config=RobotSimConfig(protocol="brp"))
    brp_robot.start()
    try:
        links.connect("robot", "127.0.0.1", port, [], False, RobotProtocol.PLAIN, Pace.OPERATOR)
        assert wait_for(lambda: plain_robot.client_count() == 1)
        assert links.robot.protocol is RobotProtocol.PLAIN
        refused = types.SimpleNamespace(pose=None, acquired_time=0.0)   # a slice whose pose completes no sample
        assert links.robot.correction_written(np.eye(4), np.eye(4), refused) and links.robot.accuracy.pending

        links.connect("robot", "127.0.0.1", brp_robot.port, [], False, RobotProtocol.BRP, Pace.OPERATOR)
        assert links.robot.protocol is RobotProtocol.BRP
        assert not links.robot.correction_written(np.eye(4), np.eye(4), None)
        assert wait_for(lambda: plain_robot.client_count() == 0)   # the plain connection was closed
    finally:
        links.close()
        plain_robot.stop()
        brp_robot.stop()
    assert links.state("robot") == "disconnected"


def test_brp_is_for_the_robot_only(scene):
    with pytest.raises(ConfigurationError, match="BRP is for the robot"):
        connections(scene).connect("scanner", "127.0.0.1", 1, [], False, RobotProtocol.BRP, Pace.OPERATOR)
    with pytest.raises(ConfigurationError, match="unknown connection"):
        connections(scene).connect("printer", "127.0.0.1", 1, [], False, RobotProtocol.PLAIN, Pace.OPERATOR)
