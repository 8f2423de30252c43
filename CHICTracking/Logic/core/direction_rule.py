"""When the thesis direction is a measurement at all. Near a perpendicular cut the frame's axis
barely tilts, and its azimuth (the direction) swings through ±180° with a standard error of tens
of degrees: shown as a number, it reads as an alarm. Standard library only, so that the Slicer
panel can apply the rule before the numeric packages are installed."""
from __future__ import annotations

import math

UNDEFINED_WITHIN_SE = 2.0   # the direction is undefined while the elevation is within this many σ of 0 (or 180)


def direction_defined(elevation_deg: float, standard_errors: dict | None) -> bool:
    """False when the direction is no measurement: the axis is so near the image normal that the
    elevation (degrees) is within `UNDEFINED_WITHIN_SE` (2) of its own standard errors from 0° (or
    180°). True without a standard error of the elevation (nothing says otherwise)."""
    se = None if standard_errors is None else standard_errors.get("elevation_deg")
    if se is None or not math.isfinite(se):
        return True
    return min(elevation_deg, 180.0 - elevation_deg) >= UNDEFINED_WITHIN_SE * se
