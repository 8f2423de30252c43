"""The robot procedure through `serve`'s server, over real sockets, against robot-sim: the operator
paces it (STRING CHIC_OPERATOR from a peer with the operator role, audited), and a robot that takes
its time to reach its targeting position is waited for -- also across a reconnect -- never started
up again. (The Slicer panel as the operator: test_slicer_brp.)"""
import json
import subprocess

import pytest
from support import chic_track, wait_for
from support.loops import EVERY_POSE, PHASES, TARGET, Loop, moving
from support.peers import Peer

from CHICTracking.Logic.core.transforms import pose_difference
from CHICTracking.Logic.dicom.audit_store import AuditSession
from CHICTracking.Logic.igtl.access import PeerRoles, PeerSet
from CHICTracking.Logic.igtl.brp_procedure import Pace
from CHICTracking.Logic.igtl.messages import StringMessage, TransformMessage
from CHICTracking.Logic.sim.robot_sim import RobotSimConfig

BRISK = dict(ack_delay_s=0.05, completion_delay_s=0.1, move_s=0.3)


@pytest.fixture
def session(tmp_path):
    """session(travel_s, pace, **link) -> Loop: robot-sim that travels, `serve`'s server with the
    operator role on 127.0.0.1 only (anyone on loopback may connect, send images and targets), its
    audit trail in a tracking database (`audit_rows()` reads it with `history --audit`); no deadband,
    so that NPOS keep flowing once the robot is in place (the procedure is under test, not the loop)."""
    made = []

    def make(travel_s=0.5, pace=Pace.OPERATOR, **link):
        audit = AuditSession(tmp_path / "audit.sqlite", "serve test")
        anyone = PeerSet.parse(["127.0.0.0/8"])
        roles = PeerRoles(clients=anyone, images=anyone, targets=anyone, operators=PeerSet.parse(["127.0.0.1/32"]))
        loop = Loop("brp", robot_config=RobotSimConfig(protocol="brp", travel_s=travel_s, **BRISK),
                    link_kwargs={"pace": pace, **link}, roles=roles, audit=audit.trail, pipeline_config=EVERY_POSE)
        loop.audit = audit
        made.append(loop)
        return loop

    def audit_rows():
        for loop in made:
            loop.close()
            loop.audit.close()
        made.clear()
        out = subprocess.run(chic_track("history", "--db", str(tmp_path / "audit.sqlite"), "--audit", "--json"),
                             capture_output=True, text=True, timeout=60, check=True).stdout
        return [json.loads(line) for line in out.splitlines()]

    make.audit_rows = audit_rows
    yield make
    for loop in made:
        loop.close()
        loop.audit.close()


def operator_says(loop, peer, text, code=None):
    """Send CHIC_OPERATOR `text` from `peer`; its answer (STATUS CHIC_OPERATOR to that peer)."""
    count = len(peer.named("CHIC_OPERATOR")) + 1
    peer.send(StringMessage(text, device_name="CHIC_OPERATOR"))
    answer = peer.wait("CHIC_OPERATOR", count=count)
    if code is not None:
        assert answer.code == code, (answer.code, answer.error_name, answer.status_string)
    return answer


def awaiting(loop, phase):
    """CHICRobotLink says the procedure awaits the operator for `phase`."""
    return any(s.error_name == "AWAITING_OPERATOR" and f"awaiting operator: {phase}" in s.status_string
               for s in loop.received("CHICRobotLink"))


def robot_phases(loop):
    return [e.detail for e in loop.robot.events_of("phase") if e.detail in PHASES]


def test_nothing_that_moves_the_robot_goes_out_before_the_operators_approval(session):
    loop = session()
    operator, intruder = Peer(loop.server.port, "127.0.0.1"), Peer(loop.server.port, "127.0.0.2")
    try:
        loop.target()
        assert loop.frames_until(lambda: awaiting(loop, "START_UP"))
        assert loop.robot.events_of("recv") == []          # no command at all, no CLB, no NPOS

        refused = operator_says(loop, intruder, "START_UP", code=5)
        assert refused.error_name == "NOT_PERMITTED" and "no operator role" in refused.status_string
        assert operator_says(loop, operator, "TARGETING", code=13).status_string.startswith("not awaiting")
        loop.frames(2)
        assert loop.robot.events_of("recv") == [] and loop.robot.start_ups == 0

        assert "START_UP sent" in operator_says(loop, operator, " start_up ", code=1).status_string
        # CALIBRATION and PLANNING follow on their own (a pose passed the gates); TARGETING waits
        assert loop.frames_until(lambda: awaiting(loop, "TARGETING"))
        # the robot logs a phase just after it tells us: its log may trail what we heard
        assert wait_for(lambda: robot_phases(loop) == ["START_UP", "CALIBRATION", "PLANNING"]), robot_phases(loop)
        assert loop.robot.target is None
        assert operator_says(loop, operator, "TARGETING", code=1).status_string == "TARGETING approved"
        assert loop.frames_until(lambda: awaiting(loop, "MOVE_TO_TARGET"))
        assert "MOVE_TO_TARGET" not in robot_phases(loop) and loop.link.stats.npos_sent == 0
        # the page and the panel read the same state
        view = loop.link.view()
        assert view.awaiting == "MOVE_TO_TARGET" and view.target_ras is not None and view.pace == "operator"
        heard = len(loop.received("CHICStatus"))
        # a slice tracked once the robot's travel settled (before, the loop holds it: HELD): every
        # tracking gate passes, the robot side holds it
        assert loop.frames_until(lambda: [s.status_string for s in loop.received("CHICStatus")[heard:]
                                          if "awaiting operator: MOVE_TO_TARGET" in s.status_string
                                          and s.code == 13], frames=1)

        operator_says(loop, operator, "MOVE_TO_TARGET", code=1)
        assert loop.frames_until(lambda: loop.link.stats.npos_acked >= 2)
        assert operator_says(loop, operator, "RETRACT_NEEDLE", code=1).status_string == "RETRACT_NEEDLE sent"
        assert wait_for(lambda: any(s.error_name == "RETRACT_NEEDLE" and s.code == 1
                                    for s in loop.received("CHICRobotLink")))
        assert operator_says(loop, operator, "DANCE", code=10).error_name == "UNKNOWN_COMMAND"
        assert loop.robot.start_ups == 1 and not loop.link.faults
    finally:
        operator.close()
        intruder.close()
    rows = [r for r in session.audit_rows() if r["action"] == "operator"]
    approved = [(r["identity"], r["peer"].split(":")[0]) for r in rows if r["outcome"] == "approved"]
    assert approved == [("START_UP", "127.0.0.1"), ("TARGETING", "127.0.0.1"), ("MOVE_TO_TARGET", "127.0.0.1"),
                        ("RETRACT_NEEDLE", "127.0.0.1")]
    assert all(f"approved {r['identity']}" in r["reason"] and "target [[" in r["reason"] and "pose [[" in r["reason"]
               for r in rows if r["outcome"] == "approved")
    # refusals: a row per peer host and kind a minute, with a count (a flood cannot grow the table)
    refused = [(r["identity"], r["peer"].split(":")[0], r["reason"].split(":")[0], r["count"]) for r in rows
               if r["outcome"] == "refused"]
    assert refused == [("START_UP", "127.0.0.2", "NOT_PERMITTED", 1),
                       ("TARGETING", "127.0.0.1", "not approved TARGETING", 2)]   # then DANCE, unknown


def test_a_new_target_during_move_to_target_goes_back_to_targeting_and_waits_again(session):
    loop = session()
    operator = Peer(loop.server.port, "127.0.0.1")
    try:
        loop.target()
        for phase in ("START_UP", "TARGETING", "MOVE_TO_TARGET"):
            assert loop.frames_until(lambda phase=phase: awaiting(loop, phase)), phase
            operator_says(loop, operator, phase, code=1)
        assert loop.frames_until(lambda: loop.link.stats.npos_acked >= 1)
        moved = TARGET.copy()
        moved[0, 3] += 2.0
        loop.operator.send(TransformMessage(moved, device_name="TargetToScanner"))   # from the target's owner
        assert loop.frames_until(lambda: awaiting(loop, "TARGETING") and loop.link.target is not None
                     and abs(loop.link.target[0, 3] - moved[0, 3]) < 1e-9)
        sent = loop.link.stats.npos_sent
        targeting = robot_phases(loop).count("TARGETING")
        loop.frames(4)
        assert loop.link.stats.npos_sent == sent and robot_phases(loop).count("TARGETING") == targeting
    finally:
        operator.close()


def test_a_robot_that_travels_3_s_is_waited_for_and_a_reconnect_resumes_it_without_start_up(session):
    """auto pace (a simulation), robot-sim --travel-s 3: MOVE_TO_TARGET is asked again until the
    robot is there (its first answer 13), NPOS flow and are acknowledged, one START_UP; the robot's
    link is cut mid-MOVE_TO_TARGET: the session asks its state, sends CALIBRATION and the target
    again, no NPOS before MOVE_TO_TARGET completed anew, and still one START_UP."""
    loop = session(travel_s=3.0, pace=Pace.AUTO, fault_retry_s=0.2)
    loop.target()
    assert loop.frames_until(lambda: loop.link.stats.npos_acked >= 3)
    assert loop.robot.events_of("not-ready") and robot_phases(loop).count("MOVE_TO_TARGET") >= 2
    assert loop.robot.start_ups == 1 and not loop.link.faults
    assert any("not in its targeting position" in s.status_string or "not ready" in s.status_string
               for s in loop.received("CHICRobotLink"))

    acked = loop.link.stats.npos_acked
    cut = len(loop.robot.events)
    loop.robot.server.io.call(loop.robot._drop_all)      # the link is cut mid-MOVE_TO_TARGET
    assert wait_for(lambda: any(s.error_name == "DISCONNECTED" for s in loop.received("CHICRobotLink")))
    assert loop.frames_until(lambda: loop.link.stats.npos_acked >= acked + 3)
    events = loop.robot.events[cut:]
    # from the reconnect on (the robot's log: the link's new connection, then its state asked first)
    reconnected = next(k for k, e in enumerate(events) if e.kind == "query")
    assert not [e for e in events[:reconnected] if e.kind == "phase"]
    after = events[reconnected:]
    resumed = [e.detail for e in after if e.kind == "phase" and e.detail in PHASES]
    assert resumed[:3] == ["CALIBRATION", "PLANNING", "TARGETING"] and "START_UP" not in resumed, resumed
    move = next(k for k, e in enumerate(after) if e.kind == "phase" and e.detail == "MOVE_TO_TARGET")
    assert not [e for e in after[:move] if e.kind == "recv" and "NPOS_" in e.detail]
    assert loop.robot.start_ups == 1 and loop.link.procedure.start_ups_sent == 1
    assert moving(loop) and pose_difference(loop.robot.pose, TARGET).distance_mm < 1.0


def test_the_operator_command_line_shows_what_awaits_then_sends_the_approval(session):
    """`chic-track operator START_UP`: prints the robot link's state (what is awaited), sends the
    command, prints the answer; exit 0 taken, 1 refused, 2 no server."""
    loop = session()
    loop.target()
    assert loop.frames_until(lambda: awaiting(loop, "START_UP"))
    where = f"127.0.0.1:{loop.server.port}"
    early = subprocess.run(chic_track("operator", "move_to_target", "--connect", where), capture_output=True,
                           text=True, timeout=60)
    assert early.returncode == 1 and "not awaiting MOVE_TO_TARGET" in early.stdout
    done = subprocess.run(chic_track("operator", "START_UP", "--connect", where), capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert lines[0].startswith("robot link: AWAITING_OPERATOR (13) awaiting operator: START_UP"), lines
    assert lines[1] == "START_UP: START_UP sent: the robot initialises (code 1 START_UP)", lines
    assert wait_for(lambda: loop.robot.start_ups == 1)
    loop.server.stop()
    gone = subprocess.run(chic_track("operator", "STOP", "--connect", where, "--timeout", "2"), capture_output=True,
                          text=True, timeout=60)
    assert gone.returncode == 2 and "chic-track operator:" in gone.stderr
