"""What a robot controller speaks (docs/design.md §8): a name the tracking side's records use too
(``robot_accuracy``), so it lives below the robot links (``igtl.robot_reports`` re-exports it)."""
from __future__ import annotations

from enum import StrEnum


class RobotProtocol(StrEnum):
    """What a robot controller speaks (docs/design.md §8)."""
    PLAIN = "plain"
    BRP = "brp"
