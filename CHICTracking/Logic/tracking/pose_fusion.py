"""Successive poses of one still frame fused into one: a recursive estimate on SE(3).

Poses are FiducialToScanner (4x4, scanner RAS, mm); covariances are 6x6 over a right perturbation
in the fiducial frame F (rotation vector rad, translation mm; ``core.pose_covariance``), which is
the same whatever slice plane a pose was measured in, so slices in different planes fuse alike.
Times are acquisition times (s since the epoch).

The estimate is X with the information Λ = Σᵢ Σᵢ⁻¹ of the slices it holds. A new pose Z (covariance
Σ_Z) is compared in the tangent space at X: ν = tangent(X, Z) (``core.pose_covariance.tangent``).

* χ² test: when νᵀ(Σ_X + Σ_Z)⁻¹ν exceeds `CHI2_RESET` (the 1 − 10⁻³ quantile of χ²(6), 22.46) the
  pose disagrees with the estimate (the frame moved, a bad slice): the estimate starts again from Z
  and the update says so (`FusionUpdate.outlier`). When one part agrees — the rotation's 3-dof test
  (ν_rᵀ S_rr⁻¹ ν_r against `CHI2_PART`, χ²(3) at 1 − 10⁻³, 16.27) passes while the translation's
  fails, or the other way round — that part of the estimate is kept (`FusionUpdate.kept`): a frame
  knocked or drifting along a line still turns as it did, and its rotation stays known from every
  slice; the estimate restarts from Z with the information of the kept part only as its prior.
* Otherwise Λ' = Λ + Σ_Z⁻¹ and X' = X · exp(Λ'⁻¹ Σ_Z⁻¹ ν): the information-weighted mean of the
  poses in the tangent space at the current estimate.

The fused covariance is Σ_X = (1 − β²) Λ⁻¹ + β² Σ_Z, with β = `SYSTEMATIC_SHARE` (0.15): the
part of one slice's error that is not noise but repeats in the next slice of a still frame in the
same plane (the registration's own bias at a fixed pose: over 6 random poses × 80 seeded slices
each, its RMS over poses is 0.10 of a slice's standard error per axis with the unbiased renderer,
``SimulationOptions.jitter``, and 0.15 with the fixed sub-sample grid). One slice keeps its own
covariance; without the share the standard errors would shrink as 1/√n for ever while the error
stops at that bias, and the χ² test would throw out slices whose only fault is to share it. A
still frame of 30 slices is thus known to √(0.98/30 + β²) = 0.24 of one slice's standard error.

The fused pose is published as `FUSED_NAME`, FiducialToScannerFused: FiducialToScanner, fused.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2 as chi2_dist

from ..core.pose_covariance import retract, tangent

# The fused pose's name (the transform, the Slicer node, the page); OpenIGTLink carries its first
# 20 bytes (``igtl.device_name.DeviceName.cut``).
FUSED_NAME = "FiducialToScannerFused"
CHI2_RESET = float(chi2_dist.isf(1e-3, 6))
CHI2_PART = float(chi2_dist.isf(1e-3, 3))
SYSTEMATIC_SHARE = 0.15
_PARTS = {"rotation": slice(0, 3), "translation": slice(3, 6)}


@dataclass(frozen=True)
class FusedPose:
    """The fused estimate: `matrix` (FiducialToScanner), its `covariance` (6x6 in F, the systematic
    share included), the `information` of the slices fused (6x6, their Σᵢ⁻¹ summed), how many
    `slices`, and the acquisition times of the first and the latest (s)."""
    matrix: np.ndarray
    covariance: np.ndarray
    information: np.ndarray
    slices: int
    first_time: float
    last_time: float


@dataclass(frozen=True)
class FusionUpdate:
    """One pose fused: the new estimate `fused`; `outlier` when the χ² test threw the old estimate
    away (the new one holds this pose alone, but for the part `kept`: "rotation", "translation" or
    ""); `chi2` the test's statistic (None: nothing to test against)."""
    fused: FusedPose
    outlier: bool = False
    chi2: float | None = None
    kept: str = ""


def start_fusion(pose, covariance, acquired_time: float) -> FusedPose:
    """An estimate holding one pose (FiducialToScanner, its 6x6 covariance in F)."""
    cov = np.asarray(covariance, float)
    return FusedPose(np.asarray(pose, float).copy(), cov.copy(), np.linalg.inv(cov), 1,
                     float(acquired_time), float(acquired_time))


def fuse(estimate: FusedPose, pose, covariance, acquired_time: float) -> FusionUpdate:
    """`estimate` with one more pose of the same still frame (module docstring)."""
    cov = np.asarray(covariance, float)
    innovation = tangent(estimate.matrix, pose)
    spread = estimate.covariance + cov
    chi2 = float(innovation @ np.linalg.solve(spread, innovation))
    if chi2 <= CHI2_RESET:
        return FusionUpdate(_updated(estimate, estimate.information, innovation, cov, estimate.slices + 1,
                                     estimate.first_time, acquired_time), chi2=chi2)
    kept = _agreeing_part(innovation, spread)
    if not kept:
        return FusionUpdate(start_fusion(pose, cov, acquired_time), outlier=True, chi2=chi2)
    part = _PARTS[kept]
    prior = np.zeros((6, 6))
    prior[part, part] = np.linalg.inv(np.linalg.inv(estimate.information)[part, part])
    return FusionUpdate(_updated(estimate, prior, innovation, cov, 1, acquired_time, acquired_time),
                        outlier=True, chi2=chi2, kept=kept)


def _updated(estimate: FusedPose, prior, innovation, cov, slices: int, first_time, acquired_time) -> FusedPose:
    """`estimate` moved to the information-weighted mean of its `prior` information (at the estimate)
    and the new pose (at `innovation`, covariance `cov`)."""
    weight = np.linalg.inv(cov)
    information = prior + weight
    step = np.linalg.solve(information, weight @ innovation)
    share = SYSTEMATIC_SHARE ** 2
    return FusedPose(retract(estimate.matrix, step), (1 - share) * np.linalg.inv(information) + share * cov,
                     information, slices, float(first_time), float(acquired_time))


def _agreeing_part(innovation, spread) -> str:
    """The one part ("rotation", "translation") whose own 3-dof χ² test passes when the other's
    fails; "" when both or neither pass."""
    passes = {name: float(innovation[p] @ np.linalg.solve(spread[p, p], innovation[p])) <= CHI2_PART
              for name, p in _PARTS.items()}
    agreeing = [name for name, ok in passes.items() if ok]
    return agreeing[0] if len(agreeing) == 1 else ""
