"""The planned pose: a target, an entry point and a tool give the requested TargetToScanner.

Frames (docs/design.md §1): points in scanner RAS (mm); the tool (``core.tool_model``) in the
fiducial frame F; every pose a 4x4 fiducial→RAS. The planned ``TargetToScanner`` is the pose that
puts the tool's tip at the target with the tool's axis along the entry→target line (the needle
advances from the entry towards the target):

    T_request · tip = target        R_request · axis = (target − entry) / |target − entry|

That leaves one freedom, the roll about the needle's axis. **The roll rule**: the planned rotation
is the reference pose's (the tracked FiducialToScanner) turned by the *minimal rotation* that takes
the reference's tool axis onto the planned line — about the axis perpendicular to both, by the angle
between them (``swing_deg``). So the correction ``inv(T_track) · T_request`` turns the frame about an
axis perpendicular to the needle and never spins it about the needle. When the reference's tool
axis points exactly against the line the perpendicular is not defined; the turn is then 180° about
the reference's image of the F direction perpendicular to the tool's axis closest to F's x axis (F's
y when the axis lies within 30° of x). Without a reference the scanner's axes (identity) stand in.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import PlanError
from .tool_model import NeedleTool
from .transforms import exp_so3, orthonormalize, rigid

# Closer than this, entry and target give no direction worth aiming a needle along (mm).
MIN_TRAJECTORY_MM = 1.0
# Below this sine the reference's tool axis is (anti)parallel to the line: no turn, or the 180° rule.
_PARALLEL_SINE = 1e-9


@dataclass(frozen=True)
class Trajectory:
    """The planned line: ``target_ras`` and ``entry_ras`` (RAS, mm), ``length_mm`` between them and
    the unit ``direction_ras`` from the entry towards the target."""
    target_ras: np.ndarray
    entry_ras: np.ndarray
    length_mm: float
    direction_ras: np.ndarray

    def as_dict(self) -> dict:
        return {"target_ras_mm": self.target_ras.tolist(), "entry_ras_mm": self.entry_ras.tolist(),
                "length_mm": self.length_mm, "direction_ras": self.direction_ras.tolist()}


@dataclass(frozen=True)
class PlannedPose:
    """``target_to_scanner`` (4x4, RAS mm, rigid) realising ``trajectory`` with ``tool``;
    ``swing_deg`` the angle the reference pose's tool axis turns to lie on the line."""
    trajectory: Trajectory
    tool: NeedleTool
    target_to_scanner: np.ndarray
    swing_deg: float

    def as_dict(self) -> dict:
        return {"trajectory": self.trajectory.as_dict(), "tool": self.tool.name,
                "target_to_scanner": self.target_to_scanner.tolist(), "swing_deg": self.swing_deg}


def trajectory(target_ras, entry_ras) -> Trajectory:
    """The line from ``entry_ras`` to ``target_ras`` (3 floats each, RAS mm). PlanError when a
    point is not finite or the two lie closer than ``MIN_TRAJECTORY_MM``."""
    target = np.asarray(target_ras, float).reshape(3)
    entry = np.asarray(entry_ras, float).reshape(3)
    if not (np.all(np.isfinite(target)) and np.all(np.isfinite(entry))):
        raise PlanError("the target or the entry point is not a finite position")
    span = target - entry
    length = float(np.linalg.norm(span))
    if length < MIN_TRAJECTORY_MM:
        raise PlanError(f"entry and target are {length:.2f} mm apart: at least {MIN_TRAJECTORY_MM:g} mm "
                        "are needed for a direction")
    return Trajectory(target, entry, length, span / length)


def plan_pose(planned_line: Trajectory, tool: NeedleTool, reference_pose=None) -> PlannedPose:
    """The TargetToScanner for ``planned_line`` and ``tool`` under the roll rule (module docstring)
    with ``reference_pose`` (4x4 fiducial→RAS, the tracked pose; None: identity)."""
    reference = np.eye(3) if reference_pose is None else orthonormalize(np.asarray(reference_pose, float)[:3, :3])
    axis_f = np.asarray(tool.axis, float)
    turn, swing = minimal_rotation(reference @ axis_f, planned_line.direction_ras,
                                   reference @ _perpendicular(axis_f))
    rotation = orthonormalize(turn @ reference)
    translation = planned_line.target_ras - rotation @ np.asarray(tool.tip_mm, float)
    return PlannedPose(planned_line, tool, rigid(rotation, translation), float(np.degrees(swing)))


def minimal_rotation(start, end, half_turn_axis) -> tuple[np.ndarray, float]:
    """(R, angle in rad): the smallest rotation taking the unit vector ``start`` onto the unit
    vector ``end``, about ``start × end``; ``half_turn_axis`` (a unit vector perpendicular to
    ``start``) is its axis when the two are opposite."""
    u, d = np.asarray(start, float), np.asarray(end, float)
    cross = np.cross(u, d)
    sine, cosine = float(np.linalg.norm(cross)), float(np.dot(u, d))
    if sine < _PARALLEL_SINE:
        if cosine > 0:
            return np.eye(3), 0.0
        axis, angle = np.asarray(half_turn_axis, float), np.pi
    else:
        axis, angle = cross / sine, float(np.arctan2(sine, cosine))
    # exactly perpendicular to start, so that start lands on end to rounding
    axis = axis - np.dot(axis, u) * u
    return exp_so3(axis / np.linalg.norm(axis) * angle), angle


def _perpendicular(axis_f) -> np.ndarray:
    """The unit F direction perpendicular to ``axis_f`` closest to F's x (y within 30° of x)."""
    x, y = np.eye(3)[:2]
    p = x - np.dot(x, axis_f) * axis_f
    if np.linalg.norm(p) < 0.5:     # within 30° of x, so at least 60° from y
        p = y - np.dot(y, axis_f) * axis_f
    return p / np.linalg.norm(p)
