"""The module's connections: the scanner's, and the robot's behind one interface whatever it speaks.

`SceneRobot` is the robot connection as the Slicer logic uses it (the scene-side face of
``igtl.robot_link.RobotLink``): connection life (`connect`, `disconnect`, `state`, `port`, `poll`)
and the procedure (`offer_slice`, `correction_written`, `on_target`, `travelling`, `command`,
`view`). Two implement it: `PlainRobotConnection` (the Correction node goes out as an outgoing
node of an OpenIGTLinkIF connector or the built-in connection, ``connections``) and
``brp_link.BRPConnection`` (the BRP session, NPOS). `Connections` holds one connection per role
and makes the robot's for the protocol asked for. Names follow docs/design.md §5.
"""
from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

from ..core.errors import ConfigurationError
from ..igtl.audit import AuditTrail
from ..igtl.brp_procedure import Decision, OperatorCommand, Pace
from ..igtl.robot_reports import RobotProtocol, RobotView
from .brp_link import BRPConnection
from .connections import make_connection

CONNECTOR_NAMES = {"scanner": "CHICScanner", "robot": "CHICRobot"}
DISCONNECTED = "disconnected"
NOT_BRP = "the robot connection is not BRP"


class SceneRobot(Protocol):
    """A robot connection in a scene (see the module's docstring)."""
    protocol: RobotProtocol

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

    def correction_written(self) -> bool:
        """The Correction node was just written: True when that is the robot being sent it."""

    def on_target(self, target) -> None: ...

    def command(self, command: OperatorCommand) -> Decision: ...

    def view(self) -> RobotView | None: ...


class PlainRobotConnection:
    """A robot that takes TRANSFORM Correction: the outgoing nodes of a plain connection (the
    connector node or the built-in one) carry it as the node changes; the robot has no phases."""
    protocol = RobotProtocol.PLAIN
    travelling = False

    def __init__(self, scene, name: str):
        self._connection = make_connection(scene, name)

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
        self._connection.connect(host, port, outgoing_nodes, server=server)

    def disconnect(self) -> None:
        self._connection.disconnect()

    def poll(self) -> None:
        self._connection.poll()

    def offer_slice(self, output, judge) -> bool:
        return False   # the Correction node, not the slice, goes to a plain robot

    def correction_written(self) -> bool:
        return self.state != DISCONNECTED

    def on_target(self, target) -> None:
        """A plain robot is not told the target: the Correction node carries it."""

    def command(self, command: OperatorCommand) -> Decision:
        return Decision(command, False, NOT_BRP)

    def view(self) -> RobotView | None:
        return None


class Connections:
    """The scanner and robot connections of one scene. `write_status` fills status nodes,
    `audit` records the operator's commands, `accept_transform(role, device name, peer)` is asked
    before a built-in connection writes a received TRANSFORM (the sender's name, or None: refused)."""

    def __init__(self, scene, write_status, audit: AuditTrail,
                 accept_transform: Callable[[str, str, str], str | None]):
        self.scene = scene
        self._write_status = write_status
        self._audit = audit
        self._accept_transform = accept_transform
        self._links: dict = {}

    @property
    def scanner(self):
        return self._links.get("scanner")

    @property
    def robot(self) -> SceneRobot | None:
        return self._links.get("robot")

    def _make(self, role: str, protocol: RobotProtocol):
        if role == "robot" and protocol is RobotProtocol.BRP:
            return BRPConnection(self.scene, self._write_status, self._audit)
        link = PlainRobotConnection(self.scene, CONNECTOR_NAMES[role])
        if hasattr(link.connection, "accept_transform"):   # the built-in connection asks; a connector node writes
            link.connection.accept_transform = lambda name, peer: self._accept_transform(role, name, peer)
        return link if role == "robot" else link.connection

    def connect(self, role: str, host: str, port: int, outgoing_nodes, server: bool, protocol: RobotProtocol,
                pace: Pace):
        """Open `role`'s connection (a new one when the robot's protocol changed); returns it."""
        if role not in CONNECTOR_NAMES:
            raise ConfigurationError(f"unknown connection {role!r}; expected one of {tuple(CONNECTOR_NAMES)}")
        try:
            protocol = RobotProtocol(protocol)
        except ValueError:
            raise ConfigurationError(f"protocol {protocol!r} for the {role} connection") from None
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
