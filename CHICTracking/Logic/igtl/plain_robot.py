"""The robot link for a controller that speaks plain OpenIGTLink.

The robot is the server; we connect to it (reconnecting with back-off: 0.1 s doubling to 2 s) and
send TRANSFORM `Correction` = inv(FiducialToScanner) @ TargetToScanner (fiducial frame, mm),
re-orthonormalized, whose timestamp is the acquisition time of the image it was measured on, so
the robot can refuse a correction measured before its last move. We read the robot's STATUS
`CURRENT_STATUS` and TRANSFORM `CURRENT_POSITION` (kept in `robot_status` / `robot_position`).

Gates applied here, after the pipeline's (`TrackingOutput.robot_ok`: pose ok, residual, spots, step
limits, image age): the link must be connected, and the robot's latest STATUS `CURRENT_STATUS`
(if it sent one) must be code 1 OK -- the plain protocol has no workphases, so "the robot accepts
it" means "the robot is there and does not report a fault, manual mode or a stop". A robot that
answers its Corrections (it has sent a CURRENT_STATUS) is not sent the next one before it answered
the last (up to `ANSWER_WAIT_S`; the plain protocol promises no answer, so a robot silent longer is
sent the next) nor one measured on an image acquired before the last one settled: a Correction sent
on top of one not yet done moves the robot by an error it may already be removing.
`offer()` returns the verdict as a `RobotVerdict`. The plain protocol has no phases for an
operator to approve: `operator()` declines every command.

Liveness (`transport`, Linux): a robot host that vanished without closing is noticed within about
10 s (keep-alive on an idle link, the 10 s limit on unacknowledged data), or 5 s after the last byte
it took while corrections keep going out; a robot that accepts but never reads, 5 s after its
buffers are full (the plain protocol has no reply to time out on). The link then reports
DISCONNECTED and reconnects with back-off.

Link states (`RobotCallbacks.on_link_state`): code 1 connected, 13 NOT_READY connecting, 7 TIME_OUT
disconnected. Every matrix from the robot is checked first (``robot_reports.LinkReports.rigid``).

Requested against reached (`accuracy`, ``tracking.robot_accuracy``; `RobotCallbacks.on_accuracy`):
a Correction sent is a move towards the TargetToScanner it was computed for, done when the robot's
next CURRENT_STATUS says OK (any other code, or the link lost, drops it); its sample is the next
pose offered from an image acquired after that, its CURRENT_POSITION the robot's account.
"""
from __future__ import annotations

import logging
import threading
import time

import numpy as np

from ..core.transforms import orthonormalize
from ..tracking.robot_accuracy import AccuracyRecorder, MoveKind
from ..tracking.status import HALT_PHASES, StatusCode
from .brp_procedure import Decision, OperatorCommand
from .messages import StatusMessage, TransformMessage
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

# How long a robot that answers Corrections is given to answer one before the next may go (s).
ANSWER_WAIT_S = 2.0

_STATE_CODES = {ClientState.CONNECTED: StatusCode.OK, ClientState.CONNECTING: StatusCode.NOT_READY}


class PlainRobotLink:
    protocol = RobotProtocol.PLAIN
    sends = RobotSends.CORRECTION

    def __init__(self, host: str, port: int, callbacks: RobotCallbacks | None = None, io=None):
        self.address = (host, int(port))
        self.callbacks = callbacks or RobotCallbacks()
        self._lock = threading.Lock()
        self.robot_status: StatusMessage | None = None
        self.robot_position: np.ndarray | None = None
        self.sent = 0
        self.unanswered = 0           # Corrections the robot did not answer within ANSWER_WAIT_S
        self._answers = False         # this robot answers Corrections with CURRENT_STATUS
        self._sent_at: float | None = None   # monotonic time of the last Correction still unanswered
        self._stopping = False
        self.reports = LinkReports(self.callbacks)
        self.accuracy = AccuracyRecorder(self.protocol, lambda sample: self.callbacks.on_accuracy(sample))
        # queue_size=0: every message is handled as it arrives (_received); a queue nobody reads would overflow
        self.client = IGTLClient(on_message=self._received, on_state=self._state, reconnect=True, io=io, queue_size=0)

    def start(self) -> None:
        try:
            self.client.connect(*self.address, timeout=2.0)
        except ConnectionError as exc:
            log.warning("robot link: %s; retrying in the background", exc)

    def stop(self, flush_s: float = 0.0) -> None:
        """Send nothing more; a Correction already queued gets up to `flush_s` s to go out."""
        self._stopping = True
        self.client.close(flush_s)

    @property
    def connected(self) -> bool:
        return self.client.state is ClientState.CONNECTED

    @property
    def phase(self) -> str | None:
        """The plain protocol has no workphases."""
        return None

    def _status_refusal(self) -> RobotVerdict | None:
        """Why the robot's own CURRENT_STATUS forbids a correction now (None: it does not)."""
        with self._lock:
            status = self.robot_status
        if status is None or status.code == StatusCode.OK:
            return None
        halted = status.code == StatusCode.MANUAL_MODE or status.error_name in HALT_PHASES
        return RobotVerdict.refused(RobotRefusal.HALTED if halted else RobotRefusal.ROBOT_STATUS,
                                    f"robot reports {status.code} {status.error_name}: {status.status_string}")

    @property
    def halted(self) -> bool:
        refusal = self._status_refusal()
        return refusal is not None and refusal.kind is RobotRefusal.HALTED

    @property
    def ready(self) -> bool:
        return self.connected and not self._stopping and self._status_refusal() is None

    @property
    def travelling(self) -> bool:
        """The plain protocol says nothing of motion but CURRENT_POSITION, which the loop reads."""
        return False

    @property
    def invalid_matrices(self) -> int:
        """TRANSFORMs from the robot dropped because their matrix is not rigid."""
        return self.reports.dropped

    def describe(self) -> str:
        return f"plain: {self.sent} Correction(s) sent"

    def view(self) -> RobotView:
        with self._lock:
            status = self.robot_status
        reply = "" if status is None else describe_reply(status)
        return RobotView(RobotProtocol.PLAIN, None, last_reply=reply, statistics=self.describe())

    def _state(self, state, detail):
        if state == ClientState.CONNECTED:
            with self._lock:
                self.robot_status = None   # a new session: the robot has not said anything yet
                self._answers = False
                self._sent_at = None
        else:
            self.accuracy.cancel()   # a Correction in flight is not known to be carried out
        log.info("robot link %s:%d %s %s", *self.address, state, detail)
        self.reports.state(_STATE_CODES.get(state, StatusCode.TIME_OUT), state.upper(), detail)

    def _received(self, received):
        message = received.message
        if message.message_type == "STATUS" and message.device_name == "CURRENT_STATUS":
            with self._lock:
                self.robot_status = message
            if message.code == StatusCode.OK:
                self.accuracy.robot_done(time.time())
            else:
                self.accuracy.cancel()
                log.warning("robot status %d %s: %s", message.code, message.error_name, message.status_string)
            with self._lock:   # after the record knows the move is done: the next offer may rely on it
                self._answers = True
                self._sent_at = None
        elif message.message_type == "TRANSFORM" and message.device_name == "CURRENT_POSITION":
            position = self.reports.rigid(message)
            if position is None:
                return
            with self._lock:
                self.robot_position = position
            self.accuracy.robot_position(position, time.time())
            self.callbacks.on_robot_pose(message)

    def on_target(self, target) -> None:
        """The plain robot is not told the target: it gets corrections."""

    def operator(self, command: OperatorCommand, who: str) -> Decision:
        return Decision(command, False, "the plain robot protocol has no phases to command (BRP has)")

    def offer(self, output) -> RobotVerdict:
        """Send the correction of `output` if every gate passed; the verdict says why not. Its pose
        first completes the accuracy sample of the last Correction, if it settled before."""
        if output.pose is not None:
            self.accuracy.tracked(output.pose, output.acquired_time, getattr(output.result, "covariance", None))
        if output.correction is None or not output.robot_ok:
            return TRACKING_GATES_REFUSED
        if self._stopping:
            return RobotVerdict.refused(RobotRefusal.STOPPING, "robot link stopping")
        if not self.connected:
            return RobotVerdict.refused(RobotRefusal.LINK_DOWN, f"robot link {self.client.state}")
        refusal = self._status_refusal() or self._awaiting_robot(output.acquired_time)
        if refusal is not None:
            return refusal
        matrix = orthonormalize(np.asarray(output.correction.matrix, dtype=float))
        # before it goes out: the robot's answer may come back before send() returns. The target
        # is the one the correction was computed for: acting pose · correction
        self.accuracy.move_sent(output.acting_pose @ matrix, time.time(), MoveKind.CORRECTION, commanded=matrix,
                                measured_s=output.acquired_time)
        if not self.client.send(TransformMessage(matrix, device_name="Correction", timestamp=output.acquired_time)):
            self.accuracy.cancel()
            return RobotVerdict.refused(RobotRefusal.LINK_DOWN, "robot link lost while sending")
        self.sent += 1
        with self._lock:
            self._sent_at = time.monotonic()
        return RobotVerdict.sent("Correction sent")

    def _awaiting_robot(self, acquired_time: float) -> RobotVerdict | None:
        """Why the last Correction is not done for a Correction measured at `acquired_time` (s), or None."""
        with self._lock:
            answers, sent_at = self._answers, self._sent_at
        if not answers:
            return None
        if sent_at is not None:
            waited = time.monotonic() - sent_at
            if waited < ANSWER_WAIT_S:
                return RobotVerdict.refused(RobotRefusal.AWAITING_ROBOT,
                                            f"robot has not answered the last Correction ({waited:.2f} s)")
            with self._lock:
                self._sent_at = None
                self.unanswered += 1
            log.warning("robot link: no CURRENT_STATUS for the last Correction in %.1f s; sending the next",
                        ANSWER_WAIT_S)
        if self.accuracy.measured_before_settled(acquired_time):
            return RobotVerdict.refused(RobotRefusal.AWAITING_ROBOT,
                                        "measured before the last Correction settled (its CURRENT_STATUS)")
        return None
