"""Helpers shared by the test files (not a test module)."""
import time

import numpy as np

from CHICTracking.Logic.transforms import exp_so3, rigid


def wait_for(predicate, timeout: float = 5.0, interval: float = 0.01) -> bool:
    """Poll ``predicate`` until it is true or ``timeout`` seconds pass; returns its last verdict."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(interval)
    return bool(predicate())


def rigid_about(axis, angle_deg, translation) -> np.ndarray:
    """4x4 rigid transform: a rotation of ``angle_deg`` about ``axis``, then ``translation`` (mm)."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return rigid(exp_so3(axis * np.radians(angle_deg)), translation)
