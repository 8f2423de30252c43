"""`chic-track demo --protocol brp` as a new user reads it: a column for the robot's phase and one
for its last answer (whole, not cut), a status column that says what became of each frame (sent,
held and why, refused and why) and agrees with the summary, and the robot link's history without
repeats."""
import io
import re

from CHICTracking.Logic.igtl.brp_protocol import PHASES
from CHICTracking.Logic.igtl.robot_reports import RobotRefusal
from CHICTracking.Logic.sim.demo import (
    DemoRow,
    FrameFate,
    LoopHold,
    Outcome,
    header_line,
    link_history,
    row_line,
    run_demo,
)
from CHICTracking.Logic.tracking.status import VERDICT_CODES

NUMBERS = r"(?:\s*-?\d+\.\d+/\s*-?\d+\.\d+|\s*-)"
HELD = "|".join([re.escape(k.value) for k in RobotRefusal if k is not RobotRefusal.SENT]
               + [re.escape(k.value) for k in LoopHold] + ["no target"])
ROW = re.compile(rf"\s*(\d+) {NUMBERS} {NUMBERS} {NUMBERS} {NUMBERS} (\S+)\s+(sent NPOS|held: (?:{HELD})|refused: (?:"
                 + "|".join(VERDICT_CODES) + r"))\s+(.*)")
# the robot's answers as the BRP link words them: a STATUS, an ACK TRANSFORM, an ACK STRING
ANSWER = re.compile(r"STATUS \S+ \d+( .*)?|TRANSFORM ACK_\S+|ACK_\S+ '.*'|-")


def test_the_brp_demo_says_what_became_of_each_frame():
    out = io.StringIO()
    summary = run_demo(duration_s=10.0, rate_hz=5.0, protocol="brp", out=out)
    lines = out.getvalue().splitlines()
    header = lines.index(header_line())
    assert header_line().split() == ["frame", "pose", "err", "mm/deg", "fused", "err", "mm/deg", "to", "target",
                                     "mm/deg", "correction", "mm/deg", "phase", "status", "robot's", "last", "answer"]
    rows = lines[header + 1:lines.index("summary:")]
    parsed = [ROW.fullmatch(line) for line in rows]
    assert all(parsed), [line for line, m in zip(rows, parsed) if not m]
    phases = [m.group(2) for m in parsed]
    statuses = [m.group(3) for m in parsed]
    assert set(phases) <= set(PHASES) | {"CONNECTING", "DISCONNECTED", "FAULT"}, phases
    for m in parsed:
        assert ANSWER.fullmatch(m.group(4)), m.group(0)
    assert any(len(m.group(4)) > 24 for m in parsed)   # STATUS CURRENT_STATUS 1 MOVE_TO_TARGET: not cut

    # the first frames come before the robot is in MOVE_TO_TARGET: held, and why; a pose goes out
    # only in MOVE_TO_TARGET
    assert statuses[0].startswith("held: ") and phases[0] != "MOVE_TO_TARGET", rows[0]
    assert all(phase == "MOVE_TO_TARGET" for phase, status in zip(phases, statuses) if status == "sent NPOS")
    assert "sent NPOS" in statuses, rows   # 10 s is time enough to reach MOVE_TO_TARGET (about 3 s)

    # the summary counts what the status column says
    counts = {outcome: sum(s.startswith(outcome.value) for s in statuses) for outcome in Outcome}
    said = re.search(r"tracked frames: sent (\d+), held (\d+)(?: \(([^)]*)\))?, refused (\d+)", out.getvalue())
    assert said, out.getvalue()
    assert [int(said.group(k)) for k in (1, 2, 4)] == [counts[Outcome.SENT], counts[Outcome.HELD],
                                                       counts[Outcome.REFUSED]]
    assert sum(counts.values()) == len(rows) == summary.tracked
    held = {why: sum(s == f"held: {why}" for s in statuses) for why in {s[6:] for s in statuses if s.startswith("held")}}
    assert dict(part.rsplit(" ", 1) for part in said.group(3).split(", ")) == {
        why: str(n) for why, n in held.items()}

    # requested against reached, one line over the moves the robot carried out (the move to the
    # target among them)
    accuracy = re.search(r"requested vs reached \(tracked after each move\): n (\d+), bias ", out.getvalue())
    assert accuracy and int(accuracy.group(1)) == summary.accuracy.count >= 1, out.getvalue()

    # the robot link's history: every step once, in order
    history = re.search(r"robot link: (.*)", out.getvalue()).group(1).split(" -> ")
    assert all(a != b for a, b in zip(history, history[1:])), history
    assert history[:4] == ["CONNECTING", "START_UP", "CALIBRATION", "PLANNING"] and "MOVE_TO_TARGET" in history, history


def test_a_row_keeps_every_text_whole_and_history_loses_only_repeats():
    reply = "STATUS CURRENT_STATUS 1 MOVE_TO_TARGET robot reports a long answer that runs on and on"
    line = row_line(DemoRow(7, None, None, None, None, "MOVE_TO_TARGET",
                            FrameFate(Outcome.HELD, RobotRefusal.NOT_IN_PHASE.value), reply))
    assert line.endswith(f" MOVE_TO_TARGET held: {RobotRefusal.NOT_IN_PHASE.value} {reply}"), line
    assert str(FrameFate(Outcome.REFUSED, "STEP_LIMIT")) == "refused: STEP_LIMIT"
    assert str(FrameFate(Outcome.SENT, "Correction")) == "sent Correction"
    assert str(FrameFate(Outcome.HELD, LoopHold.WITHIN_TOLERANCE)) == "held: within tolerance"
    assert link_history(["A", "A", "B", "B", "B", "A", "C", "C"]) == ["A", "B", "A", "C"]
    assert link_history([]) == []
