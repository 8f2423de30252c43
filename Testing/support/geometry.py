"""Poses for tests."""
import numpy as np

from CHICTracking.Logic.core.transforms import exp_so3, rigid


def rigid_about(axis, angle_deg, translation) -> np.ndarray:
    """4x4 rigid transform: a rotation of ``angle_deg`` about ``axis``, then ``translation`` (mm)."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return rigid(exp_so3(axis * np.radians(angle_deg)), translation)
