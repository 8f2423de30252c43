"""A pose's covariance in the fiducial frame: the one tangent-space convention poses are compared in.

The fit (``pose_model.refine_pose``) gives its 6x6 covariance over a *left* perturbation of
FiducialToPlane about the slice's plane origin: ``rigid(exp(δθ), δt) · FiducialToPlane``. That
frame changes with every slice, crop and scanner frame. Here the covariance is carried over a
*right* perturbation in the fiducial frame F, about F's origin:

    FiducialToScanner · rigid(exp(ξθ), ξt)      ξ = (ξθ rad, ξt mm), components along F's axes,

rotation first, which means the same for every slice plane, scanner frame and crop. Its users:

* a point x_F fixed to F (a tool's tip, a target) moves by ``ξθ × x_F + ξt`` in F, so its
  covariance is a linear map of this one (``core.target_error``);
* poses of one frame seen in different slices are compared and fused in it (``tracking.fusion``):
  `tangent(a, b)` is the ξ that takes pose `a` to pose `b` (exact: the rotation vector of
  inv(a)·b and its translation), `retract(a, ξ)` its inverse;
* it is also the correction's own frame: ``Correction = inv(FiducialToScanner) · TargetToScanner``
  moves by ``rigid(exp(−ξθ), −ξt)`` on the left when the pose moves by ξ on the right, so the
  correction's covariance (near zero) is the pose's fiducial-frame covariance.
"""
from __future__ import annotations

import numpy as np

from .thesis_parameters import thesis_standard_errors
from .transforms import exp_so3, invert_rigid, log_so3, plane_to_scanner, rigid, skew


def adjoint(matrix) -> np.ndarray:
    """The 6x6 that carries a perturbation (δθ, δt) through ``matrix`` = (R, p):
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
    fit gave `plane_covariance` over a left perturbation of `fiducial_to_plane` (4x4, mm) about the
    plane origin."""
    to_f = adjoint(invert_rigid(fiducial_to_plane))
    return to_f @ np.asarray(plane_covariance, float) @ to_f.T


def plane_frame_covariance(fiducial_to_plane, fiducial_covariance) -> np.ndarray:
    """The inverse of `fiducial_frame_covariance`: back over a left perturbation of
    `fiducial_to_plane` about the plane origin (what ``thesis_parameters.thesis_standard_errors`` takes)."""
    to_p = adjoint(fiducial_to_plane)
    return to_p @ np.asarray(fiducial_covariance, float) @ to_p.T


def tangent(a, b) -> np.ndarray:
    """ξ (6,: rad, mm, in a's fiducial frame) with ``b = a · rigid(exp(ξθ), ξt)``."""
    d = invert_rigid(a) @ np.asarray(b, float)
    return np.r_[log_so3(d[:3, :3]), d[:3, 3]]


def retract(a, xi) -> np.ndarray:
    """``a · rigid(exp(ξθ), ξt)``: pose `a` moved by ξ (rad, mm) in its fiducial frame."""
    xi = np.asarray(xi, float)
    return np.asarray(a, float) @ rigid(exp_so3(xi[:3]), xi[3:])


def slice_standard_errors(fiducial_to_scanner, covariance, ijk_to_ras) -> dict:
    """The registration's standard errors (``thesis_parameters.thesis_standard_errors``: depth,
    centre, elevation, direction, twist, axis, spin; mm and degrees) of a pose with `covariance` in
    F (module docstring) as seen in the slice `ijk_to_ras`."""
    f2p = invert_rigid(plane_to_scanner(ijk_to_ras)) @ np.asarray(fiducial_to_scanner, float)
    return thesis_standard_errors(f2p, plane_frame_covariance(f2p, covariance))
