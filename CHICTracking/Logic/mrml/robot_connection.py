"""The module's connections: the scanner's, and the robot's behind one interface whatever it speaks.

`SceneRobot` is the robot connection as the Slicer logic uses it (the scene-side face of
``igtl.robot_link.RobotLink``): connection life (`connect`, `disconnect`, `state`, `port`, `poll`)
and the procedure (`offer_slice`, `correction_written`, `on_target`, `travelling`, `command`,
`view`) and requested against reached (`accuracy`, a ``tracking.robot_accuracy.AccuracyRecorder``
whose samples go to the `on_accuracy` the connection was made with, on the scene thread). Two
implement it: `PlainRobotConnection` (the Correction node goes out as an outgoing node of an
OpenIGTLinkIF connector or the built-in connection, ``connections``; a Correction written is a move,
done at the robot's next CURRENT_STATUS OK, the robot's account its CURRENT_POSITION node) and
``brp_link.BRPConnection`` (the BRP session, NPOS; the session keeps the record). `Connections`
holds one connection per role and makes the robot's for the protocol asked for. Names follow
docs/design.md §5.
"""
from __future__ import annotations

import time
from collections.abc import Callable
from typing import Protocol

from ..core.errors import ConfigurationError
from ..igtl.audit import AuditTrail
from ..igtl.brp_procedure import Decision, OperatorCommand, Pace
from ..igtl.robot_reports import RobotProtocol, RobotView
from ..tracking.robot_accuracy import AccuracyRecorder, AccuracySample, MoveKind
from ..tracking.status import StatusCode
from .brp_link import BRPConnection
from .connections import make_connection
from .status_node import status_code
from .volume import world_matrix

CONNECTOR_NAMES = {"scanner": "CHICScanner", "robot": "CHICRobot"}
ROBOT_STATUS_NAME = "CURRENT_STATUS"     # the plain robot's STATUS after each Correction
ROBOT_POSITION_NAME = "CURRENT_POSITION"
DISCONNECTED = "disconnected"
NOT_BRP = "the robot connection is not BRP"


class SceneRobot(Protocol):
    """A robot connection in a scene (see the module's docstring)."""
    protocol: RobotProtocol
    accuracy: AccuracyRecorder

    @property
    def state(self) -> str: ...

    @property
    def port(self) -> int | None: ...

    @property
    def travelling(self) -> bool:
        """The robot may be on its way (the loop's `moving_probe`); False when the link cannot tell."""

    def connect(self, host: str, port: int, outgoing_nodes=(), server: bool = False,
                pace: Pace = Pace.OPERATOR) -> None: ...

    def disconnect(self) -> None: ...

    def poll(self) -> None: ...

    def offer_slice(self, output, judge: Callable[[], object]) -> bool:
        """Each tracked slice's pipeline output; `judge()` gives it rechecked against the current
        target when the link needs that. True: a correction went to the robot."""

    def correction_written(self, requested, commanded, output) -> bool:
        """The Correction node was just written (`commanded`, 4x4 in F, towards `requested`, the
        TargetToScanner, computed from the pipeline output `output`): True when that is the robot
        being sent it."""

    def on_target(self, target) -> None: ...

    def command(self, command: OperatorCommand) -> Decision: ...

    def view(self) -> RobotView | None: ...


class PlainRobotConnection:
    """A robot that takes TRANSFORM Correction: the outgoing nodes of a plain connection (the
    connector node or the built-in one) carry it as the node changes; the robot has no phases. Its
    CURRENT_STATUS and CURRENT_POSITION nodes (written by the connection) are read in `poll`."""
    protocol = RobotProtocol.PLAIN
    travelling = False

    def __init__(self, scene, name: str, on_accuracy: Callable[[AccuracySample], None] | None = None):
        self.scene = scene
        self._connection = make_connection(scene, name)
        self.accuracy = AccuracyRecorder(self.protocol, on_accuracy)
        self._seen: dict = {}   # node name -> the MTime it had when last read

    @property
    def connection(self):
        """The underlying scene connection (``connections``)."""
        return self._connection

    @property
    def state(self) -> str:
        return self._connection.state

    @property
    def port(self) -> int | None:
        return self._connection.port

    def connect(self, host: str, port: int, outgoing_nodes=(), server: bool = False,
                pace: Pace = Pace.OPERATOR) -> None:
        self.accuracy.cancel()
        self._connection.connect(host, port, outgoing_nodes, server=server)

    def disconnect(self) -> None:
        self.accuracy.cancel()   # a Correction in flight is not known to be carried out
        self._connection.disconnect()

    def _changed(self, name: str, class_name: str):
        """Node `name` of `class_name` when it changed since it was last read here, else None."""
        node = self.scene.GetFirstNodeByName(name)
        if node is None or not node.IsA(class_name) or self._seen.get(name) == node.GetMTime():
            return None
        self._seen[name] = node.GetMTime()
        return node

    def poll(self) -> None:
        """The connection's I/O, then what the robot reported: its status (OK: the Correction was
        carried out; anything else: it will not be) and its position (its own account)."""
        self._connection.poll()
        now = time.time()   # the image acquisition times' clock
        status = self._changed(ROBOT_STATUS_NAME, "vtkMRMLNode")
        if status is not None:
            if status_code(status) == StatusCode.OK:
                self.accuracy.robot_done(now)
            else:
                self.accuracy.cancel()
        position = self._changed(ROBOT_POSITION_NAME, "vtkMRMLLinearTransformNode")
        if position is not None:
            self.accuracy.robot_position(world_matrix(position), now)

    def _tracked(self, output) -> None:
        """An accepted pose completes the accuracy sample of the last Correction once it settled."""
        if output is not None and output.pose is not None:
            self.accuracy.tracked(output.pose, output.acquired_time, getattr(output.result, "covariance", None))

    def offer_slice(self, output, judge) -> bool:
        """A plain robot gets the Correction node, not the slice (its pose still completes a sample)."""
        self._tracked(output)
        return False

    def correction_written(self, requested, commanded, output) -> bool:
        if self.state == DISCONNECTED:
            return False
        # the pose first completes the last move's sample: the Correction from it starts the next move
        self._tracked(output)
        self.accuracy.move_sent(requested, time.time(), MoveKind.CORRECTION, commanded=commanded,
                                measured_s=output.acquired_time)
        return True

    def on_target(self, target) -> None:
        """A plain robot is not told the target: the Correction node carries it."""

    def command(self, command: OperatorCommand) -> Decision:
        return Decision(command, False, NOT_BRP)

    def view(self) -> RobotView | None:
        return None


class Connections:
    """The scanner and robot connections of one scene. `write_status` fills status nodes,
    `audit` records the operator's commands, `accept_transform(role, device name, peer)` is asked
    before a built-in connection writes a received TRANSFORM (the sender's name, or None: refused),
    `on_accuracy(AccuracySample)` gets each move the robot carried out, requested against reached."""

    def __init__(self, scene, write_status, audit: AuditTrail,
                 accept_transform: Callable[[str, str, str], str | None],
                 on_accuracy: Callable[[AccuracySample], None] | None = None):
        self.scene = scene
        self._write_status = write_status
        self._audit = audit
        self._accept_transform = accept_transform
        self._on_accuracy = on_accuracy
        self._links: dict = {}

    @property
    def scanner(self):
        return self._links.get("scanner")

    @property
    def robot(self) -> SceneRobot | None:
        return self._links.get("robot")

    def _make(self, role: str, protocol: RobotProtocol):
        if role == "robot" and protocol is RobotProtocol.BRP:
            return BRPConnection(self.scene, self._write_status, self._audit, on_accuracy=self._on_accuracy)
        link = PlainRobotConnection(self.scene, CONNECTOR_NAMES[role], self._on_accuracy)
        if hasattr(link.connection, "accept_transform"):   # the built-in connection asks; a connector node writes
            link.connection.accept_transform = lambda name, peer: self._accept_transform(role, name, peer)
        return link if role == "robot" else link.connection

    def connect(self, role: str, host: str, port: int, outgoing_nodes, server: bool, protocol: RobotProtocol,
                pace: Pace):
        """Open `role`'s connection (a new one when the robot's protocol changed); returns it."""
        if role not in CONNECTOR_NAMES:
            raise ConfigurationError(f"unknown connection {role!r}; expected one of {tuple(CONNECTOR_NAMES)}")
        if protocol is RobotProtocol.BRP and role != "robot":
            raise ConfigurationError(f"protocol {protocol!r} for the {role} connection; BRP is for the robot")
        link = self._links.get(role)
        if link is not None and role == "robot" and link.protocol is not protocol:
            self._links.pop(role).disconnect()
            link = None
        if link is None:
            link = self._links[role] = self._make(role, protocol)
        if role == "robot":
            link.connect(host, int(port), outgoing_nodes, server=server, pace=pace)
        else:
            link.connect(host, int(port), outgoing_nodes, server=server)
        return link

    def disconnect(self, role: str) -> None:
        link = self._links.get(role)
        if link is not None:
            link.disconnect()

    def state(self, role: str) -> str:
        link = self._links.get(role)
        return DISCONNECTED if link is None else link.state

    def has(self, role: str) -> bool:
        return role in self._links

    def poll(self) -> None:
        for link in self._links.values():
            link.poll()

    def close(self) -> None:
        for role in list(self._links):
            self._links.pop(role).disconnect()
