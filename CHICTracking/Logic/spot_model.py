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


def _profile(du, dv, e, f, hscale, length, radius):
    """Slab profile at in-plane offsets (du, dv) (K,N, mm) from each spot's centre."""
    a = du * e[:, 0, None] + dv * e[:, 1, None]
    b = du * f[:, 0, None] + dv * f[:, 1, None]
    h = hscale[:, None] * np.sqrt(np.clip(1.0 - (b / radius) ** 2, 0.0, None))
    half = 0.5 * length[:, None]
    ov = np.minimum(a + h, half) - np.maximum(a - h, -half)
    return np.where(ov > 0, ov, 0.0) / length[:, None]


def _pixel_templates(e, f, hscale, length, radius, spacing, reach_px, oversample):
    """Each spot's pixel-integrated profile tabulated on a grid of offsets (pixel centre − spot
    centre) with step spacing/oversample over ±reach_px pixels: (templates (K,Nv,Nu), steps)."""
    si, sj = spacing
    du, dv = si / oversample, sj / oversample
    n = 2 * reach_px * oversample + 1                              # offsets m·step − reach
    # Point samples at the centres of the fine cells that make up each pixel-sized box.
    xs = (np.arange(n + oversample - 1) + 0.5 - oversample / 2) * du - reach_px * si
    ys = (np.arange(n + oversample - 1) + 0.5 - oversample / 2) * dv - reach_px * sj
    gy, gx = np.meshgrid(ys, xs, indexing="ij")
    k = len(e)
    point = _profile(np.broadcast_to(gx.ravel(), (k, gx.size)), np.broadcast_to(gy.ravel(), (k, gy.size)),
                     e, f, hscale, length, radius).reshape(k, len(ys), len(xs))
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


class _Spots:
    """Tabulated templates of K spots and the pixel windows around their starting centres."""

    def __init__(self, uv, spacing, thickness, radius, directions, oversample):
        self.spacing = spacing
        eps = min(spacing) / oversample
        e, f, hscale, length, extent = _geometry(directions, radius, thickness, eps)
        half_px = int(np.ceil(extent.max() / min(spacing))) + 1
        reach_px = half_px + 1
        self.table, self.steps = _pixel_templates(e, f, hscale, length, radius, spacing, reach_px, oversample)
        self.reach = (reach_px * spacing[0], reach_px * spacing[1])
        ci = np.round(uv[:, 0] / spacing[0]).astype(int)
        cj = np.round(uv[:, 1] / spacing[1]).astype(int)
        off = np.arange(-half_px, half_px + 1)
        gj, gi = np.meshgrid(off, off, indexing="ij")
        self.ii = ci[:, None] + gi.ravel()[None]
        self.jj = cj[:, None] + gj.ravel()[None]

    def values(self, uv, tables=None):
        return _bilinear(tables or (self.table,), self.ii * self.spacing[0] - uv[:, :1],
                         self.jj * self.spacing[1] - uv[:, 1:], self.steps, self.reach)


def render_spots(shape, spacing, thickness, radius, uv, directions, amplitude, background: float,
                 oversample: int = 5) -> np.ndarray:
    """Noise-free image [j, i] of the spots under the slab profile (the estimator's image model)."""
    uv = np.asarray(uv, float)
    spots = _Spots(uv, spacing, thickness, radius, directions, oversample)
    (val,) = spots.values(uv)
    img = np.full(shape, float(background))
    ok = (spots.ii >= 0) & (spots.ii < shape[1]) & (spots.jj >= 0) & (spots.jj < shape[0])
    amp = np.broadcast_to(np.asarray(amplitude, float), (len(uv),))
    np.add.at(img, (spots.jj[ok], spots.ii[ok]), (amp[:, None] * val)[ok])
    return img


def _without_neighbours(spots, uv, weight):
    """Pixels a neighbouring spot reaches belong to it, not to this window's spot: every spot's
    template evaluated over every window at once, (K spots, K windows × P pixels)."""
    k, p = spots.ii.shape
    every_u = np.broadcast_to((spots.ii * spots.spacing[0]).ravel(), (k, k * p)) - uv[:, :1]
    every_v = np.broadcast_to((spots.jj * spots.spacing[1]).ravel(), (k, k * p)) - uv[:, 1:]
    reach = _bilinear((spots.table,), every_u, every_v, spots.steps, spots.reach)[0].reshape(k, k, p)
    reach[np.arange(k), np.arange(k)] = 0.0
    return np.where((reach > 0.02).any(axis=0), 0.0, weight)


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
    tables = (spots.table, np.gradient(spots.table, spots.steps[0], axis=2), np.gradient(spots.table, spots.steps[1], axis=1))
    ii, jj = spots.ii, spots.jj
    inside = (ii >= 0) & (ii < pixels.shape[1]) & (jj >= 0) & (jj < pixels.shape[0])
    data = np.where(inside, pixels[np.clip(jj, 0, pixels.shape[0] - 1), np.clip(ii, 0, pixels.shape[1] - 1)], 0.0)
    weight = inside.astype(float)
    if mask_neighbours:
        weight = _without_neighbours(spots, uv, weight)
    base = weight.copy()
    amp = bg = None
    for it in range(iterations + 1):
        tmpl, tu, tv = spots.values(uv, tables)
        if amp is None:
            # Amplitude and background enter linearly: solve them before the first centre step.
            a11, a12, a22 = (weight * tmpl * tmpl).sum(1), (weight * tmpl).sum(1), weight.sum(1)
            b1, b2 = (weight * tmpl * data).sum(1), (weight * data).sum(1)
            det = a11 * a22 - a12 * a12
            det = np.where(np.abs(det) > 1e-12, det, 1e-12)
            amp, bg = (a22 * b1 - a12 * b2) / det, (a11 * b2 - a12 * b1) / det
        res = data - (bg[:, None] + amp[:, None] * tmpl)
        if it >= 1:
            # Air bubbles: pixels inside the tube far darker than the model, judged against a
            # robust noise scale the bubble itself cannot inflate; re-judged every iteration.
            ordered = np.sort(np.where(base > 0, np.abs(res), np.inf), axis=1)
            mid = np.maximum(base.sum(1).astype(int) - 1, 0) // 2
            scale = 1.4826 * ordered[np.arange(len(uv)), mid][:, None]
            weight = np.where((res < -3 * scale) & (tmpl > 0.2), 0.0, base)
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
