"""Which spot belongs to which tube.

General (any model): every tube of a ring-like model crosses a plane in the cyclic order of its
angle about the model's axis, so spots sorted by angle about their centre map onto the tubes by
a rotation and an orientation. Hypotheses are those maps, with a few spots dropped (extras:
blobs) or tubes skipped (a missing spot); each is scored by the linear plane fit of
:func:`pose_model.linear_plane_poses` and the best go on to the full fit.

Thesis (§5.1.2, CHIC only): spots in counter-clockwise order about the ellipse centre; the four
cruciate (red) spots are four with successive even or odd serial numbers whose consecutive
included angles at the centre sum to 360° within ``tolerance_deg``; the quadrant holding two spots
holds the twist (green) markers, which must each lie 25° ± ``tolerance_deg`` from their red
neighbour (the double check), else the next candidate four is tried. Angles are measured after
mapping the fitted ellipse to a circle, where the cylinder's angles are restored.
"""
from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np

from .errors import ClassificationError
from .fiducial_model import FiducialModel, TubeRole
from .pose_model import PlaneMap, linear_plane_poses


@dataclass(frozen=True)
class Hypothesis:
    """``spots`` (K,) indices into the candidates, ``tubes`` (K,) model tube indices, ``score``
    the linear fit's RMS distance (mm), ``plane_map`` its solution."""
    spots: np.ndarray
    tubes: np.ndarray
    score: float
    plane_map: PlaneMap


def ring_order(model: FiducialModel) -> np.ndarray:
    """Tube indices in the order of their angle about F's z axis at mid-length (computed once per model)."""
    cached = getattr(model, "_ring_order", None)
    if cached is None:
        cross = model.intersect_plane([0, 0, 1.0], 0.0)
        pts = np.where(cross.valid[:, None], cross.points, np.array([c.mean(0) for c in model.centreline_points(5)]))
        # a per-model cache, not a field (the model's eq and repr stay its own)
        cached = model._ring_order = np.argsort(np.arctan2(pts[:, 1], pts[:, 0]))  # type: ignore[attr-defined]
    return cached


def _singular_values_2x2(m) -> np.ndarray:
    """(H,2) singular values, largest first, of (H,2,2) matrices: σ₁² + σ₂² = ‖M‖², σ₁σ₂ = |det M|."""
    frob = np.sum(m * m, axis=(1, 2))
    det = m[:, 0, 0] * m[:, 1, 1] - m[:, 0, 1] * m[:, 1, 0]
    root = np.sqrt(np.maximum(frob * frob - 4 * det * det, 0.0))
    return np.sqrt(np.c_[0.5 * (frob + root), np.maximum(0.5 * (frob - root), 0.0)])


def angular_order(uv) -> np.ndarray:
    c = np.median(uv, axis=0)
    return np.argsort(np.arctan2(uv[:, 1] - c[1], uv[:, 0] - c[0]))


def _assignments(n_spots, order_tubes, drop, skip):
    """Yield (spot positions, tube indices) for every cyclic map with ``drop`` spots left out and
    ``skip`` tubes unmatched."""
    m = len(order_tubes)
    for dropped in combinations(range(n_spots), drop):
        kept = [s for s in range(n_spots) if s not in dropped]
        for skipped in combinations(range(m), skip):
            tubes = [order_tubes[t] for t in range(m) if t not in skipped]
            k = len(tubes)
            for rot in range(k):
                for sign in (1, -1):
                    yield kept, [tubes[(rot + sign * i) % k] for i in range(k)]


def classify_general(model: FiducialModel, uv, max_hypotheses: int = 12000, keep: int = 6,
                     max_missing: int = 1, max_extra: int = 4):
    """Hypotheses labelling spots ``uv`` (N,2, mm), level by level: a level is a number of
    dropped spots and skipped tubes, fewest first; each yields its best ``keep`` hypotheses by
    linear fit (best first). The caller stops at the first hypothesis whose full fit passes."""
    uv = np.asarray(uv, float)
    n, m = len(uv), len(model.tubes)
    if n < m - max_missing:
        raise ClassificationError(f"{n} spots found; {model.name} needs at least {m - max_missing} of its {m}")
    order = angular_order(uv)
    tubes_ring = ring_order(model)
    levels = [(n - (m - missing), missing) for missing in range(max_missing + 1) if 0 <= n - (m - missing) <= max_extra]
    levels.sort(key=lambda dm: dm[0] + dm[1])
    produced = False
    for drop, skip in levels:
        spot_sets, tube_sets = [], []
        for kept, tubes in _assignments(n, list(tubes_ring), drop, skip):
            spot_sets.append(order[kept])
            tube_sets.append(tubes)
            if len(spot_sets) >= max_hypotheses:
                break
        spots = np.array(spot_sets)
        tubes = np.array(tube_sets)
        maps = linear_plane_poses(model, tubes, uv[spots])
        a, rms = maps.a, maps.rms_mm
        # The straight tubes fix A's xy rows exactly; its z row may be poorly determined (a
        # missing helix), so plausibility is judged on the xy block: singular values 1 and cos(tilt).
        sv = _singular_values_2x2(a[:, :2, :])
        plausible = (sv[:, 0] < 1.15) & (sv[:, 1] > 0.25) & np.isfinite(rms)
        ranked = [h for h in np.argsort(np.where(plausible, rms, np.inf))[:keep] if plausible[h]]
        if ranked:
            produced = True
            yield [Hypothesis(spots[h], tubes[h], float(rms[h]), maps[h]) for h in ranked]
    if not produced:
        raise ClassificationError(f"no assignment of the {n} spots to {model.name}'s tubes fits a plane section")


# ----------------------------------------------------------------------------- thesis method
@dataclass(frozen=True)
class Ellipse:
    """``centre_mm`` (2,), semi-axes ``major_mm`` ≥ ``minor_mm``, ``angle_rad`` of the major axis
    from the plane's x axis."""
    centre_mm: np.ndarray
    major_mm: float
    minor_mm: float
    angle_rad: float


def fit_ellipse(uv) -> Ellipse:
    """Least-squares conic through the points uv (N,2, mm): direct, Fitzgibbon-style constraint
    4ac − b² = 1."""
    x, y = uv[:, 0], uv[:, 1]
    mx, my = x.mean(), y.mean()
    sc = max(np.std(x), np.std(y), 1e-9)
    xs, ys = (x - mx) / sc, (y - my) / sc
    d1 = np.c_[xs * xs, xs * ys, ys * ys]
    d2 = np.c_[xs, ys, np.ones_like(xs)]
    s1, s2, s3 = d1.T @ d1, d1.T @ d2, d2.T @ d2
    t = -np.linalg.solve(s3, s2.T)
    mm = s1 + s2 @ t
    mm = np.array([mm[2] / 2, -mm[1], mm[0] / 2])
    _, vec = np.linalg.eig(mm)
    vec = np.real(vec)
    cond = 4 * vec[0] * vec[2] - vec[1] ** 2
    a1 = vec[:, np.argmax(cond)]
    a, b, c = a1
    d, e, f = t @ a1
    den = b * b - 4 * a * c
    if den >= 0:
        raise ClassificationError("the spots do not lie on an ellipse")
    cx = (2 * c * d - b * e) / den
    cy = (2 * a * e - b * d) / den
    val = a * cx * cx + b * cx * cy + c * cy * cy + d * cx + e * cy + f
    mat = np.array([[a, b / 2], [b / 2, c]])
    ev, evec = np.linalg.eigh(mat)
    axes = np.sqrt(-val / ev)
    if not np.all(np.isfinite(axes)):
        raise ClassificationError("the spots do not lie on an ellipse")
    major = int(np.argmax(axes))
    angle = float(np.arctan2(evec[1, major], evec[0, major]))
    return Ellipse(np.array([cx * sc + mx, cy * sc + my]), float(axes[major] * sc), float(axes[1 - major] * sc), angle)


def circle_angles(uv, ellipse: Ellipse) -> np.ndarray:
    """Angles (degrees) of points about the ellipse centre after mapping the ellipse to a circle."""
    c, a, b, phi = ellipse.centre_mm, ellipse.major_mm, ellipse.minor_mm, ellipse.angle_rad
    d = uv - c
    ca, sa = np.cos(phi), np.sin(phi)
    x = (d[:, 0] * ca + d[:, 1] * sa) / a
    y = (-d[:, 0] * sa + d[:, 1] * ca) / b
    return np.degrees(np.arctan2(y, x))


def classify_thesis(model: FiducialModel, uv, tolerance_deg: float = 8.0) -> dict:
    """Thesis labelling of exactly nine CHIC spots ``uv`` (N,2, mm; plane frame, normal toward
    the viewer). Returns {tube name: spot index}."""
    reds = [t.name for t in model.tubes if t.role == TubeRole.CRUCIATE]
    greens = [t.name for t in model.tubes if t.role == TubeRole.TWIST]
    blues = [t.name for t in model.tubes if t.role == TubeRole.HELIX]
    if (len(reds), len(greens), len(blues)) != (4, 2, 3):
        raise ClassificationError("the thesis classification needs the CHIC layout "
                                  "(4 cruciate, 2 twist, 3 helix tubes)")
    uv = np.asarray(uv, float)
    if len(uv) != 9:
        raise ClassificationError(f"the thesis classification needs exactly 9 spots, found {len(uv)}")
    ellipse = fit_ellipse(uv)
    ang = circle_angles(uv, ellipse)
    # The affine map to a circle can mirror (it keeps orientation only if det > 0, which it is).
    ccw = np.argsort(ang)
    sorted_ang = ang[ccw]
    def order_of(names):
        return sorted(names, key=lambda n: next(t.t0_deg for t in model.tubes if t.name == n))

    passing = []
    for s in range(9):
        red_pos = [(s + 2 * q) % 9 for q in range(4)]
        ra = sorted_ang[red_pos]
        gaps = (np.diff(np.r_[ra, ra[0] + 360.0])) % 360.0
        included = np.where(gaps > 180, 360 - gaps, gaps)
        if abs(included.sum() - 360.0) > tolerance_deg:
            continue
        # By construction the quadrant after the fourth red holds two spots: the greens.
        g_pos = [(s + 7) % 9, (s + 8) % 9]
        g1 = (sorted_ang[g_pos[0]] - sorted_ang[red_pos[3]]) % 360
        g2 = (sorted_ang[red_pos[0]] - sorted_ang[g_pos[1]]) % 360
        if abs(g1 - 25.0) <= tolerance_deg and abs(g2 - 25.0) <= tolerance_deg:
            passing.append((abs(g1 - 25.0) + abs(g2 - 25.0), s, red_pos, g_pos))
    if not passing:
        raise ClassificationError("no four spots pass the thesis's cruciate test and 25° twist-marker check")
    # A helix near a red can mimic a green; the thesis takes the first start that passes, here the
    # start whose greens sit closest to 25° wins.
    _, s, red_pos, g_pos = min(passing)
    labels = {}
    # The red following the green quadrant is R0 (0°), then R1, R2, R3 counter-clockwise.
    for q, name in enumerate(order_of(reds)):
        labels[name] = int(ccw[red_pos[q]])
    for q, name in enumerate(order_of(blues)):
        labels[name] = int(ccw[(s + 2 * q + 1) % 9])
    for q, name in enumerate(order_of(greens)):
        labels[name] = int(ccw[g_pos[q]])
    return labels
