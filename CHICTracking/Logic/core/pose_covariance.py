"""A pose's covariance in the fiducial frame: the one tangent-space convention poses are compared in.

The fit (``pose_model.refine_pose``) gives its 6x6 covariance over a *left* perturbation of
FiducialToPlane about the slice's plane origin: ``rigid(exp(δθ), δt) · FiducialToPlane``. That
frame changes with every slice, crop and scanner frame. Here the covariance is carried over a
*right* perturbation in the fiducial frame F, about F's origin:

    FiducialToScanner · rigid(exp(ξθ), ξt)      ξ = (ξθ rad, ξt mm), components along F's axes,

which means the same for every slice plane and crop. A point x_F fixed to F (a tool's tip) then
moves by ``ξθ × x_F + ξt`` in F, so its covariance is a linear map of this one (``core.target_error``).
"""
from __future__ import annotations

import numpy as np

from .transforms import invert_rigid, skew


def adjoint(matrix) -> np.ndarray:
    """The 6x6 that carries a perturbation through ``matrix`` = (R, p):
    ``matrix · rigid(exp(ξθ), ξt) · inv(matrix) = rigid(exp(δθ), δt)`` to first order, with
    δθ = R ξθ and δt = R ξt + p × R ξθ (rad, mm)."""
    m = np.asarray(matrix, float)
    r, p = m[:3, :3], m[:3, 3]
    out = np.zeros((6, 6))
    out[:3, :3] = r
    out[3:, 3:] = r
    out[3:, :3] = skew(p) @ r
    return out


def fiducial_frame_covariance(fiducial_to_plane, plane_covariance) -> np.ndarray:
    """The 6x6 covariance over a right perturbation in F (rad, mm; module docstring) of a pose whose
    fit gave ``plane_covariance`` over a left perturbation of ``fiducial_to_plane`` (4x4, mm) about
    the plane origin."""
    to_f = adjoint(invert_rigid(fiducial_to_plane))
    return to_f @ np.asarray(plane_covariance, float) @ to_f.T
