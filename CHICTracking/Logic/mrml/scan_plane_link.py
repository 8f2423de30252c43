"""The scan plane that follows the frame, sent through the scanner connection (as `serve --scan-plane`).

After each live result, `ScanPlaneLink.update` asks a `tracking.scan_plane.ScanPlaneFollower` (one
per fiducial model, built when first needed: ``best`` computes its candidates' bounds then, a few
seconds) where the next slice should be taken. A plane to send goes into the linear transform node
`PLANE_NODE_NAME` (scanner RAS: columns x, y, unit normal, centre; mm), the verdict into the status
node `PLANE_STATUS_NAME` (1 ``FOLLOWED``, or 13 ``HELD`` and why the last plane stays); both carry
the image's acquisition time. They are outgoing nodes of the scanner connection, so its connector
(OpenIGTLinkIF's or the built-in one) pushes them when modified: the names `serve` sends
(docs/design.md §5). Mode ``off``, the default, writes neither node.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.errors import ConfigurationError
from ..core.transforms import orthonormalize
from ..tracking.scan_plane import FOLLOWED, HELD, MODES, ScanPlaneFollower
from ..tracking.status import StatusCode
from .connections import IMAGE_TIME_ATTRIBUTE
from .volume import node_named, vtk_matrix_from_array

PLANE_NODE_NAME = "PLANE_0"
PLANE_STATUS_NAME = "CHICScanPlane"


@dataclass(frozen=True)
class ScanPlaneState:
    """What the scan plane did after the last live slice: `state` FOLLOWED or HELD ("" before the
    first slice or when off), why (`reason`), and `plane`, the last plane sent (4x4 RAS, or None)."""
    mode: str
    state: str = ""
    reason: str = ""
    plane: np.ndarray | None = None

    @property
    def text(self) -> str:
        if self.mode == "off":
            return "off"
        return f"{self.state}: {self.reason}" if self.state else f"{self.mode}: waiting for a live slice"


class ScanPlaneLink:
    """The scan-plane mode, its followers and nodes on `scene`. `write_status(node name, code, name,
    text)` writes a status node (the logic's); `model_for(fiducial)` gives a FiducialModel."""

    def __init__(self, scene, write_status, model_for):
        self.scene = scene
        self._write_status = write_status
        self._model_for = model_for
        self._followers: dict = {}   # fiducial -> ScanPlaneFollower of the current mode, or why none
        self.state = ScanPlaneState("off")

    @property
    def mode(self) -> str:
        return self.state.mode

    def set_mode(self, mode: str) -> None:
        """``off``, ``transverse`` or ``best``; a new mode starts afresh (no plane held from before)."""
        if mode not in MODES:
            raise ConfigurationError(f"unknown scan plane mode {mode!r}; expected one of {MODES}")
        if mode != self.mode:
            self._followers.clear()
            self.state = ScanPlaneState(mode)

    def nodes(self) -> list:
        """The outgoing nodes for the scanner connection: PLANE_0 and CHICScanPlane."""
        return [node_named(self.scene, PLANE_NODE_NAME, "vtkMRMLLinearTransformNode"), self._status_node()]

    def _status_node(self):
        node = self.scene.GetFirstNodeByName(PLANE_STATUS_NAME)
        if node is None:   # made by the logic's status writer, an OpenIGTLinkIF status node when it can
            self._write_status(PLANE_STATUS_NAME, StatusCode.NOT_READY, HELD, "no scan plane yet")
            node = self.scene.GetFirstNodeByName(PLANE_STATUS_NAME)
        return node

    def follower(self, fiducial: str) -> ScanPlaneFollower:
        """The follower for `fiducial` in the current mode (built now if new). ConfigurationError
        when the mode cannot be had with that model (e.g. no candidate plane for ``best``)."""
        if fiducial not in self._followers:
            try:
                self._followers[fiducial] = ScanPlaneFollower(self.mode, self._model_for(fiducial))
            except ValueError as exc:   # numpy's LinAlgError included
                # kept, so that live slices do not rebuild what failed (best: seconds each)
                self._followers[fiducial] = f"scan plane {self.mode} with the {fiducial} model: {exc}"
        follower = self._followers[fiducial]
        if isinstance(follower, str):
            raise ConfigurationError(follower)
        return follower

    def prepare(self, fiducial: str) -> None:
        """Build `fiducial`'s follower now, when live tracking starts, rather than in the first live
        slice's update on the scene thread (``best``: seconds). A mode the model cannot have is kept
        as its reason and shows as HELD once slices arrive."""
        if self.mode != "off":
            try:
                self.follower(fiducial)
            except ConfigurationError:
                pass

    def update(self, result, target) -> ScanPlaneState:
        """After one live `TrackingResult` (logic), with the current TargetToScanner (4x4 or None)."""
        if self.mode == "off":
            return self.state
        why = result.error   # no slice to track: nothing moves, for the same reason
        if result.output is not None:
            try:
                decision = self.follower(result.fiducial).update(result.output, target)
            except ConfigurationError as exc:   # live tracking goes on; the scanner keeps its plane
                why = str(exc)
            else:
                why = ""
                held, reason, plane = decision.held, decision.reason, decision.plane
        if why:
            prefix = "scan plane held" if self.state.plane is not None else "no scan plane yet"
            held, reason, plane = True, f"{prefix}: {why}", None
        if plane is not None:
            node = node_named(self.scene, PLANE_NODE_NAME, "vtkMRMLLinearTransformNode")
            node.SetAttribute(IMAGE_TIME_ATTRIBUTE, repr(result.time_s))
            plane = orthonormalize(np.asarray(plane, float))
            node.SetMatrixTransformToParent(vtk_matrix_from_array(plane))
        self._status_node().SetAttribute(IMAGE_TIME_ATTRIBUTE, repr(result.time_s))
        self._write_status(PLANE_STATUS_NAME, StatusCode.NOT_READY if held else StatusCode.OK,
                           HELD if held else FOLLOWED, reason)
        self.state = ScanPlaneState(self.mode, HELD if held else FOLLOWED, reason,
                                    plane if plane is not None else self.state.plane)
        return self.state
