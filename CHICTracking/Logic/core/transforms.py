"""Rigid-transform helpers shared by every part (4x4 homogeneous matrices, mm, radians inside).

Names follow the ``AToB`` convention: ``plane_to_scanner`` maps plane-frame coordinates to
scanner RAS. The *plane frame* of a slice has its origin at the centre of pixel (0, 0), x along
the image's i (column) direction, y along j (row) and z along the normal i × j, all in mm.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from .errors import PoseError

LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])


def orthonormalize(matrix) -> np.ndarray:
    """The nearest rigid transform (rotation by SVD, det +1) to a 4x4 or 3x3 matrix."""
    m = np.array(matrix, float)
    r = m[:3, :3]
    u, _, vt = np.linalg.svd(r)
    rr = u @ vt
    if np.linalg.det(rr) < 0:
        u[:, -1] *= -1
        rr = u @ vt
    if m.shape == (3, 3):
        return rr
    out = np.eye(4)
    out[:3, :3] = rr
    out[:3, 3] = m[:3, 3]
    return out


def rigid(rotation, translation) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = rotation
    out[:3, 3] = translation
    return out


def invert_rigid(matrix) -> np.ndarray:
    m = np.asarray(matrix, float)
    r = m[:3, :3]
    return rigid(r.T, -r.T @ m[:3, 3])


RIGID_TOLERANCE = 1e-4
# Every pose this software exchanges (fiducial, target, robot, calibration) lies within a scanner
# room: a translation beyond 10 m is garbage on the wire (finite in float32 up to 3e38), not a pose.
MAX_TRANSLATION_MM = 10_000.0


def require_rigid(matrix, what: str = "matrix", tolerance: float = RIGID_TOLERANCE) -> np.ndarray:
    """``matrix`` as a float 4x4 if it is a rigid transform: finite, last row (0, 0, 0, 1), rotation
    orthonormal within ``tolerance`` (|RᵀR − I| entries) with det +1, translation no longer than
    ``MAX_TRANSLATION_MM`` (10 m). Otherwise PoseError naming ``what`` and the defect; nothing is
    repaired, because a matrix that is not a pose was not meant as one (a scaled or sheared
    matrix, or garbage on the wire)."""
    m = np.asarray(matrix, dtype=float)
    if m.shape != (4, 4):
        raise PoseError(f"{what} is not a 4x4 matrix (shape {m.shape})")
    if not np.all(np.isfinite(m)):
        raise PoseError(f"{what} has a non-finite entry")
    if not np.array_equal(m[3], [0.0, 0.0, 0.0, 1.0]):
        raise PoseError(f"{what} last row is {m[3].tolist()}, not (0, 0, 0, 1)")
    r = m[:3, :3]
    defect = float(np.max(np.abs(r.T @ r - np.eye(3))))
    if defect > tolerance:
        raise PoseError(f"{what} rotation is not orthonormal (|RᵀR − I| up to {defect:.2g} > {tolerance:g})")
    if np.linalg.det(r) < 0:
        raise PoseError(f"{what} rotation is a reflection (det −1)")
    reach = float(np.linalg.norm(m[:3, 3]))
    if reach > MAX_TRANSLATION_MM:
        raise PoseError(f"{what} translation is {reach:.3g} mm, beyond {MAX_TRANSLATION_MM / 1000:g} m")
    return m


def rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def skew(v) -> np.ndarray:
    x, y, z = v
    return np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])


def exp_so3(w) -> np.ndarray:
    """Rotation matrix of the rotation vector ``w`` (radians)."""
    w = np.asarray(w, float)
    th = np.linalg.norm(w)
    if th < 1e-12:
        return np.eye(3) + skew(w)
    k = skew(w / th)
    return np.eye(3) + np.sin(th) * k + (1 - np.cos(th)) * (k @ k)


def log_so3(r) -> np.ndarray:
    """Rotation vector (radians) of a rotation matrix."""
    r = np.asarray(r, float)
    c = np.clip((np.trace(r) - 1) / 2, -1, 1)
    th = np.arccos(c)
    if th < 1e-9:
        return np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / 2
    if np.pi - th < 1e-6:
        # Near 180° the antisymmetric part vanishes; the axis is the dominant column of R + I.
        m = (r + np.eye(3)) / 2
        k = np.argmax(np.diag(m))
        axis = m[:, k] / np.sqrt(max(m[k, k], 1e-300))
        return axis / np.linalg.norm(axis) * th
    v = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return v * th / (2 * np.sin(th))


def perturb(matrix, delta) -> np.ndarray:
    """Left perturbation: ``rigid(exp(dθ), dt) @ matrix`` with ``delta = (dθ rad, dt mm)``."""
    return rigid(exp_so3(delta[:3]), delta[3:6]) @ matrix


def cross3(a, b) -> np.ndarray:
    """a × b of two 3-vectors (np.cross costs more than the arithmetic on the per-slice path)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def plane_to_scanner(ijk_to_ras) -> np.ndarray:
    """The orthonormal plane frame of a slice geometry (see module docstring)."""
    m = np.asarray(ijk_to_ras, float)
    out = np.zeros((4, 4))
    out[:3, 0] = m[:3, 0] / np.sqrt(m[:3, 0] @ m[:3, 0])
    out[:3, 1] = m[:3, 1] / np.sqrt(m[:3, 1] @ m[:3, 1])
    n = cross3(out[:3, 0], out[:3, 1])
    out[:3, 2] = n / np.sqrt(n @ n)
    out[:, 3] = m[:, 3]
    return out


@dataclass(frozen=True)
class PoseDifference:
    """How far pose ``b`` is from pose ``a`` (4x4 rigid): the translation ``distance_mm`` and the
    rotation ``angle_deg`` of inv(a)·b."""
    distance_mm: float
    angle_deg: float


def pose_difference(a, b) -> PoseDifference:
    """inv(a)·b as a :class:`PoseDifference`."""
    d = invert_rigid(a) @ np.asarray(b, float)
    return PoseDifference(float(np.linalg.norm(d[:3, 3])), rotation_angle_deg(d))


def angle_between_deg(a, b) -> float:
    a = np.asarray(a, float) / np.linalg.norm(a)
    b = np.asarray(b, float) / np.linalg.norm(b)
    return float(np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b)), a @ b)))


def rotation_angle_deg(r) -> float:
    return float(np.degrees(np.linalg.norm(log_so3(np.asarray(r)[:3, :3]))))


@njit(cache=True, nogil=True)
def solve_small(a, b):
    """x with a·x = b for a small dense system (Gaussian elimination, partial pivoting). Used in
    the compiled kernels instead of np.linalg.solve, whose LAPACK binding takes seconds to compile."""
    n = len(b)
    m = a.copy()
    x = b.copy()
    for c in range(n):
        p = c
        for r in range(c + 1, n):
            if abs(m[r, c]) > abs(m[p, c]):
                p = r
        if p != c:
            for k in range(n):
                m[c, k], m[p, k] = m[p, k], m[c, k]
            x[c], x[p] = x[p], x[c]
        piv = m[c, c] if m[c, c] != 0.0 else 1e-300
        for r in range(c + 1, n):
            f = m[r, c] / piv
            if f != 0.0:
                for k in range(c, n):
                    m[r, k] -= f * m[c, k]
                x[r] -= f * x[c]
    for c in range(n - 1, -1, -1):
        acc = x[c]
        for k in range(c + 1, n):
            acc -= m[c, k] * x[k]
        x[c] = acc / (m[c, c] if m[c, c] != 0.0 else 1e-300)
    return x
