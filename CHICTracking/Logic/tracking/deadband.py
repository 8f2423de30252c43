"""When a correction is nothing to correct: the deadband before the robot.

A pose carries its covariance (``RegistrationResult.covariance``, or the fused pose's,
``tracking.pose_fusion``): 6x6 over a right perturbation in the fiducial frame F (rotation vector
rad, translation mm; ``core.pose_covariance``). The correction ``C = inv(FiducialToScanner) ·
TargetToScanner`` moves by ``rigid(exp(−ξθ), −ξt)`` when the pose moves by ξ, so its parts — the
rotation vector r (rad) and the translation t (mm) of C, both in F — have the covariance
``J Σ Jᵀ`` with ``J = [[−I, 0], [[t]×, −I]]`` (`correction_covariance`).

Each part is judged on its own (`Deadband.check`); a part is *nothing to correct* when

* it lies within `sigma` standard deviations of zero: ``tᵀ (Σ_t + m_t² I)⁻¹ t ≤ sigma²`` (and
  the same for r), where Σ_t is the correction's covariance and m_t the robot's resolution
  `min_step_mm` taken as its 1-σ per axis — what a move leaves the robot off by however precise the
  command (robot-sim's `MotionModel` noise: 0.05 mm, 0.05° per axis on every move). A correction
  within that is as likely to make the frame worse as better; or
* it is smaller than the robot's resolution: ``|t| < min_step_mm`` (``angle < min_step_deg``).

The correction is *held* when both parts are nothing to correct; otherwise it goes to the robot
through every other gate, unchanged. Without a covariance (a registrar that gives none) the
pose's part of Σ is zero and only the robot's resolution counts.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.correction import Correction, Gate, GateVerdict
from ..core.errors import ConfigurationError
from ..core.transforms import skew


def correction_covariance(correction: Correction, pose_covariance) -> np.ndarray:
    """The 6x6 covariance of the correction's (rotation vector rad, translation mm), both in F, for
    a pose covariance over a right perturbation in F (module docstring; first order, exact at C = I)."""
    jac = -np.eye(6)
    jac[3:, :3] = skew(np.asarray(correction.translation_mm, float))
    return jac @ np.asarray(pose_covariance, float) @ jac.T


@dataclass(frozen=True)
class DeadbandVerdict:
    """A correction judged by the deadband: ``held`` (nothing to correct), its size
    (``distance_mm``, ``angle_deg``) and how many standard deviations each part lies from zero
    (``translation_sigmas``, ``rotation_sigmas``: √(xᵀ(Σ + m²I)⁻¹x), the robot's resolution in Σ)."""
    held: bool
    distance_mm: float
    angle_deg: float
    translation_sigmas: float
    rotation_sigmas: float
    limits: Deadband

    @property
    def text(self) -> str:
        """The figures, for CHICStatus: ``0.04 mm (1.2σ), 0.03° (0.6σ)``."""
        return (f"{self.distance_mm:.3f} mm ({self.translation_sigmas:.1f}σ), "
                f"{self.angle_deg:.3f}° ({self.rotation_sigmas:.1f}σ)")

    def gate(self) -> GateVerdict:
        """The ``deadband`` gate's verdict: ok means the correction goes out."""
        if not self.held:
            return GateVerdict(Gate.DEADBAND, True)
        d = self.limits
        return GateVerdict(Gate.DEADBAND, False, f"within tolerance: {self.text}; deadband {d.sigma:g}σ, robot "
                                              f"resolution {d.min_step_mm:g} mm, {d.min_step_deg:g}°")


@dataclass(frozen=True)
class Deadband:
    """The deadband (module docstring): `sigma` standard deviations, the robot's resolution
    `min_step_mm` (mm, 1-σ per axis) and `min_step_deg` (degrees, 1-σ per axis)."""
    sigma: float = 3.0
    min_step_mm: float = 0.05
    min_step_deg: float = 0.05

    def __post_init__(self):
        if not min(self.sigma, self.min_step_mm, self.min_step_deg) >= 0:
            raise ConfigurationError(f"deadband {self.sigma:g} sigma, robot resolution {self.min_step_mm:g} mm, "
                                     f"{self.min_step_deg:g} deg: none may be negative")

    def check(self, correction: Correction, pose_covariance=None) -> DeadbandVerdict:
        """The deadband's verdict on `correction` for the covariance of the pose it was computed
        from (None: none known)."""
        cov = (np.zeros((6, 6)) if pose_covariance is None
               else correction_covariance(correction, pose_covariance))
        resolution_rad = np.radians(self.min_step_deg)
        rotation = np.radians(np.asarray(correction.rotation_vector_deg, float))
        translation = np.asarray(correction.translation_mm, float)
        r_sigmas = _sigmas(rotation, cov[:3, :3] + resolution_rad ** 2 * np.eye(3))
        t_sigmas = _sigmas(translation, cov[3:, 3:] + self.min_step_mm ** 2 * np.eye(3))
        still_t = t_sigmas <= self.sigma or correction.distance_mm < self.min_step_mm
        still_r = r_sigmas <= self.sigma or correction.angle_deg < self.min_step_deg
        return DeadbandVerdict(bool(still_t and still_r), float(correction.distance_mm), float(correction.angle_deg),
                               t_sigmas, r_sigmas, self)


def _sigmas(x, cov) -> float:
    """√(xᵀ cov⁻¹ x): how many standard deviations `x` lies from zero (a zero resolution and no
    covariance leave cov singular: a floor of 1e-12, i.e. 1 µm or 1 µrad, keeps it invertible)."""
    cov = cov + 1e-12 * np.eye(len(x))
    return float(np.sqrt(max(float(x @ np.linalg.solve(cov, x)), 0.0)))
