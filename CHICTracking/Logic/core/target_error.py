"""The predicted error at a point: what a pose's covariance means at a tool's tip or a target.

A :class:`TargetPoint` is fixed to the fiducial (``PointFrame.FIDUCIAL``: x_F in mm, e.g. a needle
guide's tip) or given in scanner RAS (``PointFrame.SCANNER``: the point of F that the pose puts
there, e.g. a target the robot is to reach). Under the pose's covariance C over the right
perturbation ξ = (ξθ rad, ξt mm) in F (``core.pose_covariance``), that point moves by
J ξ = ξθ × x_F + ξt in F, i.e. ``R·J ξ`` in RAS (R the pose's rotation), so its covariance is
``R J C Jᵀ Rᵀ`` (mm², RAS). Two figures summarise it:

* ``rms_mm`` = √trace: the 1σ RMS 3-D error, the RMS distance of the estimated point from the true
  one over noise draws;
* ``axes_mm``: the semi-axes of the 1σ ellipsoid (√ of the eigenvalues), largest first, along
  ``axis_directions_ras``.

First order: the point's error is linear in the pose's, which holds while the rotation error is
small (a degree is 1.5e-4 of relative error in the lever arm).
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np

from .transforms import invert_rigid, skew


class PointFrame(Enum):
    """Where a target point's coordinates are given."""
    FIDUCIAL = "fiducial"   # fixed to the fiducial frame F (mm): it moves with the frame
    SCANNER = "scanner"     # scanner RAS (mm): the point of F the pose puts there


@dataclass(frozen=True)
class TargetPoint:
    """A point whose predicted error decides the precision gate: ``position_mm`` (3 floats) in
    ``frame``."""
    position_mm: tuple
    frame: PointFrame

    def in_fiducial(self, fiducial_to_scanner) -> np.ndarray:
        """The point's F coordinates (mm) under the pose ``fiducial_to_scanner`` (4x4, RAS mm)."""
        p = np.asarray(self.position_mm, float)
        if self.frame is PointFrame.FIDUCIAL:
            return p
        return (invert_rigid(fiducial_to_scanner) @ np.r_[p, 1.0])[:3]

    def as_dict(self) -> dict:
        return {"frame": self.frame.value, "position_mm": [float(v) for v in self.position_mm]}


@dataclass(frozen=True)
class PointError:
    """The predicted error of ``point`` under one pose: where it is (``point_fiducial_mm``,
    ``point_ras_mm``), its ``covariance_ras_mm2`` (3x3, RAS), ``rms_mm`` (1σ RMS 3-D error),
    ``axes_mm`` (the 1σ ellipsoid's semi-axes, largest first) and ``axis_directions_ras`` (3x3,
    row k the unit RAS direction of axes_mm[k]). Every figure is infinite when the pose's
    covariance is not finite."""
    point: TargetPoint
    point_fiducial_mm: np.ndarray
    point_ras_mm: np.ndarray
    covariance_ras_mm2: np.ndarray
    rms_mm: float
    axes_mm: tuple
    axis_directions_ras: np.ndarray

    def as_dict(self) -> dict:
        """The ``register --json`` fields (docs/design.md §6)."""
        return {"target_error_mm": round(self.rms_mm, 4),
                "target_error_axes_mm": [round(a, 4) for a in self.axes_mm]}


def point_error(fiducial_to_scanner, covariance, point: TargetPoint) -> PointError:
    """The predicted error of ``point`` for the pose ``fiducial_to_scanner`` (4x4, RAS mm) whose
    ``covariance`` (6x6) is over the right perturbation in F of ``core.pose_covariance``."""
    f2s = np.asarray(fiducial_to_scanner, float)
    x_f = point.in_fiducial(f2s)
    x_ras = f2s[:3, :3] @ x_f + f2s[:3, 3]
    c = np.asarray(covariance, float)
    if not np.all(np.isfinite(c)):
        return PointError(point, x_f, x_ras, np.full((3, 3), np.inf), float("inf"), (float("inf"),) * 3,
                          np.eye(3))
    j = f2s[:3, :3] @ np.hstack([-skew(x_f), np.eye(3)])
    cov = j @ c @ j.T
    cov = (cov + cov.T) / 2
    values, vectors = np.linalg.eigh(cov)
    order = np.argsort(values)[::-1]
    axes = tuple(float(np.sqrt(max(values[k], 0.0))) for k in order)
    return PointError(point, x_f, x_ras, cov, float(np.sqrt(max(np.trace(cov), 0.0))), axes, vectors[:, order].T)
