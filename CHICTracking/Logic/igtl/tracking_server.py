"""`chic-track serve`: track every IMAGE received over OpenIGTLink and answer every client.

Wire names (docs/design.md §5; all frames scanner RAS, mm):
- in  IMAGE (any name)          a live slice; one-slice images only;
- in  TRANSFORM TargetToScanner the requested pose, from a peer with the target role; the first
                                peer whose target is taken owns it until it disconnects or sends
                                STRING RELEASE_TARGET, and another peer's target is refused
                                meanwhile (code 5, TARGET_OWNED, to its sender);
- in  STRING RELEASE_TARGET     the owner gives the target up (the target itself stays);
- in  STRING CHIC_OPERATOR      from a peer with the operator role: the text is a robot phase to
                                approve (START_UP, TARGETING, MOVE_TO_TARGET, …), a halt (STOP,
                                EMERGENCY, MANUAL) or RETRACT_NEEDLE; answered to its sender by
                                STATUS CHIC_OPERATOR (1 done, 13 not now and why, 10 unknown
                                command, 5 NOT_PERMITTED without the role); audited;
- out TRANSFORM FiducialToScanner  the tracked pose (this slice's), only when the pose gates passed;
- out TRANSFORM FiducialToScannerFus  FiducialToScannerFused (``tracking.pose_fusion.FUSED_NAME``)
                                in the 20 bytes a device name has (``device_name.DeviceName.cut``):
                                the slices of a still frame fused, after each accepted pose while
                                the robot holds the frame still;
- out TRANSFORM Correction      inv(pose) @ TargetToScanner, the pose being the fused one when there
                                is one (else predicted while the frame moves, else the slice's:
                                ``TrackingOutput.acting_pose``), when a fresh pose passed the pose
                                gates and a target exists (to every client; to the robot only when
                                the robot gates and the deadband pass too);
- out STATUS CHICStatus         after every image: code 1 with the pose quality, else the code and
                                reason of the refusal (see ``tracking.status`` for the codes); an
                                image skipped because a newer one arrived gets code 6 BUSY, one
                                that is not a single slice code 10 CONFIG_ERROR (BAD_IMAGE). It
                                carries the image's timestamp (the received time when the sender
                                left it 0) and goes to the image's sender and to every client that
                                has sent no IMAGE (the watchers), not to other scanners; a
                                published output with no OpenIGTLink sender (dicom-serve) goes to
                                every client. A TargetToScanner that is not rigid gets code 10
                                (BAD_TARGET), to its sender, and the previous target stays;
- out STATUS CHICRobotLink      every change of the robot link or BRP procedure (code 1 OK,
                                13 connecting, not ready or AWAITING_OPERATOR, 7 disconnected,
                                2 fault, 14 robot halted); a client that connects is told the
                                current one;
- out STATUS CHICTarget         who owns the target (code 1, error name TARGET_OWNER, text
                                "target owned by IP:PORT" or "no target owner ..."): to every
                                client when it changes, and to each client on connect;
- out TRANSFORM PLANE_0         with `scan_plane` set (``serve --scan-plane``): the next scan plane
                                (centre and orientation, RAS; ``tracking.scan_plane``), to the
                                connection that sent the image, after a slice that may move it;
- out STATUS CHICScanPlane      then, to that connection: code 1 FOLLOWED, or 13 HELD with why the
                                last plane stays (no accepted or no continuous pose).
Roles (``access.PeerRoles``, loopback by default): a peer in any role may connect and receives what
is broadcast; only `images` peers may send IMAGE, only `targets` peers TargetToScanner and
RELEASE_TARGET, only `operators` peers CHIC_OPERATOR (answered on CHIC_OPERATOR, see above). A
message outside its sender's role, and a robot report (CURRENT_POSITION, CURRENT_STATUS,
REACHABLE_TARGET, TARGET) from a client -- robot reports are taken only from the robot link this
server opened -- is answered with CHICStatus code 5 NOT_PERMITTED (an IMAGE's stamped with the image's
timestamp, as every image's answer is), counted in `stats.not_permitted`, audited, and changes nothing.
Targets taken and refused, releases, every message refused NOT_PERMITTED, refused and evicted connections (the
transport's slots by host and role) and every correction sent to the robot (with the peer whose
target it came from) go to the audit trail (``audit.AuditTrail``, which logs and stores refusals
once a minute per peer host and kind, with their count).
Every outgoing TRANSFORM carries the acquisition timestamp of the image it was measured on (the
IMAGE header timestamp; the received time when the sender left it 0), so a client can pair poses
with images and measure latency.

Latest wins: images wait in a one-slot mailbox; a tracker thread takes the newest. An image that
is replaced before it was tracked is counted in `stats.skipped` and answered with STATUS 6.

Gates before anything reaches a robot: see ``tracking.pipeline`` (registration ok, RMS residual,
spot count, step limits, image age, the deadband) and the robot link (plain: link up; BRP:
MOVE_TO_TARGET). Every refusal goes out as CHICStatus and into `stats.refused`; a correction the
deadband holds is CHICStatus 1 HELD. Images come at tens a second, so the log has no line per
image: a refused slice is logged at INFO the first of its verdict in a minute, with how many so
far, and so is a robot refusal the first of its kind (every one at DEBUG). The loop hears of the
robot from here: each correction (or NPOS) the robot link sent and each CURRENT_POSITION it
reports go to the pipeline's `motion`, and a BRP robot travelling counts as moving
(``tracking.robot_motion``).
"""
from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field

import numpy as np

from ..core.errors import ConfigurationError
from ..core.images import SliceImage
from ..core.transforms import orthonormalize
from ..tracking.latest_wins import LatestWinsMailbox
from ..tracking.pipeline import TrackingOutput, TrackingPipeline
from ..tracking.pose_fusion import FUSED_NAME
from ..tracking.scan_plane import ScanPlaneFollower
from ..tracking.status import VERDICT_CODES, StatusCode, Verdict
from .access import PeerRoles, TargetOwner
from .audit import ACCEPTED, EVICTED, REFUSED, RELEASED, SENT, AuditAction, AuditTrail, peer_text
from .brp_procedure import OperatorCommand
from .crc import crc64
from .device_name import DeviceName
from .messages import ProtocolError, StatusMessage, TransformMessage, slice_from_image_message
from .robot_link import RobotLinkSpec
from .robot_reports import LinkState, RobotCallbacks, RobotVerdict
from .throttle import LogThrottle
from .transport import IGTLServer, Limits

log = logging.getLogger(__name__)

FUSED_DEVICE_NAME = DeviceName.cut(FUSED_NAME)   # "FiducialToScannerFus"

# What only the robot says; from a client such a message is an impostor's, never a robot report.
ROBOT_REPORTS = ("CURRENT_POSITION", "CURRENT_STATUS", "REACHABLE_TARGET", "TARGET")
OPERATOR_DEVICE = "CHIC_OPERATOR"
# the audit action of a message refused NOT_PERMITTED, by device name (an IMAGE by its type)
_REFUSED_ACTIONS = {"TargetToScanner": AuditAction.TARGET, "RELEASE_TARGET": AuditAction.RELEASE,
                    **{name: AuditAction.ROBOT_REPORT for name in ROBOT_REPORTS}}
_ROLE_OPTIONS = {"image": "--image-from", "target": "--target-from", "operator": "--operator-from"}


@dataclass
class ServerStats:
    images: int = 0
    tracked: int = 0
    skipped: int = 0
    refused: int = 0
    bad_images: int = 0
    poses_sent: int = 0
    corrections_sent: int = 0
    robot_sent: int = 0
    planes_sent: int = 0        # PLANE_0 sent (--scan-plane)
    fused_sent: int = 0         # FiducialToScannerFused sent
    held: int = 0               # corrections the deadband kept from the robot (CHICStatus HELD)
    not_permitted: int = 0      # messages outside their sender's role (NOT_PERMITTED)
    targets_refused: int = 0    # TargetToScanner refused: owned by another peer, not rigid
    processing_ms: list = field(default_factory=list)


@dataclass(frozen=True)
class ImageStream:
    """The stream a slice of this server belongs to (its ``TrackingOutput.stream``): one device's
    IMAGEs on one connection -- ``connection`` its id, ``peer`` its address (``IP:port``)."""
    connection: int
    device_name: str
    peer: str


@dataclass(frozen=True)
class _Waiting:
    """An IMAGE's slice in the mailbox: its times (s, epoch) and its stream."""
    image: SliceImage
    received_time: float
    acquired: float           # the header timestamp, or the received time when the sender left it 0
    stream: ImageStream


@dataclass
class Published:
    """What `TrackingServer.publish` sent for one output."""
    clients: int                          # clients connected when the TRANSFORMs were broadcast
    correction: np.ndarray | None         # the Correction every client got, as sent; None: not sent
    robot_verdict: RobotVerdict | None    # the robot link's answer to the offer; None: no robot link
    status_code: int                      # the CHICStatus code sent (to the sender and the watchers)
    status_name: str = ""                 # ... its verdict name and text, the robot's answer included
    status_text: str = ""


class TrackingServer:
    """Owns the OpenIGTLink server, the tracker thread and the optional robot link.

    `on_output(output, robot_verdict)` (optional) is called on the tracker thread after each
    tracked slice -- the demo prints its table from it.  Each of `slice_observers` (a list, empty by
    default), `observe(image, output, published, plane)`, is called there too, with the full
    `SliceImage` that was tracked, its `TrackingOutput` (its ``stream`` an `ImageStream`), what
    `publish` sent and the scan plane's `PlaneDecision` (None without `scan_plane`) -- the
    supervision page (``web``) and `serve --db`'s record (``dicom.serve_record``) follow the
    session through it; the page also through `on_untracked(name, text,
    timestamp)` (an attribute, None by default; on the I/O thread, it must not block): an IMAGE
    answered BAD_IMAGE or SKIPPED without being tracked, its CHICStatus name and text, and its
    acquisition timestamp (None when the sender left it 0).
    `publish(output)` sends an output tracked elsewhere (dicom-serve) to the clients and the robot
    exactly as a tracked slice's. `robot` (a `RobotLinkSpec`) is opened here, reporting to this
    server; `self.robot` is the link. `on_link_state(LinkState)` (an attribute, None by default)
    sees every link state the robot link reports, as the clients are told it. Each of
    `accuracy_observers` (a list, empty by default) is called with every
    ``tracking.robot_accuracy.AccuracySample`` the robot link records (requested against reached,
    its target point the pipeline's configured one), on the tracker thread: `serve --db`'s record and
    the page follow them.
    """

    def __init__(self, pipeline: TrackingPipeline, host="127.0.0.1", port=18944, robot: RobotLinkSpec | None = None,
                 roles: PeerRoles | None = None, limits: Limits | None = None, on_output=None,
                 audit: AuditTrail | None = None):
        self.pipeline = pipeline
        self.roles = roles or PeerRoles()
        self.audit = audit or AuditTrail()
        self.stats = ServerStats()
        self._owner = TargetOwner()
        self._target_source = ""   # the peer whose target the pipeline holds
        self._on_output = on_output
        self.slice_observers: list = []
        self.accuracy_observers: list = []
        self.on_untracked = None
        self.on_link_state = None
        self.scan_plane: ScanPlaneFollower | None = None   # PLANE_0 to the image's sender
        self._image_senders: set[int] = set()   # connections that sent an IMAGE (I/O thread only)
        self._mailbox: LatestWinsMailbox[_Waiting] = LatestWinsMailbox()
        self._link: LinkState | None = None   # the last robot link state, told to every client that connects later
        self._robot_stopped = False
        self._refusal_log = LogThrottle()   # a line a minute per verdict and per robot refusal kind
        self.server = IGTLServer(host, port, on_message=self._received, on_connect=self._connected,
                                 on_disconnect=self._disconnected, allow=self.roles, limits=limits,
                                 on_refused=self._refused, on_evicted=self._evicted)
        self._worker = threading.Thread(target=self._track_loop, name="tracker", daemon=True)
        # The robot's own poses go to every client under the robot's device names, so an
        # operator sees where the robot says it is beside where the image says it is.
        self.robot = None if robot is None else robot.open(RobotCallbacks(self._link_state, self._robot_pose,
                                                                          self.audit, self._accuracy))
        if self.robot is not None:
            self.pipeline.motion.moving_probe = lambda: self.robot.travelling
            self.robot.accuracy.target_point = self.pipeline.config.target_point

    @property
    def port(self) -> int:
        return self.server.port

    @property
    def link_state(self) -> LinkState | None:
        """The last CHICRobotLink sent, or None before the first."""
        return self._link

    def start(self) -> int:
        # The first registration loads (or compiles) the numeric kernels: do it before the first
        # image, not on it.
        warm_up = getattr(self.pipeline.registrar, "warm_up", None)
        if warm_up is not None:
            warm_up()
        crc64(b"")
        port = self.server.start()
        self._worker.start()
        if self.robot is not None:
            self.robot.start()
        return port

    def stop(self, flush_s: float = 1.0) -> None:
        """The orderly stop: the robot first (`stop_robot`), then the tracker (the slice in hand is
        finished and published to the clients, one still waiting is dropped), then the clients:
        their queues get up to `flush_s` s to go out before the server closes."""
        self.stop_robot(flush_s)
        self._mailbox.close()
        self._worker.join(timeout=10)
        self.server.stop(flush_s)

    def stop_robot(self, flush_s: float = 1.0) -> None:
        """Send the robot nothing more from now on (later offers are refused: "robot link
        stopping"); what is already queued to it gets up to `flush_s` s, then the link closes.
        A stop that still tracks queued images (dicom-serve's drain) calls this first."""
        if self.robot is not None and not self._robot_stopped:
            self._robot_stopped = True
            self.robot.stop(flush_s)

    # -- I/O thread --------------------------------------------------------------------------
    def _received(self, conn, received):
        m = received.message
        if m.message_type == "IMAGE":
            if self._permitted(conn, m, self.roles.images, "image"):
                self._image(conn, m, received.received_time)
        elif m.message_type == "TRANSFORM" and m.device_name == "TargetToScanner":
            if self._permitted(conn, m, self.roles.targets, "target"):
                self._target(conn, m)
        elif m.message_type == "STRING" and m.device_name == "RELEASE_TARGET":
            if self._permitted(conn, m, self.roles.targets, "target"):
                self._release(conn)
        elif m.message_type == "STRING" and m.device_name == OPERATOR_DEVICE:
            self._operator(conn, m)
        elif m.device_name in ROBOT_REPORTS:
            self._not_permitted(conn, m, f"{m.message_type} {m.device_name}: robot reports are taken only "
                                         "from the robot link")
        else:
            log.debug("ignored %s '%s' from %s", m.message_type, m.device_name, conn.peer)

    def _permitted(self, conn, message, peers, role) -> bool:
        if conn.peer[0] in peers:
            return True
        self._not_permitted(conn, message, f"{message.message_type} {message.device_name}: {conn.peer[0]} "
                                           f"has no {role} role ({_ROLE_OPTIONS[role]})")
        return False

    def _not_permitted(self, conn, message, reason) -> None:
        # every refusal is audited: the trail logs and stores a flood once a minute per host and kind
        self.stats.not_permitted += 1
        image = message.message_type == "IMAGE"
        # an IMAGE's answer carries its stamp, as every image's CHICStatus does: its sender pairs them
        self._status_to(conn, VERDICT_CODES[Verdict.NOT_PERMITTED], "NOT_PERMITTED", reason,
                        timestamp=(message.timestamp or None) if image else None)
        action = AuditAction.IMAGE if image else _REFUSED_ACTIONS.get(message.device_name, AuditAction.MESSAGE)
        self.audit.record(action, REFUSED, conn.peer, message.device_name, f"NOT_PERMITTED: {reason}")

    def _operator(self, conn, message) -> None:
        """A CHIC_OPERATOR command: from an operator peer, to the robot link's procedure; the answer
        (STATUS CHIC_OPERATOR) goes to its sender. The robot link audits what it decides."""
        who = peer_text(conn.peer)
        if conn.peer[0] not in self.roles.operators:
            self.stats.not_permitted += 1
            reason = f"{conn.peer[0]} has no operator role ({_ROLE_OPTIONS['operator']})"
            self._answer_operator(conn, VERDICT_CODES[Verdict.NOT_PERMITTED], "NOT_PERMITTED", reason)
            self.audit.record(AuditAction.OPERATOR, REFUSED, conn.peer, message.string.strip()[:40],
                              f"NOT_PERMITTED: {reason}")
            return
        try:
            command = OperatorCommand.parse(message.string)
        except ConfigurationError as exc:
            self._answer_operator(conn, StatusCode.CONFIG_ERROR, "UNKNOWN_COMMAND", str(exc))
            self.audit.record(AuditAction.OPERATOR, REFUSED, conn.peer, message.string.strip()[:40], str(exc))
            return
        if self.robot is None:
            self._answer_operator(conn, StatusCode.NOT_READY, command.value, "no robot link (--robot)")
            self.audit.record(AuditAction.OPERATOR, REFUSED, conn.peer, command.value, "no robot link")
            return
        decision = self.robot.operator(command, who)
        self._answer_operator(conn, StatusCode.OK if decision.accepted else StatusCode.NOT_READY, command.value,
                              decision.text)

    def _answer_operator(self, conn, code, name, text) -> None:
        self.server.send(conn, StatusMessage(code, 0, DeviceName.cut(name), text, device_name=OPERATOR_DEVICE))

    def _target(self, conn, message) -> None:
        owner = self._owner.other_than(conn)
        if owner is not None:
            self._refuse_target(conn, "TARGET_OWNED", f"the target is owned by {owner} until it disconnects "
                                                      "or sends RELEASE_TARGET")
            return
        try:
            self.pipeline.set_target(message.matrix)
        except ValueError as exc:
            self._refuse_target(conn, "BAD_TARGET", str(exc))
            return
        self._target_source = peer_text(conn.peer)
        self.audit.record(AuditAction.TARGET, ACCEPTED, conn.peer, "TargetToScanner", f"owner {self._target_source}")
        if self._owner.take(conn, self._target_source):
            self._announce_owner()
        if self.robot is not None:
            self.robot.on_target(self.pipeline.target)

    def _refuse_target(self, conn, name, reason) -> None:
        self.stats.targets_refused += 1
        self._status_to(conn, VERDICT_CODES[name], name, reason)
        self.audit.record(AuditAction.TARGET, REFUSED, conn.peer, "TargetToScanner", f"{name}: {reason}")

    def _release(self, conn) -> None:
        if self._owner.release(conn):
            self.audit.record(AuditAction.RELEASE, RELEASED, conn.peer, "RELEASE_TARGET", "released by its owner")
            self._announce_owner()
            return
        owner = self._owner.name or "nobody"
        reason = f"not the target owner (owner: {owner})"
        self._status_to(conn, VERDICT_CODES[Verdict.TARGET_OWNED], "TARGET_OWNED", reason)
        self.audit.record(AuditAction.RELEASE, REFUSED, conn.peer, "RELEASE_TARGET", f"TARGET_OWNED: {reason}")

    def _owner_status(self) -> StatusMessage:
        owner = self._owner.name
        if owner:
            text = f"target owned by {owner}"
        else:
            kept = f"; the target set by {self._target_source} stays" if self.pipeline.target is not None else ""
            text = "no target owner" + kept
        return StatusMessage(StatusCode.OK, 0, "TARGET_OWNER", text, device_name="CHICTarget")

    def _announce_owner(self) -> None:
        self.server.broadcast(self._owner_status())

    def _refused(self, peer, reason) -> None:
        self.audit.record(AuditAction.CONNECTION, REFUSED, peer, "", reason)

    def _evicted(self, peer, reason) -> None:
        self.audit.record(AuditAction.CONNECTION, EVICTED, peer, "", reason)

    def _image(self, conn, message, received_time):
        self.stats.images += 1
        self._image_senders.add(conn.id)
        acquired = message.timestamp if message.timestamp > 0 else received_time
        try:
            image = slice_from_image_message(message)
        except ProtocolError as exc:
            self.stats.bad_images += 1
            log.warning("unusable IMAGE from %s: %s", conn.peer, exc)
            self._untracked("BAD_IMAGE", str(exc), message.timestamp or None, acquired, conn.id)
            return
        # A stream is one device's images on one connection: a pose measured on another
        # connection or device is no evidence for this one (tracking.pipeline).
        stream = ImageStream(conn.id, message.device_name, peer_text(conn.peer))
        replaced = self._mailbox.put(_Waiting(image, received_time, acquired, stream))
        if replaced is not None:
            self.stats.skipped += 1
            self._untracked("SKIPPED", "skipped: a newer image arrived before it was tracked", replaced.acquired,
                            replaced.acquired, replaced.stream.connection)

    def _untracked(self, name, text, timestamp, acquired, sender):
        self._answer_image(sender, VERDICT_CODES[name], name, text, acquired)
        if self.on_untracked is not None:
            self.on_untracked(name, text, timestamp)

    def _status_to(self, conn, code, name, text, timestamp=None):
        self.server.send(conn, StatusMessage(code, 0, DeviceName.cut(name), text, device_name="CHICStatus",
                                             timestamp=timestamp))

    def _answer_image(self, sender, code, name, text, acquired):
        """CHICStatus for an image stamped `acquired` (s): to its sender, the connection with id
        `sender`, and to the clients that send no images; to every client when `sender` is None."""
        def addressed(conn):   # on the I/O thread, where _image_senders changes
            return conn.id == sender or conn.id not in self._image_senders

        self.server.broadcast(StatusMessage(code, 0, DeviceName.cut(name), text, device_name="CHICStatus",
                                            timestamp=acquired),
                              to=None if sender is None else addressed)

    def _link_state(self, state: LinkState):
        self._link = LinkState(state.code, DeviceName.cut(state.name), state.text)
        self.server.broadcast(StatusMessage(state.code, 0, self._link.name, state.text, device_name="CHICRobotLink"))
        if self.on_link_state is not None:
            self.on_link_state(self._link)

    def _robot_pose(self, message) -> None:
        """A rigid robot TRANSFORM (the link's thread): a CURRENT_POSITION is news for the loop;
        every one goes to the clients."""
        if message.device_name == "CURRENT_POSITION":
            self.pipeline.motion.position(message.matrix)
        self.server.broadcast(message)

    def _accuracy(self, sample) -> None:
        log.debug("robot accuracy: %s %s, tracked %.2f mm %.2f deg from the requested pose", sample.protocol,
                  sample.move, sample.tracked_error.distance_mm, sample.tracked_error.angle_deg)
        for observer in list(self.accuracy_observers):
            observer(sample)

    def _disconnected(self, conn):
        self._image_senders.discard(conn.id)
        self.pipeline.forget_where(lambda stream: isinstance(stream, ImageStream) and stream.connection == conn.id)
        if self._owner.release(conn):
            self.audit.record(AuditAction.RELEASE, RELEASED, conn.peer, "", f"owner disconnected ({conn.close_reason})")
            self._announce_owner()

    def _connected(self, conn):
        if self._link is not None:
            link = self._link
            self.server.send(conn, StatusMessage(link.code, 0, link.name, link.text, device_name="CHICRobotLink"))
        self.server.send(conn, self._owner_status())

    # -- tracker thread ------------------------------------------------------------------------
    def _track_loop(self):
        while (waiting := self._mailbox.take()) is not None:
            try:
                self._track(waiting.image, waiting.received_time, waiting.acquired, waiting.stream)
            except Exception:  # the server must outlive any one slice
                log.exception("tracking a slice failed")

    def _track(self, image, received_time, acquired, stream):
        # this server logs refusals itself, a line a minute per verdict: the images come too fast for one each
        output = self.pipeline.process(image, received_time=received_time, acquired_time=acquired, stream=stream,
                                       log_refusal=False)
        if output.status_code != StatusCode.OK:
            self._log_refusal(("slice", output.status_name), "slice refused (%s): %s", output.status_name,
                              output.status_text)
        self.stats.tracked += 1
        self.stats.processing_ms.append(output.processing_ms)
        if len(self.stats.processing_ms) > 10000:
            del self.stats.processing_ms[:5000]
        published = self.publish(output, sender=stream.connection)
        # counted here rather than in publish: stats describe this server's own tracker, and
        # outputs published for other callers (dicom-serve) are accounted for by those callers
        self.stats.poses_sent += output.pose is not None
        self.stats.fused_sent += output.fused is not None
        self.stats.held += output.held
        self.stats.corrections_sent += published.correction is not None
        self.stats.robot_sent += published.robot_verdict is not None and published.robot_verdict.ok
        self.stats.refused += published.status_code != StatusCode.OK
        plane = self._send_plane(output, stream) if self.scan_plane is not None else None
        if self._on_output is not None:
            self._on_output(output, published.robot_verdict)
        for observe in self.slice_observers:
            try:
                observe(image, output, published, plane)
            except Exception:   # one observer's failure is no reason to keep a slice from the others
                log.exception("an observer of the tracked slice failed")

    def _send_plane(self, output, stream):
        """The scan plane after this slice, to the connection that sent its image: TRANSFORM PLANE_0
        when the plane moves, and STATUS CHICScanPlane (1 followed, 13 held) with the reason.
        Returns the `PlaneDecision`."""
        assert self.scan_plane is not None   # sent only when the plane follows
        decision = self.scan_plane.update(output, self.pipeline.target)
        conn = self.server.connections.get(stream.connection)
        if conn is None:
            return decision
        if decision.plane is not None:
            self.server.send(conn, TransformMessage(orthonormalize(decision.plane), device_name="PLANE_0",
                                                    timestamp=output.acquired_time))
            self.stats.planes_sent += 1
        code = StatusCode.NOT_READY if decision.held else StatusCode.OK
        self.server.send(conn, StatusMessage(code, 0, decision.state, decision.reason,
                                             device_name="CHICScanPlane", timestamp=output.acquired_time))
        return decision

    def publish(self, output: TrackingOutput, sender: int | None = None) -> Published:
        """Send one `TrackingOutput` (tracked here or elsewhere) out as `serve` does.

        To every connected client: TRANSFORM FiducialToScanner when `output.pose` is set (the
        pipeline's pose gates passed), FiducialToScannerFused when `output.fused` is, TRANSFORM
        Correction (orthonormalized) when
        `output.correction` is set; and STATUS CHICStatus to the image's sender (`sender`, the id of
        its connection) and the clients that send no images, or to every client when `sender` is
        None (an output tracked elsewhere); all stamped with `output.acquired_time`.  To the robot
        link, if there is one: its `offer(output)`, which sends only when `output.robot_ok` (every
        tracking gate passed) and the link's own gates pass (plain: link up and robot status OK,
        sends Correction; BRP: MOVE_TO_TARGET, sends NPOS).  The CHICStatus carries the pipeline's
        verdict with the robot's answer appended; a robot refusal of an output the tracking gates
        passed becomes the verdict (13 NOT_READY, 14 MANUAL_MODE).  Returns what was sent, so a
        caller can record each send.
        """
        acquired = output.acquired_time
        if output.pose is not None:
            self.server.broadcast(TransformMessage(output.pose, device_name="FiducialToScanner", timestamp=acquired))
        if output.fused is not None:
            self.server.broadcast(TransformMessage(orthonormalize(output.fused.matrix),
                                                   device_name=FUSED_DEVICE_NAME, timestamp=acquired))
        correction = None
        if output.correction is not None:
            correction = orthonormalize(np.asarray(output.correction.matrix, dtype=float))
            self.server.broadcast(TransformMessage(correction, device_name="Correction", timestamp=acquired))
        clients = self.server.client_count()
        robot_verdict = None
        text = output.status_text
        name: str   # the verdict, or the refusing robot gate's name (below)
        code, name = output.status_code, output.status_name
        if self.robot is not None:
            robot_verdict = self.robot.offer(output)
            if robot_verdict.ok:
                self.pipeline.motion.correction_sent(acquired)
                text += "; robot: " + robot_verdict.reason
                self._audit_robot_send(output, robot_verdict)
            elif output.robot_ok:
                # every tracking gate passed, the robot side refused: that is this slice's verdict
                code, name = robot_verdict.code, robot_verdict.gate.upper()
                text += f"; robot refused: {robot_verdict.reason}"
                self._log_refusal(("robot", robot_verdict.kind), "robot gate refused: %s", robot_verdict.reason)
        self._answer_image(sender, code, name, text, acquired)
        return Published(clients=clients, correction=correction, robot_verdict=robot_verdict, status_code=code,
                         status_name=name, status_text=text)

    def _log_refusal(self, key, message: str, *args) -> None:
        """A refusal's line: INFO the first of `key` in a minute, with the count so far, else DEBUG."""
        self._refusal_log.log(log, key, message, *args)

    def _audit_robot_send(self, output, verdict) -> None:
        # plain robots get the correction, BRP robots the measured pose (NPOS): both were computed
        # against the target of the peer named here
        sent = output.correction
        assert self.robot is not None   # a send to the robot happened
        self.audit.record(AuditAction.CORRECTION, SENT, self.robot.address, self.robot.sends,
                          f"{sent.distance_mm:.2f} mm, {sent.angle_deg:.2f} deg toward the target of "
                          f"{self._target_source or 'nobody'}; {verdict.reason}")
