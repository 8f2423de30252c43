"""The correction and who owns the target: `Correction = inv(pose) · TargetToScanner`, kept up to date
in the Correction node, and the target node's owner (the operator, or a connection's peer).

Frames: track and target nodes hold world RAS poses (FiducialToScanner, TargetToScanner, mm);
the correction is expressed in the fiducial frame, so it is the Correction node's own matrix.

- The Correction node is written only when the pipeline's robot gates and its deadband pass (step
  limits, image age, something to correct) for the pose the tracker wrote and the current target (a
  target that is not rigid is refused, BAD_TARGET); otherwise it keeps its last value and `status`
  says why (HELD: within tolerance). The gate sits before the node because OpenIGTLinkIF sends an
  outgoing node on every modification. A Correction written while the robot takes it
  (`SceneRobot.correction_written`) is a correction sent, for the loop.
- `target_owner` says who set the target node last: ``operator`` (changed in the scene) or
  ``IP:port (robot connection)`` (a TargetToScanner a built-in connection received). A remote
  TRANSFORM for that node is refused while the operator's own target is set, unless
  `allow_remote_target`; `remote_target_refusal` says what was refused last. (With OpenIGTLinkIF the
  connector node writes the node itself, so this check is the built-in connection's only.)
"""
from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import slicer

from ..core.correction import Correction
from ..core.errors import PoseError
from ..core.target_error import TargetPoint
from ..core.transforms import orthonormalize, require_rigid
from ..tracking.status import Verdict
from .connections import IMAGE_TIME_ATTRIBUTE, SENDER_ATTRIBUTE
from .live_tracker import LiveTracker
from .robot_connection import SceneRobot
from .volume import vtk_matrix_from_array, world_matrix

log = logging.getLogger(__name__)

OPERATOR = "operator"   # `target_owner` of a target changed in the scene, not by a connection
NO_NODES = "no correction nodes set"


@dataclass
class CorrectionStatus:
    """Whether the Correction node holds the correction for the current poses, and why not."""
    ok: bool
    reason: str = ""
    correction: Correction | None = None  # the core's Correction when computed (even if a gate held it back)


@dataclass(frozen=True)
class CorrectionNodes:
    track: slicer.vtkMRMLTransformNode        # FiducialToScanner (or the fused pose's node)
    target: slicer.vtkMRMLTransformNode       # TargetToScanner
    correction: slicer.vtkMRMLTransformNode   # Correction


class CorrectionOwner:
    """See the module docstring. `robot()` is the current robot connection (None: none);
    `tool_tip()` the tool's tip in F (mm) that the target puts at the target point (the plan's tool);
    `accuracy_point()` the point the robot's accuracy samples are measured at (None: as they are)."""

    def __init__(self, tracker: LiveTracker, robot: Callable[[], SceneRobot | None],
                 tool_tip: Callable[[], tuple] = lambda: (0.0, 0.0, 0.0),
                 accuracy_point: Callable[[], TargetPoint] | None = None):
        self._tracker = tracker
        self._robot = robot
        self._tool_tip = tool_tip
        self._accuracy_point = accuracy_point
        self.nodes: CorrectionNodes | None = None
        self.status = CorrectionStatus(False, NO_NODES)
        self.target: np.ndarray | None = None  # TargetToScanner as the pipelines hold it (None: none)
        self.allow_remote_target = False  # may a connection's TargetToScanner replace the operator's?
        self.target_owner = ""            # who set the target node last ("" without correction nodes)
        self.remote_target_refusal = ""   # the last remote target refused, and why
        self._remote_writers: dict = {}   # node name -> the connection peer that wrote it last
        self._tags: list = []

    def set_nodes(self, track_node, target_node, correction_node) -> None:
        """Keep `correction_node` = inv(track) · target (both world) whenever either changes."""
        self.clear()
        self.nodes = CorrectionNodes(track_node, target_node, correction_node)
        self.target_owner = self._remote_writers.get(target_node.GetName(), OPERATOR)
        event = slicer.vtkMRMLTransformableNode.TransformModifiedEvent
        self._tags.append((track_node, track_node.AddObserver(event, self.update)))
        self._tags.append((target_node, target_node.AddObserver(event, self._target_modified)))
        self.update()

    def clear(self) -> None:
        for node, tag in self._tags:
            node.RemoveObserver(tag)
        self._tags = []
        self.nodes = None
        self.target_owner = ""
        self.status = CorrectionStatus(False, NO_NODES)

    def _target_modified(self, caller, event) -> None:
        # a change that no connection is writing is the operator's
        sender = caller.GetAttribute(SENDER_ATTRIBUTE)
        self.target_owner = sender or OPERATOR
        if not sender:
            self._remote_writers.pop(caller.GetName(), None)
        self.update()

    def accept_remote_transform(self, role: str, name: str, peer: str) -> str | None:
        """A built-in connection asks before it writes a received TRANSFORM into node `name`: the
        sender's name for the node, or None (refused: the operator's target is set)."""
        source = f"{peer} ({role} connection)"
        if (self.nodes is not None and self.nodes.target.GetName() == name and self.target_owner == OPERATOR
                and not self.allow_remote_target):
            self.remote_target_refusal = (f"{name} from {source} refused at {time.strftime('%H:%M:%S')}: "
                                          "the operator's target is set")
            log.warning("%s", self.remote_target_refusal)
            return None
        self._remote_writers[name] = source
        return source

    def refresh(self) -> None:
        """Judge again after a slice (a refusal changes the status without moving the track node)."""
        if self.nodes is not None:
            self.update()

    def update(self, caller=None, event=None) -> None:
        nodes = self.nodes
        assert nodes is not None, "observed and refreshed only while the correction nodes are set"
        self.status = self._judge(nodes.track, nodes.target)
        correction = self.status.correction
        if not self.status.ok:
            return
        assert correction is not None, "a status is ok only with the correction that passed the robot gates"
        nodes.correction.SetAttribute(IMAGE_TIME_ATTRIBUTE, nodes.track.GetAttribute(IMAGE_TIME_ATTRIBUTE) or "")
        matrix = orthonormalize(np.asarray(correction.matrix, dtype=float))
        nodes.correction.SetMatrixTransformToParent(vtk_matrix_from_array(matrix))
        robot = self._robot()
        written = self._tracker.written(nodes.track)
        assert written is not None, "a status is ok only for a pose the tracker wrote"
        result = written.result
        if robot is not None and robot.correction_written(self.target, matrix, result.output):
            self._tracker.correction_sent(result)

    def set_target(self, matrix) -> None:
        """Give every pipeline (with the tool's tip: the precision gate judges where the target puts
        it) and the robot the target (None: none). Raises PoseError, leaving none, if not rigid."""
        try:
            self.target = None if matrix is None else require_rigid(matrix, "TargetToScanner")
        except PoseError:
            self.target = None
            raise
        finally:
            self._tracker.set_target(self.target, self._tool_tip())
            robot = self._robot()
            if robot is not None:
                # a tool chosen since the robot connected counts from this target on
                if self._accuracy_point is not None:
                    robot.accuracy.target_point = self._accuracy_point()
                robot.on_target(self.target)

    def _judge(self, track_node, target_node) -> CorrectionStatus:
        """The pipeline's verdict on the written pose and the current target: its correction and
        robot gates (step limits, image age), as `serve` judges a correction before a robot."""
        try:
            self.set_target(world_matrix(target_node))
        except PoseError as exc:
            return CorrectionStatus(False, f"{target_node.GetName()} refused ({Verdict.BAD_TARGET}): {exc}")
        written = self._tracker.written(track_node)
        if written is None:
            return CorrectionStatus(False, f"{track_node.GetName()} holds no pose that passed the quality gates")
        if written.refusal:
            return CorrectionStatus(False, f"last slice refused ({written.refusal})")
        if not self._tracker.holds_written_pose(track_node):
            return CorrectionStatus(False, f"{track_node.GetName()} was changed outside tracking")
        judged = self._tracker.recheck(written.result)
        if judged.robot_ok:
            return CorrectionStatus(True, "", judged.correction)
        failed = next((v for v in judged.verdicts if not v.ok), None)
        return CorrectionStatus(False, f"correction held back: {failed.reason if failed else judged.status_text}",
                                judged.correction)
