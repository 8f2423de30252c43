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


def _pixel_templates(e, f, hscale, length, radius, spacing, reach_px, oversample):
    """Each spot's pixel-integrated profile tabulated on a grid of offsets (pixel centre − spot
    centre) with step spacing/oversample over ±reach_px pixels: (templates (K,Nv,Nu), steps)."""
    si, sj = spacing
    du, dv = si / oversample, sj / oversample
    n = 2 * reach_px * oversample + 1                              # offsets m·step − reach
    # Point samples at the centres of the fine cells that make up each pixel-sized box.
    xs = (np.arange(n + oversample - 1) + 0.5 - oversample / 2) * du - reach_px * si
    ys = (np.arange(n + oversample - 1) + 0.5 - oversample / 2) * dv - reach_px * sj
    point, _ = _profile(np.broadcast_to(xs[None, None, :], (len(e), len(ys), len(xs))).reshape(len(e), -1, 1),
                        np.broadcast_to(ys[None, :, None], (len(e), len(ys), len(xs))).reshape(len(e), -1, 1),
                        e, f, hscale, length, radius, False)
    point = point.reshape(len(e), len(ys), len(xs))
    c = np.cumsum(np.pad(point, ((0, 0), (1, 0), (1, 0))), axis=1).cumsum(axis=2)
    box = (c[:, oversample:, oversample:] - c[:, :-oversample, oversample:] - c[:, oversample:, :-oversample]
           + c[:, :-oversample, :-oversample]) / oversample ** 2
    return box, (du, dv)


def _bilinear(tables, ou, ov, steps, reach):
    """Values of each (K,Nv,Nu) table at offsets (ou, ov) (K,P), with clamping at the border."""
    k, nv, nu = tables[0].shape
    fu = np.clip((ou + reach[0]) / steps[0], 0, nu - 1.000001)
    fv = np.clip((ov + reach[1]) / steps[1], 0, nv - 1.000001)
    iu, iv = fu.astype(int), fv.astype(int)
    wu, wv = fu - iu, fv - iv
    base = (np.arange(k)[:, None] * nv + iv) * nu + iu
    out = []
    for t in tables:
        flat = t.reshape(-1)
        top = flat[base] * (1 - wu) + flat[base + 1] * wu
        bot = flat[base + nu] * (1 - wu) + flat[base + nu + 1] * wu
        out.append(top * (1 - wv) + bot * wv)
    return out


def fit_spots(pixels, spacing, thickness, radius, uv0, directions, iterations: int = 5,
              oversample: int = 3) -> SpotFit:
    """Fit the slab profile to each spot near ``uv0`` (K,2, mm) with tube ``directions`` (K,3).

    The pixel-integrated profile of each spot is tabulated once (step 1/``oversample`` pixel) and
    interpolated at every iteration, with its gradient, for the Gauss–Newton step.
    """
    pixels = np.asarray(pixels, float)
    uv = np.array(uv0, float)
    k = len(uv)
    si, sj = spacing
    eps = min(spacing) / oversample
    e, f, hscale, length, extent = _geometry(directions, radius, thickness, eps)
    half_px = int(np.ceil(extent.max() / min(spacing))) + 1
    reach_px = half_px + 1
    table, steps = _pixel_templates(e, f, hscale, length, radius, spacing, reach_px, oversample)
    grad_u = np.gradient(table, steps[0], axis=2)
    grad_v = np.gradient(table, steps[1], axis=1)
    reach = (reach_px * si, reach_px * sj)
    ci = np.round(uv[:, 0] / si).astype(int)
    cj = np.round(uv[:, 1] / sj).astype(int)
    off = np.arange(-half_px, half_px + 1)
    gj, gi = np.meshgrid(off, off, indexing="ij")
    ii = ci[:, None] + gi.ravel()[None]
    jj = cj[:, None] + gj.ravel()[None]
    pu, pv = ii * si, jj * sj
    inside = (ii >= 0) & (ii < pixels.shape[1]) & (jj >= 0) & (jj < pixels.shape[0])
    data = np.where(inside, pixels[np.clip(jj, 0, pixels.shape[0] - 1), np.clip(ii, 0, pixels.shape[1] - 1)], 0.0)
    weight = inside.astype(float)
    amp = bg = None
    for it in range(iterations + 1):
        tmpl, tu, tv = _bilinear((table, grad_u, grad_v), pu - uv[:, :1], pv - uv[:, 1:], steps, reach)
        if amp is None:
            # Amplitude and background enter linearly: solve them before the first centre step.
            a11, a12, a22 = (weight * tmpl * tmpl).sum(1), (weight * tmpl).sum(1), weight.sum(1)
            b1, b2 = (weight * tmpl * data).sum(1), (weight * data).sum(1)
            det = a11 * a22 - a12 * a12
            det = np.where(np.abs(det) > 1e-12, det, 1e-12)
            amp, bg = (a22 * b1 - a12 * b2) / det, (a11 * b2 - a12 * b1) / det
        res = data - (bg[:, None] + amp[:, None] * tmpl)
        if it == 2:
            s = np.sqrt((weight * res * res).sum(1) / np.maximum(weight.sum(1) - 4, 1))
            weight = np.where((res < -4 * s[:, None]) & (tmpl > 0.3), 0.0, weight)
        # The template moves with the centre: d(model)/d(centre) = −amplitude · ∇template.
        jac = np.stack([-amp[:, None] * tu, -amp[:, None] * tv, tmpl, np.ones_like(tmpl)], axis=-1)
        h = np.einsum("kpa,kpb->kab", jac * weight[..., None], jac) + 1e-9 * np.eye(4)
        if it == iterations:
            break
        step = np.linalg.solve(h, np.einsum("kpa,kp->ka", jac * weight[..., None], res)[..., None])[..., 0]
        shift = np.linalg.norm(step[:, :2], axis=1)
        scale = np.where(shift > 0.5, 0.5 / np.maximum(shift, 1e-12), 1.0)
        uv += step[:, :2] * scale[:, None]
        amp = amp + step[:, 2]
        bg = bg + step[:, 3]
    s2 = (weight * res * res).sum(1) / np.maximum(weight.sum(1) - 4, 1)
    cov = np.linalg.inv(h)[:, :2, :2] * s2[:, None, None]
    return SpotFit(uv, cov, amp, bg, np.sqrt(s2), (inside & (weight == 0)).sum(1))
