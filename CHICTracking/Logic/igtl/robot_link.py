"""The tracking server's link to a robot controller that speaks plain OpenIGTLink.

The robot is the server; we connect to it (reconnecting with back-off: 0.1 s doubling to 2 s) and
send TRANSFORM `Correction` = inv(FiducialToScanner) @ TargetToScanner (fiducial frame, mm),
re-orthonormalized, whose timestamp is the acquisition time of the image it was measured on, so
the robot can refuse a correction measured before its last move. We read the robot's STATUS
`CURRENT_STATUS` and TRANSFORM `CURRENT_POSITION` (kept in `robot_status` / `robot_position`).

Gates applied here, after the pipeline's (`TrackingOutput.robot_ok`: pose ok, residual, spots, step
limits, image age): the link must be connected, and the robot's latest STATUS `CURRENT_STATUS`
(if it sent one) must be code 1 OK -- the plain protocol has no workphases, so "the robot accepts
it" means "the robot is there and does not report a fault, manual mode or a stop".
`offer()` returns the verdict as a `GateVerdict`.

Liveness (`transport`, Linux): a robot host that vanished without closing is noticed within about
10 s (keep-alive on an idle link, the 10 s limit on unacknowledged data), or 5 s after the last byte
it took while corrections keep going out; a robot that accepts but never reads, 5 s after its
buffers are full (the plain protocol has no reply to time out on). The link then reports
DISCONNECTED and reconnects with back-off.

`on_robot_pose(message)` receives each TRANSFORM `CURRENT_POSITION` the robot sends, once it
passed the matrix check below.
`on_link_state(code, name, text)` reports every link change (OpenIGTLink STATUS code: 1 connected,
13 NOT_READY connecting, 7 TIME_OUT disconnected) so the server can tell every client.

Matrices from a robot (both protocols, `LinkReports.rigid`): each must be rigid
(`core.transforms.require_rigid`: finite, last row 0 0 0 1, rotation orthonormal within 1e-4,
det +1, translation within 10 m) before it is kept, answered or passed on. One that is not is
dropped -- never repaired: a scaled or garbage matrix is no statement of where the robot is -- counted in
`invalid_matrices`, logged, and reported through `on_link_state` with the current link state, its
text extended by the count and the last reason (the first drop and every 100th; every later state
report carries the count too).
"""
from __future__ import annotations

import logging
import threading

import numpy as np

from ..core.correction import GateVerdict
from ..core.errors import ConfigurationError, PoseError
from ..core.transforms import orthonormalize, require_rigid
from ..tracking.status import StatusCode
from .messages import StatusMessage, TransformMessage
from .transport import IGTLClient

log = logging.getLogger(__name__)

_STATE_CODES = {"connected": StatusCode.OK, "connecting": StatusCode.NOT_READY}


class LinkReports:
    """What a robot link tells CHICRobotLink (through ``link.on_link_state``, looked up at each call
    because the server sets it after the link is made) and the check of every robot matrix."""

    def __init__(self, link):
        self._link = link
        # a robot can send nothing before the link connected, and connecting is reported first
        self._state = (StatusCode.NOT_READY, "CONNECTING", "")
        self.dropped = 0
        self.last_reason = ""

    def state(self, code, name, text) -> None:
        """Report a link state (OpenIGTLink STATUS code, error name, text)."""
        self._state = (code, name, text)
        suffix = ""
        if self.dropped:
            suffix = (f"; {self.dropped} invalid robot matri{'x' if self.dropped == 1 else 'ces'} dropped "
                      f"(last: {self.last_reason})")
        self._link.on_link_state(code, name, text + suffix)

    def rigid(self, message) -> np.ndarray | None:
        """The 4x4 matrix of a TRANSFORM from the robot if it is rigid, else None: dropped, counted,
        logged and reported (the first and every 100th, as the transport counts its drops)."""
        try:
            return require_rigid(message.matrix, f"robot {message.device_name}")
        except PoseError as exc:
            self.dropped += 1
            self.last_reason = str(exc)
            if self.dropped == 1 or self.dropped % 100 == 0:
                log.warning("%s: dropped (%d invalid robot matrices so far)", exc, self.dropped)
                self.state(*self._state)
            return None


class PlainRobotLink:
    protocol = "plain"

    def __init__(self, host: str, port: int, on_link_state=None, io=None):
        self.address = (host, int(port))
        self.on_link_state = on_link_state or (lambda code, name, text: None)
        self.on_robot_pose = lambda message: None   # the robot's CURRENT_POSITION, as received
        self._lock = threading.Lock()
        self.robot_status: StatusMessage | None = None
        self.robot_position: np.ndarray | None = None
        self.sent = 0
        self._stopping = False
        self.reports = LinkReports(self)
        self.client = IGTLClient(on_message=self._received, on_state=self._state, reconnect=True, io=io)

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
        return self.client.state == "connected"

    @property
    def invalid_matrices(self) -> int:
        """TRANSFORMs from the robot dropped because their matrix is not rigid."""
        return self.reports.dropped

    def _state(self, state, detail):
        if state == "connected":
            with self._lock:
                self.robot_status = None   # a new session: the robot has not said anything yet
        log.info("robot link %s:%d %s %s", *self.address, state, detail)
        self.reports.state(_STATE_CODES.get(state, StatusCode.TIME_OUT), state.upper(), detail)

    def _received(self, received):
        message = received.message
        if message.message_type == "STATUS" and message.device_name == "CURRENT_STATUS":
            with self._lock:
                self.robot_status = message
            if message.code != StatusCode.OK:
                log.warning("robot status %d %s: %s", message.code, message.error_name, message.status_string)
        elif message.message_type == "TRANSFORM" and message.device_name == "CURRENT_POSITION":
            position = self.reports.rigid(message)
            if position is None:
                return
            with self._lock:
                self.robot_position = position
            self.on_robot_pose(message)

    def on_target(self, target) -> None:
        """The plain robot is not told the target: it gets corrections."""

    def offer(self, output) -> GateVerdict:
        """Send the correction of `output` if every gate passed; the verdict says why not."""
        if output.correction is None or not output.robot_ok:
            return GateVerdict("robot", False, "not sent: tracking gates refused")
        if self._stopping:
            return GateVerdict("robot", False, "robot link stopping")
        if not self.connected:
            return GateVerdict("robot", False, f"robot link {self.client.state}")
        with self._lock:
            status = self.robot_status
        if status is not None and status.code != StatusCode.OK:
            return GateVerdict("robot", False, f"robot reports {status.code} {status.error_name}: "
                                               f"{status.status_string}")
        matrix = orthonormalize(np.asarray(output.correction.matrix, dtype=float))
        if not self.client.send(TransformMessage(matrix, device_name="Correction", timestamp=output.acquired_time)):
            return GateVerdict("robot", False, "robot link lost while sending")
        self.sent += 1
        return GateVerdict("robot", True, "Correction sent")


def robot_link(protocol: str, host: str, port: int, brp_timeouts=None):
    """The robot session for ``protocol``: ``plain`` (`PlainRobotLink`) or ``brp`` (`BRPSession`,
    with `brp_protocol.BRPTimeouts`, default ones when None)."""
    if protocol == "plain":
        return PlainRobotLink(host, port)
    if protocol == "brp":
        from .brp_session import BRPSession
        return BRPSession(host, port, timeouts=brp_timeouts)
    raise ConfigurationError(f"robot protocol {protocol!r} is not 'plain' or 'brp'")
