"""The pose of a moving frame predicted a little ahead: a constant velocity over acquisition times.

While the frame moves (a correction went out, or the robot reports motion) a correction measured
on an image acts only when it reaches the robot, some tens of ms later: the pose it is computed
from is the last pose moved on by the velocity between the last two, for that latency.

Poses are FiducialToScanner (4x4, scanner RAS, mm), covariances 6x6 over a right perturbation in
the fiducial frame F (rad, mm; ``core.pose_covariance``), times acquisition times in seconds.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.pose_covariance import retract, tangent


@dataclass(frozen=True)
class TimedPose:
    """A pose, its covariance in F (None: unknown) and the acquisition time of its image (s)."""
    matrix: np.ndarray
    covariance: np.ndarray | None
    acquired_time: float


@dataclass(frozen=True)
class PredictedPose:
    """`matrix` (FiducialToScanner) predicted `horizon_s` after the latest pose's acquisition, its
    `covariance` (6x6 in F) and the velocity it assumed: `speed_mm_s` of F's origin, `turn_deg_s`."""
    matrix: np.ndarray
    covariance: np.ndarray | None
    horizon_s: float
    speed_mm_s: float
    turn_deg_s: float


def predict_constant_velocity(earlier: TimedPose, latest: TimedPose, horizon_s: float) -> PredictedPose | None:
    """`latest` moved on for `horizon_s` (s) at the velocity from `earlier` to `latest` (in F);
    None when the two are not in time order. Linear extrapolation X = latest · exp(a ν), a =
    horizon / Δt, so the covariance is (1 + a)² Σ_latest + a² Σ_earlier."""
    dt = latest.acquired_time - earlier.acquired_time
    if dt <= 0:
        return None
    velocity = tangent(earlier.matrix, latest.matrix) / dt
    a = max(float(horizon_s), 0.0) / dt
    cov = None
    if latest.covariance is not None and earlier.covariance is not None:
        cov = (1 + a) ** 2 * np.asarray(latest.covariance, float) + a ** 2 * np.asarray(earlier.covariance, float)
    return PredictedPose(retract(latest.matrix, velocity * max(float(horizon_s), 0.0)), cov, float(horizon_s),
                         float(np.linalg.norm(velocity[3:])), float(np.degrees(np.linalg.norm(velocity[:3]))))
