"""The Plan panel's scene part: a target and an entry point become the requested TargetToScanner.

Nodes: two markups point lists (vtkMRMLMarkupsFiducialNode), the *target* and the *entry*, each
giving its first placed control point in world RAS (a list under a parent transform counts where
it is shown); the *track* node (FiducialToScanner) and the *target* transform node. From the two
points and the tool (``core.tool_model``, the built-in ``chic_bore`` unless `setTool` says
otherwise) ``core.trajectory.plan_pose`` makes the pose that puts the tool's tip at the target with
its axis along the entry→target line, the roll fixed by the tracked pose (that module's roll rule).
It is written to the target transform node (world), so the Correction path of the logic
(`setCorrectionNodes`) gates and sends it like any target the operator sets.

The target is written when a point is placed or moved (a drag: once it is released; the line and
the ellipsoid follow it meanwhile), when the tool or the nodes are set, and at the first tracked
pose after a plan made without one. Not at every pose: a target that changed with every image
would be a new target each time (a BRP robot goes back to TARGETING and awaits a new approval),
so the roll reference is the pose at the time the plan was made. A plan that cannot be made
(a point missing, entry and target too close) leaves the target node as it was.

Shown in the views, in world RAS (no parent transform):
- `CHIC plan trajectory`: the planned line, a tube of 1 mm diameter from the entry to the target;
- `CHIC plan error (3 sigma)`: the 3σ ellipsoid of the predicted error at the target for the
  current pose — centred at the target, semi-axes 3 × ``core.target_error``'s 1σ axes along its
  directions — recomputed at every pose and every move of a point, hidden while the tracked pose
  has no covariance (none yet, or the track node changed outside tracking).
The predicted error is that of the point of F the current pose puts at the target
(``TargetPoint`` in scanner RAS): the correction computed from this pose moves the frame by
inv(T_track)·T_request in F, so the tip lands off the target by the current pose's error carried to
that point (first order). It is the point the precision gate judges: where the target puts the
tool's tip (the logic gives the pipelines this tool's tip with the target, docs/design.md §7). The
covariance is that of the pose the track node holds: the fused one for FiducialToScannerFused.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import slicer
import vtk

from ..core.errors import PlanError
from ..core.target_error import PointError, PointFrame, TargetPoint, point_error
from ..core.tool_model import DEFAULT_TOOL, NeedleTool
from ..core.trajectory import PlannedPose, Trajectory, plan_pose, trajectory
from .volume import node_named, set_world_matrix, vtk_matrix_from_array, world_matrix

TRAJECTORY_MODEL_NAME = "CHIC plan trajectory"
ELLIPSOID_MODEL_NAME = "CHIC plan error (3 sigma)"
ELLIPSOID_SIGMAS = 3.0
TRAJECTORY_RADIUS_MM = 0.5
_COLOURS = {TRAJECTORY_MODEL_NAME: (1.0, 0.85, 0.1), ELLIPSOID_MODEL_NAME: (1.0, 0.45, 0.1)}
_OPACITY = {TRAJECTORY_MODEL_NAME: 1.0, ELLIPSOID_MODEL_NAME: 0.5}
# The plan's observer of the track node runs before the logic's correction observer (priority 0),
# so a target written at the first tracked pose is in place when the correction is computed.
_BEFORE_CORRECTION = 1.0
# A flat ellipsoid (a direction the pose fixes exactly) still renders, with finite normals.
_MIN_AXIS_MM = 1e-6
NO_NODES = "no plan: choose a target and an entry point list"


@dataclass(frozen=True)
class PlanState:
    """What the Plan panel shows: the ``planned`` pose (None: no plan, ``status`` says why),
    whether it is ``written`` to the target node, the predicted ``error`` at the target for the
    current pose (None: ``error_reason`` says why)."""
    planned: PlannedPose | None = None
    written: bool = False
    status: str = NO_NODES
    error: PointError | None = None
    error_reason: str = "-"

    @property
    def length_text(self) -> str:
        return "-" if self.planned is None else f"{self.planned.trajectory.length_mm:.1f} mm"

    @property
    def error_text(self) -> str:
        if self.error is None:
            return self.error_reason
        axes = ", ".join(f"{ELLIPSOID_SIGMAS * a:.2f}" for a in self.error.axes_mm)
        return (f"1σ {self.error.rms_mm:.2f} mm, 3σ {ELLIPSOID_SIGMAS * self.error.rms_mm:.2f} mm (RMS; "
                f"3σ ellipsoid semi-axes {axes} mm)")


class TrajectoryPlanner:
    """The plan on a scene (module docstring). ``covariance_of(track_node)`` gives the 6x6
    covariance (right perturbation in F, ``core.pose_covariance``) of the pose the track node holds,
    or None when it holds no tracked pose."""

    def __init__(self, scene, covariance_of):
        self.scene = scene
        self._covariance_of = covariance_of
        self.tool = NeedleTool.load(DEFAULT_TOOL)
        self.state = PlanState()
        self._nodes = None          # (target points, entry points, track node, target transform node)
        self._tags: list = []       # (node, observer tag)
        self._dragging: set = set()  # IDs of the point lists a point is being dragged in
        self._reference_tracked = False  # the written plan's roll came from a tracked pose

    # ------------------------------------------------------------------ set-up
    def setTool(self, nameOrPath) -> NeedleTool:
        """Plan with the tool `nameOrPath` (a built-in name or a JSON file); ToolError, and the
        tool unchanged, when it cannot be used."""
        self.tool = NeedleTool.load(nameOrPath)
        if self._nodes is not None:
            self._update(write=True)
        return self.tool

    def setNodes(self, targetPoints, entryPoints, trackNode, targetNode) -> None:
        """Plan from the point lists `targetPoints` and `entryPoints` with the roll of `trackNode`'s
        pose into `targetNode`, now and at every change (module docstring); a None ends the plan."""
        nodes = (targetPoints, entryPoints, trackNode, targetNode)
        if self._nodes is not None and all(a is b for a, b in zip(nodes, self._nodes, strict=True)):
            return
        self.clear()
        if any(node is None for node in nodes):
            return
        self._nodes = nodes
        markups = slicer.vtkMRMLMarkupsNode
        for points in (targetPoints, entryPoints):
            for event in (markups.PointAddedEvent, markups.PointRemovedEvent, markups.PointModifiedEvent,
                          markups.PointPositionDefinedEvent, markups.PointPositionUndefinedEvent,
                          slicer.vtkMRMLTransformableNode.TransformModifiedEvent):
                self._tags.append((points, points.AddObserver(event, self._on_point)))
            self._tags.append((points, points.AddObserver(markups.PointStartInteractionEvent, self._on_drag_start)))
            self._tags.append((points, points.AddObserver(markups.PointEndInteractionEvent, self._on_drag_end)))
        self._tags.append((trackNode, trackNode.AddObserver(slicer.vtkMRMLTransformableNode.TransformModifiedEvent,
                                                            self._on_pose, _BEFORE_CORRECTION)))
        self._update(write=True)

    def clear(self) -> None:
        """No plan: observers dropped, models hidden, the target node left as it is."""
        for node, tag in self._tags:
            node.RemoveObserver(tag)
        self._tags = []
        self._nodes = None
        self._dragging.clear()
        self._reference_tracked = False
        self.state = PlanState()
        self._show(None, None)

    # ------------------------------------------------------------------ events
    def _on_point(self, caller, event) -> None:
        self._update(write=caller.GetID() not in self._dragging)

    def _on_drag_start(self, caller, event) -> None:
        self._dragging.add(caller.GetID())

    def _on_drag_end(self, caller, event) -> None:
        self._dragging.discard(caller.GetID())
        self._update(write=True)

    def _on_pose(self, caller, event) -> None:
        if self.state.planned is None:
            return
        if not (self._reference_tracked or self._dragging) and self._covariance_of(caller) is not None:
            self._update(write=True)   # the first tracked pose gives the roll (a drag's release writes it)
            return
        self._refresh_error(self.state)

    # ------------------------------------------------------------------ the plan
    def _update(self, write: bool) -> None:
        assert self._nodes is not None   # called while a plan's nodes are set
        target_points, entry_points, track_node, target_node = self._nodes
        target, entry = _first_point(target_points), _first_point(entry_points)
        missing = [node.GetName() for node, point in ((target_points, target), (entry_points, entry)) if point is None]
        if missing:
            self._no_plan(f"no plan: place a point in {' and '.join(missing)}")
            return
        try:
            line = trajectory(target, entry)
        except PlanError as exc:
            self._no_plan(f"no plan: {exc}")
            return
        planned = plan_pose(line, self.tool, world_matrix(track_node))
        if write:
            self._reference_tracked = self._covariance_of(track_node) is not None
            roll = "the tracked pose" if self._reference_tracked else "the scanner's axes (no tracked pose yet)"
            status = (f"{target_node.GetName()} set for tool {self.tool.name}: the axis turns "
                      f"{planned.swing_deg:.1f}° from {roll}")
            state = PlanState(planned, True, status)
        else:
            state = PlanState(planned, False, "following the point: the target is set when it is released")
        # the state first: the target's observers (the correction, the panel) may read it
        self.state = state
        if write:
            set_world_matrix(target_node, planned.target_to_scanner)
        self._refresh_error(state)

    def _no_plan(self, status: str) -> None:
        self.state = PlanState(status=status)
        self._show(None, None)

    def _refresh_error(self, state: PlanState) -> None:
        """The predicted error at the planned target for the track node's pose now, and the models."""
        assert self._nodes is not None and state.planned is not None   # called while a plan is shown
        track_node = self._nodes[2]
        line = state.planned.trajectory
        covariance = self._covariance_of(track_node)
        error, reason = None, "no tracked pose yet: the prediction needs one"
        if covariance is not None:
            error = point_error(world_matrix(track_node), covariance,
                                TargetPoint(tuple(float(v) for v in line.target_ras), PointFrame.SCANNER))
            if not np.isfinite(error.rms_mm):
                error, reason = None, "the tracked pose's covariance is not finite"
        self.state = replace(state, error=error, error_reason="" if error is not None else reason)
        self._show(line, error)

    # ------------------------------------------------------------------ models
    def _show(self, line: Trajectory | None, error: PointError | None) -> None:
        for name, polydata in ((TRAJECTORY_MODEL_NAME, None if line is None else trajectory_polydata(line)),
                               (ELLIPSOID_MODEL_NAME, None if error is None else ellipsoid_polydata(error))):
            if polydata is None:
                node = self.scene.GetFirstNodeByName(name)
                if node is not None and node.IsA("vtkMRMLModelNode") and node.GetDisplayNode() is not None:
                    node.GetDisplayNode().SetVisibility(False)
                continue
            node = node_named(self.scene, name, "vtkMRMLModelNode")
            if node.GetDisplayNode() is None:
                node.CreateDefaultDisplayNodes()
                display = node.GetDisplayNode()
                display.SetColor(*_COLOURS[name])
                display.SetOpacity(_OPACITY[name])
                display.SetVisibility2D(True)
            node.SetAndObservePolyData(polydata)
            node.GetDisplayNode().SetVisibility(True)


def _first_point(points_node) -> np.ndarray | None:
    """The first control point whose position is defined (world RAS, mm), or None."""
    for index in range(points_node.GetNumberOfControlPoints()):
        if points_node.GetNthControlPointPositionStatus(index) == points_node.PositionDefined:
            position = [0.0, 0.0, 0.0]
            points_node.GetNthControlPointPositionWorld(index, position)
            return np.array(position)
    return None


def trajectory_polydata(line: Trajectory) -> vtk.vtkPolyData:
    """The planned line as a capped tube (RAS, mm) from the entry to the target."""
    source = vtk.vtkLineSource()
    source.SetPoint1(*line.entry_ras)
    source.SetPoint2(*line.target_ras)
    tube = vtk.vtkTubeFilter()
    tube.SetInputConnection(source.GetOutputPort())
    tube.SetRadius(TRAJECTORY_RADIUS_MM)
    tube.SetNumberOfSides(12)
    tube.CappingOn()
    tube.Update()
    out = vtk.vtkPolyData()
    out.DeepCopy(tube.GetOutput())
    return out


def ellipsoid_polydata(error: PointError, sigmas: float = ELLIPSOID_SIGMAS) -> vtk.vtkPolyData:
    """The `sigmas` ellipsoid of `error` (RAS, mm): a unit sphere stretched to sigmas × the 1σ
    semi-axes along their directions and moved to the point. The sphere's resolution puts vertices
    on the ends of every semi-axis, so the surface reaches each axis's full length."""
    sphere = vtk.vtkSphereSource()
    sphere.SetRadius(1.0)
    sphere.SetThetaResolution(24)
    sphere.SetPhiResolution(13)
    axes = sigmas * np.maximum(np.asarray(error.axes_mm, float), _MIN_AXIS_MM)
    directions = np.array(error.axis_directions_ras, float)
    if np.linalg.det(directions) < 0:   # a right-handed stretch keeps the surface's normals outward
        directions[2] *= -1
    matrix = np.eye(4)
    matrix[:3, :3] = directions.T * axes   # column k: direction k times its length
    matrix[:3, 3] = error.point_ras_mm
    transform = vtk.vtkTransform()
    transform.SetMatrix(vtk_matrix_from_array(matrix))
    stretched = vtk.vtkTransformPolyDataFilter()
    stretched.SetInputConnection(sphere.GetOutputPort())
    stretched.SetTransform(transform)
    stretched.Update()
    out = vtk.vtkPolyData()
    out.DeepCopy(stretched.GetOutput())
    return out
