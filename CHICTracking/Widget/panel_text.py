"""The Tracking panel's thesis-parameter lines: each value with its 1-sigma standard error.

Pure text, no Qt, so that it is tested without a GUI. `standard_errors` is the registration's dict
(``core.thesis_parameters.SE_KEYS``: mm and degrees); without it the values stand alone.
"""
from dataclasses import dataclass

NO_VALUE = "-"


@dataclass(frozen=True)
class ThesisTexts:
    depth: str = NO_VALUE
    centre: str = NO_VALUE
    elevation: str = NO_VALUE
    direction: str = NO_VALUE
    twist: str = NO_VALUE


def _with_error(value, standard_errors, key) -> str:
    error = None if standard_errors is None else standard_errors.get(key)
    return f"{value:.2f}" if error is None else f"{value:.2f} ± {error:.2f}"


def thesis_texts(thesis, standard_errors=None) -> ThesisTexts:
    """The five lines for `thesis` (a ThesisParameters, or None: dashes)."""
    if thesis is None:
        return ThesisTexts()
    se = standard_errors
    return ThesisTexts(
        depth=_with_error(thesis.depth_mm, se, "depth_mm"),
        centre=(f"({_with_error(thesis.centre_mm[0], se, 'centre_x_mm')}, "
                f"{_with_error(thesis.centre_mm[1], se, 'centre_y_mm')})"),
        elevation=_with_error(thesis.elevation_deg, se, "elevation_deg"),
        direction=_with_error(thesis.direction_deg, se, "direction_deg"),
        twist=_with_error(thesis.twist_deg, se, "twist_deg"))
