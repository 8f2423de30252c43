"""The model check (`chic-track fiducial check`): measurement range, spot separation, symmetries.

A plane is *measurable* when it cuts every tube's centreline inside the tube's extent. Planes are
parameterised by their axis crossing z0 (F, mm), tilt α from the axis and tilt direction φ:
normal (sin α cos φ, sin α sin φ, cos α). The maximum tilt at z0 is the largest α measurable for
every φ. A *self-symmetry* is a rigid motion other than the identity mapping the set of tube
centrelines onto itself; each makes one image fit two poses, so registration needs a hint.
"""
from __future__ import annotations

from dataclasses import dataclass
from itertools import product

import numpy as np

from .fiducial_model import FiducialModel
from .transforms import log_so3, rigid


@dataclass(frozen=True)
class Symmetry:
    """``matrix`` (4x4, F→F) maps the model onto itself; ``permutation[k]`` is the tube tube k
    goes to; ``axis`` and ``angle_deg`` describe its rotation."""
    matrix: np.ndarray
    permutation: tuple
    axis: tuple
    angle_deg: float

    def as_dict(self, names) -> dict:
        return {"matrix": np.round(self.matrix, 9).tolist(), "axis": [round(a, 6) for a in self.axis],
                "angle_deg": round(self.angle_deg, 6),
                "tube_map": {names[k]: names[p] for k, p in enumerate(self.permutation)}}


@dataclass(frozen=True)
class ModelReport:
    name: str
    tubes: int
    max_tilt_mid_deg: float
    max_tilt_central_35mm_deg: float
    min_spot_separation_mm: float
    symmetries: list

    def as_dict(self, names) -> dict:
        return {"name": self.name, "tubes": self.tubes, "max_tilt_mid_deg": round(self.max_tilt_mid_deg, 2),
                "max_tilt_central_35mm_deg": round(self.max_tilt_central_35mm_deg, 2),
                "min_spot_separation_mm": round(self.min_spot_separation_mm, 3),
                "symmetries": [s.as_dict(names) for s in self.symmetries]}


def _plane(z0, alpha, phi):
    n = np.stack([np.sin(alpha) * np.cos(phi), np.sin(alpha) * np.sin(phi), np.cos(alpha)], axis=-1)
    return n, n[..., 2] * z0


def max_tilt_deg(model: FiducialModel, z0_values, directions: int = 180, resolution_deg: float = 0.05) -> float:
    """Largest tilt measurable in every direction for every axis crossing in ``z0_values`` (mm)."""
    phi = np.linspace(0, 2 * np.pi, directions, endpoint=False)
    zz, pp = np.meshgrid(np.asarray(z0_values, float), phi, indexing="ij")
    zz, pp = zz.ravel(), pp.ravel()
    lo, hi = np.zeros_like(zz), np.full_like(zz, np.radians(89.0))
    for _ in range(int(np.ceil(np.log2(89.0 / resolution_deg)))):
        mid = 0.5 * (lo + hi)
        n, off = _plane(zz, mid, pp)
        ok = model.intersect_planes(n, off).inside.all(axis=1)
        lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid)
    return float(np.degrees(lo.min()))


def min_spot_separation_mm(model: FiducialModel, z_half_range: float, max_tilt: float) -> float:
    """Smallest distance between two spot centres over measurable planes with |z0| ≤ z_half_range
    and tilt ≤ max_tilt (degrees)."""
    z0, al, ph = np.meshgrid(np.linspace(-z_half_range, z_half_range, 15), np.radians(np.linspace(0, max_tilt, 9)),
                             np.linspace(0, 2 * np.pi, 72, endpoint=False), indexing="ij")
    n, off = _plane(z0.ravel(), al.ravel(), ph.ravel())
    c = model.intersect_planes(n, off)
    keep = c.inside.all(axis=1)
    pts = c.points[keep]
    d = np.linalg.norm(pts[:, :, None] - pts[:, None, :], axis=-1)
    m = len(model.tubes)
    d[:, np.arange(m), np.arange(m)] = np.inf
    return float(d.min()) if len(pts) else float("nan")


def _kabsch(src, dst):
    cs, cd = src.mean(0), dst.mean(0)
    u, _, vt = np.linalg.svd((src - cs).T @ (dst - cd))
    dmat = np.diag([1, 1, np.sign(np.linalg.det(vt.T @ u.T))])
    r = vt.T @ dmat @ u.T
    return rigid(r, cd - r @ cs)


def find_symmetries(model: FiducialModel, tol_mm: float = 1e-3, samples: int = 9) -> list:
    """Every rigid motion (not the identity) mapping the tube centrelines onto themselves."""
    curves = [np.asarray(c) for c in model.centreline_points(samples)]
    m = len(curves)
    found: list[Symmetry] = []
    ref = curves[0]
    other = curves[1] if m > 1 else curves[0]
    src = np.array([ref[0], ref[-1], other[samples // 3]])
    for k, rev_k, k_other, pick in product(range(m), (False, True), range(m), range(samples)):
        if k_other == k:
            continue
        ck = curves[k][::-1] if rev_k else curves[k]
        dst = np.array([ck[0], ck[-1], curves[k_other][pick]])
        if np.any(np.abs(np.linalg.norm(src[:, None] - src[None], axis=-1)
                         - np.linalg.norm(dst[:, None] - dst[None], axis=-1)) > 10 * tol_mm):
            continue
        t = _kabsch(src, dst)
        if np.allclose(t, np.eye(4), atol=1e-6):
            continue
        perm = []
        for c in curves:
            mapped = c @ t[:3, :3].T + t[:3, 3]
            hit = [j for j, cj in enumerate(curves)
                   if np.max(np.linalg.norm(mapped - cj, axis=1)) < tol_mm
                   or np.max(np.linalg.norm(mapped - cj[::-1], axis=1)) < tol_mm]
            if len(hit) != 1:
                break
            perm.append(hit[0])
        if len(perm) != m or len(set(perm)) != m:
            continue
        if any(np.allclose(t, s.matrix, atol=1e-6) for s in found):
            continue
        w = log_so3(t[:3, :3])
        ang = float(np.degrees(np.linalg.norm(w)))
        axis = tuple(float(a) for a in (w / np.linalg.norm(w) if ang > 1e-9 else np.array([0, 0, 1.0])))
        found.append(Symmetry(t, tuple(perm), axis, ang))
    return found


def check_model(model: FiducialModel) -> ModelReport:
    """The full model report (docs/design.md §6 fields)."""
    ext = model.axial_extent_mm()
    z_lo, z_hi = float(ext[:, 0].max()), float(ext[:, 1].min())
    mid = 0.5 * (z_lo + z_hi)
    tilt_mid = max_tilt_deg(model, [mid])
    half = min(17.5, 0.5 * (z_hi - z_lo))
    tilt_central = max_tilt_deg(model, np.linspace(mid - half, mid + half, 15))
    sep = min_spot_separation_mm(model, half, tilt_central)
    return ModelReport(model.name, len(model.tubes), tilt_mid, tilt_central, sep, find_symmetries(model))
