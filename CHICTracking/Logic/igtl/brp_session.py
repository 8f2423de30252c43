"""The tracking side's session with a BRP robot controller: the procedure (``brp_procedure``) on
the pure protocol (``brp_protocol``), driven over an `IGTLClient` (the robot is the server) by
one thread.

What goes out and when is the procedure's (START_UP once, PLANNING and CALIBRATION on their own,
TARGETING and MOVE_TO_TARGET for the current target; in ``operator`` pace START_UP, TARGETING and
MOVE_TO_TARGET wait for the operator's approval; a robot that says 13 NOT_READY is asked again; a
reconnect or a fault resumes from the phase the robot reports). Every tracked slice is offered
(`offer`): the latest gated pose is kept for CLB, and in MOVE_TO_TARGET (entered and completed)
goes out as `NPOS_<id>` (timestamp = image acquisition time).

The operator (`operator`: STRING CHIC_OPERATOR through `serve`, the Slicer panel's buttons)
approves a phase, halts the robot (STOP, EMERGENCY, MANUAL: at any time), re-initialises it
(START_UP) or retracts the needle (RETRACT_NEEDLE, passed on; a robot that refuses it is
reported, not faulted). Every decision is audited with who sent it, the phase, the target and
the pose in use.

Reports (`RobotCallbacks.on_link_state`, CHICRobotLink): code 1 with the phase on each phase
entered; 13 AWAITING_OPERATOR "awaiting operator: <phase> ..." with what it will do (the target's
position, how far the robot is from it); 13 with the step while the robot is not ready, with the
back-off; the robot's code and text for a refusal; 2 FAULT (timeout, broken echo); 14 for a halt;
13/7 while connecting / disconnected. While the robot travels its position is polled (2/s) and
the remaining distance to the reachable target is reported.

Requested against reached (`accuracy`, ``tracking.robot_accuracy``; `RobotCallbacks.on_accuracy`):
MOVE_TO_TARGET entered is a move to the target, done at its completion (STATUS MOVE_TO_TARGET 1);
each NPOS a move by inv(pose) · target, done at its ACK; a refusal, halt, fault or the link lost
drops the move in hand. Its sample is the next pose offered from an image acquired once the
robot's CURRENT_POSITION reports settled after that (at least one report after it was done: a
robot that reports no position gives no sample), the last of them the robot's account.

Every TRANSFORM from the robot must be rigid (``robot_reports.LinkReports.rigid``) before the
protocol sees it: one that is not is dropped, counted in `invalid_matrices` and reported.
"""
from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from ..core.correction import Gate
from ..core.transforms import invert_rigid, orthonormalize
from ..tracking.robot_accuracy import AccuracyRecorder, MoveKind
from ..tracking.status import StatusCode
from .audit import APPROVED, REFUSED, AuditAction
from .brp_procedure import BRPProcedure, Decision, OperatorCommand, Pace, ProcedureState, Wait
from .brp_protocol import (
    REACHABLE_NAMES,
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
    QueryRefused,
    ReachableTarget,
    Refused,
    RetractAnswered,
    RobotPosition,
    StateReported,
    Transfer,
)
from .device_name import DeviceName
from .robot_reports import (
    TRACKING_GATES_REFUSED,
    LinkReports,
    RobotCallbacks,
    RobotProtocol,
    RobotRefusal,
    RobotSends,
    RobotVerdict,
    RobotView,
    describe_reply,
)
from .transport import ClientState, IGTLClient

log = logging.getLogger(__name__)

ROBOT_POSES = ("CURRENT_POSITION",) + REACHABLE_NAMES   # the robot's TRANSFORMs for the clients
AWAITING_OPERATOR = "AWAITING_OPERATOR"
_WHAT_IT_DOES = {Phase.START_UP: "initialises the robot (homing, checks)",
                 Phase.TARGETING: "the robot travels to its targeting position",
                 Phase.MOVE_TO_TARGET: "the robot inserts to the target"}


@dataclass(frozen=True)
class BRPSettings:
    """How a BRP session runs: the protocol's timeouts, who paces the motion phases, how long a
    robot that says NOT_READY is waited for (s), and the pause after a fault (s)."""
    timeouts: BRPTimeouts = field(default_factory=BRPTimeouts)
    pace: Pace = Pace.OPERATOR
    ready_timeout_s: float = 60.0
    fault_retry_s: float = 1.0


def _position(matrix) -> tuple | None:
    return None if matrix is None else tuple(round(float(v), 3) for v in np.asarray(matrix)[:3, 3])


def _matrix_text(matrix) -> str:
    if matrix is None:
        return "none"
    return "[" + ", ".join("[" + ", ".join(f"{v:.4f}" for v in row) + "]" for row in np.asarray(matrix)[:3]) + "]"


class BRPSession:
    """A BRP robot link for `TrackingServer` and the Slicer logic. `phase` is the robot's phase as
    the protocol established it ("DISCONNECTED" while the link is down, "FAULT" after a fault);
    `last_reply` the robot's last ACK or STATUS in words."""
    protocol = RobotProtocol.BRP
    sends = RobotSends.NPOS

    def __init__(self, host: str, port: int, callbacks: RobotCallbacks | None = None,
                 settings: BRPSettings | None = None, io=None):
        self.address = (host, int(port))
        self.settings = settings or BRPSettings()
        self.timeouts = self.settings.timeouts
        self.callbacks = callbacks or RobotCallbacks()
        self.protocol_state = BRPNavigation(self.timeouts)
        self.procedure = BRPProcedure(self.protocol_state, self.settings.pace, self.settings.ready_timeout_s,
                                      self.settings.fault_retry_s)
        self._lock = threading.RLock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._link = "DISCONNECTED"      # or FAULT until the procedure resumes
        self.faults: list[str] = []
        self.last_reply = ""
        self.calibration: np.ndarray | None = None   # the CLB the robot accepted
        self.reachable_target: np.ndarray | None = None
        self.robot_position: np.ndarray | None = None
        self._reported_state: ProcedureState | None = None
        self._reported_remaining: float | None = None
        self._announced = ""   # the phase "robot in ..." was last reported for
        self.reports = LinkReports(self.callbacks)
        # an NPOS is acknowledged before the robot moves: its position reports say when it is done
        self.accuracy = AccuracyRecorder(self.protocol, lambda sample: self.callbacks.on_accuracy(sample),
                                         report_required=True)
        # queue_size=0: every message is handled as it arrives (_received); a queue nobody reads would overflow
        self.client = IGTLClient(on_message=self._received, on_state=self._state, reconnect=True, io=io, queue_size=0)
        self._thread = threading.Thread(target=self._run, name="brp-session", daemon=True)

    # -- state ---------------------------------------------------------------------------------
    @property
    def phase(self) -> str:
        with self._lock:
            return self._link or self.protocol_state.phase

    @property
    def halted(self) -> bool:
        with self._lock:
            return self.protocol_state.halted

    @property
    def ready(self) -> bool:
        """MOVE_TO_TARGET completed and nothing held: the next gated pose goes out as NPOS."""
        with self._lock:
            p = self.protocol_state
            return (self._link == "" and not p.halted and p.refused is None and p.pending is None
                    and Phase.MOVE_TO_TARGET in p.completed and not self.procedure.may_send_pose())

    @property
    def travelling(self) -> bool:
        """From the TGT until MOVE_TO_TARGET completed (and while a step waits for the robot to be
        ready): the robot may be on its way, its position is polled."""
        with self._lock:
            return self.procedure.travelling

    @property
    def pose(self) -> np.ndarray | None:
        return self.procedure.pose

    @property
    def target(self) -> np.ndarray | None:
        return self.procedure.target

    @property
    def stats(self):
        return self.protocol_state.stats

    @property
    def sent_npos(self) -> int:
        return self.stats.npos_sent

    @property
    def invalid_matrices(self) -> int:
        """TRANSFORMs from the robot dropped because their matrix is not rigid."""
        return self.reports.dropped

    def describe(self) -> str:
        return f"BRP (pace {self.settings.pace}, START_UP sent {self.procedure.start_ups_sent}) {self.stats.describe()}"

    def remaining_mm(self) -> float | None:
        """From the robot's last reported position to the reachable target (or our target), mm."""
        with self._lock:
            goal = self.reachable_target if self.reachable_target is not None else self.procedure.target
            if goal is None or self.robot_position is None:
                return None
            return float(np.linalg.norm(self.robot_position[:3, 3] - goal[:3, 3]))

    def view(self) -> RobotView:
        with self._lock:
            state = self.procedure.state(time.monotonic())
            waiting = "" if state.wait is None else f"{state.wait}: {state.step}" + (
                f" ({state.detail})" if state.detail else "")
            return RobotView(RobotProtocol.BRP, self.phase, pace=str(self.settings.pace),
                             awaiting=state.step if state.awaits_operator else None, waiting=waiting,
                             target_ras=_position(self.procedure.target), robot_ras=_position(self.robot_position),
                             remaining_mm=self.remaining_mm(), last_reply=self.last_reply,
                             faults=tuple(self.faults[-5:]), statistics=self.stats.describe(),
                             start_ups_sent=self.procedure.start_ups_sent)

    def _report(self, code, name, text):
        log.info("BRP %s: %s", name, text)
        self.reports.state(code, name, text)

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        if self.settings.pace is Pace.AUTO:
            log.warning("BRP pace auto: START_UP, TARGETING and MOVE_TO_TARGET go out without an operator's "
                        "approval -- for simulations, demos, benchmarks and tests only")
        try:
            self.client.connect(*self.address, timeout=2.0)
        except ConnectionError as exc:
            log.warning("BRP link: %s; retrying in the background", exc)
        self._thread.start()

    def stop(self, flush_s: float = 0.0) -> None:
        """End the session: no new command or pose goes out; what is queued gets up to `flush_s` s."""
        self._stop.set()
        self._wake.set()
        self.client.close(flush_s)
        self._thread.join(timeout=5.0)

    def _state(self, state, detail):
        with self._lock:
            if state == ClientState.CONNECTED:
                self._link = ""
                self.procedure.connected(time.monotonic())
            else:
                self._link = "DISCONNECTED"
                self.procedure.disconnected()
                self.accuracy.cancel()
            self._reported_state = None
            self._announced = ""
        if state != ClientState.CONNECTED:
            code = StatusCode.TIME_OUT if state != ClientState.CONNECTING else StatusCode.NOT_READY
            self._report(code, state.upper(), detail)
        self._wake.set()

    # -- from the tracking side ------------------------------------------------------------------
    def on_target(self, target) -> None:
        """A new TargetToScanner (4x4 RAS mm, rigid; None: none). The same one again changes
        nothing; another one sends the robot through TARGETING again (approved again)."""
        with self._lock:
            changed = self.procedure.set_target(target)
        if changed:
            self._wake.set()

    def offer(self, output) -> RobotVerdict:
        """Keep the latest gated pose (for CALIBRATION); in MOVE_TO_TARGET send it as NPOS. The pose
        is the one the correction was computed from (``TrackingOutput.acting_pose``: fused while
        the frame is still), so the robot moves by the correction the deadband judged. The slice's
        pose first completes the accuracy sample of the last move, if it settled before."""
        if output.pose is not None:
            self.accuracy.tracked(output.pose, output.acquired_time, getattr(output.result, "covariance", None))
        pose = output.acting_pose
        if pose is not None:
            with self._lock:
                self.procedure.pose = pose
            self._wake.set()
        if output.pose is None or not output.robot_ok:
            return TRACKING_GATES_REFUSED
        if self._stop.is_set():
            return RobotVerdict.refused(RobotRefusal.STOPPING, "robot link stopping", Gate.WORKPHASE)
        with self._lock:
            state = self.procedure.state(time.monotonic())
            if state.wait is Wait.APPROVAL:
                return RobotVerdict.refused(RobotRefusal.AWAITING_OPERATOR, f"awaiting operator: {state.step}",
                                            Gate.WORKPHASE)
            held = self.procedure.may_send_pose()
            if held:
                return RobotVerdict.refused(RobotRefusal.NOT_IN_PHASE, held, Gate.WORKPHASE)
            measured = orthonormalize(pose)
            offer = self.protocol_state.send_pose(measured, output.acquired_time, time.monotonic())
            if not offer.messages:
                return RobotVerdict.refused(offer.refusal, offer.reason, Gate.WORKPHASE)
            target = self.procedure.target
            if target is not None:   # before it goes out: its ACK may come back before send() returns
                self.accuracy.move_sent(target, time.time(), MoveKind.NPOS, commanded=invert_rigid(measured) @ target,
                                        name=offer.messages[0].device_name, measured_s=output.acquired_time)
            if not self._send(offer.messages):
                self.accuracy.cancel()
                return RobotVerdict.refused(RobotRefusal.LINK_DOWN, "robot link lost while sending", Gate.WORKPHASE)
        return RobotVerdict.sent(offer.reason, Gate.WORKPHASE)

    def operator(self, command: OperatorCommand, who: str) -> Decision:
        """The operator's command (`who`: the peer or the panel that sent it): decided by the
        procedure, sent if it goes out at once, audited in every case."""
        with self._lock:
            pose, target = self.procedure.pose, self.procedure.target
            remaining = self.remaining_mm()
            if self._link == "DISCONNECTED":
                decision = Decision(command, False, f"robot link {self.client.state}")
            else:
                decision = self.procedure.operator(command, time.monotonic())
                if decision.messages and not self._send(list(decision.messages)):
                    decision = Decision(command, False, "robot link lost while sending")
            self._reported_state = None
        distance = "" if remaining is None else f"; robot {remaining:.1f} mm from the target"
        self.callbacks.audit.record(
            AuditAction.OPERATOR, APPROVED if decision.accepted else REFUSED, who, command.value,
            f"{'approved' if decision.accepted else 'not approved'} {command}: {decision.text}; "
            f"target {_matrix_text(target)}; pose {_matrix_text(pose)}{distance}")
        self._wake.set()
        return decision

    # -- messages from the robot -----------------------------------------------------------------
    def _received(self, received):
        m = received.message
        if m.message_type == "TRANSFORM" and (m.device_name in ROBOT_POSES or m.device_name.startswith("ACK_")):
            if self.reports.rigid(m) is None:
                return
        now = time.monotonic()
        with self._lock:
            events = self.protocol_state.receive(m, now)
            if m.message_type == "STATUS" or m.device_name.startswith("ACK_"):
                self.last_reply = describe_reply(m)
            self._handle(events, now)
        if m.message_type == "TRANSFORM" and m.device_name in ROBOT_POSES:
            self.callbacks.on_robot_pose(m)
        self._wake.set()

    def _handle(self, events, now) -> None:
        """What each protocol event does to the session and its reports (lock held)."""
        self.procedure.on_events(events, now)
        self._account(events)
        for e in events:
            if isinstance(e, RobotPosition):
                self.robot_position = e.matrix
            elif isinstance(e, ReachableTarget):
                # a robot may answer the CLB with one too: only the TGT's is the target's
                pending = self.protocol_state.pending
                if Transfer.TGT in self.protocol_state.transferred or (
                        pending is not None and pending.name is Transfer.TGT):
                    self.reachable_target = e.matrix
            elif isinstance(e, (PhaseEntered, Completed)):
                name = e.phase if isinstance(e, PhaseEntered) else e.name
                self._link = ""
                if name is Transfer.CLB:
                    self.calibration = self.procedure.sent_calibration
                if isinstance(name, Transfer):
                    self._report(StatusCode.OK, self.protocol_state.phase, f"{name} accepted by the robot")
                elif name != self._announced and (isinstance(e, PhaseEntered) or not name.is_halt):
                    self._announced = name   # entered, then completed: one report
                    self._report(StatusCode.OK, name, f"robot in {name}")
            elif isinstance(e, Refused):
                self._report(e.code, e.name, f"robot refused {e.name} (code {e.code}): {e.text}; "
                                             "awaiting operator")
            elif isinstance(e, NotReady):
                self._announced = ""
                log.info("BRP %s: robot not ready (%s)", e.name, e.text or "no reason given")
            elif isinstance(e, Halted):
                self._report(StatusCode.MANUAL_MODE, e.phase,
                             f"robot in {e.phase}: nothing is sent; {e.text}".rstrip("; "))
            elif isinstance(e, Fault):
                self.faults.append(e.reason)
                self._link = "FAULT"
                self._report(StatusCode.UNKNOWN_ERROR, "FAULT", e.reason)
            elif isinstance(e, StateReported):
                self._link = ""
                self._report(StatusCode.OK, DeviceName.cut(e.phase),
                             f"robot reports {e.phase}: resuming there, no START_UP")
            elif isinstance(e, Arrived):
                self._report(StatusCode.OK, Phase.MOVE_TO_TARGET, "robot reports the target reached")
            elif isinstance(e, RetractAnswered):
                self._report(e.code, "RETRACT_NEEDLE", "robot retracts the needle" if e.code == StatusCode.OK else
                             f"robot refused RETRACT_NEEDLE (code {e.code}): {e.text}".rstrip(": "))
            elif isinstance(e, QueryRefused) and e.name == "RETRACT_NEEDLE":
                self._report(e.code, "RETRACT_NEEDLE", f"robot does not offer RETRACT_NEEDLE (code {e.code})")
            elif isinstance(e, PoseUnacknowledged):
                log.info("BRP %s: no ACK within %.0f ms", e.name, self.timeouts.npos_ack_s * 1e3)
            elif isinstance(e, Acknowledged):
                log.debug("BRP %s acknowledged after %.0f ms", e.name, e.latency_s * 1e3)

    def _account(self, events) -> None:
        """What the protocol's events mean for the accuracy record (lock held)."""
        wall = time.time()   # the image acquisition times' clock
        for e in events:
            if isinstance(e, RobotPosition):
                self.accuracy.robot_position(e.matrix, wall)
            elif isinstance(e, PoseAcknowledged):
                self.accuracy.robot_done(wall, e.name.replace("ACK_", "NPOS_", 1))
            elif isinstance(e, (PhaseEntered, Completed)):
                name = e.phase if isinstance(e, PhaseEntered) else e.name
                if name != "MOVE_TO_TARGET" or self.procedure.target is None:
                    continue
                # a robot may complete without a CURRENT_STATUS first: then the move starts here
                if isinstance(e, PhaseEntered) or self.accuracy.pending_move is not MoveKind.MOVE_TO_TARGET:
                    self.accuracy.move_sent(self.procedure.target, wall, MoveKind.MOVE_TO_TARGET)
                if isinstance(e, Completed):
                    self.accuracy.robot_done(wall)
            elif isinstance(e, (Refused, Halted, Fault)) or (isinstance(e, NotReady) and e.name == "MOVE_TO_TARGET"):
                self.accuracy.cancel()

    def _report_state(self, now) -> None:
        """CHICRobotLink when what the procedure waits for changed (lock held)."""
        state = self.procedure.state(now)
        if self._link == "DISCONNECTED" or state == self._reported_state:
            return
        previous, self._reported_state = self._reported_state, state
        remaining = self.remaining_mm()
        to_go = "" if remaining is None else f"; robot {remaining:.1f} mm from the target"
        if state.wait is Wait.APPROVAL:
            self._report(StatusCode.NOT_READY, AWAITING_OPERATOR,
                         f"awaiting operator: {state.step} ({self._what(state.step)}){to_go}")
        elif state.wait is Wait.NOT_READY:
            if previous is None or previous.wait is not Wait.NOT_READY:
                self._report(StatusCode.NOT_READY, state.step, f"robot not ready for {state.step}: {state.detail}")
        elif state.wait in (Wait.READY_TIMEOUT, Wait.STATE_UNKNOWN):
            self._report(StatusCode.NOT_READY, AWAITING_OPERATOR, f"{state.detail}; awaiting operator: {state.step}")

    def _what(self, phase) -> str:
        what = _WHAT_IT_DOES.get(phase, phase)
        target = _position(self.procedure.target)
        if phase in (Phase.TARGETING, Phase.MOVE_TO_TARGET) and target is not None:
            what += f"; target at R {target[0]:.1f} A {target[1]:.1f} S {target[2]:.1f} mm"
        return what

    def _report_travel(self, now) -> None:
        """The remaining distance while the robot travels (lock held), at most once per poll."""
        remaining = self.remaining_mm()
        if remaining is None or not self.procedure.travelling:
            return
        if self._reported_remaining is not None and abs(self._reported_remaining - remaining) < 0.1:
            return
        self._reported_remaining = remaining
        self._report(StatusCode.OK, self.protocol_state.phase,
                     f"robot in {self.protocol_state.phase}: {remaining:.1f} mm from the target")

    def _send(self, messages) -> bool:
        return all(self.client.send(m) for m in messages)

    # -- the workflow ------------------------------------------------------------------------------
    def _run(self):
        while not self._stop.is_set():
            self._wake.wait(0.05)
            self._wake.clear()
            # the link's own state, set with the procedure's: the client's turns "connected" just
            # before the procedure hears of it, and a step taken in between would be taken again
            if self._stop.is_set() or self._link == "DISCONNECTED":
                continue
            now = time.monotonic()
            with self._lock:
                self._handle(self.protocol_state.tick(now), now)
                messages = self.procedure.step(now)
                if messages and not self._send(messages):
                    log.info("BRP link lost while sending %s", messages[-1].device_name)
                self._report_state(now)
                self._report_travel(now)
