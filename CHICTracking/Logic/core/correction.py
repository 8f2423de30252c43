"""The robot correction ``T_correction = inv(T_track) · T_request`` and the gates before it.

``T_track`` is the tracked FiducialToScanner, ``T_request`` the requested TargetToScanner; the
correction maps target coordinates into the tracked fiducial frame, i.e. the motion the robot has
still to make expressed in its end-effector (fiducial) frame. Both inputs are re-orthonormalised
first (they may have crossed the wire as float32).

Gates (both return a :class:`GateVerdict`; a pose or correction that fails one must not reach a robot):

* :class:`PoseGates` — the registration is ``ok``, its RMS spot residual is at most
  ``max_rms_residual_mm`` and it matched at least ``min_spots`` spots;
* :class:`StepLimits` — the correction moves at most ``max_translation_mm`` and turns at most
  ``max_rotation_deg`` in one step.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from enum import StrEnum

import numpy as np

from .thesis_parameters import rotation_angles
from .transforms import invert_rigid, log_so3, orthonormalize, rotation_angle_deg


class Gate(StrEnum):
    """The gates a pose or a correction passes, in order (``GateVerdict.name``; its value is what
    the database, the supervision page and ``serve --db`` records say)."""
    REGISTRATION = "registration"   # the registrar accepted the slice
    PRECISION = "precision"         # its standard errors, or its predicted error at the target point
    QUALITY = "quality"             # PoseGates
    TARGET = "target"               # a TargetToScanner is set
    STEP = "step"                   # StepLimits
    IMAGE_AGE = "image_age"         # the image is recent (tracking.pipeline)
    ROBOT = "robot"                 # the plain robot link's own gate (igtl.robot_reports.RobotVerdict.gate)
    WORKPHASE = "workphase"         # the BRP robot link's
    DEADBAND = "deadband"           # the correction is something to correct (tracking.deadband)


@dataclass(frozen=True)
class GateVerdict:
    """One gate's decision on a pose or a correction: the gate's ``name``, ``ok``, and the
    ``reason`` when not ok."""
    name: Gate
    ok: bool
    reason: str = ""


@dataclass(frozen=True)
class Correction:
    """``matrix`` (4x4 rigid, target → fiducial frame); ``translation_mm`` (3,) and
    ``rotation_vector_deg`` (3,) its parts (axis × angle, degrees); ``distance_mm`` and
    ``angle_deg`` their magnitudes; ``elevation_deg``, ``direction_deg``, ``twist_deg`` its rotation
    in the thesis's angles, R = Rz(direction)·Rx(elevation)·Rz(twist − direction) (eqs 6–9)."""
    matrix: np.ndarray
    translation_mm: np.ndarray
    rotation_vector_deg: np.ndarray
    distance_mm: float
    angle_deg: float
    elevation_deg: float
    direction_deg: float
    twist_deg: float

    def as_dict(self) -> dict:
        return {"matrix": self.matrix.tolist(), "translation_mm": self.translation_mm.tolist(),
                "rotation_vector_deg": self.rotation_vector_deg.tolist(), "distance_mm": self.distance_mm,
                "angle_deg": self.angle_deg, "elevation_deg": self.elevation_deg,
                "direction_deg": self.direction_deg, "twist_deg": self.twist_deg}


def compute_correction(fiducial_to_scanner, target_to_scanner) -> Correction:
    """``inv(FiducialToScanner) · TargetToScanner``, orthonormalised."""
    track = orthonormalize(fiducial_to_scanner)
    target = orthonormalize(target_to_scanner)
    m = orthonormalize(invert_rigid(track) @ target)
    rv = np.degrees(log_so3(m[:3, :3]))
    angles = rotation_angles(m[:3, :3])
    return Correction(m, m[:3, 3].copy(), rv, float(np.linalg.norm(m[:3, 3])), rotation_angle_deg(m),
                      angles.elevation_deg, angles.direction_deg, angles.twist_deg)


@dataclass(frozen=True)
class StepLimits:
    """Per-step limits on a correction (mm, degrees)."""
    max_translation_mm: float = 5.0
    max_rotation_deg: float = 5.0

    def check(self, correction: Correction) -> GateVerdict:
        """The ``step`` verdict on ``correction``."""
        if correction.distance_mm > self.max_translation_mm:
            return GateVerdict(Gate.STEP, False, f"correction of {correction.distance_mm:.2f} mm exceeds the "
                                              f"{self.max_translation_mm:g} mm step limit")
        if correction.angle_deg > self.max_rotation_deg:
            return GateVerdict(Gate.STEP, False, f"correction of {correction.angle_deg:.2f}° exceeds the "
                                              f"{self.max_rotation_deg:g}° step limit")
        return GateVerdict(Gate.STEP, True)


@dataclass(frozen=True)
class PoseGates:
    """Quality gates on a registration result before its pose may be used."""
    max_rms_residual_mm: float = 0.3
    min_spots: int = 8

    def for_tubes(self, tube_count: int) -> PoseGates:
        """These gates for a model of ``tube_count`` tubes: one with fewer tubes than ``min_spots``
        (the Z-frame has 7 rods) needs them all."""
        return self if tube_count >= self.min_spots else replace(self, min_spots=int(tube_count))

    def check(self, result) -> GateVerdict:
        """The ``quality`` verdict on a registration result."""
        if not result.ok:
            return GateVerdict(Gate.QUALITY, False, f"pose refused: {result.reason}")
        rms = result.rms_residual_mm
        if rms is None:
            return GateVerdict(Gate.QUALITY, False, "no RMS residual to judge the pose by")
        if rms > self.max_rms_residual_mm:
            # to the digits every other RMS of this image is written with: one value, not two
            return GateVerdict(Gate.QUALITY, False,
                               f"residual {rms:.3f} mm above the {self.max_rms_residual_mm:g} mm gate")
        if result.spots < self.min_spots:
            return GateVerdict(Gate.QUALITY, False,
                               f"{result.spots} spots, fewer than the {self.min_spots} the gate needs")
        return GateVerdict(Gate.QUALITY, True)
