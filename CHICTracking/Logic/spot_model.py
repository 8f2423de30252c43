"""The slab profile of a tube spot, and its least-squares fit to the pixels (the accurate centroid).

A tube of radius R whose axis has unit direction ``d`` in the plane frame (x, y in the image
plane, z along the normal) meets the plane z = w in an ellipse of semi-axes R/|d_z| (along the
in-plane projection ``e`` of d) and R (along ``f`` ⟂ e), centred at c + (d_xy/d_z)·w. Averaged
through a rectangular slab of thickness T, the fraction of the slab inside the tube at an in-plane
point (a, b) (coordinates along e, f relative to c) is

    overlap([a − h(b), a + h(b)], [−L/2, L/2]) / L,   h(b) = (R/|d_z|)·√(1 − b²/R²),
    L = T·|d_xy|/|d_z|,

which is continuous in the centre c; L is floored at the sub-sample spacing so a perpendicular
cut stays continuous too. Each pixel averages ``subsample``² such points. The fit adjusts, per spot,
the centre (2), amplitude and background by Gauss–Newton on all spots at once, drops pixels far
darker than the model inside the tube (air bubbles) after two iterations, and returns the centre
covariance from the Jacobian and the residual variance. All lengths in mm, plane frame.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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


def _profile(du, dv, e, f, hscale, length, radius, derivative: bool):
    """Slab profile at offsets (du, dv) from the centres, shapes (K, P, S); optionally d/dc."""
    a = du * e[:, 0, None, None] + dv * e[:, 1, None, None]
    b = du * f[:, 0, None, None] + dv * f[:, 1, None, None]
    q = np.clip(1.0 - (b / radius) ** 2, 0.0, None)
    h = hscale[:, None, None] * np.sqrt(q)
    half = 0.5 * length[:, None, None]
    hi_in = a + h < half
    lo_in = a - h > -half
    ov = np.minimum(a + h, half) - np.maximum(a - h, -half)
    pos = ov > 0
    val = np.where(pos, ov, 0.0) / length[:, None, None]
    if not derivative:
        return val.mean(axis=2), None
    dov_da = np.where(pos, hi_in.astype(float) - lo_in, 0.0)
    dov_dh = np.where(pos, hi_in.astype(float) + lo_in, 0.0)
    dh_db = np.where(q > 0, -hscale[:, None, None] * (b / radius ** 2) / np.sqrt(np.maximum(q, 1e-3)), 0.0)
    g_b = dov_dh * dh_db
    # a and b fall as the centre moves along e and f respectively.
    dcu = -(dov_da * e[:, 0, None, None] + g_b * f[:, 0, None, None]) / length[:, None, None]
    dcv = -(dov_da * e[:, 1, None, None] + g_b * f[:, 1, None, None]) / length[:, None, None]
    return val.mean(axis=2), np.stack([dcu.mean(axis=2), dcv.mean(axis=2)], axis=-1)


def _grid(uv, spacing, half_px, subsample):
    si, sj = spacing
    ci = np.round(uv[:, 0] / si).astype(int)
    cj = np.round(uv[:, 1] / sj).astype(int)
    off = np.arange(-half_px, half_px + 1)
    gj, gi = np.meshgrid(off, off, indexing="ij")
    ii = ci[:, None] + gi.ravel()[None]
    jj = cj[:, None] + gj.ravel()[None]
    sub = (np.arange(subsample) + 0.5) / subsample - 0.5
    sb, sa = np.meshgrid(sub, sub, indexing="ij")
    u = (ii[:, :, None] + sa.ravel()[None, None]) * si
    v = (jj[:, :, None] + sb.ravel()[None, None]) * sj
    return ii, jj, u, v


def render_spots(shape, spacing, thickness, radius, uv, directions, amplitude, background: float,
                 subsample: int = 5) -> np.ndarray:
    """Noise-free image [j, i] of the spots under the slab profile (the estimator's image model)."""
    uv = np.asarray(uv, float)
    eps = min(spacing) / subsample
    e, f, hscale, length, extent = _geometry(directions, radius, thickness, eps)
    half_px = int(np.ceil(extent.max() / min(spacing))) + 1
    ii, jj, u, v = _grid(uv, spacing, half_px, subsample)
    val, _ = _profile(u - uv[:, 0, None, None], v - uv[:, 1, None, None], e, f, hscale, length, radius, False)
    img = np.full(shape, float(background))
    ok = (ii >= 0) & (ii < shape[1]) & (jj >= 0) & (jj < shape[0])
    amp = np.broadcast_to(np.asarray(amplitude, float), (len(uv),))
    np.add.at(img, (jj[ok], ii[ok]), (amp[:, None] * val)[ok])
    return img


def fit_spots(pixels, spacing, thickness, radius, uv0, directions, iterations: int = 5,
              subsample: int = 3) -> SpotFit:
    """Fit the slab profile to each spot near ``uv0`` (K,2, mm) with tube ``directions`` (K,3)."""
    pixels = np.asarray(pixels, float)
    uv = np.array(uv0, float)
    k = len(uv)
    eps = min(spacing) / subsample
    e, f, hscale, length, extent = _geometry(directions, radius, thickness, eps)
    half_px = int(np.ceil(extent.max() / min(spacing))) + 1
    ii, jj, u, v = _grid(uv, spacing, half_px, subsample)
    inside = (ii >= 0) & (ii < pixels.shape[1]) & (jj >= 0) & (jj < pixels.shape[0])
    data = np.where(inside, pixels[np.clip(jj, 0, pixels.shape[0] - 1), np.clip(ii, 0, pixels.shape[1] - 1)], 0.0)
    weight = inside.astype(float)
    amp = np.zeros(k)
    bg = np.zeros(k)
    first = True
    for it in range(iterations):
        tmpl, dt = _profile(u - uv[:, 0, None, None], v - uv[:, 1, None, None], e, f, hscale, length, radius, True)
        if first:
            # Amplitude and background enter linearly: solve them before the first centre step.
            a11 = (weight * tmpl * tmpl).sum(1)
            a12 = (weight * tmpl).sum(1)
            a22 = weight.sum(1)
            b1 = (weight * tmpl * data).sum(1)
            b2 = (weight * data).sum(1)
            det = np.where(np.abs(a11 * a22 - a12 * a12) > 1e-12, a11 * a22 - a12 * a12, 1e-12)
            amp = (a22 * b1 - a12 * b2) / det
            bg = (a11 * b2 - a12 * b1) / det
            first = False
        model = bg[:, None] + amp[:, None] * tmpl
        res = data - model
        if it == 2:
            s = np.sqrt((weight * res * res).sum(1) / np.maximum(weight.sum(1) - 4, 1))
            weight = np.where((res < -4 * s[:, None]) & (tmpl > 0.3), 0.0, weight)
        jac = np.stack([amp[:, None] * dt[..., 0], amp[:, None] * dt[..., 1], tmpl, np.ones_like(tmpl)], axis=-1)
        jw = jac * weight[..., None]
        h = np.einsum("kpa,kpb->kab", jw, jac) + 1e-9 * np.eye(4)
        g = np.einsum("kpa,kp->ka", jw, res)
        step = np.linalg.solve(h, g[..., None])[..., 0]
        shift = np.linalg.norm(step[:, :2], axis=1)
        scale = np.where(shift > 0.5, 0.5 / np.maximum(shift, 1e-12), 1.0)
        uv += step[:, :2] * scale[:, None]
        amp += step[:, 2]
        bg += step[:, 3]
    tmpl, dt = _profile(u - uv[:, 0, None, None], v - uv[:, 1, None, None], e, f, hscale, length, radius, True)
    res = data - (bg[:, None] + amp[:, None] * tmpl)
    dof = np.maximum(weight.sum(1) - 4, 1)
    s2 = (weight * res * res).sum(1) / dof
    jac = np.stack([amp[:, None] * dt[..., 0], amp[:, None] * dt[..., 1], tmpl, np.ones_like(tmpl)], axis=-1)
    h = np.einsum("kpa,kpb->kab", jac * weight[..., None], jac) + 1e-9 * np.eye(4)
    cov = np.linalg.inv(h)[:, :2, :2] * s2[:, None, None]
    return SpotFit(uv, cov, amp, bg, np.sqrt(s2), (inside & (weight == 0)).sum(1))
