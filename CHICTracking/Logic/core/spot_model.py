"""The slab profile of a tube spot, and its least-squares fit to the pixels (the accurate centroid).

A tube of radius R whose axis has unit direction ``d`` in the plane frame (x, y in the image
plane, z along the normal) meets the plane z = w in an ellipse of semi-axes R/|d_z| (along the
in-plane projection ``e`` of d) and R (along ``f`` ⟂ e), centred at c + (d_xy/d_z)·w. Averaged
through a rectangular slab of thickness T, the fraction of the slab inside the tube at an in-plane
point (a, b) (coordinates along e, f relative to c) is

    overlap([a − h(b), a + h(b)], [−L/2, L/2]) / L,   h(b) = (R/|d_z|)·√(1 − b²/R²),
    L = T·|d_xy|/|d_z|,

which is continuous in the centre c; L is floored at the sub-sample spacing so a perpendicular
cut stays continuous too. A pixel averages the profile over its area. The fit adjusts, per spot,
the centre (2), amplitude and background by Gauss–Newton on all spots at once, drops pixels inside
the tube far darker than the model (air bubbles) against a robust noise scale, and returns the
centre covariance from the Jacobian and the residual variance. All lengths in mm, plane frame.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numba import njit

from .transforms import solve_small


@dataclass(frozen=True)
class SpotFit:
    """Fitted spots: ``uv_mm`` (K,2) centres in the plane frame; ``cov_mm2`` (K,2,2) their
    covariance; ``amplitude``, ``background`` (K,) intensities; ``rms`` (K,) residual RMS;
    ``bubble_pixels`` (K,) pixels rejected as air."""
    uv_mm: np.ndarray
    cov_mm2: np.ndarray
    amplitude: np.ndarray
    background: np.ndarray
    rms: np.ndarray
    bubble_pixels: np.ndarray


@njit(cache=True, nogil=True)
def _geometry(d, radius, thickness, eps):
    """Per spot: the in-plane unit vectors e (along the tube's projection) and f ⟂ e, the
    half-width scale R/|d_z|, the slab's sweep L (floored at ``eps``) and the reach from the
    centre (mm) of the module docstring's profile for tube directions ``d`` (K,3)."""
    k_count = len(d)
    e, f = np.zeros((k_count, 2)), np.zeros((k_count, 2))
    hscale, length, extent = np.zeros(k_count), np.zeros(k_count), np.zeros(k_count)
    for k in range(k_count):
        norm = np.sqrt(d[k, 0] ** 2 + d[k, 1] ** 2 + d[k, 2] ** 2)
        dz = max(abs(d[k, 2]) / norm, 0.15)
        dxy = np.hypot(d[k, 0], d[k, 1]) / norm
        if dxy > 1e-9:
            e[k, 0], e[k, 1] = d[k, 0] / norm / dxy, d[k, 1] / norm / dxy
        else:
            e[k, 0], e[k, 1] = 1.0, 0.0
        f[k, 0], f[k, 1] = -e[k, 1], e[k, 0]
        hscale[k] = radius / dz
        length[k] = max(thickness * dxy / dz, eps)
        extent[k] = hscale[k] + 0.5 * length[k]
    return e, f, hscale, length, extent


@njit(cache=True, nogil=True)
def _pixel_templates(e, f, hscale, length, radius, spacing, reach_px, spot_reach_px, oversample):
    """Each spot's pixel-integrated profile tabulated on a grid of offsets (pixel centre − spot
    centre) with step spacing/oversample over ±reach_px pixels, with its gradient:
    (templates, ∂/∂u, ∂/∂v (K,N,N), steps). Each entry averages the point profile (the module
    docstring's formula) over the oversample² cells of one pixel-sized box. Spot k is computed
    only within ±spot_reach_px[k] pixels, beyond which its profile is zero."""
    du, dv = spacing[0] / oversample, spacing[1] / oversample
    n = 2 * reach_px * oversample + 1                              # offsets m·step − reach
    k_count = len(e)
    out = np.zeros((k_count, n, n))
    grad_u = np.zeros((k_count, n, n))
    grad_v = np.zeros((k_count, n, n))
    norm = 1.0 / (oversample * oversample)
    for k in range(k_count):
        lo = (reach_px - spot_reach_px[k]) * oversample
        nk = 2 * spot_reach_px[k] * oversample + 1                 # table indices lo … lo + nk − 1
        m = nk + oversample - 1
        half = 0.5 * length[k]
        point = np.empty((m, m))
        for jv in range(m):
            y = (lo + jv + 0.5 - oversample / 2) * dv - reach_px * spacing[1]
            for iu in range(m):
                x = (lo + iu + 0.5 - oversample / 2) * du - reach_px * spacing[0]
                a = x * e[k, 0] + y * e[k, 1]
                b = x * f[k, 0] + y * f[k, 1]
                q = 1.0 - (b / radius) ** 2
                h = hscale[k] * np.sqrt(q) if q > 0 else 0.0
                ov = min(a + h, half) - max(a - h, -half)
                point[jv, iu] = ov / length[k] if ov > 0 else 0.0
        # Box average by separable running sums: along u, then along v.
        rows = np.zeros((m, nk))
        for jv in range(m):
            acc = 0.0
            for iu in range(oversample):
                acc += point[jv, iu]
            rows[jv, 0] = acc
            for iu in range(1, nk):
                acc += point[jv, iu + oversample - 1] - point[jv, iu - 1]
                rows[jv, iu] = acc
        for iu in range(nk):
            acc = 0.0
            for jv in range(oversample):
                acc += rows[jv, iu]
            out[k, lo, lo + iu] = acc * norm
            for jv in range(1, nk):
                acc += rows[jv + oversample - 1, iu] - rows[jv - 1, iu]
                out[k, lo + jv, lo + iu] = acc * norm
        # Central differences inside the table, one-sided at its edges (as numpy.gradient).
        for jv in range(lo, lo + nk):
            for iu in range(lo, lo + nk):
                i0, i1 = max(iu - 1, 0), min(iu + 1, n - 1)
                j0, j1 = max(jv - 1, 0), min(jv + 1, n - 1)
                grad_u[k, jv, iu] = (out[k, jv, i1] - out[k, jv, i0]) / ((i1 - i0) * du)
                grad_v[k, jv, iu] = (out[k, j1, iu] - out[k, j0, iu]) / ((j1 - j0) * dv)
    return out, grad_u, grad_v, (du, dv)


@lru_cache(maxsize=32)
def _ring_offsets(half_px: int):
    """Pixel offsets (i, j) of the square window ±half_px, in square rings about the centre, so
    that the first (2h + 1)² are the window ±h for every h ≤ half_px."""
    off = np.arange(-half_px, half_px + 1)
    gj, gi = (g.ravel() for g in np.meshgrid(off, off, indexing="ij"))
    ring = np.argsort(np.maximum(np.abs(gi), np.abs(gj)), kind="stable")
    return gi[ring], gj[ring]


class _Spots:
    """Tabulated templates of K spots and the pixel windows around their starting centres. Spot k
    uses the first ``count[k]`` window pixels (its own reach): a round spot needs far fewer than a
    slanted one."""

    def __init__(self, uv, spacing, thickness, radius, directions, oversample, drift_px=0):
        small = min(spacing)
        e, f, hscale, length, extent = _geometry(np.asarray(directions, float), float(radius), float(thickness),
                                                 small / oversample)
        # The window reaches a pixel past the profile plus ``drift_px`` for how far the centre may
        # move from its start during the fit; the table one more, so a lookup anywhere in the
        # window stays inside it.
        spot_reach = np.ceil(extent / small).astype(np.int64) + 2 + int(drift_px)
        reach_px = int(spot_reach.max())
        spacing = np.asarray(spacing, float)
        self.table, self.grad_u, self.grad_v, steps = _pixel_templates(
            e, f, hscale, length, float(radius), spacing, reach_px, spot_reach, oversample)
        self.steps = np.array(steps, float)
        self.reach = reach_px * spacing
        self.reach_mm = spot_reach * float(spacing.max()) * np.sqrt(2.0)
        gi, gj = _ring_offsets(reach_px - 1)
        self.count = (2 * spot_reach - 1) ** 2
        self.ii = np.round(uv[:, 0] / spacing[0]).astype(np.int64)[:, None] + gi[None]
        self.jj = np.round(uv[:, 1] / spacing[1]).astype(np.int64)[:, None] + gj[None]
        self.pu, self.pv = self.ii * spacing[0], self.jj * spacing[1]


def render_spots(shape, spacing, thickness, radius, uv, directions, amplitude, background: float,
                 oversample: int = 5) -> np.ndarray:
    """Noise-free image [j, i] of the spots under the slab profile (the estimator's image model)."""
    uv = np.asarray(uv, float)
    spots = _Spots(uv, spacing, thickness, radius, directions, oversample)
    val = _template_values(spots.table, spots.pu, spots.pv, uv, spots.steps, spots.reach)
    img = np.full(shape, float(background))
    ok = (spots.ii >= 0) & (spots.ii < shape[1]) & (spots.jj >= 0) & (spots.jj < shape[0])
    amp = np.broadcast_to(np.asarray(amplitude, float), (len(uv),))
    np.add.at(img, (spots.jj[ok], spots.ii[ok]), (amp[:, None] * val)[ok])
    return img


@njit(cache=True, nogil=True)
def _lookup(table, k, fu, fv):
    """Bilinear value of table[k] at fractional indices (fu, fv), clamped at the border."""
    nv, nu = table.shape[1], table.shape[2]
    fu = min(max(fu, 0.0), nu - 1.000001)
    fv = min(max(fv, 0.0), nv - 1.000001)
    iu, iv = int(fu), int(fv)
    wu, wv = fu - iu, fv - iv
    top = table[k, iv, iu] * (1 - wu) + table[k, iv, iu + 1] * wu
    bot = table[k, iv + 1, iu] * (1 - wu) + table[k, iv + 1, iu + 1] * wu
    return top * (1 - wv) + bot * wv


@njit(cache=True, nogil=True)
def _template_values(table, pu, pv, uv, steps, reach):
    """Each spot's template (K,P) at its window pixels for centres ``uv``."""
    k_count, p_count = pu.shape
    out = np.empty((k_count, p_count))
    for k in range(k_count):
        for p in range(p_count):
            out[k, p] = _lookup(table, k, (pu[k, p] - uv[k, 0] + reach[0]) / steps[0],
                                (pv[k, p] - uv[k, 1] + reach[1]) / steps[1])
    return out


@njit(cache=True, nogil=True)
def _without_neighbours(table, pu, pv, uv, steps, reach, weight, count, reach_mm):
    """Pixels a neighbouring spot reaches belong to it, not to this window's spot. ``reach_mm``
    bounds how far each spot's window and profile extend from its centre."""
    k_count = pu.shape[0]
    out = weight.copy()
    for k in range(k_count):
        for j in range(k_count):
            if j == k or np.hypot(uv[j, 0] - uv[k, 0], uv[j, 1] - uv[k, 1]) > reach_mm[j] + reach_mm[k]:
                continue
            for p in range(count[k]):
                if out[k, p] > 0 and _lookup(table, j, (pu[k, p] - uv[j, 0] + reach[0]) / steps[0],
                                             (pv[k, p] - uv[j, 1] + reach[1]) / steps[1]) > 0.02:
                    out[k, p] = 0.0
    return out


@njit(cache=True, nogil=True)
def _window_pixels(pixels, ii, jj, count):
    """Each spot's first ``count[k]`` window pixels [j, i] and weights 1 (0 outside the image
    and beyond the spot's own window)."""
    k_count, p_count = ii.shape
    nj, ni = pixels.shape
    data = np.zeros((k_count, p_count))
    weight = np.zeros((k_count, p_count))
    for k in range(k_count):
        for p in range(count[k]):
            i, j = ii[k, p], jj[k, p]
            if 0 <= i < ni and 0 <= j < nj:
                data[k, p] = pixels[j, i]
                weight[k, p] = 1.0
    return data, weight


@njit(cache=True, nogil=True)
def _lower_median(values):
    """The ((n − 1) // 2)-th smallest value (by selection; values is reordered)."""
    k = (len(values) - 1) // 2
    lo, hi = 0, len(values) - 1
    while lo < hi:
        pivot = values[(lo + hi) // 2]
        i, j = lo, hi
        while i <= j:
            while values[i] < pivot:
                i += 1
            while values[j] > pivot:
                j -= 1
            if i <= j:
                values[i], values[j] = values[j], values[i]
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            break
    return values[k]


@njit(cache=True, nogil=True)
def _lookup3(table, grad_u, grad_v, k, fu, fv):
    """:func:`_lookup` of the template and its two gradients at one point (shared weights)."""
    nv, nu = table.shape[1], table.shape[2]
    fu = min(max(fu, 0.0), nu - 1.000001)
    fv = min(max(fv, 0.0), nv - 1.000001)
    iu, iv = int(fu), int(fv)
    wu, wv = fu - iu, fv - iv
    w00, w01, w10, w11 = (1 - wu) * (1 - wv), wu * (1 - wv), (1 - wu) * wv, wu * wv
    t = (table[k, iv, iu] * w00 + table[k, iv, iu + 1] * w01
         + table[k, iv + 1, iu] * w10 + table[k, iv + 1, iu + 1] * w11)
    gu = (grad_u[k, iv, iu] * w00 + grad_u[k, iv, iu + 1] * w01
          + grad_u[k, iv + 1, iu] * w10 + grad_u[k, iv + 1, iu + 1] * w11)
    gv = (grad_v[k, iv, iu] * w00 + grad_v[k, iv, iu + 1] * w01
          + grad_v[k, iv + 1, iu] * w10 + grad_v[k, iv + 1, iu + 1] * w11)
    return t, gu, gv


@njit(cache=True, nogil=True)
def _gauss_newton(data, base, table, grad_u, grad_v, pu, pv, uv0, steps, reach, count, iterations):
    """Per spot: amplitude and background solved linearly, then Gauss–Newton on (centre, amplitude,
    background) with the tabulated template; air-bubble pixels (inside the tube, 3 robust σ darker
    than the model) re-judged every iteration. Returns (uv, amplitude, background, centre
    covariance (K,2,2), weights, residual variance). Spot k uses its first ``count[k]`` window pixels."""
    k_count, p_count = data.shape
    uv = uv0.copy()
    amp = np.zeros(k_count)
    bg = np.zeros(k_count)
    cov = np.zeros((k_count, 2, 2))
    weight = base.copy()
    s2 = np.zeros(k_count)
    tm = np.empty(p_count)
    tu = np.empty(p_count)
    tv = np.empty(p_count)
    res = np.empty(p_count)
    magnitudes = np.empty(p_count)
    h = np.zeros((4, 4))
    g = np.zeros(4)
    for k in range(k_count):
        n_pix = count[k]
        cu, cv = uv[k, 0], uv[k, 1]
        w = weight[k]
        a = 0.0
        b = 0.0
        for it in range(iterations + 1):
            for p in range(n_pix):
                tm[p], tu[p], tv[p] = _lookup3(table, grad_u, grad_v, k, (pu[k, p] - cu + reach[0]) / steps[0],
                                               (pv[k, p] - cv + reach[1]) / steps[1])
            if it == 0:
                a11 = a12 = a22 = b1 = b2 = 0.0
                for p in range(n_pix):
                    a11 += w[p] * tm[p] * tm[p]
                    a12 += w[p] * tm[p]
                    a22 += w[p]
                    b1 += w[p] * tm[p] * data[k, p]
                    b2 += w[p] * data[k, p]
                det = a11 * a22 - a12 * a12
                if abs(det) < 1e-12:
                    det = 1e-12
                a = (a22 * b1 - a12 * b2) / det
                b = (a11 * b2 - a12 * b1) / det
            for p in range(n_pix):
                res[p] = data[k, p] - (b + a * tm[p])
            if it >= 1:
                n = 0
                for p in range(n_pix):
                    if base[k, p] > 0:
                        magnitudes[n] = abs(res[p])
                        n += 1
                # Floored at 2 % of the amplitude so that a noise-free image keeps its pixels.
                if n == 0:   # no pixel of this spot is in the image: all its weights are 0 anyway
                    magnitudes[0] = 0.0
                scale = max(1.4826 * _lower_median(magnitudes[:max(n, 1)]), 0.02 * abs(a))
                for p in range(n_pix):
                    w[p] = 0.0 if (res[p] < -3 * scale and tm[p] > 0.2) else base[k, p]
            # Normal equations of the Jacobian (−a·∂u, −a·∂v, template, 1): the template moves
            # with the centre. Sums over pixels first, the amplitude factored out after.
            suu = suv = svv = sut = svt = su = sv = stt = st = s1 = 0.0
            ru = rv = rt = r1 = 0.0
            for p in range(n_pix):
                wp = w[p]
                if wp > 0:
                    x, y, t, r = tu[p], tv[p], tm[p], res[p]
                    suu += wp * x * x
                    suv += wp * x * y
                    svv += wp * y * y
                    sut += wp * x * t
                    svt += wp * y * t
                    su += wp * x
                    sv += wp * y
                    stt += wp * t * t
                    st += wp * t
                    s1 += wp
                    ru += wp * x * r
                    rv += wp * y * r
                    rt += wp * t * r
                    r1 += wp * r
            h[0, 0], h[0, 1], h[0, 2], h[0, 3] = a * a * suu, a * a * suv, -a * sut, -a * su
            h[1, 1], h[1, 2], h[1, 3] = a * a * svv, -a * svt, -a * sv
            h[2, 2], h[2, 3], h[3, 3] = stt, st, s1
            for i in range(4):
                h[i, i] += 1e-9
                for j in range(i):
                    h[i, j] = h[j, i]
            g[0], g[1], g[2], g[3] = -a * ru, -a * rv, rt, r1
            if it == iterations:
                break
            step = solve_small(h, g)
            shift = np.sqrt(step[0] * step[0] + step[1] * step[1])
            clamp = 0.5 / shift if shift > 0.5 else 1.0
            cu += step[0] * clamp
            cv += step[1] * clamp
            a += step[2]
            b += step[3]
        uv[k, 0], uv[k, 1] = cu, cv
        amp[k], bg[k] = a, b
        sw = 0.0
        sr = 0.0
        for p in range(n_pix):
            sw += w[p]
            sr += w[p] * res[p] * res[p]
        s2[k] = sr / max(sw - 4.0, 1.0)
        for c in range(2):
            unit = np.zeros(4)
            unit[c] = 1.0
            column = solve_small(h, unit)
            cov[k, 0, c], cov[k, 1, c] = column[0] * s2[k], column[1] * s2[k]
    return uv, amp, bg, cov, weight, s2


def fit_spots(pixels, spacing, thickness, radius, uv0, directions, iterations: int = 5,
              oversample: int = 3, mask_neighbours: bool = True, drift_px: int = 1) -> SpotFit:
    """Fit the slab profile to each spot near ``uv0`` (K,2, mm) with tube ``directions`` (K,3).

    The pixel-integrated profile of each spot is tabulated once (step 1/``oversample`` pixel) and
    interpolated at every iteration, with its gradient, for the Gauss–Newton step.
    ``mask_neighbours`` leaves out the pixels another spot reaches (skip it for a rough first fit).
    ``drift_px``: pixels the window reaches beyond each profile for the centre's move from ``uv0``
    (1 for starts from detection; 0 where a fitted pose already puts each spot).
    """
    pixels = np.asarray(pixels, float)
    uv = np.array(uv0, float)
    spots = _Spots(uv, spacing, thickness, radius, directions, oversample, drift_px)
    data, weight = _window_pixels(pixels, spots.ii, spots.jj, spots.count)
    inside = weight > 0
    if mask_neighbours:
        weight = _without_neighbours(spots.table, spots.pu, spots.pv, uv, spots.steps, spots.reach, weight, spots.count,
                                     spots.reach_mm)
    uv, amp, bg, cov, weight, s2 = _gauss_newton(data, weight, spots.table, spots.grad_u, spots.grad_v, spots.pu,
                                                    spots.pv, uv, spots.steps, spots.reach, spots.count, iterations)
    return SpotFit(uv, cov, amp, bg, np.sqrt(s2), (inside & (weight == 0)).sum(1))
