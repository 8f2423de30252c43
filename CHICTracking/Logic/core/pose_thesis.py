"""The thesis's closed-form pose (§5.2, eqs 1–18) from nine labelled CHIC spots.

1. Least-squares ellipse through all spots: centre O = the axis crossing (x0, y0); elevation
   α = acos(r_minor / r_major) (eq 1); the major axis lies along the axis's projection, so the
   direction η is the major-axis angle ± 90° (eqs 2–3; the sign is the tilt sign).
2. Undo Rz(η)·Rx(α) (eqs 6–9): each spot p − O becomes m = Rx(−α)Rz(−η)(p − O), whose angle about
   the axis is the tube angle plus ψ = twist − direction, and whose z is the spot's offset along
   the axis from O (the thesis's OO′ correction, eqs 11–12, in vector form).
3. Twist: the mean over the four cruciate spots of (angle − nominal angle) gives ψ (§5.2.2).
4. Depth: each helix spot's angle gives its own z through t = t0 + w z (eq 10); minus its
   offset OO′ this is the depth of O (eq 16); the three are averaged (eq 17).
5. T = [R | P0] (eq 18).
The thesis leaves the tilt sign open; here both are computed and the one whose three helix depths
agree best is kept (the straight tubes alone cannot tell +α from −α; only the helices can).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .classification import fit_ellipse
from .errors import ClassificationError
from .fiducial_model import FiducialModel, TubeRole
from .thesis_parameters import wrap_deg
from .transforms import rigid, rot_x, rot_z


@dataclass(frozen=True)
class ThesisPose:
    """``fiducial_to_plane`` (4x4); ``helix_depths_mm`` the per-helix depth estimates (eq 16);
    ``elevation_deg``, ``direction_deg``, ``twist_deg``, ``depth_mm``, ``centre_mm`` as computed."""
    fiducial_to_plane: np.ndarray
    helix_depths_mm: np.ndarray
    elevation_deg: float
    direction_deg: float
    twist_deg: float
    depth_mm: float
    centre_mm: tuple


def _circmean_deg(a):
    r = np.radians(a)
    return float(np.degrees(np.arctan2(np.sin(r).mean(), np.cos(r).mean())))


def thesis_pose(model: FiducialModel, labels: dict, uv) -> ThesisPose:
    """Closed-form pose from ``labels`` {tube name: spot index} and spot centres ``uv`` (mm)."""
    uv = np.asarray(uv, float)
    tubes = {t.name: t for t in model.tubes}
    ellipse = fit_ellipse(uv[list(labels.values())])
    centre, a, b, phi = ellipse.centre_mm, ellipse.major_mm, ellipse.minor_mm, ellipse.angle_rad
    alpha = np.degrees(np.arccos(np.clip(b / a, -1, 1)))
    best: tuple[float, float, float, np.ndarray] | None = None
    for eta in (np.degrees(phi) + 90.0, np.degrees(phi) - 90.0):
        r1 = rot_z(np.radians(eta)) @ rot_x(np.radians(alpha))
        m = {n: r1.T @ np.r_[uv[i] - centre, 0.0] for n, i in labels.items()}
        ang = {n: np.degrees(np.arctan2(v[1], v[0])) for n, v in m.items()}
        psi = _circmean_deg([wrap_deg(ang[n] - tubes[n].t0_deg) for n in labels if tubes[n].role == TubeRole.CRUCIATE])
        depths = np.array([wrap_deg(ang[n] - psi - tubes[n].t0_deg) / tubes[n].w_deg_per_mm - m[n][2]
                           for n in labels if tubes[n].role == TubeRole.HELIX and tubes[n].w_deg_per_mm != 0])
        if len(depths) == 0:
            raise ClassificationError("no helix spot: the depth is unobservable")
        spread = float(np.ptp(depths))
        if best is None or spread < best[0]:
            best = (spread, eta, psi, depths)
    assert best is not None   # each of the two branches sets it or raises
    _, eta, psi, depths = best
    depth = float(depths.mean())
    r = rot_z(np.radians(eta)) @ rot_x(np.radians(alpha)) @ rot_z(np.radians(psi))
    f2p = rigid(r, np.r_[centre, 0.0] - r @ np.array([0, 0, depth]))
    return ThesisPose(f2p, depths, float(alpha), float(wrap_deg(eta)), float(wrap_deg(psi + eta)), depth,
                      (float(centre[0]), float(centre[1])))
