"""Scanner and robot OpenIGTLink connections for the Slicer module.

Two ways to connect, behind one interface (`connect(host, port, outgoing_nodes, server)`,
`add_outgoing(node)`, `disconnect()`, `state`, `port`, `poll()`):

- `ConnectorNodeConnection` -- when the OpenIGTLinkIF extension is loaded, a
  `vtkMRMLIGTLConnectorNode` (created, or reused by name) does everything: incoming IMAGE and
  TRANSFORM messages become nodes named after their device, and every registered outgoing node is
  pushed on each modification. This is the usual Slicer set-up.
- `BridgedConnection` -- without OpenIGTLinkIF, the project's own OpenIGTLink layer
  (`igtl.transport`: `IGTLClient`, or `IGTLServer` when listening) does the same for what this
  module needs: outgoing linear transforms are sent when modified, the CHICStatus text node as
  STATUS; an incoming IMAGE updates (or creates) a scalar volume named after its device, an
  incoming TRANSFORM a linear transform node. Network I/O runs on the transport's thread; MRML is
  touched only in `poll()`, which the module calls from its timer. Before an incoming TRANSFORM
  touches its node, `accept_transform(device_name, peer)` (set by the logic) names the sender, or
  refuses it with None: that is how the logic keeps a remote TargetToScanner off the operator's own
  target (peer: ``IP:port`` of the sender when listening, of the server when connected). While the
  matrix is written the node carries the sender in SENDER_ATTRIBUTE, so an observer of the node
  can tell a connection's change from the operator's.

Device names are node names (docs/design.md §5), an outgoing one cut to the header's 20 bytes as the
OpenIGTLink library cuts it (``igtl.messages.wire_device_name``: FiducialToScannerFused goes out as
FiducialToScannerFus). The robot (BRP) is a server, so the robot connection is
normally a client; a scanner bridge may be either (`chic-track scanner-sim` connects to a server).
Acquisition times travel as the node attribute IMAGE_TIME_ATTRIBUTE (seconds since the epoch):
an incoming IMAGE's header timestamp is put on its volume node, tracking copies it to the pose
and the correction, and an outgoing TRANSFORM carries it as its timestamp, so a robot can discard
corrections measured before its last move. OpenIGTLinkIF stamps messages with their send time.
"""
from __future__ import annotations

import collections
import logging
import threading
import time

import slicer
import vtk

from ..core.errors import PoseError
from ..core.transforms import require_rigid
from ..igtl.audit import peer_text
from .volume import node_named, update_volume_from_slice, vtk_matrix_from_array, world_matrix

log = logging.getLogger(__name__)

STATUS_CODE_ATTRIBUTE = "CHICTracking.StatusCode"
STATUS_NAME_ATTRIBUTE = "CHICTracking.StatusName"
IMAGE_TIME_ATTRIBUTE = "CHICTracking.ImageTime"
SENDER_ATTRIBUTE = "CHICTracking.Sender"
# Messages received but not yet turned into nodes; beyond this the oldest go (only the latest
# image and pose matter).
RECEIVE_QUEUE = 256


def openigtlinkif_available() -> bool:
    """True when the OpenIGTLinkIF extension's MRML classes are loaded."""
    return hasattr(slicer, "vtkMRMLIGTLConnectorNode")


class ConnectorNodeConnection:
    """An OpenIGTLinkIF connector node."""

    kind = "OpenIGTLinkIF"

    def __init__(self, scene, name: str):
        self.scene = scene
        self.name = name
        node = scene.GetFirstNodeByName(name)
        if node is None or not node.IsA("vtkMRMLIGTLConnectorNode"):
            node = scene.AddNewNodeByClass("vtkMRMLIGTLConnectorNode", name)
        self.node = node

    def connect(self, host: str, port: int, outgoing_nodes=(), server: bool = False) -> None:
        self.node.Stop()
        if server:
            self.node.SetTypeServer(int(port))
        else:
            self.node.SetTypeClient(host, int(port))
        for outgoing in outgoing_nodes:
            self.add_outgoing(outgoing)
        self.node.Start()

    def add_outgoing(self, node) -> None:
        """Push `node` from now on whenever it is modified (its name is the device name)."""
        self.node.RegisterOutgoingMRMLNode(node)

    def disconnect(self) -> None:
        self.node.Stop()

    @property
    def port(self) -> int:
        return self.node.GetServerPort()

    @property
    def state(self) -> str:
        states = {self.node.StateOff: "disconnected", self.node.StateWaitConnection: "waiting",
                  self.node.StateConnected: "connected"}
        return states.get(self.node.GetState(), "unknown")

    def poll(self) -> None:
        """Nothing to do: OpenIGTLinkIF imports messages on its own timer."""


class _ServerTransport:
    """`IGTLServer` with the client's face: send() broadcasts, receive(0) pops what arrived."""

    def __init__(self, host, port):
        from ..igtl.transport import IGTLServer

        self._received: collections.deque[tuple] = collections.deque(maxlen=RECEIVE_QUEUE)   # (received, peer)
        self._lock = threading.Lock()
        self._server = IGTLServer(host, port, on_message=self._on_message)
        self.port = self._server.start()

    def _on_message(self, connection, received):
        with self._lock:
            self._received.append((received, peer_text(connection.peer)))

    def send(self, message) -> bool:
        self._server.broadcast(message)
        return True

    def receive(self, timeout=None):
        """(Received, sender's IP:port) that arrived first, or None."""
        with self._lock:
            return self._received.popleft() if self._received else None

    @property
    def state(self) -> str:
        count = self._server.client_count()
        return f"listening on port {self.port}, {count} client{'s' if count != 1 else ''}"

    def close(self) -> None:
        self._server.stop()


class _ClientTransport:
    """`IGTLClient` connected to host:port (it reconnects by itself)."""

    def __init__(self, host, port):
        from ..igtl.transport import IGTLClient

        self._client = IGTLClient()
        self._client.connect(host, int(port))
        self.port = int(port)
        self._peer = peer_text((host, int(port)))
        self.send, self.close = self._client.send, self._client.close

    def receive(self, timeout=None):
        """(Received, the server's IP:port) that arrived first, or None."""
        received = self._client.receive(timeout)
        return None if received is None else (received, self._peer)

    @property
    def state(self) -> str:
        return self._client.state


class BridgedConnection:
    """The project's own OpenIGTLink layer (client or server), bridged to MRML nodes in `poll()`."""

    kind = "CHICTracking built-in OpenIGTLink"

    def __init__(self, scene, name: str):
        self.scene = scene
        self.name = name
        self._transport: _ServerTransport | _ClientTransport | None = None
        self._observations: list[tuple] = []   # (node, observer tag)
        self._dirty: set[str] = set()          # node IDs
        self.accept_transform = lambda device_name, peer: peer

    def connect(self, host: str, port: int, outgoing_nodes=(), server: bool = False) -> None:
        self.disconnect()
        self._transport = _ServerTransport(host, int(port)) if server else _ClientTransport(host, int(port))
        for node in outgoing_nodes:
            self.add_outgoing(node)

    def add_outgoing(self, node) -> None:
        """Send `node` (its name is the device name) at the next poll after each modification, until
        `disconnect`. Nothing is sent until it changes: a Correction left over from before must not
        reach a robot that has just connected."""
        if any(observed is node for observed, _ in self._observations):
            return
        event = (slicer.vtkMRMLTransformableNode.TransformModifiedEvent
                 if node.IsA("vtkMRMLTransformNode") else vtk.vtkCommand.ModifiedEvent)
        tag = node.AddObserver(event, lambda caller, _event, n=node: self._dirty.add(n.GetID()))
        self._observations.append((node, tag))

    def disconnect(self) -> None:
        for node, tag in self._observations:
            node.RemoveObserver(tag)
        self._observations = []
        self._dirty.clear()
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    @property
    def port(self) -> int | None:
        return None if self._transport is None else self._transport.port

    @property
    def state(self) -> str:
        return "disconnected" if self._transport is None else self._transport.state

    def poll(self) -> None:
        """Send modified outgoing nodes, then turn received messages into nodes."""
        if self._transport is None:
            return
        for node_id in sorted(self._dirty):
            node = self.scene.GetNodeByID(node_id)
            if node is not None:
                self._send(node)
        self._dirty.clear()
        while True:
            received = self._transport.receive(0)
            if received is None:
                break
            self._import(*received)

    def _send(self, node):
        from ..igtl.messages import StatusMessage, TransformMessage, wire_device_name

        transport = self._transport
        assert transport is not None   # poll sends only when connected
        name = wire_device_name(node.GetName())   # as OpenIGTLinkIF would send it
        stamp = node.GetAttribute(IMAGE_TIME_ATTRIBUTE)
        stamp = float(stamp) if stamp else time.time()
        if node.IsA("vtkMRMLLinearTransformNode"):
            transport.send(TransformMessage(world_matrix(node), device_name=name, timestamp=stamp))
        elif node.IsA("vtkMRMLTextNode"):
            transport.send(StatusMessage(code=int(node.GetAttribute(STATUS_CODE_ATTRIBUTE) or 1),
                                         error_name=node.GetAttribute(STATUS_NAME_ATTRIBUTE) or "",
                                         status_string=node.GetText() or "", device_name=name,
                                         timestamp=stamp))

    def _import(self, received, peer):
        from ..igtl.messages import ImageMessage, StatusMessage, TransformMessage, slice_from_image_message

        message = received.message

        if isinstance(message, ImageMessage):
            try:
                image = slice_from_image_message(message)
            except ValueError as exc:
                log.warning("IMAGE %s refused: %s", message.device_name, exc)
                return
            volume = node_named(self.scene, message.device_name, "vtkMRMLScalarVolumeNode")
            # Set before the voxels: tracking reads it when the image-data change arrives. A sender
            # that leaves the timestamp 0 gets the received time, as in `serve`.
            stamp = float(message.timestamp) if message.timestamp > 0 else time.time()
            volume.SetAttribute(IMAGE_TIME_ATTRIBUTE, repr(stamp))
            update_volume_from_slice(volume, image)
        elif isinstance(message, StatusMessage):
            from .status_node import write_status  # status_node uses this module's attribute names

            node = write_status(self.scene, message.device_name, message.code, message.error_name,
                                message.status_string)
            node.Modified()   # each STATUS is news (a robot's CURRENT_STATUS OK after every Correction), alike or not
        elif isinstance(message, TransformMessage):
            try:
                matrix = require_rigid(message.matrix, f"TRANSFORM {message.device_name}")
            except PoseError as exc:   # never into the scene, where it would drive a correction
                log.warning("%s refused: %s", message.device_name, exc)
                return
            sender = self.accept_transform(message.device_name, peer)
            if sender is None:
                return
            node = node_named(self.scene, message.device_name, "vtkMRMLLinearTransformNode")
            node.SetAttribute(SENDER_ATTRIBUTE, sender)
            node.SetMatrixTransformToParent(vtk_matrix_from_array(matrix))
            node.RemoveAttribute(SENDER_ATTRIBUTE)


def make_connection(scene, name: str):
    """The connector-node connection when OpenIGTLinkIF is loaded, else the built-in one."""
    if openigtlinkif_available():
        return ConnectorNodeConnection(scene, name)
    return BridgedConnection(scene, name)
