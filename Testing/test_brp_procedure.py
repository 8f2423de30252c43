"""The BRP procedure on its own (``igtl.brp_procedure``): who starts each phase, what a robot that is
not ready yet is waited for, START_UP once and the resume after a reconnect -- messages, events and
a clock of the test's, no sockets."""
import numpy as np
import pytest

from CHICTracking.Logic.igtl.brp_procedure import BRPProcedure, OperatorCommand, Pace, Wait
from CHICTracking.Logic.igtl.brp_protocol import BRPNavigation, BRPTimeouts
from CHICTracking.Logic.igtl.messages import StatusMessage, StringMessage, TransformMessage

POSE = np.array([[0, -1, 0, 5.0], [1, 0, 0, -3.0], [0, 0, 1, 20.0], [0, 0, 0, 1]])
TARGET = np.array([[1, 0, 0, 10.0], [0, 1, 0, 20.0], [0, 0, 1, 30.0], [0, 0, 0, 1]])


class Robot:
    """Answers what the procedure sends as the later robots do, at once: ACK, CURRENT_STATUS, the
    phase's STATUS (not for PLANNING and CALIBRATION); CLB/TGT echoed then their STATUS. `not_ready`
    lists the commands it answers 13; `in_position` is its IS_IN_TARGETING_POS (None: it has no such
    flag and answers a poll with the position only)."""

    def __init__(self, procedure, in_position=None):
        self.procedure = procedure
        self.sent = []            # (time, device name, text or kind)
        self.not_ready = set()
        self.refuse = {}          # step -> code
        self.in_position = in_position
        self.position = np.eye(4)
        self.answer_state = "MOVE_TO_TARGET"

    def commands(self):
        return [text for _, name, text in self.sent if name.startswith("CMD_")]

    def step(self, now):
        """One tick of the session: what timed out, then the procedure's messages, answered."""
        self.procedure.on_events(self.procedure.protocol.tick(now), now)
        messages = self.procedure.step(now)
        for m in messages:
            self.sent.append((now, m.device_name, getattr(m, "string", m.message_type)))
            self._answer(m, now)
        return messages

    def run(self, start, end, dt=0.05):
        t = start
        while t < end:
            self.step(t)
            t += dt
        return t

    def _receive(self, message, now):
        nav = self.procedure.protocol
        self.procedure.on_events(nav.receive(message, now), now)

    def _answer(self, m, now):
        name = m.device_name
        if name == "CURRENT_POSITION":
            self._receive(TransformMessage(self.position, device_name="CURRENT_POSITION"), now)
            if self.in_position is not None:
                self._receive(StringMessage(str(int(self.in_position)), device_name="IS_IN_TARGETING_POS"), now)
        elif name == "CURRENT_STATUS":
            if self.answer_state is not None:
                self._receive(StatusMessage(1, 0, "", "", device_name=self.answer_state), now)
        elif name.startswith("CMD_"):
            phase = m.string
            self._receive(StringMessage(phase, device_name="ACK_" + name[4:]), now)
            self._receive(StatusMessage(1, 0, phase, "", device_name="CURRENT_STATUS"), now)
            if phase in self.not_ready:
                self._receive(StatusMessage(13, 0, "", "not yet", device_name=phase), now)
            elif phase in self.refuse:
                self._receive(StatusMessage(self.refuse[phase], 0, "", "no", device_name=phase), now)
            elif phase not in ("PLANNING", "CALIBRATION"):
                self._receive(StatusMessage(1, 0, "", "", device_name=phase), now)
        elif name[:4] in ("CLB_", "TGT_"):
            self._receive(TransformMessage(m.matrix, device_name="ACK_" + name[4:]), now)
            self._receive(StatusMessage(1, 0, "", "", device_name="CALIBRATION" if name[:3] == "CLB" else "TARGET"),
                          now)


def procedure(pace=Pace.AUTO, **kwargs):
    p = BRPProcedure(BRPNavigation(BRPTimeouts()), pace, **kwargs)
    p.connected(0.0)
    return p


def test_auto_pace_runs_the_phases_in_the_order_every_robot_takes():
    p = procedure()
    robot = Robot(p, in_position=True)
    robot.run(0, 1)
    assert robot.commands() == ["START_UP"] and p.state(1).wait is Wait.POSE
    p.pose = POSE
    robot.run(1, 2)
    assert robot.commands() == ["START_UP", "CALIBRATION", "PLANNING"] and p.state(2).wait is Wait.TARGET
    p.set_target(TARGET)
    robot.run(2, 3)
    assert robot.commands() == ["START_UP", "CALIBRATION", "PLANNING", "TARGETING", "MOVE_TO_TARGET"]
    assert [name[:4] for _, name, _ in robot.sent if name[:4] in ("CLB_", "TGT_")] == ["CLB_", "TGT_"]
    assert "MOVE_TO_TARGET" in p.protocol.completed and p.state(3).wait is None
    assert p.started and p.start_ups_sent == 1


def test_operator_pace_waits_for_each_motion_phase_and_an_approval_holds_for_its_target():
    p = procedure(Pace.OPERATOR)
    p.pose = POSE
    p.set_target(TARGET)
    robot = Robot(p, in_position=True)
    robot.run(0, 1)
    state = p.state(1)
    assert robot.commands() == [] and (state.step, state.wait) == ("START_UP", Wait.APPROVAL)
    refused = p.operator(OperatorCommand.TARGETING, 1)
    assert not refused.accepted and "not awaiting TARGETING" in refused.text
    decision = p.operator(OperatorCommand.START_UP, 1)
    assert decision.accepted and [m.string for m in decision.messages] == ["START_UP"]
    for m in decision.messages:   # as the session sends it
        robot._answer(m, 1)
    robot.run(1, 2)
    assert robot.commands() == ["CALIBRATION", "PLANNING"]      # no motion: on their own
    assert (p.state(2).step, p.state(2).wait) == ("TARGETING", Wait.APPROVAL)
    assert p.operator(OperatorCommand.TARGETING, 2).accepted
    robot.run(2, 3)
    assert robot.commands()[-1] == "TARGETING" and (p.state(3).step, p.state(3).wait) == ("MOVE_TO_TARGET",
                                                                                          Wait.APPROVAL)
    # a new target before MOVE_TO_TARGET: back to TARGETING, approved again
    p.set_target(TARGET + _shift(2.0))
    robot.run(3, 4)
    assert (p.state(4).step, p.state(4).wait) == ("TARGETING", Wait.APPROVAL)
    assert not p.operator(OperatorCommand.MOVE_TO_TARGET, 4).accepted
    assert p.operator(OperatorCommand.TARGETING, 4).accepted
    robot.run(4, 5)
    assert p.operator(OperatorCommand.MOVE_TO_TARGET, 5).accepted
    robot.run(5, 6)
    assert robot.commands() == ["CALIBRATION", "PLANNING", "TARGETING", "TARGETING", "MOVE_TO_TARGET"]
    assert "MOVE_TO_TARGET" in p.protocol.completed


def _shift(mm):
    shift = np.zeros((4, 4))
    shift[0, 3] = mm
    return shift


def _at_move(p, robot, start=0.0):
    p.pose = POSE
    p.set_target(TARGET)
    return robot.run(start, start + 1)


def test_a_robot_not_ready_to_move_goes_back_to_targeting_and_moves_once_in_place():
    """13 to MOVE_TO_TARGET: TARGETING again (a travelling robot stands still in MOVE_TO_TARGET),
    then MOVE_TO_TARGET (a new id) only once IS_IN_TARGETING_POS says "1"."""
    p = procedure()
    robot = Robot(p, in_position=False)
    robot.not_ready = {"MOVE_TO_TARGET"}
    t = _at_move(p, robot)
    assert robot.commands()[-2:] == ["MOVE_TO_TARGET", "TARGETING"]
    state = p.state(t)
    assert (state.step, state.wait) == ("MOVE_TO_TARGET", Wait.NOT_READY)
    assert "targeting position" in state.detail
    t = robot.run(t, t + 20)           # the robot says "0": no MOVE_TO_TARGET, however long the back-off
    assert robot.commands().count("MOVE_TO_TARGET") == 1
    robot.not_ready, robot.in_position = set(), True
    t = robot.run(t, t + 1)
    moves = [name for _, name, text in robot.sent if text == "MOVE_TO_TARGET"]
    assert len(moves) == 2 and moves[0] != moves[1]   # asked again with a new id
    assert "MOVE_TO_TARGET" in p.protocol.completed and p.start_ups_sent == 1


def test_without_position_flags_not_ready_is_asked_again_with_a_doubling_back_off_then_the_operator():
    p = procedure(ready_timeout_s=10.0)
    robot = Robot(p, in_position=None)
    robot.not_ready = {"START_UP"}
    robot.run(0, 12, dt=0.01)
    asks = [t for t, _, text in robot.sent if text == "START_UP"]
    gaps = np.diff(asks)
    assert gaps[:4] == pytest.approx([0.5, 1.0, 2.0, 4.0], abs=0.02)   # then 4 s each
    assert all(g == pytest.approx(4.0, abs=0.02) for g in gaps[4:])
    state = p.state(12)
    assert (state.step, state.wait) == ("START_UP", Wait.READY_TIMEOUT) and state.awaits_operator
    assert "not ready for START_UP after 1" in state.detail      # 10 s and some, 6 asks
    n = len(asks)
    robot.run(12, 20)
    assert len([1 for _, _, text in robot.sent if text == "START_UP"]) == n   # waits for the operator
    robot.not_ready = set()
    decision = p.operator(OperatorCommand.START_UP, 20)
    assert decision.accepted


def test_a_robot_without_flags_that_moved_and_settled_is_asked_again_before_the_back_off_ends():
    p = procedure()
    robot = Robot(p, in_position=None)
    robot.not_ready = {"MOVE_TO_TARGET"}
    t = robot.run(_at_move(p, robot), 8.0)    # asked at 0.3, 0.8, 1.8, 3.8: the next at 7.8, then 11.8
    asked = [when for when, _, text in robot.sent if text == "MOVE_TO_TARGET"]
    assert np.diff(asked) == pytest.approx([0.5, 1.0, 2.0, 4.0], abs=0.051)   # ticks of 0.05 s
    robot.not_ready = set()
    for k in range(4):                        # it travels (its reports move), then stands still
        robot.position = np.eye(4) + _shift(2.0 * (k + 1))
        t = robot.run(t, t + 0.5)
    t = robot.run(t, asked[-1] + 3.9)
    again = [when for when, _, text in robot.sent if text == "MOVE_TO_TARGET"][len(asked):]
    assert len(again) == 1 and again[0] < asked[-1] + 4.0 - 0.5    # settled: asked before the back-off ends
    assert "MOVE_TO_TARGET" in p.protocol.completed


def test_polls_at_most_every_half_second_while_travelling():
    p = procedure()
    robot = Robot(p, in_position=False)
    robot.not_ready = {"MOVE_TO_TARGET"}
    t = _at_move(p, robot)
    polls = [when for when, name, _ in robot.sent if name == "CURRENT_POSITION"]
    t = robot.run(t, t + 5, dt=0.01)
    polls = [when for when, name, _ in robot.sent if name == "CURRENT_POSITION"]
    assert len(polls) >= 9 and min(np.diff(polls)) >= 0.5 - 1e-9
    robot.not_ready, robot.in_position = set(), True
    robot.run(t, t + 1)
    done = len([1 for _, name, _ in robot.sent if name == "CURRENT_POSITION"])
    robot.run(t + 1, t + 5)   # MOVE_TO_TARGET completed: no more travel to watch
    assert len([1 for _, name, _ in robot.sent if name == "CURRENT_POSITION"]) == done


def test_a_reconnect_resumes_from_the_reported_phase_without_start_up():
    p = procedure(Pace.AUTO)
    robot = Robot(p, in_position=True)
    t = _at_move(p, robot)
    assert "MOVE_TO_TARGET" in p.protocol.completed
    p.disconnected()
    p.connected(t)
    assert p.state(t).wait is Wait.ROBOT
    before = len(robot.sent)
    t = robot.run(t, t + 1)
    after = [text for _, name, text in robot.sent[before:] if not name.startswith("CURRENT_POSITION")]
    assert after[0] == "CURRENT_STATUS"     # asked its state first
    assert [text for text in after if text in ("START_UP", "CALIBRATION", "PLANNING", "TARGETING",
                                                "MOVE_TO_TARGET")] == ["CALIBRATION", "PLANNING", "TARGETING",
                                                                       "MOVE_TO_TARGET"]
    assert p.start_ups_sent == 1 and "MOVE_TO_TARGET" in p.protocol.completed


def test_in_operator_pace_a_reconnect_asks_for_move_to_target_again():
    p = procedure(Pace.OPERATOR)
    robot = Robot(p, in_position=True)
    p.pose = POSE
    p.set_target(TARGET)
    for command in (OperatorCommand.START_UP, OperatorCommand.TARGETING, OperatorCommand.MOVE_TO_TARGET):
        decision = p.operator(command, 0)
        assert decision.accepted, decision
        for m in decision.messages:
            robot._answer(m, 0)
        robot.run(0, 1)
    assert "MOVE_TO_TARGET" in p.protocol.completed
    p.disconnected()
    p.connected(2)
    robot.run(2, 3)
    state = p.state(3)
    assert (state.step, state.wait) == ("MOVE_TO_TARGET", Wait.APPROVAL)   # TARGETING held for this target
    assert robot.commands().count("START_UP") == 0 and p.start_ups_sent == 1


@pytest.mark.parametrize("answer", [None, "UNDEFINED"])
def test_a_robot_that_cannot_say_where_it_is_waits_for_the_operators_start_up(answer):
    """No answer to CURRENT_STATUS within the ACK timeout, or a state it cannot resume from (the
    robots measured forget their phase with the connection): never a silent re-initialisation."""
    p = procedure(Pace.AUTO)
    robot = Robot(p, in_position=True)
    t = _at_move(p, robot)
    robot.answer_state = answer
    p.disconnected()
    p.connected(t)
    t = robot.run(t, t + 5)
    state = p.state(t)
    assert (state.step, state.wait) == ("START_UP", Wait.STATE_UNKNOWN) and state.awaits_operator
    assert robot.commands().count("START_UP") == 1 and p.start_ups_sent == 1     # the first one only
    assert p.operator(OperatorCommand.START_UP, t).accepted and p.start_ups_sent == 2


def test_a_fault_after_start_up_resumes_like_a_reconnect():
    p = procedure(Pace.AUTO, fault_retry_s=1.0)
    robot = Robot(p, in_position=True)
    t = _at_move(p, robot)
    from CHICTracking.Logic.igtl.brp_protocol import Fault
    p.on_events([Fault("test")], t)
    assert p.state(t).wait is Wait.ROBOT
    before = len(robot.sent)
    t = robot.run(t, t + 0.9)
    assert [text for _, name, text in robot.sent[before:] if name == "CURRENT_STATUS"] == []   # after fault_retry_s
    t = robot.run(t, t + 1.5)
    texts = [text for _, _, text in robot.sent[before:]]
    assert "CURRENT_STATUS" in texts and "START_UP" not in texts and "MOVE_TO_TARGET" in p.protocol.completed


def test_a_refusal_waits_for_the_operator_who_may_command_the_phase_again():
    p = procedure(Pace.AUTO)
    robot = Robot(p, in_position=True)
    robot.refuse = {"TARGETING": 10}
    t = _at_move(p, robot)
    t = robot.run(t, t + 5)
    assert robot.commands().count("TARGETING") == 1
    state = p.state(t)
    assert (state.step, state.wait) == ("TARGETING", Wait.REFUSED) and "code 10" in state.detail
    robot.refuse = {}
    assert p.operator(OperatorCommand.TARGETING, t).accepted
    robot.run(t, t + 1)
    assert robot.commands().count("TARGETING") == 2 and "MOVE_TO_TARGET" in p.protocol.completed


def test_a_halt_is_sent_at_once_and_only_start_up_starts_again():
    p = procedure(Pace.AUTO)
    robot = Robot(p, in_position=True)
    t = _at_move(p, robot)
    decision = p.operator(OperatorCommand.STOP, t)
    assert decision.accepted and [m.string for m in decision.messages] == ["STOP"]
    for m in decision.messages:
        robot._answer(m, t)
    t = robot.run(t, t + 1)
    state = p.state(t)
    assert (state.step, state.wait) == ("START_UP", Wait.HALTED)
    assert not p.operator(OperatorCommand.MOVE_TO_TARGET, t).accepted
    retract = p.operator(OperatorCommand.RETRACT_NEEDLE, t)
    assert retract.accepted and [m.device_name for m in retract.messages] == ["RETRACT_NEEDLE"]
    assert p.operator(OperatorCommand.START_UP, t).accepted


def test_operator_commands_are_parsed_from_their_text():
    assert OperatorCommand.parse(" move_to_target\n") is OperatorCommand.MOVE_TO_TARGET
    assert OperatorCommand.STOP.is_halt and not OperatorCommand.START_UP.is_halt
    with pytest.raises(ValueError, match="unknown operator command 'DANCE'"):
        OperatorCommand.parse("DANCE")


def test_both_robot_links_have_one_interface():
    """`robot_link.RobotLink`: what the server and the Slicer module use, whatever the protocol."""
    from CHICTracking.Logic.igtl.robot_link import RobotLink, RobotLinkSpec
    for spec in (RobotLinkSpec("plain", "127.0.0.1", 1), RobotLinkSpec("brp", "127.0.0.1", 1)):
        link = spec.open()
        assert isinstance(link, RobotLink), spec
        assert link.protocol == spec.protocol and link.sends in ("Correction", "NPOS")
        assert not link.ready and not link.halted    # not started: not connected
