"""Matrices from the wire must be rigid (core.transforms.require_rigid): a robot's CURRENT_POSITION,
REACHABLE_TARGET or ACK echo that is not is dropped, counted, logged, reported in CHICRobotLink and
never forwarded; a TargetToScanner that is not is answered BAD_TARGET to its sender and sets
nothing."""
import logging
import time
from types import SimpleNamespace

import numpy as np
import pytest
from support import WAIT_S, rigid_about, wait_for

from CHICTracking.Logic.core.errors import PoseError
from CHICTracking.Logic.core.simulate import SimulationOptions, simulate_slice, standard_geometry
from CHICTracking.Logic.igtl.brp_procedure import Pace
from CHICTracking.Logic.igtl.brp_protocol import BRPTimeouts
from CHICTracking.Logic.igtl.brp_session import BRPSession, BRPSettings
from CHICTracking.Logic.igtl.messages import StatusMessage, StringMessage, TransformMessage, image_message_from_slice
from CHICTracking.Logic.igtl.robot_link import RobotLinkSpec
from CHICTracking.Logic.igtl.robot_reports import RobotCallbacks
from CHICTracking.Logic.igtl.tracking_server import TrackingServer
from CHICTracking.Logic.igtl.transport import IGTLClient, IGTLServer
from CHICTracking.Logic.sim.demo import demo_poses
from CHICTracking.Logic.sim.robot_sim import RobotSim
from CHICTracking.Logic.tracking.pipeline import TrackingPipeline

GEOMETRY = standard_geometry()
_POSES = demo_poses(GEOMETRY)
TARGET, START = _POSES.target, _POSES.start
MOVED = START @ rigid_about([0.0, 1.0, 0.0], 3.0, [1.5, 0.0, -0.5])


def garbage_1e28():
    m = np.full((4, 4), 1e28)   # finite in float32, so it survives the wire
    m[3] = [0.0, 0.0, 0.0, 1.0]
    return m


def scaled_rotation(pose, factor=1.01):
    m = np.array(pose, dtype=float)
    m[:3, :3] *= factor
    return m


def with_nan(pose):
    m = np.array(pose, dtype=float)
    m[1, 2] = np.nan
    return m


def far_away(pose, mm=1e12):
    m = np.array(pose, dtype=float)   # rigid and finite in float32: only the 10 m bound refuses it
    m[:3, 3] = mm
    return m


def drain(client, into):
    while (received := client.receive(timeout=0)) is not None:
        into.append(received.message)
    return into


def named(messages, name):
    return [m for m in messages if m.device_name == name]


# -- plain robot: CURRENT_POSITION -------------------------------------------------------------

@pytest.fixture
def plain_loop():
    robot = RobotSim(START, port=0)
    robot.start()
    server = TrackingServer(TrackingPipeline(), port=0, robot=RobotLinkSpec("plain", "127.0.0.1", robot.port))
    link = server.robot
    server.start()
    operator = IGTLClient(queue_size=1024)
    operator.connect("127.0.0.1", server.port)
    assert wait_for(lambda: link.connected and server.server.client_count() == 1)
    yield robot, link, server, operator
    operator.close()
    server.stop()
    robot.stop()


def test_invalid_current_positions_dropped_counted_reported_valid_one_forwarded(plain_loop, caplog):
    robot, link, server, operator = plain_loop
    caplog.set_level(logging.WARNING, logger="CHICTracking.Logic.igtl.robot_reports")
    assert wait_for(lambda: link.robot_position is not None)   # the robot's report on connect
    for bad in (garbage_1e28(), scaled_rotation(MOVED), with_nan(MOVED)):
        robot.server.broadcast(TransformMessage(bad, device_name="CURRENT_POSITION"))
    robot.server.broadcast(TransformMessage(MOVED, device_name="CURRENT_POSITION"))
    got = []
    # one connection keeps the robot's order: when MOVED is through, so are the three before it
    assert wait_for(lambda: any(np.allclose(m.matrix, MOVED, atol=1e-5)
                                for m in named(drain(operator, got), "CURRENT_POSITION")))
    assert link.invalid_matrices == 3
    # the report on connect (START) may have reached the operator too, if it connected first
    forwarded = [m.matrix for m in named(got, "CURRENT_POSITION") if not np.allclose(m.matrix, START, atol=1e-5)]
    assert len(forwarded) == 1
    np.testing.assert_allclose(forwarded[0], MOVED, atol=1e-5)
    np.testing.assert_allclose(link.robot_position, MOVED, atol=1e-5)

    (report,) = [s for s in named(got, "CHICRobotLink") if "invalid" in s.status_string]
    assert report.code == 1 and report.error_name == "CONNECTED"
    assert "1 invalid robot matrix dropped (last: robot CURRENT_POSITION rotation is not orthonormal" in (
        report.status_string)
    warnings = [r.getMessage() for r in caplog.records if "invalid robot matrices" in r.getMessage()]
    assert len(warnings) == 1 and "not orthonormal" in warnings[0]   # a line a minute per device name

    robot.stop()   # the next link state carries the count
    assert wait_for(lambda: any("3 invalid robot matrices dropped (last: robot CURRENT_POSITION has a "
                                "non-finite entry)" in s.status_string
                                for s in named(drain(operator, got), "CHICRobotLink")))


# -- BRP: REACHABLE_TARGET, CURRENT_POSITION, ACK echoes ---------------------------------------

class EchoRobot:
    """A BRP robot in a few lines: every CMD is acknowledged, entered and (but PLANNING and
    CALIBRATION, as the reference robot) completed at once, every CLB/TGT TRANSFORM is echoed as
    ACK with the matrix `echo` makes of it, then its STATUS follows."""

    def __init__(self, echo=lambda matrix: matrix):
        self.echo = echo
        self.server = IGTLServer("127.0.0.1", 0, on_message=self._received)
        self.server.start()

    def _received(self, conn, received):
        m = received.message
        if m.message_type == "STRING" and m.device_name.startswith("CMD_"):
            self.server.send(conn, StringMessage(m.string, device_name="ACK_" + m.device_name[4:]))
            self.server.send(conn, StatusMessage(1, 0, m.string, "entered", device_name="CURRENT_STATUS"))
            if m.string not in ("PLANNING", "CALIBRATION"):
                self.server.send(conn, StatusMessage(1, 0, "", "", device_name=m.string))
        elif m.message_type == "TRANSFORM" and m.device_name[:4] in ("CLB_", "TGT_"):
            self.server.send(conn, TransformMessage(self.echo(m.matrix), device_name="ACK_" + m.device_name[4:]))
            status = "CALIBRATION" if m.device_name.startswith("CLB_") else "TARGET"
            self.server.send(conn, StatusMessage(1, 0, status, "ok", device_name=status))


@pytest.fixture
def brp():
    made = []

    def make(echo=lambda matrix: matrix, ack_s=WAIT_S):
        """`ack_s`: how long the session waits for an ACK -- only a test that wants the fault shortens it."""
        robot = EchoRobot(echo)
        reports_seen, forwarded = [], []
        link = BRPSession("127.0.0.1", robot.server.port,
                          RobotCallbacks(lambda state: reports_seen.append((state.code, state.name, state.text)),
                                         forwarded.append),
                          BRPSettings(timeouts=BRPTimeouts(ack_s=ack_s), pace=Pace.AUTO, fault_retry_s=5.0))
        link.reports_seen, link.forwarded = reports_seen, forwarded
        link.start()
        made.append((robot, link))
        assert wait_for(lambda: "START_UP" in link.protocol_state.completed)   # then it waits for a pose
        return robot, link

    yield make
    for robot, link in made:
        link.stop()
        robot.server.stop()


def test_brp_invalid_robot_poses_dropped_valid_one_kept_and_forwarded(brp):
    robot, link = brp()
    robot.server.broadcast(TransformMessage(scaled_rotation(TARGET, 0.98), device_name="REACHABLE_TARGET"))
    robot.server.broadcast(TransformMessage(garbage_1e28(), device_name="CURRENT_POSITION"))
    robot.server.broadcast(TransformMessage(TARGET, device_name="REACHABLE_TARGET"))
    assert wait_for(lambda: link.forwarded)
    assert link.invalid_matrices == 2 and link.robot_position is None
    assert [m.device_name for m in link.forwarded] == ["REACHABLE_TARGET"]
    np.testing.assert_allclose(link.forwarded[0].matrix, TARGET, atol=1e-5)
    assert link.reachable_target is None   # no TGT was sent: not the target's (BRPRobotComm sends one after CLB)
    # the current state, told again with each drop (once a minute per device name)
    first, second = [r for r in link.reports_seen if "invalid" in r[2]]
    assert first[:2] == second[:2] == (1, "START_UP")
    assert "1 invalid robot matrix dropped (last: robot REACHABLE_TARGET rotation is not orthonormal" in first[2]
    assert "2 invalid robot matrices dropped (last: robot CURRENT_POSITION" in second[2]


def test_brp_ack_echo_that_is_not_rigid_is_no_echo(brp):
    # the echo robot answers at once: 2 s is what a loaded machine needs for the START_UP's ACK
    robot, link = brp(echo=lambda matrix: scaled_rotation(matrix), ack_s=2.0)
    # a gated pose: the session calibrates
    link.offer(SimpleNamespace(pose=START, acting_pose=START, robot_ok=False, acquired_time=0.0, result=None))
    assert wait_for(lambda: link.faults)
    assert link.invalid_matrices == 1 and link.calibration is None
    assert "no ACK_0003 for CLB_0003 within 2000 ms" in link.faults[0]
    texts = [text for _, _, text in link.reports_seen]
    assert any("robot ACK_0003 rotation is not orthonormal" in text for text in texts)
    assert link.reports_seen[-1][:2] == (2, "FAULT")


def test_brp_rigid_ack_echo_calibrates(brp):
    robot, link = brp()
    link.offer(SimpleNamespace(pose=START, acting_pose=START, robot_ok=False, acquired_time=0.0, result=None))
    assert wait_for(lambda: link.calibration is not None)
    assert link.invalid_matrices == 0 and not link.faults


# -- TargetToScanner ---------------------------------------------------------------------------

@pytest.fixture
def served():
    server = TrackingServer(TrackingPipeline(), port=0)
    server.start()
    sender, other = IGTLClient(queue_size=256), IGTLClient(queue_size=256)
    sender.connect("127.0.0.1", server.port)
    other.connect("127.0.0.1", server.port)
    assert wait_for(lambda: server.server.client_count() == 2)
    yield server, sender, other
    sender.close()
    other.close()
    server.stop()


@pytest.mark.parametrize("bad, reason", [
    (scaled_rotation(TARGET), "not orthonormal"),
    (with_nan(TARGET), "non-finite"),
    (TARGET @ np.diag([1.0, 1.0, -1.0, 1.0]), "reflection"),
    (far_away(TARGET), "beyond 10 m"),
])
def test_non_rigid_target_answered_bad_target_and_sets_nothing(served, bad, reason, caplog):
    server, sender, other = served
    caplog.set_level(logging.WARNING, logger="CHICTracking.Logic.igtl.audit")   # refused targets are audited
    sender.send(TransformMessage(bad, device_name="TargetToScanner"))
    got = []
    assert wait_for(lambda: named(drain(sender, got), "CHICStatus"))
    (status,) = named(got, "CHICStatus")
    assert (status.code, status.error_name) == (10, "BAD_TARGET") and reason in status.status_string
    assert server.pipeline.target is None
    assert any("target refused from" in r.getMessage() and reason in r.getMessage() for r in caplog.records)
    assert sender.connection is not None and not sender.connection.closed   # an answer, not a hang-up

    image = simulate_slice("chic", START, GEOMETRY, SimulationOptions(), np.random.default_rng(0))
    sender.send(image_message_from_slice(image, device_name="Slice"))
    end = time.monotonic() + 30.0
    while time.monotonic() < end and len(named(got, "CHICStatus")) < 2:
        drain(sender, got)
        time.sleep(0.02)
    tracked = named(got, "CHICStatus")[1]
    assert tracked.code == 1 and named(got, "FiducialToScanner") and not named(got, "Correction")
    others = drain(other, [])
    assert not [s for s in named(others, "CHICStatus") if s.error_name == "BAD_TARGET"]   # to its sender only


def test_target_with_last_row_0011_refused_previous_kept():
    # a TRANSFORM carries 12 numbers, so this last row cannot come over the wire; the module and
    # other callers hand matrices to set_target directly
    pipeline = TrackingPipeline()
    pipeline.set_target(TARGET)
    bad = np.array(TARGET)
    bad[3] = [0.0, 0.0, 1.0, 1.0]
    with pytest.raises(PoseError, match="last row"):
        pipeline.set_target(bad)
    np.testing.assert_allclose(pipeline.target, TARGET)
