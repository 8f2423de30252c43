"""Maximum-likelihood 6-DOF fit of a fiducial model to measured spot centres.

Frames: ``FiducialToPlane`` (4x4) maps F to the slice's plane frame (x, y in the image plane
along i and j, z along the normal; mm). A tube's predicted spot is where its centreline meets the
plane z = 0, projected to (x, y). Measured centres carry covariances ``C_k`` (mm²) from the spot
fit; the fit minimises Σ rₖᵀ (Cₖ + σ_m² I)⁻¹ rₖ by Levenberg–Marquardt over a left perturbation
(rotation vector, translation) of FiducialToPlane with the analytic Jacobian of the crossing
point. ``σ_m`` (``MODEL_SIGMA_MM``) absorbs what the straight-tube spot profile does not model.

A linear start: the plane maps into F as x_F = A·(x, y) + b; each spot on tube line (a, û) gives
[û]ₓ(A·uv + b − a) = 0, linear in (A, b). Helices enter as their chords. The straight tubes alone
leave the tilt sign open (A's z-row up to sign), so :func:`tilt_sign_partner` gives the other start.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from .fiducial_model import FiducialModel, tube_crossing
from .transforms import cross3, invert_rigid, orthonormalize, rigid, solve_small

MODEL_SIGMA_MM = 0.02


@dataclass(frozen=True)
class PoseFit:
    """Result of :func:`refine_pose`. ``covariance`` (6,6) is over (δθ rad, δt mm), a left
    perturbation of ``fiducial_to_plane`` in the plane frame; ``residuals_mm`` (K,2) predicted − measured."""
    fiducial_to_plane: np.ndarray
    residuals_mm: np.ndarray
    chi2: float
    dof: int
    covariance: np.ndarray
    converged: bool

    @property
    def rms_mm(self) -> float:
        return float(np.sqrt(np.mean(np.sum(self.residuals_mm ** 2, axis=1))))


@dataclass(frozen=True)
class SpotPrediction:
    """Where a pose puts the spots of K tubes: ``uv_mm`` (K,2) in the image plane, ``points_mm``
    (K,3) and ``tangents`` (K,3) of the centrelines' crossings in the plane frame, ``axial_mm`` (K,)
    the crossings' F z, ``inside`` (K,) within each tube's extent, ``valid`` (K,) a crossing found."""
    uv_mm: np.ndarray
    points_mm: np.ndarray
    tangents: np.ndarray
    axial_mm: np.ndarray
    inside: np.ndarray
    valid: np.ndarray


def predict_spots(model: FiducialModel, fiducial_to_plane, tubes=None) -> SpotPrediction:
    """Predicted spots of ``tubes`` (indices; all by default) for a FiducialToPlane pose."""
    f2p = np.asarray(fiducial_to_plane, float)
    cross = model.intersect_plane(f2p[2, :3], -f2p[2, 3])
    idx = np.arange(len(model.tubes)) if tubes is None else np.asarray(tubes, int)
    r, t = f2p[:3, :3], f2p[:3, 3]
    pts = cross.points[idx] @ r.T + t
    tan = cross.tangents[idx] @ r.T
    return SpotPrediction(pts[:, :2], pts, tan, cross.axial_mm[idx], cross.inside[idx], cross.valid[idx])


def spot_jacobian(points, tangents) -> np.ndarray:
    """d(uv)/d(δθ, δt) (K,2,6) of each crossing under a left perturbation in the plane frame.

    A perturbation moves the curve point x by δθ × x + δt; the crossing then slides along the
    tangent g until it is back in the plane: δuv = P(I − g e₃ᵀ/g_z)(δθ × x + δt).
    """
    gz = np.where(np.abs(tangents[:, 2]) > 1e-9, tangents[:, 2], 1e-9)
    s = tangents[:, :2] / gz[:, None]                    # (K,2): the slide per unit normal offset
    x = points
    # Rows of (δθ × x + δt) for the u, v and normal components, as linear maps of (δθ, δt).
    zeros = np.zeros(len(x))
    ones = np.ones(len(x))
    row_u = np.stack([zeros, x[:, 2], -x[:, 1], ones, zeros, zeros], axis=1)
    row_v = np.stack([-x[:, 2], zeros, x[:, 0], zeros, ones, zeros], axis=1)
    row_w = np.stack([x[:, 1], -x[:, 0], zeros, zeros, zeros, ones], axis=1)
    return np.stack([row_u - s[:, 0, None] * row_w, row_v - s[:, 1, None] * row_w], axis=1)


def _weights(cov, sigma_model):
    c = np.asarray(cov, float) + sigma_model ** 2 * np.eye(2)
    return np.linalg.inv(c)


@njit(cache=True, nogil=True)
def _crossings(kind, p0, d, helix, zlim, tubes, pose, points, tangents):
    """Each listed tube's crossing with the plane z = 0 of ``pose`` (FiducialToPlane), written to
    ``points``/``tangents`` in the plane frame; False if some tube does not cross it."""
    for q in range(len(tubes)):
        c, ct, ok, _ = tube_crossing(kind, p0, d, helix, zlim, tubes[q],
                                     pose[2, 0], pose[2, 1], pose[2, 2], -pose[2, 3])
        if not ok:
            return False
        for i in range(3):
            points[q, i] = pose[i, 0] * c[0] + pose[i, 1] * c[1] + pose[i, 2] * c[2] + pose[i, 3]
            tangents[q, i] = pose[i, 0] * ct[0] + pose[i, 1] * ct[1] + pose[i, 2] * ct[2]
    return True


@njit(cache=True, nogil=True)
def _cost(points, uv, w):
    total = 0.0
    for q in range(len(uv)):
        r0, r1 = points[q, 0] - uv[q, 0], points[q, 1] - uv[q, 1]
        total += r0 * (w[q, 0, 0] * r0 + w[q, 0, 1] * r1) + r1 * (w[q, 1, 0] * r0 + w[q, 1, 1] * r1)
    return total


@njit(cache=True, nogil=True)
def _step_pose(pose, step, pivot):
    """pose ← T(pivot) · [exp(δθ) | δt] · T(−pivot) · pose."""
    th = np.sqrt(step[0] ** 2 + step[1] ** 2 + step[2] ** 2)
    kx = np.array([[0.0, -step[2], step[1]], [step[2], 0.0, -step[0]], [-step[1], step[0], 0.0]])
    if th < 1e-12:
        rot = np.eye(3) + kx
    else:
        kn = kx / th
        rot = np.eye(3) + np.sin(th) * kn + (1 - np.cos(th)) * (kn @ kn)
    out = np.empty((4, 4))
    out[3] = pose[3]
    for i in range(3):
        for j in range(3):
            out[i, j] = rot[i, 0] * pose[0, j] + rot[i, 1] * pose[1, j] + rot[i, 2] * pose[2, j]
        out[i, 3] = (rot[i, 0] * (pose[0, 3] - pivot[0]) + rot[i, 1] * (pose[1, 3] - pivot[1])
                     + rot[i, 2] * (pose[2, 3] - pivot[2]) + step[3 + i] + pivot[i])
    return out


@njit(cache=True, nogil=True)
def _normal_equations(pts, tan, uv, w, pivot):
    """JᵀWJ and JᵀWr of the spots for a left perturbation about ``pivot`` (plane frame)."""
    h = np.zeros((6, 6))
    g = np.zeros(6)
    jac = np.zeros((2, 6))
    for q in range(len(uv)):
        x0, x1, x2 = pts[q, 0] - pivot[0], pts[q, 1] - pivot[1], pts[q, 2] - pivot[2]
        gz = tan[q, 2] if abs(tan[q, 2]) > 1e-9 else 1e-9
        s0, s1 = tan[q, 0] / gz, tan[q, 1] / gz
        # Rows of (δθ × x + δt) along u, v and the normal; the crossing slides back along g.
        row_w = (x1, -x0, 0.0, 0.0, 0.0, 1.0)
        row_u = (0.0, x2, -x1, 1.0, 0.0, 0.0)
        row_v = (-x2, 0.0, x0, 0.0, 1.0, 0.0)
        for i in range(6):
            jac[0, i] = row_u[i] - s0 * row_w[i]
            jac[1, i] = row_v[i] - s1 * row_w[i]
        r0, r1 = pts[q, 0] - uv[q, 0], pts[q, 1] - uv[q, 1]
        wr0 = w[q, 0, 0] * r0 + w[q, 0, 1] * r1
        wr1 = w[q, 1, 0] * r0 + w[q, 1, 1] * r1
        for i in range(6):
            g[i] += jac[0, i] * wr0 + jac[1, i] * wr1
            for j in range(6):
                h[i, j] += (jac[0, i] * (w[q, 0, 0] * jac[0, j] + w[q, 0, 1] * jac[1, j])
                            + jac[1, i] * (w[q, 1, 0] * jac[0, j] + w[q, 1, 1] * jac[1, j]))
    return h, g


@njit(cache=True, nogil=True)
def _levenberg_marquardt(kind, p0, d, helix, zlim, tubes, uv, w, pose, iterations):
    """The LM loop of :func:`refine_pose` (same steps, damping and stopping rules)."""
    k_count = len(tubes)
    pts = np.empty((k_count, 3))
    tan = np.empty((k_count, 3))
    if not _crossings(kind, p0, d, helix, zlim, tubes, pose, pts, tan):
        return pose, False, np.inf, pts, np.full((6, 6), np.nan)
    cost = _cost(pts, uv, w)
    converged = False
    pivot = pose[:3, 3].copy()
    lam = 1e-4
    cand_pts = np.empty((k_count, 3))
    cand_tan = np.empty((k_count, 3))
    for _ in range(iterations):
        h, g = _normal_equations(pts, tan, uv, w, pivot)
        improved = small = False
        step = np.zeros(6)
        for _ in range(8):
            damped = h.copy()
            for i in range(6):
                damped[i, i] += lam * (h[i, i] + 1e-9)
            step = -solve_small(damped, g)
            cand = _step_pose(pose, step, pivot)
            if _crossings(kind, p0, d, helix, zlim, tubes, cand, cand_pts, cand_tan):
                c2 = _cost(cand_pts, uv, w)
                if np.isfinite(c2) and c2 <= cost:
                    small = cost - c2 <= 1e-8 * max(cost, 1e-12)
                    pose, cost = cand, c2
                    pts[:], tan[:] = cand_pts, cand_tan
                    lam = max(lam / 10, 1e-12)
                    improved = True
                    break
            lam *= 10
        if (not improved or small or (np.sqrt(step[0] ** 2 + step[1] ** 2 + step[2] ** 2) < 1e-6
                                      and np.sqrt(step[3] ** 2 + step[4] ** 2 + step[5] ** 2) < 1e-4)):
            converged = True
            break
    h, _ = _normal_equations(pts, tan, uv, w, np.zeros(3))
    return pose, converged, cost, pts, h


def refine_pose(model: FiducialModel, tubes, uv, cov, fiducial_to_plane, iterations: int = 50,
                sigma_model: float = MODEL_SIGMA_MM) -> PoseFit:
    """Levenberg–Marquardt from ``fiducial_to_plane`` for spots ``uv`` (K,2, mm) on ``tubes``.

    It iterates on a perturbation about the fiducial origin: about the plane origin (tens of mm
    away) rotation and translation are so correlated that damped steps crawl. The returned
    covariance is over the left perturbation about the plane origin (module docstring).
    """
    tubes = np.asarray(tubes, np.int64)
    uv = np.asarray(uv, float)
    w = _weights(cov, sigma_model)
    x, converged, cost, pts, h = _levenberg_marquardt(*model.kernel_arrays, tubes, uv, w,
                                                      np.array(fiducial_to_plane, float), iterations)
    return PoseFit(orthonormalize(x), pts[:, :2] - uv, float(cost), 2 * len(tubes) - 6,
                   np.linalg.pinv(h) if np.all(np.isfinite(h)) else np.full((6, 6), np.inf), converged)


def tube_lines(model: FiducialModel):
    """Each tube as a line in F: (points a (M,3), projectors P = I − ûûᵀ (M,3,3) onto the plane
    across its unit direction û, P·a (M,3)); straight tubes exactly, helices by chord. Computed once
    per model (it is on the per-slice path)."""
    cached = getattr(model, "_chord_lines", None)
    if cached is None:
        ends = np.array([c for c in model.centreline_points(2)])
        d = ends[:, 1] - ends[:, 0]
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        proj = np.eye(3) - d[:, :, None] * d[:, None, :]
        cached = (ends[:, 0], proj, np.einsum("mab,mb->ma", proj, ends[:, 0]))
        model._chord_lines = cached   # type: ignore[attr-defined]  # a per-model cache, not a field (eq, repr)
    return cached


@dataclass(frozen=True)
class PlaneMap:
    """A linear solution x_F = a·uv + b mapping image-plane points uv (mm) into F: ``a`` (…,3,2),
    ``b`` (…,3) mm, ``rms_mm`` (…) the spots' RMS distance from their tube lines under it. Indexing
    a batch gives one hypothesis's map."""
    a: np.ndarray
    b: np.ndarray
    rms_mm: np.ndarray

    def __getitem__(self, h) -> PlaneMap:
        return PlaneMap(self.a[h], self.b[h], self.rms_mm[h])


def linear_plane_poses(model: FiducialModel, spot_tubes, uv_batch) -> PlaneMap:
    """Batched linear start: for H hypotheses assigning K spots ``uv_batch`` (H,K,2, mm) to
    ``spot_tubes`` (H,K), the least-squares maps x_F = A·uv + b (a batch of H)."""
    _, proj, proj_pts = tube_lines(model)
    spot_tubes = np.asarray(spot_tubes, int)
    uv_batch = np.asarray(uv_batch, float)
    h, k = spot_tubes.shape
    # With θ = (A's columns, b) and w = (u, v, 1), a spot's distance from its line is
    # |P (Σᵢ wᵢθᵢ − a)|, P the projector across it: rows P·wᵢ of a linear least-squares problem.
    w = np.concatenate([uv_batch, np.ones((h, k, 1))], axis=2)
    m = (proj[spot_tubes][:, :, :, None, :] * w[:, :, None, :, None]).reshape(h, 3 * k, 9)
    pa = proj_pts[spot_tubes].reshape(h, 3 * k, 1)
    mt = np.swapaxes(m, 1, 2)
    theta = np.linalg.solve(mt @ m + 1e-9 * np.eye(9), mt @ pa)
    rms = np.sqrt(np.sum((m @ theta - pa) ** 2, axis=(1, 2)) / k)
    theta = theta.reshape(h, 3, 3)
    return PlaneMap(np.swapaxes(theta[:, :2], 1, 2), theta[:, 2], rms)


def pose_from_plane_map(a, b) -> np.ndarray:
    """FiducialToPlane from x_F = A·uv + b, A made orthonormal (nearest 3x2 by SVD)."""
    u, _, vt = np.linalg.svd(a, full_matrices=False)
    q = u @ vt
    n = cross3(q[:, 0], q[:, 1])
    plane_to_f = rigid(np.column_stack([q[:, 0], q[:, 1], n]), b)
    return invert_rigid(plane_to_f)


def start_pose(model: FiducialModel, tubes, uv, plane_map: PlaneMap) -> np.ndarray:
    """A FiducialToPlane to start the fit from one hypothesis's :class:`PlaneMap` (A, b).

    A's z row is replaced by the one orthonormality implies for its xy rows (sign taken from the
    linear solution: the tilt sign), since only the helices inform it and one may be missing;
    b is then solved again by least squares with A fixed.
    """
    a = np.array(plane_map.a, float)
    axy = a[:2]
    u, sv, vt = np.linalg.svd(axy)
    axy = u @ np.diag(np.clip(sv, 0.0, 1.0)) @ vt
    g = axy.T @ axy                                          # = I - z zᵀ for the true z row
    z = np.sqrt(np.clip(1.0 - np.diag(g), 0.0, None))
    if z[0] * z[1] > 1e-9:
        sign = np.sign(-g[0, 1]) if abs(g[0, 1]) > 1e-9 else np.sign(a[2, 0] * a[2, 1] or 1.0)
        s0 = np.sign(a[2, 0]) or 1.0
        z = np.array([s0 * z[0], s0 * sign * z[1]])
    else:
        z = np.where(np.sign(a[2]) == 0, 1.0, np.sign(a[2])) * z
    a_full = np.vstack([axy, z])
    pts, proj, _ = tube_lines(model)
    tubes = np.asarray(tubes, int)
    # b minimising Σ distance²(A·uv + b, tube line): Σ P (A·uv + b − a) = 0.
    p = proj[tubes]
    rhs = np.einsum("kab,kb->a", p, pts[tubes] - np.asarray(uv, float) @ a_full.T)
    # lstsq: a user model whose listed tubes are all parallel leaves b's component along them free
    return pose_from_plane_map(a_full, np.linalg.lstsq(p.sum(axis=0), rhs, rcond=None)[0])


def tilt_sign_partner(fiducial_to_plane) -> np.ndarray:
    """The pose whose plane is tilted the other way about F's axis, same axis crossing and in-plane
    map of F's x and y: what the straight tubes alone cannot tell from the original."""
    p2f = invert_rigid(fiducial_to_plane)
    a = p2f[:3, :2].copy()
    b = p2f[:3, 3].copy()
    axy = a[:2]
    if abs(np.linalg.det(axy)) < 1e-9:
        return np.array(fiducial_to_plane)
    ustar = -np.linalg.solve(axy, b[:2])
    zstar = a[2] @ ustar + b[2]
    a[2] = -a[2]
    b[2] = zstar - a[2] @ ustar
    return pose_from_plane_map(a, b)
