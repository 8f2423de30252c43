"""Scanner and robot OpenIGTLink connections for the Slicer module.

Two ways to connect, behind one `Connection` interface (`connect`, `disconnect`, `state`, `poll`):

- `ConnectorNodeConnection` -- when the OpenIGTLinkIF extension is loaded, a
  `vtkMRMLIGTLConnectorNode` (created, or reused by name) does everything: incoming IMAGE and
  TRANSFORM messages become nodes named after their device, and every registered outgoing node is
  pushed on each modification. This is the usual Slicer set-up.
- `ClientConnection` -- without OpenIGTLinkIF, the project's own client (`igtl_transport.IGTLClient`)
  does the same for what this module needs: outgoing linear transforms are sent when modified,
  the CHICStatus text node as STATUS, incoming IMAGE updates (or creates) a scalar volume named
  after the device, incoming TRANSFORM a linear transform node. Network I/O runs on the client's
  thread; MRML is touched only in `poll()`, which the module calls from its timer.

Device names are node names (DESIGN §5). Both kinds are clients: the scanner bridge and the robot
(BRP) are servers.
"""
from __future__ import annotations

import logging
import time

import numpy as np
import vtk

import slicer

from CHICTracking.Logic.mrml_volume import update_volume_from_slice, vtk_matrix_from_array, world_matrix

log = logging.getLogger(__name__)

STATUS_CODE_ATTRIBUTE = "CHICTracking.StatusCode"
STATUS_NAME_ATTRIBUTE = "CHICTracking.StatusName"


def openigtlinkif_available() -> bool:
    """True when the OpenIGTLinkIF extension's MRML classes are loaded."""
    return hasattr(slicer, "vtkMRMLIGTLConnectorNode")


class ConnectorNodeConnection:
    """An OpenIGTLinkIF connector node used as a client."""

    kind = "OpenIGTLinkIF"

    def __init__(self, scene, name: str):
        self.scene = scene
        self.name = name
        node = scene.GetFirstNodeByName(name)
        if node is None or not node.IsA("vtkMRMLIGTLConnectorNode"):
            node = scene.AddNewNodeByClass("vtkMRMLIGTLConnectorNode", name)
        self.node = node

    def connect(self, host: str, port: int, outgoing_nodes=()) -> None:
        self.node.Stop()
        self.node.SetTypeClient(host, int(port))
        for outgoing in outgoing_nodes:
            self.node.RegisterOutgoingMRMLNode(outgoing)
        self.node.Start()

    def disconnect(self) -> None:
        self.node.Stop()

    @property
    def state(self) -> str:
        states = {self.node.StateOff: "disconnected", self.node.StateWaitConnection: "connecting",
                  self.node.StateConnected: "connected"}
        return states.get(self.node.GetState(), "unknown")

    def poll(self) -> None:
        """Nothing to do: OpenIGTLinkIF imports messages on its own timer."""


class ClientConnection:
    """The project's own OpenIGTLink client, bridged to MRML nodes in `poll()`."""

    kind = "CHICTracking client"

    def __init__(self, scene, name: str, client_factory=None):
        self.scene = scene
        self.name = name
        if client_factory is None:
            from CHICTracking.Logic.igtl_transport import IGTLClient as client_factory
        self._client_factory = client_factory
        self._client = None
        self._observations = []
        self._dirty = set()

    def connect(self, host: str, port: int, outgoing_nodes=()) -> None:
        self.disconnect()
        self._client = self._client_factory()
        for node in outgoing_nodes:
            event = (slicer.vtkMRMLTransformableNode.TransformModifiedEvent
                     if node.IsA("vtkMRMLTransformNode") else vtk.vtkCommand.ModifiedEvent)
            tag = node.AddObserver(event, lambda caller, _event, n=node: self._dirty.add(n.GetID()))
            self._observations.append((node, tag))
        # Nothing is sent until a node changes: a Correction left over from before must not
        # reach a robot that has just connected.
        self._client.connect(host, int(port))

    def disconnect(self) -> None:
        for node, tag in self._observations:
            node.RemoveObserver(tag)
        self._observations = []
        self._dirty.clear()
        if self._client is not None:
            self._client.close()
            self._client = None

    @property
    def state(self) -> str:
        return "disconnected" if self._client is None else self._client.state

    def poll(self) -> None:
        """Send modified outgoing nodes, then turn received messages into nodes."""
        if self._client is None:
            return
        from CHICTracking.Logic.igtl_messages import ImageMessage, StatusMessage, TransformMessage, slice_from_image_message

        for node_id in sorted(self._dirty):
            node = self.scene.GetNodeByID(node_id)
            if node is None:
                continue
            name = node.GetName()
            if node.IsA("vtkMRMLLinearTransformNode"):
                self._client.send(TransformMessage(world_matrix(node), device_name=name, timestamp=time.time()))
            elif node.IsA("vtkMRMLTextNode"):
                self._client.send(StatusMessage(code=int(node.GetAttribute(STATUS_CODE_ATTRIBUTE) or 1),
                                                error_name=node.GetAttribute(STATUS_NAME_ATTRIBUTE) or "",
                                                status_string=node.GetText() or "", device_name=name,
                                                timestamp=time.time()))
        self._dirty.clear()
        while True:
            received = self._client.receive(0)
            if received is None:
                break
            message = received.message
            if isinstance(message, ImageMessage):
                try:
                    image = slice_from_image_message(message)
                except ValueError as exc:
                    log.warning("IMAGE %s refused: %s", message.device_name, exc)
                    continue
                update_volume_from_slice(self._node_named(message.device_name, "vtkMRMLScalarVolumeNode"), image)
            elif isinstance(message, TransformMessage):
                node = self._node_named(message.device_name, "vtkMRMLLinearTransformNode")
                node.SetMatrixTransformToParent(vtk_matrix_from_array(np.asarray(message.matrix, dtype=float)))

    def _node_named(self, name, class_name):
        node = self.scene.GetFirstNodeByName(name)
        if node is None or not node.IsA(class_name):
            node = self.scene.AddNewNodeByClass(class_name, name)
            if class_name == "vtkMRMLScalarVolumeNode":
                node.CreateDefaultDisplayNodes()
        return node


def make_connection(scene, name: str):
    """The connector-node connection when OpenIGTLinkIF is loaded, else the project's client."""
    if openigtlinkif_available():
        return ConnectorNodeConnection(scene, name)
    return ClientConnection(scene, name)
