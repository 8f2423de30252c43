"""Candidate tube spots in a slice and their sub-pixel centroids (thesis §5.1.1 and better).

Candidates: a Gaussian smoothing matched to the tube size (σ = 0.35 × diameter) before any
threshold, so that SNR-10 noise leaves no false maxima; local maxima above the robust background
by ``k_sigma`` times the smoothed noise; nearby maxima (a bubble splitting a spot) merged; size
limits on the half-maximum area. Centroids: the thesis's Otsu threshold + intensity-weighted
centroid, and the thesis's 2-D Gaussian fit, both in pixel coordinates (i, j). The accurate
centroid used by the model method is the slab-profile fit in :mod:`spot_model`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy import ndimage


@dataclass(frozen=True)
class SpotCandidates:
    """Candidates: ``ij`` (N,2) pixel coordinates (i, j); ``peak`` (N,) smoothed height above the
    background; ``area_mm2`` (N,) half-maximum area."""
    ij: np.ndarray
    peak: np.ndarray
    area_mm2: np.ndarray

    def __len__(self):
        return len(self.ij)


def robust_background(pixels) -> tuple:
    """(median, 1.4826·MAD) of the image: the fiducial covers a few percent of any slice."""
    sample = pixels[::2, ::2] if pixels.size > 4096 else pixels
    # Masked images (the Z-frame reference) hold a constant outside the mask: leave it out.
    floor = sample.min()
    if np.mean(sample == floor) > 0.3 and np.any(sample != floor):
        sample = sample[sample != floor]
    med = float(np.median(sample))
    mad = float(np.median(np.abs(sample - med)))
    return med, max(1.4826 * mad, 1e-6)


def detect_spots(pixels, spacing_mm, tube_diameter_mm: float, roi=None, k_sigma: float = 7.0,
                 max_candidates: int = 40) -> SpotCandidates:
    """Candidate spots of tubes of ``tube_diameter_mm`` in ``pixels`` [j, i].

    ``spacing_mm`` = (along i, along j); ``roi`` = the ``PixelBox`` to search, or None (whole image).
    """
    pixels = np.asarray(pixels, float)
    si, sj = spacing_mm
    rad = 0.5 * tube_diameter_mm
    smooth_px = (0.35 * tube_diameter_mm / sj, 0.35 * tube_diameter_mm / si)
    sm = ndimage.gaussian_filter(pixels, smooth_px, mode="nearest", truncate=3.0)
    sbg, ssig = robust_background(sm)
    half = (max(1, int(round(0.8 * rad / sj))), max(1, int(round(0.8 * rad / si))))
    box = np.array([0, 0, pixels.shape[1], pixels.shape[0]] if roi is None else [roi.i0, roi.j0, roi.i1, roi.j1],
                   np.int64)
    jj, ii = _local_maxima(sm, sbg + k_sigma * ssig, half[0], half[1], box)
    height = sm[jj, ii] - sbg
    order = np.argsort(-height)[: 4 * max_candidates]
    jj, ii, height = jj[order], ii[order], height[order]
    # Merge maxima closer than 0.8 diameter: one tube, split by a bubble or by noise.
    pos = np.c_[ii * si, jj * sj]
    close = np.linalg.norm(pos[:, None] - pos[None], axis=-1) <= 0.8 * tube_diameter_mm
    keep: list[int] = []
    for n in range(len(ii)):
        if not close[n, keep].any():
            keep.append(n)
    jj, ii, height = jj[keep], ii[keep], height[keep]
    cents, areas = _peak_shape(sm, sbg, jj, ii, height, si, sj, 2.2 * rad)
    tube_area = np.pi * rad * rad
    ok = (areas >= 0.25 * tube_area) & (areas <= 8.0 * tube_area)
    ok_idx = np.nonzero(ok)[0][:max_candidates]
    return SpotCandidates(cents[ok_idx], height[ok_idx], areas[ok_idx])


@njit(cache=True, nogil=True)
def _local_maxima(sm, threshold, half_j, half_i, box):
    """Pixels of ``sm`` inside ``box`` (i0, j0, i1, j1) above ``threshold`` that no pixel within
    ±half (the image's own pixels at its border) exceeds: (jj, ii)."""
    nj, ni = sm.shape
    jj, ii = [], []
    for j in range(max(box[1], 0), min(box[3], nj)):
        for i in range(max(box[0], 0), min(box[2], ni)):
            v = sm[j, i]
            if not v > threshold:   # NaN is no peak either
                continue
            peak = True
            for b in range(max(j - half_j, 0), min(j + half_j + 1, nj)):
                for a in range(max(i - half_i, 0), min(i + half_i + 1, ni)):
                    if sm[b, a] > v:
                        peak = False
                        break
                if not peak:
                    break
            if peak:
                jj.append(j)
                ii.append(i)
    return np.array(jj, np.int64), np.array(ii, np.int64)


@njit(cache=True, nogil=True)
def _peak_shape(sm, background, jj, ii, height, si, sj, radius_mm):
    """Sub-pixel peaks (i, j) by a quadratic through each maximum's 3x3 neighbourhood of the
    smoothed image (the smoothing is symmetric, so a symmetric spot peaks at its centre), and the
    half-maximum area (mm²) within ``radius_mm``."""
    nj, ni = sm.shape
    n = len(jj)
    cents = np.empty((n, 2))
    areas = np.empty(n)
    hw_i, hw_j = int(np.ceil(radius_mm / si)), int(np.ceil(radius_mm / sj))
    for q in range(n):
        j, i = jj[q], ii[q]
        c0 = sm[j, i]
        left, right = sm[j, max(i - 1, 0)], sm[j, min(i + 1, ni - 1)]
        up, down = sm[max(j - 1, 0), i], sm[min(j + 1, nj - 1), i]
        di = 0.5 * (right - left) / max(2 * c0 - right - left, 1e-12)
        dj = 0.5 * (down - up) / max(2 * c0 - down - up, 1e-12)
        cents[q, 0] = i + min(max(di, -0.5), 0.5)
        cents[q, 1] = j + min(max(dj, -0.5), 0.5)
        count = 0
        for b in range(-hw_j, hw_j + 1):
            for a in range(-hw_i, hw_i + 1):
                if (a * si) ** 2 + (b * sj) ** 2 > radius_mm ** 2:
                    continue
                y, x = j + b, i + a
                if 0 <= y < nj and 0 <= x < ni and sm[y, x] - background > 0.5 * height[q]:
                    count += 1
        areas[q] = count * si * sj
    return cents, areas


def _window(pixels, ij, half_px):
    """The pixels within ``half_px`` of ``ij``, divided by their largest magnitude, and the window's
    first column and row. A centroid does not depend on the intensity scale, but the sums and the
    fit's squared residuals of intensities near 1e300 overflow to inf."""
    i, j = int(round(ij[0])), int(round(ij[1]))
    j0, j1 = max(j - half_px, 0), min(j + half_px + 1, pixels.shape[0])
    i0, i1 = max(i - half_px, 0), min(i + half_px + 1, pixels.shape[1])
    win = pixels[j0:j1, i0:i1]
    scale = float(np.max(np.abs(win))) if win.size else 0.0
    return (win / scale if scale > 0 else win), i0, j0


def centroids_otsu(pixels, candidates: SpotCandidates, half_window_px: int) -> np.ndarray:
    """Thesis centroid: Otsu threshold in a window, the component holding the peak, and the
    intensity-weighted centroid of its pixels. Returns (N,2) pixel coordinates (i, j)."""
    from skimage.filters import threshold_otsu
    out = np.zeros((len(candidates), 2))
    for n, ij in enumerate(candidates.ij):
        win, i0, j0 = _window(pixels, ij, half_window_px)
        thr = threshold_otsu(win)
        lab, _ = ndimage.label(win > thr)
        ci = min(max(int(round(ij[0])) - i0, 0), win.shape[1] - 1)
        cj = min(max(int(round(ij[1])) - j0, 0), win.shape[0] - 1)
        target = lab[cj, ci] if lab[cj, ci] else np.bincount(lab.ravel())[1:].argmax() + 1
        w = np.where(lab == target, win, 0.0)
        gj, gi = np.mgrid[0:win.shape[0], 0:win.shape[1]]
        out[n] = (i0 + (w * gi).sum() / w.sum(), j0 + (w * gj).sum() / w.sum())
    return out


def centroids_gaussian(pixels, candidates: SpotCandidates, half_window_px: int) -> np.ndarray:
    """Thesis §5.1.1: each spot's pixels fitted with a correlated 2-D Gaussian plus background
    (least squares); the Gaussian's centre is the centroid. Returns (N,2) pixel coordinates."""
    from scipy.optimize import least_squares
    start = centroids_otsu(pixels, candidates, half_window_px)
    out = np.zeros_like(start)
    for n, ij in enumerate(start):
        win, i0, j0 = _window(pixels, candidates.ij[n], half_window_px)
        gj, gi = np.mgrid[0:win.shape[0], 0:win.shape[1]]
        gi, gj, v = gi.ravel() + i0, gj.ravel() + j0, win.ravel()
        bg = float(np.percentile(v, 20))

        def resid(p, gi=gi, gj=gj, v=v):
            x0, y0, a, b, sx, sy, r = p
            dx, dy = (gi - x0) / sx, (gj - y0) / sy
            q = (dx * dx - 2 * r * dx * dy + dy * dy) / (2 * (1 - r * r))
            return a * np.exp(-q) + b - v
        p0 = [ij[0], ij[1], float(v.max() - bg), bg, 1.5, 1.5, 0.0]
        fit = least_squares(resid, p0, bounds=([-np.inf, -np.inf, 0, -np.inf, 0.3, 0.3, -0.95],
                                               [np.inf, np.inf, np.inf, np.inf, 50, 50, 0.95]), x_scale="jac")
        out[n] = fit.x[:2] if fit.success and np.hypot(*(fit.x[:2] - ij)) < half_window_px else ij
    return out
