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


def _geometry(directions, radius, thickness, eps):
    d = np.asarray(directions, float)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    dz = np.maximum(np.abs(d[:, 2]), 0.15)
    dxy = np.hypot(d[:, 0], d[:, 1])
    e = np.where(dxy[:, None] > 1e-9, d[:, :2] / np.maximum(dxy, 1e-12)[:, None], np.array([1.0, 0.0]))
    f = np.c_[-e[:, 1], e[:, 0]]
    hscale = radius / dz
    length = np.maximum(thickness * dxy / dz, eps)
    extent = hscale + 0.5 * length
    return e, f, hscale, length, extent


@njit(cache=True, nogil=True)
def _pixel_templates(e, f, hscale, length, radius, spacing, reach_px, oversample):
    """Each spot's pixel-integrated profile tabulated on a grid of offsets (pixel centre − spot
    centre) with step spacing/oversample over ±reach_px pixels: (templates (K,N,N), steps).
    Each entry averages the point profile (the module docstring's formula) over the oversample²
    cells of one pixel-sized box."""
    du, dv = spacing[0] / oversample, spacing[1] / oversample
    n = 2 * reach_px * oversample + 1                              # offsets m·step − reach
    k_count = len(e)
    out = np.zeros((k_count, n, n))
    m = n + oversample - 1
    point = np.empty((m, m))
    for k in range(k_count):
        half = 0.5 * length[k]
        for jv in range(m):
            y = (jv + 0.5 - oversample / 2) * dv - reach_px * spacing[1]
            for iu in range(m):
                x = (iu + 0.5 - oversample / 2) * du - reach_px * spacing[0]
                a = x * e[k, 0] + y * e[k, 1]
                b = x * f[k, 0] + y * f[k, 1]
                q = 1.0 - (b / radius) ** 2
                h = hscale[k] * np.sqrt(q) if q > 0 else 0.0
                ov = min(a + h, half) - max(a - h, -half)
                point[jv, iu] = ov / length[k] if ov > 0 else 0.0
        # Box average by separable running sums: along u, then along v.
        rows = np.zeros((m, n))
        for jv in range(m):
            acc = 0.0
            for iu in range(oversample):
                acc += point[jv, iu]
            rows[jv, 0] = acc
            for iu in range(1, n):
                acc += point[jv, iu + oversample - 1] - point[jv, iu - 1]
                rows[jv, iu] = acc
        for iu in range(n):
            acc = 0.0
            for jv in range(oversample):
                acc += rows[jv, iu]
            out[k, 0, iu] = acc / (oversample * oversample)
            for jv in range(1, n):
                acc += rows[jv + oversample - 1, iu] - rows[jv - 1, iu]
                out[k, jv, iu] = acc / (oversample * oversample)
    return out, (du, dv)


class _Spots:
    """Tabulated templates of K spots and the pixel windows around their starting centres."""

    def __init__(self, uv, spacing, thickness, radius, directions, oversample):
        eps = min(spacing) / oversample
        e, f, hscale, length, extent = _geometry(directions, radius, thickness, eps)
        half_px = int(np.ceil(extent.max() / min(spacing))) + 1
        reach_px = half_px + 1
        self.table, self.steps = _pixel_templates(e, f, hscale, length, float(radius), np.asarray(spacing, float),
                                                  reach_px, oversample)
        self.steps = np.array(self.steps, float)
        self.reach = np.array([reach_px * spacing[0], reach_px * spacing[1]], float)
        ci = np.round(uv[:, 0] / spacing[0]).astype(int)
        cj = np.round(uv[:, 1] / spacing[1]).astype(int)
        off = np.arange(-half_px, half_px + 1)
        gj, gi = np.meshgrid(off, off, indexing="ij")
        self.ii = ci[:, None] + gi.ravel()[None]
        self.jj = cj[:, None] + gj.ravel()[None]
        self.pu, self.pv = self.ii * float(spacing[0]), self.jj * float(spacing[1])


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
def _gradients(table, du, dv):
    """∂/∂u and ∂/∂v of each (K,Nv,Nu) table: central differences inside, one-sided at the
    edges (as numpy.gradient)."""
    k_count, nv, nu = table.shape
    gu = np.empty_like(table)
    gv = np.empty_like(table)
    for k in range(k_count):
        for j in range(nv):
            gu[k, j, 0] = (table[k, j, 1] - table[k, j, 0]) / du
            gu[k, j, nu - 1] = (table[k, j, nu - 1] - table[k, j, nu - 2]) / du
            for i in range(1, nu - 1):
                gu[k, j, i] = (table[k, j, i + 1] - table[k, j, i - 1]) / (2 * du)
        for i in range(nu):
            gv[k, 0, i] = (table[k, 1, i] - table[k, 0, i]) / dv
            gv[k, nv - 1, i] = (table[k, nv - 1, i] - table[k, nv - 2, i]) / dv
            for j in range(1, nv - 1):
                gv[k, j, i] = (table[k, j + 1, i] - table[k, j - 1, i]) / (2 * dv)
    return gu, gv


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
def _without_neighbours(table, pu, pv, uv, steps, reach, weight):
    """Pixels a neighbouring spot reaches belong to it, not to this window's spot."""
    k_count, p_count = pu.shape
    out = weight.copy()
    for k in range(k_count):
        for j in range(k_count):
            if j == k:
                continue
            for p in range(p_count):
                if out[k, p] > 0 and _lookup(table, j, (pu[k, p] - uv[j, 0] + reach[0]) / steps[0],
                                             (pv[k, p] - uv[j, 1] + reach[1]) / steps[1]) > 0.02:
                    out[k, p] = 0.0
    return out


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
def _gauss_newton(data, base, table, grad_u, grad_v, pu, pv, uv0, steps, reach, iterations):
    """Per spot: amplitude and background solved linearly, then Gauss–Newton on (centre, amplitude,
    background) with the tabulated template; air-bubble pixels (inside the tube, 3 robust σ darker
    than the model) re-judged every iteration. Returns (uv, amplitude, background, normal matrices,
    weights, residual variance)."""
    k_count, p_count = data.shape
    uv = uv0.copy()
    amp = np.zeros(k_count)
    bg = np.zeros(k_count)
    normal = np.zeros((k_count, 4, 4))
    weight = base.copy()
    s2 = np.zeros(k_count)
    tm = np.empty(p_count)
    tu = np.empty(p_count)
    tv = np.empty(p_count)
    res = np.empty(p_count)
    for k in range(k_count):
        cu, cv = uv[k, 0], uv[k, 1]
        w = base[k].copy()
        a = 0.0
        b = 0.0
        h = np.zeros((4, 4))
        for it in range(iterations + 1):
            for p in range(p_count):
                fu = (pu[k, p] - cu + reach[0]) / steps[0]
                fv = (pv[k, p] - cv + reach[1]) / steps[1]
                tm[p] = _lookup(table, k, fu, fv)
                tu[p] = _lookup(grad_u, k, fu, fv)
                tv[p] = _lookup(grad_v, k, fu, fv)
            if it == 0:
                a11 = a12 = a22 = b1 = b2 = 0.0
                for p in range(p_count):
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
            for p in range(p_count):
                res[p] = data[k, p] - (b + a * tm[p])
            if it >= 1:
                n_in = 0
                for p in range(p_count):
                    if base[k, p] > 0:
                        n_in += 1
                magnitudes = np.zeros(max(n_in, 1))
                n = 0
                for p in range(p_count):
                    if base[k, p] > 0:
                        magnitudes[n] = abs(res[p])
                        n += 1
                # Floored at 2 % of the amplitude so that a noise-free image keeps its pixels.
                scale = max(1.4826 * _lower_median(magnitudes), 0.02 * abs(a))
                for p in range(p_count):
                    w[p] = 0.0 if (res[p] < -3 * scale and tm[p] > 0.2) else base[k, p]
            h = np.zeros((4, 4))
            g = np.zeros(4)
            jac = np.empty(4)
            for p in range(p_count):
                if w[p] > 0:
                    # The template moves with the centre: d(model)/d(centre) = −amplitude · ∇template.
                    jac[0], jac[1], jac[2], jac[3] = -a * tu[p], -a * tv[p], tm[p], 1.0
                    for i in range(4):
                        g[i] += w[p] * jac[i] * res[p]
                        for j in range(4):
                            h[i, j] += w[p] * jac[i] * jac[j]
            for i in range(4):
                h[i, i] += 1e-9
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
        normal[k] = h
        weight[k] = w
        sw = 0.0
        sr = 0.0
        for p in range(p_count):
            sw += w[p]
            sr += w[p] * res[p] * res[p]
        s2[k] = sr / max(sw - 4.0, 1.0)
    return uv, amp, bg, normal, weight, s2


def fit_spots(pixels, spacing, thickness, radius, uv0, directions, iterations: int = 5,
              oversample: int = 3, mask_neighbours: bool = True) -> SpotFit:
    """Fit the slab profile to each spot near ``uv0`` (K,2, mm) with tube ``directions`` (K,3).

    The pixel-integrated profile of each spot is tabulated once (step 1/``oversample`` pixel) and
    interpolated at every iteration, with its gradient, for the Gauss–Newton step.
    ``mask_neighbours`` leaves out the pixels another spot reaches (skip it for a rough first fit).
    """
    pixels = np.asarray(pixels, float)
    uv = np.array(uv0, float)
    spots = _Spots(uv, spacing, thickness, radius, directions, oversample)
    ii, jj = spots.ii, spots.jj
    inside = (ii >= 0) & (ii < pixels.shape[1]) & (jj >= 0) & (jj < pixels.shape[0])
    data = np.where(inside, pixels[np.clip(jj, 0, pixels.shape[0] - 1), np.clip(ii, 0, pixels.shape[1] - 1)], 0.0)
    weight = inside.astype(float)
    if mask_neighbours:
        weight = _without_neighbours(spots.table, spots.pu, spots.pv, uv, spots.steps, spots.reach, weight)
    grad_u, grad_v = _gradients(spots.table, spots.steps[0], spots.steps[1])
    uv, amp, bg, normal, weight, s2 = _gauss_newton(data, weight, spots.table, grad_u, grad_v, spots.pu, spots.pv,
                                                    uv, spots.steps, spots.reach, iterations)
    cov = np.linalg.inv(normal)[:, :2, :2] * s2[:, None, None]
    return SpotFit(uv, cov, amp, bg, np.sqrt(s2), (inside & (weight == 0)).sum(1))
