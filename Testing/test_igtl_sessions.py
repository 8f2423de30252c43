"""Robot sessions against robot-sim, plain and BRP: the full loop, a robot that does not ACK,
a gate refusal, a robot that disconnects mid-move. Real registration of simulated slices; the
scanner simulator images the fiducial where the robot put it."""
import time
from types import SimpleNamespace

import numpy as np
import pytest
from support import wait_for
from support.loops import EVERY_POSE, GEOMETRY, PHASES, START, TARGET, Loop, moving

from CHICTracking.Logic.core.transforms import pose_difference
from CHICTracking.Logic.igtl import plain_robot
from CHICTracking.Logic.igtl.brp_protocol import BRPTimeouts
from CHICTracking.Logic.igtl.messages import StatusMessage, TransformMessage
from CHICTracking.Logic.igtl.robot_reports import RobotRefusal
from CHICTracking.Logic.igtl.transport import IGTLClient, IGTLServer
from CHICTracking.Logic.sim.robot_sim import RobotSim, RobotSimConfig
from CHICTracking.Logic.sim.scanner_sim import ScannerSim, Trajectory
from CHICTracking.Logic.tracking.pipeline import PipelineConfig


@pytest.fixture
def loops():
    made = []

    def make(*args, **kwargs):
        loop = Loop(*args, **kwargs)
        made.append(loop)
        return loop

    yield make
    for loop in made:
        loop.close()


def test_plain_closed_loop_reaches_target(loops):
    loop = loops("plain")
    loop.target()
    start_mm = pose_difference(loop.robot.pose, TARGET).distance_mm
    # the robot takes a correction on its own connection, after the operator heard its slice's verdict
    assert loop.frames_until(lambda: loop.robot.moves >= 1), loop.server.stats
    assert loop.link.sent >= 1
    difference = pose_difference(loop.robot.pose, TARGET)
    end_mm, end_deg = difference.distance_mm, difference.angle_deg
    assert end_mm < 0.5 and end_deg < 0.5 and start_mm > 2.5
    statuses = loop.received("CHICStatus")
    assert any("robot: Correction sent" in s.status_string for s in statuses)
    links = loop.received("CHICRobotLink")
    assert links and links[0].error_name == "CONNECTED"
    # where the robot last said it is (robot -> link -> server -> operator), once it has arrived
    assert wait_for(lambda: (positions := loop.received("CURRENT_POSITION"))
                    and np.allclose(positions[-1].matrix, loop.robot.pose, atol=1e-4))


def test_plain_loop_holds_what_is_within_tolerance_and_publishes_the_fused_pose(loops):
    """From 3 mm / 2 deg off: a few corrections reach the robot, then the frame is within the deadband
    and every later correction is held (CHICStatus 1 HELD, with its figures) while the still frame's
    slices are fused: FiducialToScannerFused goes out beside each FiducialToScanner, stamped alike
    (on the wire its first 20 bytes, FiducialToScannerFus),
    and the fusion started again after every correction the robot was sent."""
    loop = loops("plain")
    loop.target()
    loop.frames(24)
    assert 1 <= loop.robot.moves <= 6, loop.robot.moves
    statuses = loop.received("CHICStatus")
    assert statuses[-1].error_name == "HELD" and statuses[-1].code == 1, statuses[-1].status_string
    assert "within tolerance" in statuses[-1].status_string and "fused" in statuses[-1].status_string
    assert loop.server.stats.held >= 1 and loop.server.stats.robot_sent == loop.link.sent
    fused = loop.received("FiducialToScannerFus")
    single = {round(m.timestamp, 4) for m in loop.received("FiducialToScanner")}
    assert fused and {round(m.timestamp, 4) for m in fused} <= single
    resets = loop.server.pipeline.loop_statistics.resets
    # the fusion starts again after each correction, on the first still slice after it
    assert resets.get("correction sent", 0) >= loop.link.sent - 1
    assert pose_difference(fused[-1].matrix, loop.robot.pose).distance_mm < 0.1


def test_robot_sim_ignores_corrections_measured_before_its_last_move():
    robot = RobotSim(START, port=0)
    robot.start()
    client = IGTLClient()
    try:
        client.connect("127.0.0.1", robot.port)
        step = np.eye(4)
        step[0, 3] = 1.0
        measured = time.time()
        client.send(TransformMessage(step, device_name="Correction", timestamp=measured))
        assert wait_for(lambda: robot.moves == 1)
        client.send(TransformMessage(step, device_name="Correction", timestamp=robot.last_move_time + 0.01))
        assert wait_for(lambda: robot.events_of("stale"))
        assert robot.moves == 1
        moved_mm = pose_difference(START, robot.pose).distance_mm
        assert 0.8 < moved_mm < 1.3   # 1 mm with the 5 % gain error and noise
        client.send(TransformMessage(step, device_name="Correction", timestamp=time.time() + 0.1))
        assert wait_for(lambda: robot.moves == 2)
    finally:
        client.close()
        robot.stop()


def _offered(acquired_s):
    """What the pipeline hands the robot link: an accepted pose and its correction (identity)."""
    return SimpleNamespace(pose=np.eye(4), acquired_time=acquired_s, result=None, robot_ok=True,
                           correction=SimpleNamespace(matrix=np.eye(4)), acting_pose=np.eye(4))


def test_plain_link_waits_for_the_robot_to_finish_the_last_correction(monkeypatch):
    """A robot that answers its Corrections gets the next only once it answered the last and from an
    image acquired after that one settled; one silent for ANSWER_WAIT_S is sent the next."""
    answer = [True]
    corrections = []

    def robot(conn, received):
        if received.message.device_name == "Correction":
            corrections.append(received.message)
            if answer[0]:
                server.send(conn, StatusMessage(1, 0, "MOVED", "", device_name="CURRENT_STATUS"))

    server = IGTLServer("127.0.0.1", 0, on_message=robot)
    server.start()
    link = plain_robot.PlainRobotLink("127.0.0.1", server.port)
    try:
        link.start()
        assert wait_for(lambda: link.connected)
        assert link.offer(_offered(time.time())).ok   # it has not answered anything yet: no wait
        assert wait_for(lambda: link.robot_status is not None)
        before = link.offer(_offered(time.time() - 1.0))   # an image of before that move
        assert before.kind is RobotRefusal.AWAITING_ROBOT and "settled" in before.reason
        answer[0] = False
        assert link.offer(_offered(time.time() + 1.0)).ok   # after it: its sample, then the next move
        assert link.accuracy.samples == 1
        monkeypatch.setattr(plain_robot, "ANSWER_WAIT_S", 600.0)
        unanswered = link.offer(_offered(time.time() + 2.0))
        assert unanswered.kind is RobotRefusal.AWAITING_ROBOT and "not answered" in unanswered.reason
        assert unanswered.code == 13
        monkeypatch.setattr(plain_robot, "ANSWER_WAIT_S", 0.0)   # silent for longer than it is given
        assert link.offer(_offered(time.time() + 3.0)).ok and link.unanswered == 1
        assert wait_for(lambda: len(corrections) == 3)
    finally:
        link.stop()
        server.stop()


def test_plain_gate_refusal_keeps_robot_still(loops):
    loop = loops("plain", pipeline_config=PipelineConfig(max_translation_mm=1.0))
    loop.target()
    loop.frames(4)
    assert loop.robot.moves == 0 and not loop.robot.events_of("recv")
    # BUSY (6) answers a skipped image; of 4 images at least 2 are tracked, and each is refused
    tracked = [s for s in loop.received("CHICStatus") if s.code != 6]
    assert len(tracked) >= 2 and all(s.code == 8 for s in tracked)
    assert loop.received("Correction")   # clients still see the correction that was refused


def test_plain_robot_down_is_refused_at_the_link(loops):
    loop = loops("plain")
    loop.robot.stop()
    assert wait_for(lambda: not loop.link.connected)
    loop.target()
    loop.scanner.close()   # no robot to follow: image the fiducial standing still
    loop.scanner = ScannerSim("127.0.0.1", loop.server.port, rate_hz=20.0,
                              trajectory=Trajectory(START, 0.0, 0.0), geometry=GEOMETRY)
    loop.scanner.connect()
    loop.frames(3)
    statuses = [s for s in loop.received("CHICStatus") if s.code != 6]
    assert len(statuses) >= 2 and all(s.code == 13 and "robot link" in s.status_string for s in statuses)


def test_plain_robot_in_manual_mode_gets_nothing(loops):
    loop = loops("plain")
    loop.target()
    loop.robot.server.broadcast(StatusMessage(14, 0, "MANUAL", "operator took over", device_name="CURRENT_STATUS"))
    assert wait_for(lambda: loop.link.robot_status is not None and loop.link.robot_status.code == 14)
    loop.frames(3)
    assert loop.robot.moves == 0
    refusals = [s for s in loop.received("CHICStatus") if s.code not in (1, 6)]
    assert refusals and all(s.code == 14 and "MANUAL" in s.status_string for s in refusals)


def brp_loop(loops, robot=None, link=None, **kwargs):
    """A BRP loop with fast robot delays and a short travel (unless `robot` says otherwise) and the
    default session in auto pace."""
    fast = dict(ack_delay_s=0.05, completion_delay_s=0.1, move_s=0.3, travel_s=0.5)
    config = RobotSimConfig(protocol="brp", **{**fast, **(robot or {})})
    return loops("brp", robot_config=config, link_kwargs=link, **kwargs)


def commands(loop):
    """The robot's log of what it received, in order: CMD phases and transfer kinds."""
    return [e.detail for e in loop.robot.events_of("recv")]


def test_brp_full_session(loops):
    loop = brp_loop(loops)
    loop.frames(2)   # a gated pose for CALIBRATION
    # the robot keeps the CLB, then its STATUS CALIBRATION tells the link it was accepted
    assert wait_for(lambda: loop.robot.calibration is not None and loop.link.calibration is not None)
    np.testing.assert_allclose(loop.robot.calibration, loop.link.calibration, atol=1e-5)
    loop.target()
    assert wait_for(lambda: moving(loop))
    phases = [e.detail for e in loop.robot.events_of("phase") if e.detail in PHASES]
    # in the order every robot takes (CALIBRATION before PLANNING); a MOVE_TO_TARGET the travelling
    # robot was not ready for goes back through TARGETING
    assert phases[:4] == ["START_UP", "CALIBRATION", "PLANNING", "TARGETING"], phases
    assert phases[-1] == "MOVE_TO_TARGET" and set(phases[4:]) <= {"TARGETING", "MOVE_TO_TARGET"}, phases
    assert loop.robot.start_ups == 1
    np.testing.assert_allclose(loop.link.reachable_target, TARGET, atol=1e-5)
    assert pose_difference(loop.robot.pose, TARGET).distance_mm > 1.0   # the simulated calibration error

    def fed_back():   # an NPOS acknowledged and executed, and the robot at the target
        difference = pose_difference(loop.robot.pose, TARGET)
        npos_moved = any(e.detail.startswith("NPOS_") for e in loop.robot.events_of("move"))
        return (loop.link.stats.npos_acked >= 1 and npos_moved
                and difference.distance_mm < 0.5 and difference.angle_deg < 0.5)
    assert loop.frames_until(fed_back), (loop.link.stats, pose_difference(loop.robot.pose, TARGET))
    stats = loop.link.stats
    assert stats.npos_sent >= 1
    assert [s.error_name for s in loop.received("CHICRobotLink")][-1] == "MOVE_TO_TARGET"
    reachable = loop.received("TARGET")
    assert reachable and np.allclose(reachable[-1].matrix, TARGET, atol=1e-4)
    assert set(stats.handshake_s) >= {"START_UP", "PLANNING", "CALIBRATION", "CLB", "TARGETING", "TGT",
                                      "MOVE_TO_TARGET"}
    assert not loop.link.faults


def test_brp_sends_no_npos_measured_before_the_move_to_target_settled(loops):
    """The reference robot moves through its calibration in MOVE_TO_TARGET (over `move_s`, reporting
    CURRENT_POSITION as it goes) while slices keep coming: every NPOS is measured on an image
    acquired after that motion settled (its last position change + settle_s); the first such one
    moves the robot."""
    loop = brp_loop(loops, robot=dict(travel_s=0.0, move_s=0.5), pipeline_config=EVERY_POSE)
    loop.frames(2)
    loop.target()

    def npos_moved():
        return any(e.detail.startswith("NPOS_") for e in loop.robot.events_of("move"))
    assert loop.frames_until(npos_moved), loop.link.stats
    arrived = next(e.time for e in loop.robot.events_of("move") if e.detail == "MOVE_TO_TARGET")
    sent = [s.timestamp for s in loop.received("CHICStatus") if "; robot: " in s.status_string]
    assert sent and min(sent) > arrived + loop.robot.config.settle_s, (arrived, sent)


def test_brp_slow_robot_acks_late_and_completes_later(loops):
    """1.5 s to acknowledge, 3 s to complete: within the 2 s / 10 s limits, and never a command
    before the previous phase completed."""
    loop = brp_loop(loops, robot=dict(ack_delay_s=1.5, completion_delay_s=3.0, move_s=0.5))
    loop.frames(2)
    loop.target()
    assert wait_for(lambda: moving(loop), 60)
    assert not loop.link.faults
    received = [(e.time, e.detail.split()[-1].split("_")[0]) for e in loop.robot.events_of("recv")
                if e.detail.startswith(("STRING CMD_", "TRANSFORM CLB_", "TRANSFORM TGT_"))]
    assert [kind for _, kind in received][:7] == ["CMD", "CMD", "CLB", "CMD", "CMD", "TGT", "CMD"]
    assert [e.detail for e in loop.robot.events_of("phase")][:5] == [
        "START_UP", "CALIBRATION", "PLANNING", "TARGETING", "MOVE_TO_TARGET"]
    t = [when for when, _ in received]
    # The next step goes out only after the ACK (1.5 s) and, where there is one, the completion (3 s):
    # START_UP -> CALIBRATION, CALIBRATION -> CLB, CLB -> PLANNING, PLANNING -> TARGETING, TARGETING -> TGT.
    assert t[1] - t[0] >= 4.5 and t[2] - t[1] >= 1.5 and t[3] - t[2] >= 4.5 and t[4] - t[3] >= 1.5
    assert t[5] - t[4] >= 4.5
    assert min(loop.link.stats.ack_latencies_s) >= 1.5


@pytest.mark.parametrize("refused, name", [("START_UP", "START_UP"), ("CALIBRATION", "CLB"),
                                           ("TARGETING", "TARGETING"), ("TARGET", "TGT"),
                                           ("MOVE_TO_TARGET", "MOVE_TO_TARGET")])
def test_brp_refusal_is_reported_and_nothing_more_goes_out(loops, refused, name):
    """A completion with code 10 at each step (PLANNING has none to refuse): reported with the
    robot's code and text, and nothing more goes out in that phase: the operator decides."""
    loop = brp_loop(loops, robot=dict(refuse=(refused,)))
    loop.frames(2)
    loop.target()

    def refusals():
        return [s for s in loop.received("CHICRobotLink") if s.error_name == name and s.code == 10]
    assert wait_for(refusals, 20)
    assert "robot refused" in refusals()[0].status_string and "fault injection" in refusals()[0].status_string
    assert "awaiting operator" in refusals()[0].status_string
    sent = list(commands(loop))
    loop.frames(6)
    assert commands(loop) == sent      # nothing more: the operator decides
    assert loop.robot.start_ups == 1
    assert loop.link.stats.npos_sent == 0
    assert not [e for e in loop.robot.events_of("move") if e.detail.startswith("NPOS_")]


def test_brp_lost_npos_acks_are_counted_not_fatal(loops):
    # EVERY_POSE: every pose goes out as NPOS, so that some of their ACKs are lost (seed 1 loses
    # the 4th, 6th and 7th)
    loop = brp_loop(loops, robot=dict(npos_ack_loss=0.2, seed=1), pipeline_config=EVERY_POSE)
    loop.frames(2)
    loop.target()
    assert wait_for(lambda: moving(loop))

    def lost_and_counted():   # slices until then: a loaded machine tracks (and sends NPOS for) fewer of them
        stats = loop.link.stats
        return stats.npos_unacknowledged >= 1 and stats.npos_acked > stats.npos_unacknowledged
    assert loop.frames_until(lost_and_counted), loop.link.stats
    assert not loop.link.faults and loop.link.phase == "MOVE_TO_TARGET"


def test_brp_garbage_robot_position_is_dropped_not_forwarded(loops):
    loop = brp_loop(loops)
    assert wait_for(lambda: "START_UP" in loop.link.protocol_state.completed)
    garbage = np.full((4, 4), 1e28)
    garbage[3] = [0, 0, 0, 1]
    loop.robot.server.broadcast(TransformMessage(garbage, device_name="CURRENT_POSITION"))
    assert wait_for(lambda: loop.link.invalid_matrices == 1)
    # a rigid one sent after it is forwarded: had the garbage been, it would have arrived first
    marker = np.eye(4)
    marker[:3, 3] = [7.25, -3.5, 1.0]
    loop.robot.server.broadcast(TransformMessage(marker, device_name="CURRENT_POSITION"))
    assert wait_for(lambda: any(np.allclose(m.matrix, marker) for m in loop.received("CURRENT_POSITION")))
    assert not any(np.abs(m.matrix).max() > 1e6 for m in loop.received("CURRENT_POSITION"))
    assert any("invalid robot matrix" in s.status_string for s in loop.received("CHICRobotLink"))


def test_brp_robot_that_does_not_ack(loops):
    loop = brp_loop(loops, robot=dict(ack=False), link=dict(timeouts=BRPTimeouts(ack_s=0.5)))
    assert wait_for(lambda: loop.link.faults)
    assert loop.link.faults[0] == "no ACK_0001 for CMD_0001 START_UP within 500 ms"
    # the link knows first; its report reaches the client after
    assert wait_for(lambda: [s for s in loop.received("CHICRobotLink") if s.error_name == "FAULT"])
    faults = [s for s in loop.received("CHICRobotLink") if s.error_name == "FAULT"]
    assert faults[0].code == 2
    loop.target()
    loop.frames(2)
    assert loop.robot.moves == 0 and loop.link.sent_npos == 0


def test_brp_robot_disconnects_mid_move_and_the_session_resumes_without_start_up(loops):
    loop = brp_loop(loops, robot=dict(disconnect_after_moves=2), link=dict(fault_retry_s=0.1))
    loop.frames(2)
    loop.target()
    assert wait_for(lambda: moving(loop))
    # the travel is move 1, the first NPOS move is 2: then the robot hangs up
    assert loop.frames_until(lambda: loop.robot.events_of("disconnect")), loop.link.stats
    cut = loop.robot.events_of("disconnect")[0].time
    assert wait_for(lambda: "DISCONNECTED" in [s.error_name for s in loop.received("CHICRobotLink")])
    # asked its state, the robot says MOVE_TO_TARGET: CALIBRATION, the target and MOVE_TO_TARGET again
    assert wait_for(lambda: loop.robot.events_of("query") and moving(loop), 20)
    assert loop.robot.start_ups == 1 and loop.link.procedure.start_ups_sent == 1
    # no NPOS between the cut and the new session's MOVE_TO_TARGET completion
    after = [e for e in loop.robot.events if e.time > cut]
    first_move = next(k for k, e in enumerate(after) if e.kind == "phase" and e.detail == "MOVE_TO_TARGET")
    assert not [e for e in after[:first_move] if e.kind == "recv" and "NPOS_" in e.detail]


def test_brp_robot_halt_stops_sending(loops):
    loop = brp_loop(loops)
    loop.frames(2)
    loop.target()
    assert wait_for(lambda: moving(loop))
    loop.robot.halt("STOP")
    assert wait_for(lambda: loop.link.phase == "STOP")
    sent = loop.link.stats.npos_sent
    loop.frames(4)
    assert loop.link.stats.npos_sent == sent
    refusals = [s for s in loop.received("CHICStatus") if s.code == 14]
    assert refusals and "STOP" in refusals[-1].status_string
