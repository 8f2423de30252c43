"""The robot connection of the Slicer module when the robot speaks BRP: the same
`igtl.brp_session.BRPSession` as `chic-track serve` (docs/design.md §8), on the project's own
OpenIGTLink client.

It is a ``robot_connection.SceneRobot`` (`connect`, `disconnect`, `state`, `port`, `poll`):
`offer_slice` for each tracked slice (NPOS in MOVE_TO_TARGET), `on_target` for
the TargetToScanner, `command(phase)` for the operator's buttons (the panel is the operator: in
operator pace START_UP, TARGETING and MOVE_TO_TARGET go out only when its button is pressed, each
press audited) and `view()` for the panel. The session runs on its own threads; the scene is
touched only in `poll()` (the module's timer): the link state goes to the `CHICRobotLink` status
node, the robot's CURRENT_POSITION and REACHABLE_TARGET to linear transform nodes of those names
(world RAS, mm).

Not yet: carrying BRP over an OpenIGTLinkIF connector node; with the extension loaded the robot
still gets this built-in client (the scanner connection uses the connector node).
"""
from __future__ import annotations

import collections
import getpass
import threading
from dataclasses import replace

from ..core.errors import ConfigurationError
from ..igtl.audit import AuditTrail
from ..igtl.brp_procedure import Decision, OperatorCommand, Pace
from ..igtl.brp_session import BRPSession, BRPSettings
from ..igtl.robot_reports import LinkState, RobotCallbacks, RobotProtocol, RobotView
from .volume import node_named, set_world_matrix

ROBOT_LINK_NODE_NAME = "CHICRobotLink"


def panel_operator() -> str:
    """Who pressed a button of the panel, for the audit trail."""
    try:
        user = getpass.getuser()
    except (KeyError, OSError):   # no user name in this environment
        user = "unknown user"
    return f"Slicer panel ({user})"


class BRPConnection:
    """A BRP robot link in a scene. `write_status(node name, code, error name, text)` fills a
    status node (the logic's, an OpenIGTLinkIF status node when that extension is loaded);
    `audit` records the operator's commands; `settings` (``brp_session.BRPSettings``) the pace
    (operator by default), timeouts and ready timeout; `on_accuracy(AccuracySample)` each move
    the robot carried out (called where the slices are offered: the scene thread)."""
    protocol = RobotProtocol.BRP

    def __init__(self, scene, write_status, audit: AuditTrail | None = None, settings: BRPSettings | None = None,
                 on_accuracy=None):
        self.scene = scene
        self._on_accuracy = on_accuracy or (lambda sample: None)
        self._write_status = write_status
        self.audit = audit or AuditTrail()
        self.settings = settings or BRPSettings()
        self.session: BRPSession | None = None
        self._lock = threading.Lock()
        self._link_states: collections.deque[LinkState] = collections.deque(maxlen=64)
        self._poses: dict = {}

    def connect(self, host: str, port: int, outgoing_nodes=(), server: bool = False,
                pace: Pace | None = None) -> None:
        """Connect to the controller at host:port (`outgoing_nodes` unused: BRP sends its own
        messages); `pace` (None: as set) says who paces the motion phases."""
        if server:
            raise ConfigurationError("a BRP robot controller is the server: connect to it")
        self.disconnect()
        if pace is not None:
            self.settings = replace(self.settings, pace=Pace(pace))
        self.session = BRPSession(host, int(port), RobotCallbacks(self._link_state, self._robot_pose, self.audit,
                                                                  self._on_accuracy), self.settings)
        self.session.start()

    def disconnect(self) -> None:
        if self.session is not None:
            self.session.stop(flush_s=0.5)
            self.session = None

    @property
    def port(self) -> int | None:
        return None if self.session is None else self.session.address[1]

    @property
    def state(self) -> str:
        return "disconnected" if self.session is None else self.session.client.state

    # -- from the session's threads ---------------------------------------------------------------
    def _link_state(self, state: LinkState):
        with self._lock:
            self._link_states.append(state)

    def _robot_pose(self, message):
        with self._lock:
            self._poses[message.device_name] = message.matrix

    # -- the scene (its thread) ---------------------------------------------------------------------
    def poll(self) -> None:
        with self._lock:
            states, self._link_states = list(self._link_states), collections.deque(maxlen=64)
            poses, self._poses = self._poses, {}
        for state in states[-1:]:
            self._write_status(ROBOT_LINK_NODE_NAME, state.code, state.name, state.text)
        for device, matrix in poses.items():
            set_world_matrix(node_named(self.scene, device, "vtkMRMLLinearTransformNode"), matrix)

    # -- what the module asks ------------------------------------------------------------------------
    @property
    def accuracy(self):
        """The session's requested-against-reached record (None: not connected)."""
        return None if self.session is None else self.session.accuracy

    @property
    def travelling(self) -> bool:
        """The robot may be on its way to its targeting position or the target."""
        return self.session is not None and self.session.travelling

    def offer_slice(self, output, judge) -> bool:
        """Each slice as `serve` offers it: an accepted pose judged against the current target
        (`judge()`; the session keeps it for CALIBRATION, sends NPOS in MOVE_TO_TARGET). True: an
        NPOS went out."""
        if output is None or self.session is None:
            return False
        return self.session.offer(judge() if output.pose is not None else output).ok

    def correction_written(self, requested, commanded, output) -> bool:
        return False   # the robot is sent NPOS by the session, never the Correction node

    def on_target(self, target) -> None:
        if self.session is not None:
            self.session.on_target(target)

    def command(self, command: OperatorCommand, who: str | None = None) -> Decision:
        """The operator's command from the panel (`who`: the panel's user by default), audited."""
        if self.session is None:
            return Decision(command, False, "not connected")
        return self.session.operator(command, who or panel_operator())

    def view(self) -> RobotView:
        """For the panel: the phase, what awaits the operator, the distance to the target, the
        last reply, faults, statistics."""
        if self.session is None:
            return RobotView(RobotProtocol.BRP, "DISCONNECTED", pace=str(self.settings.pace))
        return self.session.view()
