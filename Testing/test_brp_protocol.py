"""The BRP navigation state machine on its own: messages and times in, messages and events out."""
import numpy as np
import pytest

from CHICTracking.Logic.core.errors import StateError
from CHICTracking.Logic.igtl.brp_protocol import (
    Acknowledged,
    Arrived,
    BRPNavigation,
    BRPTimeouts,
    Completed,
    Fault,
    Halted,
    NotReady,
    Phase,
    PhaseEntered,
    PoseAcknowledged,
    PoseUnacknowledged,
    PositionFlag,
    QueryRefused,
    ReachableTarget,
    Refused,
    RetractAnswered,
    StateReported,
    Transfer,
)
from CHICTracking.Logic.igtl.messages import StatusMessage, StringMessage, TransformMessage
from CHICTracking.Logic.igtl.robot_reports import RobotRefusal

T = BRPTimeouts(ack_s=2.0, completion_s=10.0, npos_ack_s=2.0, npos_window=2, missing_acks_fault=3)
POSE = np.array([[0, -1, 0, 5.0], [1, 0, 0, -3.0], [0, 0, 1, 20.0], [0, 0, 0, 1]])


def ack(cmd):
    return StringMessage(cmd.string, device_name=cmd.device_name.replace("CMD_", "ACK_"))


def current(phase, code=1):
    return StatusMessage(code, 0, phase, "", device_name="CURRENT_STATUS")


def status(name, code=1, text=""):
    return StatusMessage(code, 0, "", text, device_name=name)


def echo(transform, matrix=None):
    return TransformMessage(transform.matrix if matrix is None else matrix,
                            device_name="ACK_" + transform.device_name.split("_", 1)[1])


def kinds(events):
    return [type(e) for e in events]


def enter(nav, phase, now, completion=True):
    """CMD -> ACK 1.5 s later -> CURRENT_STATUS -> (STATUS phase 3 s later); returns all events."""
    (cmd,) = nav.command(phase, now)
    assert cmd.device_name.startswith("CMD_") and cmd.string == phase
    events = nav.receive(ack(cmd), now + 1.5) + nav.receive(current(phase), now + 1.6)
    if completion:
        events += nav.receive(status(phase), now + 4.5)
    return events


def to_targeting(nav):
    """START_UP … CLB … TARGETING completed, by t = 45 s."""
    enter(nav, "START_UP", 0)
    enter(nav, "PLANNING", 10, completion=False)
    enter(nav, "CALIBRATION", 20, completion=False)
    (clb,) = nav.transfer("CLB", POSE, 30)
    nav.receive(echo(clb), 30.5)
    nav.receive(status("CALIBRATION"), 31)
    enter(nav, "TARGETING", 40)


def to_move_ready(nav):
    """... and TGT taken (t = 51 s): MOVE_TO_TARGET is next."""
    to_targeting(nav)
    (tgt,) = nav.transfer("TGT", POSE, 50)
    nav.receive(echo(tgt), 50.5)
    nav.receive(status("TARGET"), 51)


def to_move(nav):
    to_targeting(nav)
    (tgt,) = nav.transfer("TGT", POSE, 50)
    nav.receive(echo(tgt), 50.5)
    nav.receive(status("TARGET"), 51)
    nav.receive(TransformMessage(POSE, device_name="TARGET"), 51.1)
    enter(nav, "MOVE_TO_TARGET", 60)
    assert nav.phase == "MOVE_TO_TARGET" and nav.idle


def test_a_phase_completes_only_with_its_own_status():
    nav = BRPNavigation(T)
    (cmd,) = nav.command("START_UP", 0.0)
    assert nav.receive(current("START_UP"), 0.1) == []          # before the ACK: not an answer
    assert kinds(nav.receive(ack(cmd), 1.5)) == [Acknowledged]
    assert kinds(nav.receive(current("START_UP"), 1.6)) == [PhaseEntered]
    assert not nav.idle                                         # CURRENT_STATUS is no completion
    with pytest.raises(StateError):
        nav.command("PLANNING", 2.0)                            # never before the completion
    events = nav.receive(status("START_UP"), 4.6)
    assert kinds(events) == [Completed] and events[0].handshake_s == pytest.approx(4.6)
    assert nav.idle and "START_UP" in nav.completed
    assert nav.stats.ack_latencies_s == [1.5]


def test_phases_without_a_completion_are_done_when_entered():
    nav = BRPNavigation(T)
    enter(nav, "START_UP", 0)
    assert kinds(enter(nav, "PLANNING", 10, completion=False)) == [Acknowledged, PhaseEntered]
    assert nav.idle and nav.phase == "PLANNING"


def test_refusal_stops_the_phase():
    nav = BRPNavigation(T)
    (cmd,) = nav.command("START_UP", 0)
    nav.receive(ack(cmd), 0.2)
    events = nav.receive(status("START_UP", 10, "bad configuration"), 0.4)
    assert kinds(events) == [Refused] and events[0].code == 10 and events[0].text == "bad configuration"
    assert nav.idle and nav.refused is not None and "START_UP" not in nav.completed


def test_not_ready_is_not_a_refusal_and_the_phase_may_be_asked_again():
    nav = BRPNavigation(T)
    to_move_ready(nav)
    (cmd,) = nav.command("MOVE_TO_TARGET", 60)
    nav.receive(ack(cmd), 60.2)
    nav.receive(current("MOVE_TO_TARGET"), 60.3)
    (event,) = nav.receive(status("MOVE_TO_TARGET", 13, "not in the targeting position"), 60.4)
    assert isinstance(event, NotReady) and event.name == "MOVE_TO_TARGET"
    assert nav.idle and nav.refused is None and "MOVE_TO_TARGET" not in nav.completed
    offer = nav.send_pose(POSE, 1.0, 60.5)
    assert offer.messages == [] and offer.refusal is RobotRefusal.NOT_IN_PHASE   # no NPOS before it completed
    (again,) = nav.command("MOVE_TO_TARGET", 61)
    assert again.device_name != cmd.device_name and again.string == "MOVE_TO_TARGET"    # a new id
    nav.receive(ack(again), 61.2)
    assert kinds(nav.receive(status("MOVE_TO_TARGET"), 62)) == [Completed]
    assert nav.not_ready is None and nav.send_pose(POSE, 1.0, 62.1).messages


def test_ack_and_completion_timeouts_are_faults():
    nav = BRPNavigation(T)
    nav.command("START_UP", 0)
    assert nav.tick(1.9) == []
    (fault,) = nav.tick(2.1)
    assert isinstance(fault, Fault) and "no ACK_0001 for CMD_0001 START_UP within 2000 ms" == fault.reason
    (cmd,) = nav.command("START_UP", 3)
    nav.receive(ack(cmd), 4.9)                    # 1.9 s: within the ACK limit
    assert nav.tick(14.8) == []                  # 9.9 s after the ACK
    (fault,) = nav.tick(15.0)
    assert "no STATUS START_UP within 10000 ms" in fault.reason


def test_wrong_echoes_are_faults():
    nav = BRPNavigation(T)
    (cmd,) = nav.command("START_UP", 0)
    (fault,) = nav.receive(StringMessage("PLANNING", device_name=cmd.device_name.replace("CMD", "ACK")), 0.1)
    assert isinstance(fault, Fault) and "echoed 'PLANNING'" in fault.reason
    enter(nav, "START_UP", 1)
    enter(nav, "PLANNING", 10, completion=False)
    enter(nav, "CALIBRATION", 20, completion=False)
    (clb,) = nav.transfer("CLB", POSE, 30)
    moved = POSE.copy()
    moved[0, 3] += 0.01
    (fault,) = nav.receive(echo(clb, moved), 30.2)
    assert isinstance(fault, Fault) and "does not echo" in fault.reason


def test_transfers_need_their_phase():
    nav = BRPNavigation(T)
    with pytest.raises(StateError):
        nav.transfer("CLB", POSE, 0)
    enter(nav, "START_UP", 0)
    enter(nav, "PLANNING", 10, completion=False)
    enter(nav, "CALIBRATION", 20, completion=False)
    with pytest.raises(StateError):
        nav.transfer("TGT", POSE, 25)          # TARGETING has not completed
    (clb,) = nav.transfer("CLB", POSE, 30)
    nav.receive(echo(clb), 30.5)
    assert kinds(nav.receive(status("CALIBRATION", 10, "not rigid"), 31)) == [Refused]


def test_reachable_target_before_or_after_the_status():
    for order in (("status", "transform"), ("transform", "status")):
        nav = BRPNavigation(T)
        to_targeting(nav)
        (tgt,) = nav.transfer("TGT", POSE, 50)
        nav.receive(echo(tgt), 50.5)
        events = []
        for item in order:
            events += nav.receive(status("TARGET") if item == "status" else
                                  TransformMessage(POSE, device_name="REACHABLE_TARGET"), 51)
        assert {type(e) for e in events} == {Completed, ReachableTarget}
        assert "TGT" in nav.transferred


def test_npos_window_acks_and_missing_acks():
    nav = BRPNavigation(T)
    to_move(nav)
    (m1,) = nav.send_pose(POSE, 1.0, 100.0).messages
    (m2,) = nav.send_pose(POSE, 1.0, 100.1).messages
    full = nav.send_pose(POSE, 1.0, 100.2)
    assert full.messages == [] and full.refusal is RobotRefusal.WINDOW_FULL and nav.stats.npos_skipped == 1
    assert m1.device_name.startswith("NPOS_") and m1.timestamp == pytest.approx(1.0)
    (acked,) = nav.receive(echo(m1), 100.3)
    assert isinstance(acked, PoseAcknowledged) and acked.latency_s == pytest.approx(0.3)
    assert kinds(nav.tick(102.2)) == [PoseUnacknowledged]       # m2: 2.1 s without its ACK
    assert nav.stats.npos_acked == 1 and nav.stats.npos_unacknowledged == 1
    events = []
    for k in range(2):                                          # two more lost: three in a row
        nav.send_pose(POSE, 1.0, 103.0 + k * 3)
        events += nav.tick(105.1 + k * 3)
    assert Fault in kinds(events)


def test_status_move_to_target_not_ok_stops_npos_and_ok_changes_nothing():
    nav = BRPNavigation(T)
    to_move(nav)
    assert kinds(nav.receive(status("MOVE_TO_TARGET"), 70)) == [Arrived]
    assert nav.send_pose(POSE, 1.0, 71).messages
    assert kinds(nav.receive(status("MOVE_TO_TARGET", 13, "collision"), 72)) == [Refused]
    offer = nav.send_pose(POSE, 1.0, 73)
    assert offer.messages == [] and "collision" in offer.reason
    assert "MOVE_TO_TARGET" not in nav.completed      # to be commanded again


@pytest.mark.parametrize("phase", ["STOP", "EMERGENCY", "MANUAL"])
def test_robot_halt_stops_everything_at_once(phase):
    nav = BRPNavigation(T)
    to_move(nav)
    nav.send_pose(POSE, 1.0, 80)
    (halt,) = nav.receive(current(phase), 80.1)
    assert isinstance(halt, Halted) and nav.phase == phase
    assert nav.send_pose(POSE, 1.0, 81).refusal is RobotRefusal.HALTED
    with pytest.raises(StateError):
        nav.command("TARGETING", 82)
    assert nav.command("START_UP", 83)        # a new session


def test_operator_halt_interrupts_a_pending_command():
    nav = BRPNavigation(T)
    nav.command("START_UP", 0)
    (stop,) = nav.command("STOP", 0.5)
    assert stop.string == "STOP" and nav.halted
    events = nav.receive(ack(stop), 0.6) + nav.receive(current("STOP"), 0.7) + nav.receive(status("STOP"), 1.0)
    assert kinds(events) == [Acknowledged, PhaseEntered, Completed, Halted]


def test_a_new_target_asks_for_targeting_again():
    nav = BRPNavigation(T)
    to_move(nav)
    nav.send_pose(POSE, 1.0, 90)
    nav.retarget()
    assert "TGT" not in nav.transferred and "TARGETING" not in nav.completed
    enter(nav, "TARGETING", 91)
    assert nav.send_pose(POSE, 1.0, 96).messages == []   # not in MOVE_TO_TARGET any more


def test_replies_to_an_old_session_are_ignored_after_reset():
    nav = BRPNavigation(T)
    (old,) = nav.command("START_UP", 0)
    nav.reset()
    (new,) = nav.command("START_UP", 1)
    assert new.device_name != old.device_name
    assert nav.receive(ack(old), 1.1) == []


def test_the_state_query_is_answered_either_way_and_only_while_nothing_is_pending():
    nav = BRPNavigation(T)
    nav.command("START_UP", 0)
    with pytest.raises(StateError):
        nav.query_state(0.1)          # its answer would look like START_UP's completion
    nav.reset()
    (query,) = nav.query_state(1)
    assert (query.message_type, query.device_name) == ("STRING", "CURRENT_STATUS")
    # the later robots answer with a STATUS named after their phase, code 1 ...
    (reported,) = nav.receive(status("MOVE_TO_TARGET"), 1.1)
    assert reported == StateReported("MOVE_TO_TARGET") and not nav.querying_state
    # ... robot-sim style robots with CURRENT_STATUS and the phase in the error name
    nav.query_state(2)
    assert nav.receive(current("TARGETING"), 2.1) == [StateReported("TARGETING")]
    # a robot that does not know the query: STATUS ACK_CURRENT_STATUS, another code; or silence
    nav.query_state(3)
    assert kinds(nav.receive(StatusMessage(3, 0, "", "", device_name="ACK_CURRENT_STATUS"), 3.1)) == [QueryRefused]
    nav.query_state(4)
    assert nav.tick(5.9) == []
    (silent,) = nav.tick(6.1)
    assert isinstance(silent, QueryRefused) and silent.code == 0 and not nav.querying_state


def test_resume_keeps_start_up_and_redoes_calibration_target_and_move():
    nav = BRPNavigation(T)
    to_move(nav)
    nav.resume("MOVE_TO_TARGET")
    assert nav.completed == {"START_UP"} and not nav.transferred and nav.phase == "MOVE_TO_TARGET"
    assert nav.send_pose(POSE, 1.0, 100).messages == []          # no NPOS before MOVE_TO_TARGET anew
    nav.resume("START_UP")
    assert nav.completed == {"START_UP"}
    nav.resume("EMERGENCY")
    assert nav.halted and nav.send_pose(POSE, 1.0, 101).refusal is RobotRefusal.HALTED


def test_position_flags_and_retract_answers():
    nav = BRPNavigation(T)
    (poll,) = nav.query_position()
    assert (poll.message_type, poll.device_name) == ("STRING", "CURRENT_POSITION")
    assert nav.receive(StringMessage("1", device_name="IS_IN_TARGETING_POS"), 0) == [
        PositionFlag("IS_IN_TARGETING_POS", True)]
    assert nav.receive(StringMessage("0", device_name="HAS_REACHED_TARGET"), 0) == [
        PositionFlag("HAS_REACHED_TARGET", False)]
    (retract,) = nav.retract_needle()
    assert (retract.message_type, retract.device_name) == ("STRING", "RETRACT_NEEDLE")
    assert nav.receive(status("RETRACT_NEEDLE", 13, "no needle"), 0) == [RetractAnswered(13, "no needle")]
    assert kinds(nav.receive(StatusMessage(3, 0, "", "", device_name="ACK_RETRACT_NEEDLE"), 0)) == [QueryRefused]


def test_phase_names_are_parsed_once_and_unknown_words_stay_the_robots():
    nav = BRPNavigation(T)
    assert nav.phase is Phase.NONE and Phase.parse("NONE") is None and Phase.parse("UNDEFINED") is None
    enter(nav, "START_UP", 0)
    assert nav.phase is Phase.START_UP and nav.completed == {Phase.START_UP}
    # a state report that names no workphase keeps the robot's word; one that does is typed
    nav.query_state(10)
    (said,) = nav.receive(status("UNDEFINED"), 10.1)
    assert said == StateReported("UNDEFINED") and not isinstance(said.phase, Phase)
    nav.query_state(11)
    (said,) = nav.receive(current("TARGETING"), 11.1)
    assert said.phase is Phase.TARGETING
    with pytest.raises(StateError, match=r"unknown BRP phase 'UNDEFINED'; one of \('START_UP', "):
        nav.command("UNDEFINED", 12)
    with pytest.raises(StateError, match="not a BRP phase to resume from"):
        nav.resume("UNDEFINED")
    assert [t.completion for t in Transfer] == ["CALIBRATION", "TARGET"]
    assert [t.phase for t in Transfer] == [Phase.CALIBRATION, Phase.TARGETING]
