"""The BRP procedure around the protocol: which step comes next, who approves it, what a robot
that is not ready yet is waited for -- pure, like ``brp_protocol`` (events and times in, messages
and decisions out; the session in ``brp_session`` runs it over a link).

The steps (docs/design.md §8, docs/protocol.md "The robot procedure"), in the order every robot measured
takes them (BRPRobotComm refuses PLANNING before CALIBRATION; the others take any order):

| step | started by | what the robot does |
|---|---|---|
| START_UP | the operator (operator pace), once per procedure | initialises its hardware (homing, checks) |
| CALIBRATION + CLB | follows once a pose passed the gates | nothing moves; takes the registration |
| PLANNING | follows on its own | nothing moves |
| TARGETING + TGT | the operator, for this target | travels to its targeting position |
| MOVE_TO_TARGET | the operator, for this target; sent once the robot is in place | inserts (NPOS correct it) |

- **Pace** (`Pace`): in ``operator`` pace START_UP, TARGETING and MOVE_TO_TARGET each wait for the
  operator's approval (`operator`); an approval of TARGETING or MOVE_TO_TARGET holds for the target
  it was given for -- a new target goes back to TARGETING and waits again. ``auto`` (simulations,
  the demo, benchmarks, tests) approves by itself.
- **Not ready yet**: a robot that has reported STRING IS_IN_TARGETING_POS (polled) gets
  MOVE_TO_TARGET once it says "1" since the TGT. A completion 13 NOT_READY leaves the step to do:
  for MOVE_TO_TARGET the robot is back to TARGETING and the TGT first (a travelling robot stops
  while it is in MOVE_TO_TARGET; one measured travels on only after a new TGT), then MOVE_TO_TARGET
  is asked again (a new id) when the robot says it is in place ("1"; for a robot without that
  flag, when its CURRENT_POSITION reports moved and then settled, or after a back-off of 0.5 s
  doubling to 4 s); any other step is asked again after the back-off. For at most
  `ready_timeout_s` (60 s) from the first 13 or "0": then the step waits for the operator.
- **Refusals** (any other code) wait for the operator, who may command the phase again.
- **START_UP once**: after a reconnect or a fault, a robot that had started up is asked its state
  (STRING CURRENT_STATUS) and resumes from the phase it reports: CALIBRATION and the target are sent
  again and MOVE_TO_TARGET needs a new approval (no NPOS before it completed anew). A robot that
  does not answer, or reports a state it cannot resume from (the robots measured all forget their
  phase when the navigation disconnects: UNDEFINED), waits for the operator's START_UP. Halts
  (STOP, EMERGENCY, MANUAL: the robot's or the operator's) also wait for the operator's START_UP.
- **Travel**: while the robot travels (from TGT until MOVE_TO_TARGET completed, and while a step
  is not ready) its position is polled (STRING CURRENT_POSITION) at most every `poll_interval_s`.

Times are seconds on a monotonic clock; matrices 4x4, RAS mm.
"""
from __future__ import annotations

import collections
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from ..core.errors import ConfigurationError, StateError
from ..core.transforms import orthonormalize, pose_difference
from .brp_protocol import (
    BRPNavigation,
    Completed,
    Fault,
    Halted,
    NotReady,
    Phase,
    PhaseEntered,
    PositionFlag,
    QueryRefused,
    Refused,
    RobotPosition,
    StateReported,
    Step,
    Transfer,
    phase_of,
)


class Pace(StrEnum):
    """Who starts the phases that move the robot."""
    OPERATOR = "operator"   # each of START_UP, TARGETING, MOVE_TO_TARGET waits for the operator's approval
    AUTO = "auto"           # simulations, the demo, benchmarks and tests: no approval is asked


class OperatorCommand(StrEnum):
    """What an operator may send (STRING CHIC_OPERATOR, the Slicer panel's buttons)."""
    START_UP = "START_UP"
    PLANNING = "PLANNING"
    CALIBRATION = "CALIBRATION"
    TARGETING = "TARGETING"
    MOVE_TO_TARGET = "MOVE_TO_TARGET"
    STOP = "STOP"
    EMERGENCY = "EMERGENCY"
    MANUAL = "MANUAL"
    RETRACT_NEEDLE = "RETRACT_NEEDLE"

    @classmethod
    def parse(cls, text: str) -> OperatorCommand:
        """From the text of a CHIC_OPERATOR STRING (case and surrounding blanks ignored)."""
        try:
            return cls(text.strip().upper())
        except ValueError:
            raise ConfigurationError(f"unknown operator command {text.strip()[:40]!r}; one of "
                                     f"{', '.join(c.value for c in cls)}") from None

    @property
    def phase(self) -> Phase | None:
        """The phase it commands (None: RETRACT_NEEDLE)."""
        return Phase.parse(self.value)

    @property
    def is_halt(self) -> bool:
        return self.phase is not None and self.phase.is_halt


class Wait(StrEnum):
    """Why the procedure sends nothing now."""
    APPROVAL = "awaiting operator"          # operator pace: a motion phase waits for its approval
    REFUSED = "refused"                     # the robot refused the step: the operator decides
    NOT_READY = "robot not ready"           # 13 NOT_READY: asked again after a back-off
    READY_TIMEOUT = "robot not ready in time"   # ... for `ready_timeout_s`: the operator decides
    STATE_UNKNOWN = "robot state unknown"   # after a reconnect or fault: the operator's START_UP
    HALTED = "halted"                       # STOP, EMERGENCY, MANUAL: the operator's START_UP
    ROBOT = "awaiting the robot"            # a command or transfer, or the state query, is pending
    POSE = "awaiting a tracked pose"        # CALIBRATION needs a pose that passed the gates
    TARGET = "awaiting a target"            # TARGETING needs a TargetToScanner


# Waits only an operator's command ends; the others end by themselves.
OPERATOR_WAITS = (Wait.APPROVAL, Wait.REFUSED, Wait.READY_TIMEOUT, Wait.STATE_UNKNOWN, Wait.HALTED)


@dataclass(frozen=True)
class ProcedureState:
    """Where the procedure is: the robot's `phase` as established, the `step` next (a phase, CLB
    or TGT; the query CURRENT_STATUS while its answer is awaited; None in MOVE_TO_TARGET, or while
    waiting for a pose or target), why nothing goes out (`wait`, None when the step is about to go),
    and `detail` (the robot's text, the back-off)."""
    phase: Phase
    step: Step | str | None
    wait: Wait | None
    detail: str = ""

    @property
    def awaits_operator(self) -> bool:
        return self.wait in OPERATOR_WAITS


@dataclass(frozen=True)
class Decision:
    """The procedure's answer to an operator's `command`: `accepted` or not, why, and what goes
    to the robot at once (approvals of a step go out with the next `step`)."""
    command: OperatorCommand
    accepted: bool
    text: str
    messages: tuple = ()


@dataclass
class _Block:
    phase: Phase
    wait: Wait
    detail: str


@dataclass
class _NotReadyWait:
    step: Step
    since: float
    attempts: int
    next_at: float
    text: str
    ready: bool = False          # the robot said it is in place: ask now


class BRPProcedure:
    """One procedure with one robot (a `serve` run, a Slicer connection). `pose` and `target`
    (4x4 RAS mm, or None) are the latest gated FiducialToScanner and TargetToScanner."""

    def __init__(self, protocol: BRPNavigation, pace: Pace = Pace.OPERATOR, ready_timeout_s: float = 60.0,
                 fault_retry_s: float = 1.0, poll_interval_s: float = 0.5):
        self.protocol = protocol
        self.pace = Pace(pace)
        self.ready_timeout_s = ready_timeout_s
        self.fault_retry_s = fault_retry_s
        self.poll_interval_s = poll_interval_s
        self.pose: np.ndarray | None = None
        self.target: np.ndarray | None = None
        self.target_version = 0
        self.sent_target_version = -1
        self.sent_calibration: np.ndarray | None = None   # the last CLB sent
        self.started = False              # START_UP completed in this procedure
        self.start_ups_sent = 0
        self._connected_once = False
        self._resync_at: float | None = None
        self._hold_until = 0.0            # after a fault: nothing before this
        self._approved: dict[Phase, int] = {}   # phase -> the target version it was approved for
        self._block: _Block | None = None
        self._not_ready: _NotReadyWait | None = None
        self._last_poll = -np.inf
        self._positions: collections.deque = collections.deque(maxlen=8)   # (time, matrix)
        self._moved = False
        self._in_position: bool | None = None   # IS_IN_TARGETING_POS since the TGT (None: not said)
        self._flags_seen = False   # the robot says IS_IN_TARGETING_POS: MOVE_TO_TARGET waits for its "1"

    # -- inputs -------------------------------------------------------------------------------------
    def set_target(self, target) -> bool:
        """A new TargetToScanner (None: none); False when it is the one already held."""
        new = None if target is None else np.asarray(target, dtype=float)
        if (new is None and self.target is None) or (
                new is not None and self.target is not None and np.array_equal(new, self.target)):
            return False
        self.target = new
        self.target_version += 1
        if self._block is not None and self._block.phase in (Phase.TARGETING, Phase.MOVE_TO_TARGET):
            self._block = None            # refused or not ready for the old target: try the new one
        return True

    def connected(self, now: float) -> None:
        """The link is up: the first time the procedure begins with START_UP; later, a robot that
        had started up is asked its state."""
        self.protocol.reset()
        self._not_ready = None
        self._approved.pop(Phase.MOVE_TO_TARGET, None)
        if self._block is not None and self._block.wait is Wait.STATE_UNKNOWN:
            self._block = None    # asked again below
        if self._connected_once and self.started:
            self._resync_at = now
        self._connected_once = True

    def disconnected(self) -> None:
        self.protocol.reset()
        self._resync_at = None
        self._not_ready = None
        self._approved.pop(Phase.MOVE_TO_TARGET, None)
        if not self.started:
            self._approved.pop(Phase.START_UP, None)

    def on_events(self, events, now: float) -> None:
        """What the protocol's events (from `receive` and `tick`) change in the procedure."""
        for e in events:
            if isinstance(e, (Completed, PhaseEntered)):
                name = e.name if isinstance(e, Completed) else e.phase
                # entering a phase is no sign of being ready: the robot enters, then says 13
                done = name in self.protocol.completed or name in self.protocol.transferred
                if self._not_ready is not None and self._not_ready.step == name and done:
                    self._not_ready = None
                if isinstance(e, Completed) and name is Phase.START_UP:
                    self.started = True
                    self._approved.pop(Phase.START_UP, None)
            elif isinstance(e, NotReady):
                self._not_yet(e, now)
            elif isinstance(e, Refused):
                self._not_ready = None
                self._block = _Block(phase_of(e.name), Wait.REFUSED,
                                     f"robot refused {e.name} (code {e.code}): {e.text}".rstrip(": "))
            elif isinstance(e, Halted):
                self._halted(e.phase, e.text)
            elif isinstance(e, Fault):
                self._fault(now)
            elif isinstance(e, StateReported):
                self._resume(e.phase)
            elif isinstance(e, QueryRefused) and e.name == "CURRENT_STATUS":
                self._block = _Block(Phase.START_UP, Wait.STATE_UNKNOWN,
                                     f"the robot did not report its state ({e.text or f'code {e.code}'}); "
                                     "START_UP re-initialises it, on the operator's command")
            elif isinstance(e, PositionFlag) and e.name == "IS_IN_TARGETING_POS":
                self._in_position, self._flags_seen = e.value, True
                if e.value and self._not_ready is not None:
                    self._not_ready.ready = True
            elif isinstance(e, RobotPosition):
                self._position(e.matrix, now)

    def _not_yet(self, e: NotReady, now: float) -> None:
        wait = self._waiting(e.name, now, e.text)
        wait.attempts += 1
        wait.text, wait.ready = e.text, False
        wait.next_at = now + min(0.5 * 2 ** (wait.attempts - 1), 4.0)
        if e.name is Phase.MOVE_TO_TARGET:
            # the robot is in MOVE_TO_TARGET all the same, where a travelling robot stands still:
            # back to TARGETING and the same target again (a robot measured travels on only after a
            # new TGT), then MOVE_TO_TARGET once it is in place
            self.protocol.completed.discard(Phase.TARGETING)
            self.protocol.transferred.discard(Transfer.TGT)
            self._in_position = False if self._flags_seen else None
        self._check_ready_timeout(now)

    def _waiting(self, step: Step, now: float, text: str) -> _NotReadyWait:
        """The wait for `step` (a new one since `now` unless it is that step's already)."""
        wait = self._not_ready
        if wait is None or wait.step != step:
            wait = self._not_ready = _NotReadyWait(step, now, 0, now, text)
            self._moved = False
        return wait

    def _check_ready_timeout(self, now: float) -> None:
        wait = self._not_ready
        if wait is not None and now - wait.since >= self.ready_timeout_s:
            self._not_ready = None
            self._block = _Block(phase_of(wait.step), Wait.READY_TIMEOUT,
                                 f"not ready for {wait.step} after {now - wait.since:.0f} s "
                                 f"({wait.attempts} asks): {wait.text}".rstrip(": "))

    def _halted(self, phase: Phase, text: str) -> None:
        self._not_ready = None
        self._approved.clear()
        self._block = _Block(Phase.START_UP, Wait.HALTED, f"robot in {phase}{': ' + text if text else ''}; "
                                                      "START_UP on the operator's command starts again")

    def _fault(self, now: float) -> None:
        self._not_ready = None
        self._approved.pop(Phase.MOVE_TO_TARGET, None)
        self.protocol.reset()
        if self.started:
            self._resync_at = now + self.fault_retry_s
        else:
            self._approved.pop(Phase.START_UP, None)
            self._hold_until = now + self.fault_retry_s

    def _resume(self, robot_phase: Phase | str) -> None:
        """The robot reported `robot_phase` (its own word when it is no workphase)."""
        self._resync_at = None
        if isinstance(robot_phase, Phase) and robot_phase.is_halt:
            self.protocol.resume(robot_phase)
            self._halted(robot_phase, "reported after the reconnect")
        elif isinstance(robot_phase, Phase):
            self.protocol.resume(robot_phase)
            if self._block is not None and self._block.wait is Wait.STATE_UNKNOWN:
                self._block = None
        else:
            self._block = _Block(Phase.START_UP, Wait.STATE_UNKNOWN,
                                 f"the robot reports {robot_phase!r}, not a phase it can resume from; "
                                 "START_UP re-initialises it, on the operator's command")

    def _position(self, matrix, now: float) -> None:
        if self._positions:
            step = pose_difference(self._positions[-1][1], matrix)
            if step.distance_mm > 0.05 or step.angle_deg > 0.05:
                self._moved = True
        self._positions.append((now, np.asarray(matrix, dtype=float)))
        wait = self._not_ready
        if wait is not None and self._moved and self._settled(now):
            wait.ready = True
            self._moved = False

    def _settled(self, now: float) -> bool:
        """The reports of the last second (at least 2, spanning 0.5 s) all within 0.05 mm / 0.05°."""
        recent = [(t, m) for t, m in self._positions if now - t <= 1.0]
        if len(recent) < 2 or recent[-1][0] - recent[0][0] < 0.5:
            return False
        last = recent[-1][1]
        return all(pose_difference(m, last).distance_mm <= 0.05 and pose_difference(m, last).angle_deg <= 0.05
                   for _, m in recent)

    # -- what goes out ------------------------------------------------------------------------------
    def _wanted(self) -> tuple[Step | None, Wait | None]:
        """The next step of the workflow, before approvals, refusals and back-offs."""
        p = self.protocol
        if p.halted:
            return Phase.START_UP, Wait.HALTED
        if Phase.START_UP not in p.completed:
            return Phase.START_UP, None
        if self.pose is None:
            return None, Wait.POSE
        if Phase.CALIBRATION not in p.completed:
            return Phase.CALIBRATION, None
        if Transfer.CLB not in p.transferred:
            return Transfer.CLB, None
        if Phase.PLANNING not in p.completed:
            return Phase.PLANNING, None
        if self.target is None:
            return None, Wait.TARGET
        if Phase.TARGETING not in p.completed or self._retargeted():
            return Phase.TARGETING, None
        if Transfer.TGT not in p.transferred:
            return Transfer.TGT, None
        if Phase.MOVE_TO_TARGET not in p.completed:
            return Phase.MOVE_TO_TARGET, None
        return None, None

    def _held(self, step: Step, now: float) -> str:
        """Why `step` waits for the robot to be ready ("" when it need not): MOVE_TO_TARGET for a
        robot that says where it is, until it says it is in place; a step it answered 13, until it
        says so or the back-off passed."""
        if step is Phase.MOVE_TO_TARGET and self._flags_seen:
            return "" if self._in_position else "not in its targeting position yet"
        nr = self._not_ready
        if nr is None or nr.step != step or nr.ready or now >= nr.next_at:
            return ""
        return (f"{nr.text or 'not ready'}; asked {nr.attempts}x, again in {nr.next_at - now:.1f} s "
                f"({now - nr.since:.0f} of {self.ready_timeout_s:.0f} s)")

    def _retargeted(self) -> bool:
        """A target other than the one the robot took: TARGETING again (and no NPOS meanwhile)."""
        return Transfer.TGT in self.protocol.transferred and self.target_version != self.sent_target_version

    def _approved_for(self, phase: Phase) -> bool:
        if self.pace is Pace.AUTO or not phase.moves:
            return True
        version = self._approved.get(phase)
        return version is not None and (phase is Phase.START_UP or version == self.target_version)

    def state(self, now: float) -> ProcedureState:
        """Where the procedure stands and why nothing goes out, if nothing does."""
        p = self.protocol
        if not p.idle or p.querying_state or self._resync_at is not None:
            pending = p.pending.name if p.pending is not None else "CURRENT_STATUS"
            return ProcedureState(p.phase, pending, Wait.ROBOT)
        step, wait = self._wanted()
        phase = None if step is None else phase_of(step)
        if self._block is not None and (phase == self._block.phase or self._block.wait is Wait.STATE_UNKNOWN):
            return ProcedureState(p.phase, self._block.phase, self._block.wait, self._block.detail)
        if wait is not None:
            return ProcedureState(p.phase, step, wait)
        if step is None or phase is None:
            return ProcedureState(p.phase, None, None)
        if not self._approved_for(phase):
            return ProcedureState(p.phase, phase, Wait.APPROVAL)
        held = self._held(step, now)
        if held:
            return ProcedureState(p.phase, step, Wait.NOT_READY, held)
        if now < self._hold_until:
            return ProcedureState(p.phase, step, Wait.ROBOT, "after a fault")
        return ProcedureState(p.phase, step, None)

    def step(self, now: float) -> list:
        """The messages due now: a position poll while the robot travels, then the next step of the
        workflow if nothing waits."""
        p = self.protocol
        messages = []
        if self.travelling and now - self._last_poll >= self.poll_interval_s:
            self._last_poll = now
            messages += p.query_position()
        if self._resync_at is not None and now >= self._resync_at and p.idle and not p.querying_state:
            self._resync_at = None
            p.reset()
            return messages + p.query_state(now)
        state = self.state(now)
        step = state.step if isinstance(state.step, (Phase, Transfer)) else None   # None: no step, or the query
        if state.wait is Wait.NOT_READY and step is not None:
            if self._not_ready is None or self._not_ready.step != step:
                self._waiting(step, now, state.detail)   # a hold counts toward the ready timeout
            self._check_ready_timeout(now)
        if state.wait is not None or step is None:
            return messages
        return messages + self._send(step, now)

    def _send(self, step: Step, now: float) -> list:
        p = self.protocol
        if step is Transfer.CLB:
            self.sent_calibration = orthonormalize(self.pose)
            return p.transfer(Transfer.CLB, self.sent_calibration, now)
        if step is Transfer.TGT:
            self.sent_target_version = self.target_version
            self._in_position = None
            return p.transfer(Transfer.TGT, orthonormalize(self.target), now)
        if step is Phase.START_UP:
            self.start_ups_sent += 1
        if step is Phase.TARGETING and self._retargeted():
            p.retarget()
        return p.command(step, now)

    @property
    def travelling(self) -> bool:
        """The robot may be moving to its targeting position or the target: its position is polled."""
        p = self.protocol
        if p.halted:
            return False
        return self._not_ready is not None or (Transfer.TGT in p.transferred
                                                and Phase.MOVE_TO_TARGET not in p.completed)

    def may_send_pose(self) -> str:
        """"" when a gated pose may go out as NPOS (the protocol has its own checks too), else why not."""
        if self.target_version != self.sent_target_version:
            return "a new target waits for TARGETING"
        return ""

    # -- the operator ----------------------------------------------------------------------------------
    def operator(self, command: OperatorCommand, now: float) -> Decision:
        """The operator's command: a halt or RETRACT_NEEDLE goes out at once; START_UP starts (or
        re-initialises) the robot at once; any other phase is approved when it is the step the
        procedure waits for (and ends a wait for the operator there)."""
        p = self.protocol
        phase = command.phase
        if phase is not None and phase.is_halt:
            messages = p.command(phase, now)
            self._not_ready = None
            self._approved.clear()
            return Decision(command, True, f"{command} sent", tuple(messages))
        if command is OperatorCommand.RETRACT_NEEDLE:
            return Decision(command, True, "RETRACT_NEEDLE sent", tuple(p.retract_needle()))
        if command is OperatorCommand.START_UP:
            try:
                messages = p.command(Phase.START_UP, now)
            except StateError as exc:
                return Decision(command, False, str(exc))
            self.start_ups_sent += 1
            self._block = self._not_ready = self._resync_at = None
            self._hold_until = 0.0
            self._approved = {Phase.START_UP: self.target_version}
            return Decision(command, True, "START_UP sent: the robot initialises", tuple(messages))
        state = self.state(now)
        if state.wait is Wait.ROBOT:
            return Decision(command, False, f"{state.step} is still awaiting the robot; {command} must wait")
        step, _ = self._wanted()
        wanted = None if step is None else phase_of(step)
        if wanted is None or wanted is not phase:
            awaited = f"the next step is {wanted}" if wanted else "no phase is to be commanded now"
            return Decision(command, False, f"not awaiting {command}: robot in {p.phase}, {awaited}")
        self._approved[wanted] = self.target_version
        if self._block is not None and self._block.phase is wanted:
            self._block = None
        if self._not_ready is not None and phase_of(self._not_ready.step) is wanted:
            self._not_ready.ready = True
        return Decision(command, True, f"{command} approved")
