"""The thesis's pose parameters (docs/design.md §1) and their conversion to and from FiducialToScanner.

``depth_mm``: F's z where the fiducial axis meets the image plane (thesis z0). ``centre_mm``: that
crossing in the image plane, along the image's i and j directions from the centre of pixel (0,0).
``elevation_deg``: angle between F's +z and the image normal. ``direction_deg``, ``twist_deg``:
``R_image = Rz(direction) · Rx(elevation) · Rz(twist − direction)``, R_image being F's rotation in
the plane frame (i, j, normal) — the thesis's eqs 6–9. At zero elevation only the twist is
defined and the direction is reported as 0; near it (`core.direction_rule`: the elevation within 2σ
of 0) the estimated direction is noise, anywhere in ±180°, and front ends show it as undefined.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .transforms import exp_so3, invert_rigid, plane_to_scanner, rigid, rot_x, rot_z


@dataclass(frozen=True)
class ThesisParameters:
    depth_mm: float
    centre_mm: tuple
    elevation_deg: float
    direction_deg: float
    twist_deg: float

    def as_dict(self) -> dict:
        d = asdict(self)
        d["centre_mm"] = [float(c) for c in self.centre_mm]
        return d


@dataclass(frozen=True)
class RotationAngles:
    """A rotation R = Rz(direction)·Rx(elevation)·Rz(twist − direction), in degrees."""
    elevation_deg: float
    direction_deg: float
    twist_deg: float


def wrap_deg(a):
    """Angle(s) in degrees wrapped to (-180, 180]."""
    return -((-np.asarray(a, float) + 180.0) % 360.0 - 180.0)


def thesis_parameters(fiducial_to_scanner, ijk_to_ras) -> ThesisParameters:
    """Thesis parameters of a pose seen in the slice with geometry ``ijk_to_ras``."""
    return thesis_parameters_in_plane(invert_rigid(plane_to_scanner(ijk_to_ras))
                                      @ np.asarray(fiducial_to_scanner, float))


def thesis_parameters_in_plane(fiducial_to_plane) -> ThesisParameters:
    """Thesis parameters of a FiducialToPlane pose (plane frame of the slice)."""
    depth, cx, cy, elevation, direction, twist = (float(v) for v in _parameter_rows(fiducial_to_plane))
    return ThesisParameters(depth, (cx, cy), elevation, direction, twist)


def _parameter_rows(fiducial_to_plane) -> np.ndarray:
    """(…,6) depth, centre x, centre y (mm), elevation, direction, twist (degrees) of (…,4,4)
    FiducialToPlane poses."""
    f2p = np.asarray(fiducial_to_plane, float)
    axis, t = f2p[..., :3, 2], f2p[..., :3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.where(np.abs(axis[..., 2]) > 1e-12, -t[..., 2] / axis[..., 2], np.nan)
    centre = t + axis * depth[..., None]
    return np.concatenate([depth[..., None], centre[..., :2], _angle_rows(f2p[..., :3, :3])], axis=-1)


def _angle_rows(r) -> np.ndarray:
    """(…,3) elevation, direction, twist (degrees) of (…,3,3) rotations: see :func:`rotation_angles`."""
    # atan2, not arccos(r22): near zero elevation arccos loses half the digits (1e-8 rad of rounding)
    sine = np.hypot(r[..., 0, 2], r[..., 1, 2])
    elevation = np.degrees(np.arctan2(sine, r[..., 2, 2]))
    tilted = sine >= 1e-9
    direction = np.where(tilted, np.degrees(np.arctan2(r[..., 0, 2], -r[..., 1, 2])), 0.0)
    twist = np.where(tilted, np.degrees(np.arctan2(r[..., 2, 0], r[..., 2, 1])) + direction,
                     np.degrees(np.arctan2(r[..., 1, 0], r[..., 0, 0])))
    return np.stack([elevation, direction, wrap_deg(twist)], axis=-1)


def rotation_angles(rotation) -> RotationAngles:
    """The thesis's angles of a 3x3 rotation; at zero elevation only the twist is defined and the
    direction is 0."""
    return RotationAngles(*(float(v) for v in _angle_rows(np.asarray(rotation, float))))


def rotation_from_angles(elevation_deg, direction_deg, twist_deg) -> np.ndarray:
    """R_image (F in the plane frame) from the thesis angles (degrees)."""
    a, eta, tw = np.radians([elevation_deg, direction_deg, twist_deg])
    return rot_z(eta) @ rot_x(a) @ rot_z(tw - eta)


def pose_from_thesis_parameters(depth_mm, elevation_deg, direction_deg, twist_deg, centre_mm,
                                ijk_to_ras) -> np.ndarray:
    """FiducialToScanner for the given thesis parameters in the slice geometry ``ijk_to_ras``."""
    r = rotation_from_angles(elevation_deg, direction_deg, twist_deg)
    c = np.array([centre_mm[0], centre_mm[1], 0.0])
    f2p = rigid(r, c - r @ np.array([0.0, 0.0, depth_mm]))
    return plane_to_scanner(ijk_to_ras) @ f2p


SE_KEYS = ("depth_mm", "centre_x_mm", "centre_y_mm", "elevation_deg", "direction_deg", "twist_deg")
# every standard error a result carries: the thesis parameters', then the axis direction's and the spin's
STANDARD_ERROR_KEYS = SE_KEYS + ("axis_deg", "spin_deg")


# Forward differences: the identity, then left perturbations by 1e-6 rad about x, y, z and 1e-6 mm
# along them. The rotations are exact: at zero elevation arccos(r22) is not differentiable, and a
# first-order perturbation would leave r22 at 1.
_STEP = 1e-6
_STEPS = np.stack([np.eye(4)] + [rigid(exp_so3(_STEP * e), np.zeros(3)) for e in np.eye(3)]
                  + [rigid(np.eye(3), _STEP * e) for e in np.eye(3)])


def thesis_standard_errors(fiducial_to_plane, covariance) -> dict:
    """1-σ of the thesis parameters, of the axis direction (``axis_deg``) and of the rotation about
    the axis (``spin_deg``) for a pose covariance
    (6,6) over a left perturbation (δθ rad, δt mm) of ``fiducial_to_plane`` in the plane frame."""
    f2p = np.asarray(fiducial_to_plane, float)
    rows = _parameter_rows(_STEPS @ f2p)
    diff = rows[1:] - rows[0]
    diff[:, 4:] = wrap_deg(diff[:, 4:])
    jac = diff.T / _STEP
    se = np.sqrt(np.clip(np.diag(jac @ covariance @ jac.T), 0, None))
    ax = np.asarray(fiducial_to_plane)[:3, 2]
    axis_var = np.trace((np.eye(3) - np.outer(ax, ax)) @ covariance[:3, :3])
    out = {k: float(v) for k, v in zip(SE_KEYS, se, strict=True)}
    # Frame-free companions of elevation/direction and twist, defined at every elevation:
    # the tilt of the axis and the spin about it.
    out["axis_deg"] = float(np.degrees(np.sqrt(max(axis_var, 0.0))))
    out["spin_deg"] = float(np.degrees(np.sqrt(max(ax @ covariance[:3, :3] @ ax, 0.0))))
    return out
