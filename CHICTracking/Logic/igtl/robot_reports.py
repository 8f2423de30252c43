"""What a robot link reports, and how: the link state (CHICRobotLink), the robot's own poses, the
audit trail, the verdict on each offered pose, and the check of every matrix the robot sends.

Both robot links (``plain_robot.PlainRobotLink``, ``brp_session.BRPSession``) are given a
`RobotCallbacks` when they are made and answer every offered pose with a `RobotVerdict`.

Matrices from a robot (both protocols, `LinkReports.rigid`): each must be rigid
(`core.transforms.require_rigid`: finite, last row 0 0 0 1, rotation orthonormal within 1e-4,
det +1, translation within 10 m) before it is kept, answered or passed on. One that is not is
dropped -- never repaired: a scaled or garbage matrix is no statement of where the robot is --
counted in `dropped`, logged, and reported with the current link state, its text extended by the
count and the last reason (a line and a report a minute per device name; every later state report
carries the count too).
"""
from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from ..core.correction import Gate
from ..core.errors import PoseError
from ..core.transforms import require_rigid
from ..tracking.robot_accuracy import AccuracySample
from ..tracking.robot_protocol import RobotProtocol
from ..tracking.status import StatusCode
from .audit import AuditTrail
from .throttle import LogThrottle

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LinkState:
    """One CHICRobotLink report: an OpenIGTLink STATUS `code` (1 connected or a phase entered,
    13 connecting or waiting, 7 disconnected, 2 fault, 14 halted), its error `name` (at most 20
    bytes: a phase, a link state, AWAITING_OPERATOR) and the `text`."""
    code: int
    name: str
    text: str


@dataclass
class RobotCallbacks:
    """What a robot link calls: `on_link_state(LinkState)` for every change of the link or the
    procedure, `on_robot_pose(TransformMessage)` for each rigid CURRENT_POSITION / reachable
    target the robot sends, `audit` for the operator's decisions and what is sent to the
    robot, and `on_accuracy(AccuracySample)` for each move the robot carried out, requested
    against reached (``tracking.robot_accuracy``). Called on the link's threads (`on_accuracy` on
    the thread that offers the poses): they must not block."""
    on_link_state: Callable[[LinkState], None] = lambda state: None
    on_robot_pose: Callable[[object], None] = lambda message: None
    audit: AuditTrail = field(default_factory=AuditTrail)
    on_accuracy: Callable[[AccuracySample], None] = lambda sample: None


class RobotSends(StrEnum):
    """What a robot link sends the robot for an accepted output (its ``sends``; the value is what
    the audit rows and the database's correction records say)."""
    CORRECTION = "Correction"   # plain: TRANSFORM Correction, inv(pose) @ TargetToScanner
    NPOS = "NPOS"               # BRP: TRANSFORM NPOS_<id>, the pose itself (``TrackingOutput.acting_pose``)


class RobotRefusal(StrEnum):
    """Why a robot link did not send an offered pose (SENT: it did)."""
    SENT = "sent"
    TRACKING_GATES = "tracking gates"       # the pipeline's gates refused it: never meant for the robot
    STOPPING = "link stopping"
    LINK_DOWN = "link down"
    ROBOT_STATUS = "robot status"           # plain: the robot's CURRENT_STATUS is not OK
    HALTED = "halted"                       # STOP, EMERGENCY, MANUAL
    AWAITING_OPERATOR = "awaiting operator"  # BRP: a phase waits for the operator's approval
    NOT_IN_PHASE = "MOVE_TO_TARGET not completed"  # BRP: poses go out only in MOVE_TO_TARGET, once completed
    WINDOW_FULL = "NPOS window full"        # BRP: too many NPOS await their ACK (the next is newer)
    AWAITING_ROBOT = "last Correction not yet done"  # plain: the robot has not answered it, or it had not settled


@dataclass(frozen=True)
class RobotVerdict:
    """A robot link's answer to one offered pose: `ok` (sent), `kind`, the `reason` in words, and
    `gate`, the name of the gate that decided (``robot`` for the plain link, ``workphase`` for BRP)."""
    ok: bool
    kind: RobotRefusal
    reason: str
    gate: Gate = Gate.ROBOT

    @property
    def name(self) -> str:
        return self.gate

    @property
    def code(self) -> StatusCode:
        """The CHICStatus code of a slice every tracking gate passed but the robot side refused:
        14 MANUAL_MODE for a halted robot, else 13 NOT_READY (not, or not yet, accepting)."""
        return StatusCode.MANUAL_MODE if self.kind is RobotRefusal.HALTED else StatusCode.NOT_READY

    @classmethod
    def sent(cls, reason: str, gate: Gate = Gate.ROBOT) -> RobotVerdict:
        return cls(True, RobotRefusal.SENT, reason, gate)

    @classmethod
    def refused(cls, kind: RobotRefusal, reason: str, gate: Gate = Gate.ROBOT) -> RobotVerdict:
        return cls(False, kind, reason, gate)


@dataclass(frozen=True)
class RobotView:
    """A robot link as a panel or the page shows it: its `protocol` and the robot's `phase` (None
    without workphases); for BRP, who paces it, the step that awaits the operator (None: none), why
    nothing goes out (`waiting`, "" when something does), the target's and the robot's positions
    (RAS mm, None when unknown) and the distance between them, the robot's last reply, the latest
    faults, the statistics in words and how many START_UPs this procedure sent. For a plain
    link only `last_reply` (the robot's last CURRENT_STATUS) and the statistics."""
    protocol: RobotProtocol
    phase: str | None
    pace: str = ""
    awaiting: str | None = None
    waiting: str = ""
    target_ras: tuple | None = None
    robot_ras: tuple | None = None
    remaining_mm: float | None = None
    last_reply: str = ""
    faults: tuple = ()
    statistics: str = ""
    start_ups_sent: int = 0


TRACKING_GATES_REFUSED = RobotVerdict.refused(RobotRefusal.TRACKING_GATES, "not sent: tracking gates refused")


def describe_reply(message) -> str:
    """A robot's answer in words, as `RobotView.last_reply` shows it: a STATUS with its device,
    code, error name and text; an acknowledging STRING with its text; a TRANSFORM by its name."""
    if message.message_type == "STATUS":
        return f"STATUS {message.device_name} {message.code} {message.error_name} {message.status_string}".rstrip()
    if message.message_type == "STRING":
        return f"{message.device_name} '{message.string}'"
    return f"TRANSFORM {message.device_name}"


class LinkReports:
    """A link's CHICRobotLink reports (through `callbacks.on_link_state`) and the check of every
    robot matrix."""

    def __init__(self, callbacks: RobotCallbacks):
        self.callbacks = callbacks
        # a robot can send nothing before the link connected, and connecting is reported first
        self.current = LinkState(StatusCode.NOT_READY, "CONNECTING", "")
        self.dropped = 0
        self.last_reason = ""
        self._throttle = LogThrottle()

    def state(self, code, name: str, text: str) -> None:
        """Report a link state (OpenIGTLink STATUS code, error name, text)."""
        self.current = LinkState(int(code), name, text)
        suffix = ""
        if self.dropped:
            suffix = (f"; {self.dropped} invalid robot matri{'x' if self.dropped == 1 else 'ces'} dropped "
                      f"(last: {self.last_reason})")
        self.callbacks.on_link_state(LinkState(int(code), name, text + suffix))

    def rigid(self, message) -> np.ndarray | None:
        """The 4x4 matrix of a TRANSFORM from the robot if it is rigid, else None: dropped, counted,
        logged and reported (a line and a report a minute per device name, with the count)."""
        try:
            return require_rigid(message.matrix, f"robot {message.device_name}")
        except PoseError as exc:
            self.dropped += 1
            self.last_reason = str(exc)
            if self._throttle.should_log(message.device_name):
                log.warning("%s: dropped (%d invalid robot matrices so far)", exc, self.dropped)
                self.state(self.current.code, self.current.name, self.current.text)
            return None
