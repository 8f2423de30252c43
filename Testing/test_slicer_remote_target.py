"""The module's own target against a remote one (built-in connection, real TCP): the Correction
panel's target node shows who set it last, and a TargetToScanner from a connection is refused while
the operator's own target is set, unless the operator allows remote targets."""

import numpy as np
import pytest
import slicer
from support.slicer_scene import pump

from CHICTracking.Logic.igtl.messages import TransformMessage
from CHICTracking.Logic.igtl.transport import IGTLServer
from CHICTracking.Logic.mrml.connections import openigtlinkif_available
from CHICTracking.Logic.mrml.logic import OPERATOR, CHICTrackingLogic
from CHICTracking.Logic.mrml.volume import set_world_matrix, world_matrix


def moved(mm):
    m = np.eye(4)
    m[:3, 3] = [mm, 2.0 * mm, 0.0]
    return m


@pytest.fixture
def robot_and_logic():
    assert not openigtlinkif_available()
    scene = slicer.vtkMRMLScene()
    robot = IGTLServer("127.0.0.1", 0)
    port = robot.start()
    logic = CHICTrackingLogic(scene)
    logic.connect("robot", "127.0.0.1", port)
    assert pump(logic, lambda: robot.client_count() == 1)
    yield scene, logic, robot, port
    logic.cleanup()
    robot.stop()
    scene.Clear(1)


def remote_target(logic, robot, matrix, then):
    robot.broadcast(TransformMessage(matrix, device_name="TargetToScanner"))
    assert pump(logic, then)


def test_a_remote_target_is_refused_while_the_operators_own_target_is_set(robot_and_logic):
    scene, logic, robot, port = robot_and_logic
    target = logic.outputTransformNode("TargetToScanner")
    logic.setCorrectionNodes(targetNode=target)
    set_world_matrix(target, moved(1.0))                  # the operator sets the target
    assert logic.targetOwner == OPERATOR

    remote_target(logic, robot, moved(5.0), lambda: logic.remoteTargetRefusal)
    assert f"from 127.0.0.1:{port} (robot connection) refused" in logic.remoteTargetRefusal
    np.testing.assert_allclose(world_matrix(target), moved(1.0), atol=1e-6)
    assert logic.targetOwner == OPERATOR

    logic.allowRemoteTarget = True                        # the operator accepts remote targets
    remote_target(logic, robot, moved(5.0), lambda: logic.targetOwner != OPERATOR)
    assert logic.targetOwner == f"127.0.0.1:{port} (robot connection)"
    np.testing.assert_allclose(world_matrix(target), moved(5.0), atol=1e-5)

    logic.allowRemoteTarget = False
    # the target is the remote peer's now, so that peer (or another) may move it on
    remote_target(logic, robot, moved(6.0), lambda: abs(world_matrix(target)[0, 3] - 6.0) < 1e-5)
    set_world_matrix(target, moved(2.0))                  # the operator takes it back
    assert logic.targetOwner == OPERATOR


def test_a_target_node_a_connection_created_belongs_to_that_connection(robot_and_logic):
    scene, logic, robot, port = robot_and_logic
    remote_target(logic, robot, moved(3.0), lambda: scene.GetFirstNodeByName("TargetToScanner") is not None)
    logic.setCorrectionNodes(targetNode=scene.GetFirstNodeByName("TargetToScanner"))
    assert logic.targetOwner == f"127.0.0.1:{port} (robot connection)"
    remote_target(logic, robot, moved(4.0), lambda: abs(world_matrix(
        scene.GetFirstNodeByName("TargetToScanner"))[0, 3] - 4.0) < 1e-5)
    assert not logic.remoteTargetRefusal
