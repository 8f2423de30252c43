"""The navigation side of the BRP robot protocol as a pure state machine: messages and times in,
messages and events out, no sockets, threads or clocks (in the manner of h11).

The protocol (docs/design.md §8; the NA-MIC page "ProstateBRP OpenIGTLink Communication (June
2013)", the public reference programs ProstateBRP/CommunicationTest and the later NPOS extension):

- **A phase command**: STRING `CMD_<id>` = the phase. The robot acknowledges it when it has taken
  it — STRING `ACK_<id>` echoing the phase, within `BRPTimeouts.ack_s` — then reports STATUS
  `CURRENT_STATUS` (its phase in the error-name field: the robot's state report, never a
  completion), and completes the phase with a STATUS whose device name is the phase within
  `completion_s` of the ACK: code 1 completes it, any other code is the robot's refusal (13 not
  ready, 10 configuration error, …) and nothing more is sent in that phase. PLANNING and
  CALIBRATION have no completion of their own (the reference robot sends none): the phase is
  entered when the CURRENT_STATUS names it; CALIBRATION completes with its transfer.
- **A transfer**: TRANSFORM `CLB_<id>` (the calibration, in CALIBRATION) or `TGT_<id>` (the target,
  once TARGETING completed) → TRANSFORM `ACK_<id>` echoing the matrix (within 1e-4) within `ack_s`
  → STATUS `CALIBRATION` / `TARGET` within `completion_s`. The robot's reachable target arrives as
  TRANSFORM `TARGET` or `REACHABLE_TARGET`, before or after that STATUS.
- **MOVE_TO_TARGET**: once entered, each gated pose goes out as TRANSFORM `NPOS_<id>`; each must be
  answered by TRANSFORM `ACK_<id>` within `npos_ack_s`. At most `npos_window` may be outstanding:
  a pose offered while the window is full is not sent (counted in `skipped`; the next one is the
  newer anyway). `missing_acks_fault` ACKs missing in a row are a fault. STATUS `MOVE_TO_TARGET`
  code 1 (arrived) changes nothing; any other code stops NPOS.
- **Halts**: STOP, EMERGENCY and MANUAL — a CURRENT_STATUS naming one of them from the robot, or
  the operator's command — halt all sending at once: `send_pose` refuses until a new session.
- **Not ready yet**: a completion with code 13 NOT_READY (a robot still travelling to its
  targeting position says it to MOVE_TO_TARGET) is `NotReady`, not a refusal: the phase stays
  undone and may be asked again (same command, a new id); what decides when is the procedure's
  (``brp_procedure``).
- **Queries** the navigation may send at any time, answered by the later robots: STRING
  `CURRENT_POSITION` (TRANSFORM `CURRENT_POSITION`, and on some STRING `IS_IN_TARGETING_POS` and
  `HAS_REACHED_TARGET`, "1" or "0"); STRING `CURRENT_STATUS` (a STATUS named after the robot's
  phase, code 1 — or, from a robot that reports it that way, STATUS `CURRENT_STATUS` with the phase
  in the error-name field). That answer is indistinguishable from a phase's completion, so the
  state is asked only while nothing is pending (`query_state`), and its answer is `StateReported`.
  STRING `RETRACT_NEEDLE` (the operator's) is answered by a STATUS `RETRACT_NEEDLE`
  (`RetractAnswered`); a robot that does not know a STRING may answer STATUS `ACK_<name>` with
  another code (`QueryRefused`) — never a fault.
- Never a command before the previous one completed or failed (`StateError`), except a halt.

Ids are 4-digit counters shared by every command and transfer (at most 16 bytes, docs/design.md
§5). Matrices from the robot must have passed `core.transforms.require_rigid` before they are
given to `receive` (the session counts and reports those that did not). Times are seconds on any
monotonic clock.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from ..core.errors import StateError
from ..tracking.status import HALT_PHASES, StatusCode
from .messages import StringMessage, TransformMessage
from .robot_reports import RobotRefusal


class Phase(StrEnum):
    """A BRP workphase. The value is its name on the wire: the STRING of `CMD_<id>`, its ACK's
    echo, the device name of its completion STATUS, the error name of a CURRENT_STATUS."""
    START_UP = "START_UP"
    PLANNING = "PLANNING"
    CALIBRATION = "CALIBRATION"
    TARGETING = "TARGETING"
    MOVE_TO_TARGET = "MOVE_TO_TARGET"
    STOP = "STOP"
    MANUAL = "MANUAL"
    EMERGENCY = "EMERGENCY"
    NONE = "NONE"   # the navigation's own: no phase established yet (before START_UP); no robot says it

    @classmethod
    def parse(cls, name: str) -> Phase | None:
        """The workphase a peer named, or None for any other word (NONE included)."""
        try:
            phase = cls(name)
        except ValueError:
            return None
        return None if phase is cls.NONE else phase

    @property
    def is_halt(self) -> bool:
        """STOP, MANUAL, EMERGENCY: the robot takes no motion command."""
        return self in HALT_PHASES

    @property
    def moves(self) -> bool:
        """The robot moves in it (homing, travel, insertion): in operator pace it waits for an approval."""
        return self in (Phase.START_UP, Phase.TARGETING, Phase.MOVE_TO_TARGET)

    @property
    def completes_itself(self) -> bool:
        """False for the phases the reference robot enters without a completion STATUS of their own."""
        return self not in (Phase.PLANNING, Phase.CALIBRATION)


class Transfer(StrEnum):
    """A BRP transfer; the value is the device-name prefix of its TRANSFORM (`CLB_<id>`, `TGT_<id>`)."""
    CLB = "CLB"   # the calibration (ZFrameToScanner), in CALIBRATION
    TGT = "TGT"   # the target, once TARGETING completed

    @property
    def phase(self) -> Phase:
        """The phase it belongs to: the robot must be in it, and the operator commands it again."""
        return Phase.CALIBRATION if self is Transfer.CLB else Phase.TARGETING

    @property
    def completion(self) -> str:
        """The device name of the STATUS that completes it."""
        return "CALIBRATION" if self is Transfer.CLB else "TARGET"


Step = Phase | Transfer   # what is commanded or transferred: a pending message's, an answer's name


def phase_of(step: Step) -> Phase:
    """The phase a step belongs to (a transfer's phase; a phase is its own)."""
    return step.phase if isinstance(step, Transfer) else step


# the workphases by name, as plain strings (their repr in error messages is the name)
PHASES = tuple(p.value for p in Phase if p is not Phase.NONE)
COMPLETIONS = tuple(t.completion for t in Transfer)
REACHABLE_NAMES = ("TARGET", "REACHABLE_TARGET")
POSITION_FLAGS = ("IS_IN_TARGETING_POS", "HAS_REACHED_TARGET")
ECHO_TOLERANCE = 1e-4


@dataclass(frozen=True)
class BRPTimeouts:
    """Seconds: the ACK of a command or transfer, its completion after the ACK, an NPOS's ACK;
    how many NPOS may be outstanding and how many missing ACKs in a row are a fault."""
    ack_s: float = 2.0
    completion_s: float = 10.0
    npos_ack_s: float = 2.0
    npos_window: int = 2
    missing_acks_fault: int = 5


# -- events ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Acknowledged:
    """The robot took `name` (a phase or CLB/TGT) after `latency_s`."""
    name: Step
    latency_s: float


@dataclass(frozen=True)
class PhaseEntered:
    phase: Phase


@dataclass(frozen=True)
class Completed:
    """`name` (a phase, or CLB/TGT) completed, `handshake_s` after its command or transfer was sent."""
    name: Step
    handshake_s: float
    text: str = ""


@dataclass(frozen=True)
class Refused:
    """The robot answered `name` with a code other than 1: nothing more goes out in that phase."""
    name: Step
    code: int
    text: str


@dataclass(frozen=True)
class NotReady:
    """The robot answered `name` (a phase, or CLB/TGT) with 13 NOT_READY: not yet. Nothing is
    pending; the phase stays undone and may be asked again."""
    name: Step
    text: str


@dataclass(frozen=True)
class StateReported:
    """The robot's answer to `query_state`: the phase it says it is in -- a `Phase`, or its own word
    (a str) when that is no workphase (the robots measured say UNDEFINED after a reconnect)."""
    phase: Phase | str


@dataclass(frozen=True)
class QueryRefused:
    """The robot answered the STRING `name` (a query or RETRACT_NEEDLE) with STATUS ACK_<name>
    and a code other than 1, or did not answer `query_state` within the ACK timeout (code 0)."""
    name: str
    code: int
    text: str = ""


@dataclass(frozen=True)
class PositionFlag:
    """STRING IS_IN_TARGETING_POS or HAS_REACHED_TARGET from the robot: ``name`` and its value."""
    name: str
    value: bool


@dataclass(frozen=True)
class RetractAnswered:
    """STATUS RETRACT_NEEDLE: code 1, the robot retracts; any other, it refused."""
    code: int
    text: str = ""


@dataclass(frozen=True)
class Halted:
    """The robot (or the operator's command) went to STOP, EMERGENCY or MANUAL."""
    phase: Phase
    text: str = ""


@dataclass(frozen=True)
class Fault:
    """The robot broke the protocol or did not answer in time; the session starts again."""
    reason: str


@dataclass(frozen=True)
class ReachableTarget:
    matrix: np.ndarray


@dataclass(frozen=True)
class RobotPosition:
    matrix: np.ndarray


@dataclass(frozen=True)
class PoseAcknowledged:
    name: str
    latency_s: float


@dataclass(frozen=True)
class PoseUnacknowledged:
    name: str


@dataclass(frozen=True)
class Arrived:
    """STATUS MOVE_TO_TARGET code 1: the robot says it reached the target."""
    text: str = ""


@dataclass(frozen=True)
class PoseOffer:
    """What `send_pose` did: the NPOS to send (none, or one), and what kind of refusal it was if none."""
    messages: list
    refusal: RobotRefusal
    reason: str


# -- the machine ---------------------------------------------------------------------------------
class _Sent(StrEnum):
    """What a pending message was: a phase command (STRING CMD_*), or a transfer (TRANSFORM CLB_* / TGT_*)."""
    COMMAND = "command"
    TRANSFER = "transfer"


@dataclass
class _Pending:
    kind: _Sent
    name: Step
    ident: str
    sent: float
    deadline: float
    acked: float | None = None
    matrix: np.ndarray | None = None
    completes: str = ""  # the STATUS device name that completes it ("" : entering is enough)


@dataclass
class BRPStatistics:
    """Handshake seconds per phase or transfer (last one), ACK latencies (s), NPOS counts."""
    handshake_s: dict = field(default_factory=dict)
    ack_latencies_s: list = field(default_factory=list)
    npos_sent: int = 0
    npos_acked: int = 0
    npos_skipped: int = 0
    npos_unacknowledged: int = 0

    def ack_percentile_ms(self, q: float) -> float:
        return float(np.percentile(self.ack_latencies_s, q) * 1e3) if self.ack_latencies_s else float("nan")

    def describe(self) -> str:
        phases = ", ".join(f"{k} {v * 1e3:.0f} ms" for k, v in self.handshake_s.items())
        return (f"handshakes {phases or 'none'}; ACK p50 {self.ack_percentile_ms(50):.0f} ms "
                f"p99 {self.ack_percentile_ms(99):.0f} ms; NPOS sent {self.npos_sent}, acked {self.npos_acked}, "
                f"skipped {self.npos_skipped}, unacknowledged {self.npos_unacknowledged}")


class BRPNavigation:
    """One BRP session's state on the navigation side. `phase` is the robot's phase as far as the
    protocol established it (`Phase.NONE` before START_UP); `pending` what is awaited, if anything."""

    def __init__(self, timeouts: BRPTimeouts | None = None):
        self.timeouts = timeouts or BRPTimeouts()
        self.stats = BRPStatistics()
        self._ids = itertools.count(1)
        self.reset()

    def reset(self) -> None:
        """A new session (after a fault or a reconnect): nothing pending, no phase, no NPOS.
        Statistics and ids carry on, so a reply to an old command can never match a new one."""
        self.phase = Phase.NONE
        self.completed: set[Phase] = set()       # phases whose command completed (or was entered)
        self.transferred: set[Transfer] = set()  # CLB, TGT once their STATUS said 1
        self.refused: Refused | None = None
        self.not_ready: NotReady | None = None
        self.halted = False
        self._state_query: float | None = None   # the deadline of a CURRENT_STATUS query
        self._arrived = False                     # STATUS MOVE_TO_TARGET 1 after its completion
        self.pending: _Pending | None = None
        self._npos: dict[str, float] = {}
        self._missing_in_row = 0

    @property
    def idle(self) -> bool:
        return self.pending is None

    def retarget(self) -> None:
        """A new target: TARGETING, TGT and MOVE_TO_TARGET are to be done again; no NPOS until then."""
        again = (Phase.TARGETING, Transfer.TGT, Phase.MOVE_TO_TARGET)
        self.completed -= {Phase.TARGETING, Phase.MOVE_TO_TARGET}
        self.transferred.discard(Transfer.TGT)
        self._npos.clear()
        if self.refused is not None and self.refused.name in again:
            self.refused = None
        if self.not_ready is not None and self.not_ready.name in again:
            self.not_ready = None

    def resume(self, name: Phase | str) -> None:
        """After a reconnect or a fault, the robot reports `robot_phase`: a robot that has started up
        (START_UP … MOVE_TO_TARGET) resumes without a new START_UP -- CALIBRATION, PLANNING, the
        target and MOVE_TO_TARGET are to be done again, so no NPOS goes out before MOVE_TO_TARGET is
        entered and completed anew. A halt phase leaves it halted. Any other word is a StateError:
        nothing to resume from (the procedure waits for the operator's START_UP then)."""
        robot_phase = Phase.parse(name)
        if robot_phase is None:
            raise StateError(f"the robot reports {str(name)!r}, not a BRP phase to resume from")
        self.reset()
        self.phase = robot_phase
        if robot_phase.is_halt:
            self.halted = True
        else:
            self.completed = {Phase.START_UP}

    @property
    def querying_state(self) -> bool:
        return self._state_query is not None

    def _next_id(self) -> str:
        return f"{next(self._ids):04d}"

    # -- what the navigation sends --------------------------------------------------------------
    def command(self, name: Phase | str, now: float) -> list:
        """The CMD for the phase `name`. A halt may interrupt anything; any other command needs the
        previous one finished (StateError)."""
        phase = Phase.parse(name)
        if phase is None:
            raise StateError(f"unknown BRP phase {str(name)!r}; one of {PHASES}")
        if not phase.is_halt:
            if self.pending is not None:
                raise StateError(f"{self.pending.name} is still awaiting the robot; {phase} must wait")
            if phase is Phase.START_UP:
                self.reset()   # a new session, also after a halt
            elif self.halted:
                raise StateError(f"the robot is in {self.phase}: a new session starts from START_UP")
        ident = self._next_id()
        self._state_query = None
        self._arrived = False
        # asked again: the last answer to it is history
        if self.not_ready is not None and self.not_ready.name == phase:
            self.not_ready = None
        if self.refused is not None and self.refused.name == phase:
            self.refused = None
        self.pending = _Pending(_Sent.COMMAND, phase, ident, now, now + self.timeouts.ack_s,
                                completes=phase if phase.completes_itself else "")
        if phase.is_halt:
            self.halted = True
            self._npos.clear()
        return [StringMessage(phase, device_name=f"CMD_{ident}")]

    def transfer(self, name: Transfer | str, matrix, now: float) -> list:
        """CLB (in CALIBRATION) or TGT (once TARGETING completed) with `matrix` (4x4, RAS mm)."""
        try:
            prefix = Transfer(name)
        except ValueError:
            raise StateError(f"unknown BRP transfer {str(name)!r}") from None
        needed = prefix.phase
        if self.pending is not None or self.halted:
            raise StateError(f"{prefix} cannot go out now ({self._state_text()})")
        if self.phase != needed or (prefix is Transfer.TGT and Phase.TARGETING not in self.completed):
            raise StateError(f"{prefix} needs the robot in {needed}, it is in {self.phase}")
        ident = self._next_id()
        if self.not_ready is not None and self.not_ready.name == prefix:
            self.not_ready = None
        if self.refused is not None and self.refused.name == prefix:
            self.refused = None
        m = np.asarray(matrix, dtype=float)
        self.pending = _Pending(_Sent.TRANSFER, prefix, ident, now, now + self.timeouts.ack_s, matrix=m,
                                completes=prefix.completion)
        return [TransformMessage(m, device_name=f"{prefix}_{ident}")]

    def send_pose(self, matrix, timestamp: float, now: float) -> PoseOffer:
        """An NPOS for a gated pose, or no message and why not."""
        if self.halted:
            return PoseOffer([], RobotRefusal.HALTED, f"robot in {self.phase}: halted")
        if self.refused is not None:
            return PoseOffer([], RobotRefusal.NOT_IN_PHASE,
                             f"robot refused {self.refused.name} (code {self.refused.code}): {self.refused.text}")
        if (self.phase is not Phase.MOVE_TO_TARGET or self.pending is not None
                or Phase.MOVE_TO_TARGET not in self.completed):
            return PoseOffer([], RobotRefusal.NOT_IN_PHASE,
                             f"robot in {self._state_text()}; poses go out only in MOVE_TO_TARGET, once completed")
        if len(self._npos) >= self.timeouts.npos_window:
            self.stats.npos_skipped += 1
            return PoseOffer([], RobotRefusal.WINDOW_FULL, f"{len(self._npos)} NPOS awaiting their ACK: skipped "
                                                           "(latest wins)")
        name = f"NPOS_{self._next_id()}"
        self._npos[name] = now
        self.stats.npos_sent += 1
        message = TransformMessage(np.asarray(matrix, dtype=float), device_name=name, timestamp=timestamp)
        return PoseOffer([message], RobotRefusal.SENT, f"{name} sent")

    def query_state(self, now: float) -> list:
        """STRING CURRENT_STATUS: the robot is to say its phase (`StateReported`, or `QueryRefused`
        after the ACK timeout). Only while nothing is pending: its answer looks like a completion."""
        if self.pending is not None:
            raise StateError(f"{self.pending.name} is still awaiting the robot; its state is asked afterwards")
        self._state_query = now + self.timeouts.ack_s
        return [StringMessage("CURRENT_STATUS", device_name="CURRENT_STATUS")]

    @staticmethod
    def query_position() -> list:
        """STRING CURRENT_POSITION: the robot answers TRANSFORM CURRENT_POSITION (and, on some,
        IS_IN_TARGETING_POS and HAS_REACHED_TARGET)."""
        return [StringMessage("CURRENT_POSITION", device_name="CURRENT_POSITION")]

    @staticmethod
    def retract_needle() -> list:
        """STRING RETRACT_NEEDLE (the operator's): answered by STATUS RETRACT_NEEDLE."""
        return [StringMessage("RETRACT_NEEDLE", device_name="RETRACT_NEEDLE")]

    def _state_text(self) -> str:
        if self.pending is not None:
            return f"{self.phase}, awaiting {self.pending.name}"
        return self.phase

    # -- what the robot sends -------------------------------------------------------------------
    def receive(self, message, now: float) -> list:
        """Events for one message from the robot (its matrices already checked rigid)."""
        kind, name = message.message_type, message.device_name
        if kind == "TRANSFORM":
            if name == "CURRENT_POSITION":
                return [RobotPosition(np.asarray(message.matrix, float))]
            if name in REACHABLE_NAMES:
                return [ReachableTarget(np.asarray(message.matrix, float))]
            if name.startswith("ACK_"):
                return self._transform_ack(message, now)
            return []
        if kind == "STRING" and name.startswith("ACK_"):
            return self._command_ack(message, now)
        if kind == "STRING" and name in POSITION_FLAGS:
            return [PositionFlag(name, message.string.strip() == "1")]
        if kind == "STATUS":
            if name.startswith("ACK_") and message.code != StatusCode.OK:
                return self._query_refused(name[4:], message)
            if name == "RETRACT_NEEDLE":
                return [RetractAnswered(int(message.code), message.status_string)]
            if self._state_query is not None and self.pending is None and name not in COMPLETIONS:
                self._state_query = None
                # a robot that reports its state as CURRENT_STATUS puts the phase in the error name
                said = message.error_name if name == "CURRENT_STATUS" else name
                return [StateReported(Phase.parse(said) or said)]
            if name == "CURRENT_STATUS":
                return self._state_report(message, now)
            return self._completion(message, now)
        return []

    def _query_refused(self, name, message) -> list:
        if name == "CURRENT_STATUS":
            self._state_query = None
        return [QueryRefused(name, int(message.code), message.status_string)]

    def _command_ack(self, message, now) -> list:
        p = self.pending
        if p is None or p.kind is not _Sent.COMMAND or message.device_name != f"ACK_{p.ident}" or p.acked is not None:
            return []   # a late or repeated ACK of something already settled
        if message.string != p.name:
            return self._fault(f"ACK_{p.ident} echoed '{message.string}', not '{p.name}'")
        p.acked, p.deadline = now, now + self.timeouts.completion_s
        self.stats.ack_latencies_s.append(now - p.sent)
        return [Acknowledged(p.name, now - p.sent)]

    def _transform_ack(self, message, now) -> list:
        name = message.device_name
        if name.replace("ACK_", "NPOS_", 1) in self._npos:
            sent = self._npos.pop(name.replace("ACK_", "NPOS_", 1))
            self.stats.npos_acked += 1
            self.stats.ack_latencies_s.append(now - sent)
            self._missing_in_row = 0
            return [PoseAcknowledged(name, now - sent)]
        p = self.pending
        if p is None or p.kind is not _Sent.TRANSFER or name != f"ACK_{p.ident}" or p.acked is not None:
            return []
        assert p.matrix is not None   # a transfer carries its matrix
        if not np.allclose(message.matrix, p.matrix, atol=ECHO_TOLERANCE):
            return self._fault(f"ACK_{p.ident} does not echo {p.name}_{p.ident}")
        p.acked, p.deadline = now, now + self.timeouts.completion_s
        self.stats.ack_latencies_s.append(now - p.sent)
        return [Acknowledged(p.name, now - p.sent)]

    def _state_report(self, message, now) -> list:
        robot_phase = Phase.parse(message.error_name)   # None: a word that is no workphase
        p = self.pending
        if robot_phase is not None and robot_phase.is_halt and not (p is not None and p.name == robot_phase):
            self.halted, self.phase, self.pending = True, robot_phase, None
            self._npos.clear()
            return [Halted(robot_phase, message.status_string)]
        if p is None or p.kind is not _Sent.COMMAND or p.acked is None or robot_phase is not p.name:
            return []   # the robot's state, reported on its own or before it took the command
        phase = phase_of(p.name)
        if message.code != StatusCode.OK:
            return self._refuse(p.name, message.code, message.status_string)
        events: list = [] if self.phase is phase else [PhaseEntered(phase)]
        self.phase = phase
        if not p.completes:
            self.pending = None
            self.completed.add(phase)
            self.stats.handshake_s[p.name] = now - p.sent
        return events

    def _completion(self, message, now) -> list:
        name, code = message.device_name, message.code
        p = self.pending
        if p is not None and p.acked is not None and name == p.completes:
            self.pending = None
            if isinstance(p.name, Phase) and self.phase is not p.name:
                self.phase = p.name   # a robot that completes without a CURRENT_STATUS first
            if code == StatusCode.NOT_READY:
                self.not_ready = NotReady(p.name, message.status_string)
                return [self.not_ready]
            if code != StatusCode.OK:
                return self._refuse(p.name, code, message.status_string)
            if isinstance(p.name, Phase):
                self.completed.add(p.name)
            else:
                self.transferred.add(p.name)
            self.stats.handshake_s[p.name] = now - p.sent
            events: list = [Completed(p.name, now - p.sent, message.status_string)]
            if isinstance(p.name, Phase) and p.name.is_halt:
                events.append(Halted(p.name, message.status_string))
            return events
        if name == Phase.MOVE_TO_TARGET and self.phase is Phase.MOVE_TO_TARGET and p is None:
            if code == StatusCode.OK:
                # some robots say it again after every NPOS: once is news
                if self._arrived:
                    return []
                self._arrived = True
                return [Arrived(message.status_string)]
            self._npos.clear()
            return self._refuse(Phase.MOVE_TO_TARGET, code, message.status_string)
        return []

    def _refuse(self, name: Step, code, text) -> list:
        self.pending = None
        if isinstance(name, Phase):
            self.completed.discard(name)   # refused after it completed (MOVE_TO_TARGET): to be done again
        self.refused = Refused(name, int(code), text)
        self._npos.clear()
        return [self.refused]

    def _fault(self, reason) -> list:
        self.pending = None
        return [Fault(reason)]

    # -- time --------------------------------------------------------------------------------------
    def tick(self, now: float) -> list:
        """Events for what timed out by `now`."""
        events: list = []
        for name, sent in list(self._npos.items()):
            if now - sent > self.timeouts.npos_ack_s:
                del self._npos[name]
                self.stats.npos_unacknowledged += 1
                self._missing_in_row += 1
                events.append(PoseUnacknowledged(name))
        if self._missing_in_row >= self.timeouts.missing_acks_fault:
            self._missing_in_row = 0
            events += self._fault(f"{self.timeouts.missing_acks_fault} NPOS in a row without an ACK "
                                  f"within {self.timeouts.npos_ack_s * 1e3:.0f} ms")
        if self._state_query is not None and now > self._state_query:
            self._state_query = None
            events.append(QueryRefused("CURRENT_STATUS", 0, f"no answer within {self.timeouts.ack_s * 1e3:.0f} ms"))
        p = self.pending
        if p is not None and now > p.deadline:
            label = f"{p.name}_{p.ident}" if p.kind is _Sent.TRANSFER else f"CMD_{p.ident} {p.name}"
            if p.acked is None:
                events += self._fault(f"no ACK_{p.ident} for {label} within {self.timeouts.ack_s * 1e3:.0f} ms")
            else:
                awaited = f"STATUS {p.completes}" if p.completes else f"CURRENT_STATUS naming {p.name}"
                events += self._fault(f"no {awaited} within {self.timeouts.completion_s * 1e3:.0f} ms "
                                      f"of ACK_{p.ident}")
        return events

