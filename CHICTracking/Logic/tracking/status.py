"""OpenIGTLink STATUS codes and the verdict names `CHICStatus` carries: the one place they are set.

`CHICStatus` goes out after every image (docs/design.md §5): its code is an
OpenIGTLink status code (``igtl_status.h``) and its error-name field says which verdict chose the
code. :class:`Verdict` names each verdict and :data:`VERDICT_CODES` pairs it with its code
(``Verdict.code``), so a name is never sent with another code. A robot link that refuses a slice
every tracking gate passed sends its own gate's name instead (``ROBOT`` for the plain link,
``WORKPHASE`` for BRP), with the code its verdict's kind gives
(``igtl.robot_reports.RobotVerdict.code``: 14 halted, else 13).
"""
from __future__ import annotations

from enum import IntEnum, StrEnum


class StatusCode(IntEnum):
    """The codes of OpenIGTLink's ``igtl_status.h`` that CHICTracking sends or acts on."""
    OK = 1
    UNKNOWN_ERROR = 2
    NOT_FOUND = 4
    ACCESS_DENIED = 5
    BUSY = 6
    TIME_OUT = 7
    OVERFLOW = 8
    CONFIG_ERROR = 10
    NOT_READY = 13
    MANUAL_MODE = 14


class Verdict(StrEnum):
    """The verdict names CHICStatus carries in its error-name field (the value is the name sent)."""
    OK = "OK"                          # tracked (with or without a correction)
    HELD = "HELD"                      # tracked; the correction is nothing to correct (the deadband)
    NOT_FOUND = "NOT_FOUND"            # the registration refused the slice
    QUALITY = "QUALITY"                # the pose gates refused the pose
    STEP_LIMIT = "STEP_LIMIT"          # the correction is larger than one step may be
    IMAGE_AGE = "IMAGE_AGE"            # the image is too old (or from the future)
    ERROR = "ERROR"                    # the registration raised
    SKIPPED = "SKIPPED"                # a newer image replaced this one before it was tracked
    BAD_IMAGE = "BAD_IMAGE"            # an IMAGE message that is not a usable slice
    BAD_TARGET = "BAD_TARGET"          # a TargetToScanner that cannot be a pose
    NOT_PERMITTED = "NOT_PERMITTED"    # a message outside its sender's role (docs/security.md)
    TARGET_OWNED = "TARGET_OWNED"      # a target (or release) from a peer that does not own it

    @property
    def code(self) -> StatusCode:
        return VERDICT_CODES[self]


VERDICT_CODES = {
    Verdict.OK: StatusCode.OK,
    Verdict.HELD: StatusCode.OK,
    Verdict.NOT_FOUND: StatusCode.NOT_FOUND,
    Verdict.QUALITY: StatusCode.ACCESS_DENIED,
    Verdict.STEP_LIMIT: StatusCode.OVERFLOW,
    Verdict.IMAGE_AGE: StatusCode.TIME_OUT,
    Verdict.ERROR: StatusCode.UNKNOWN_ERROR,
    Verdict.SKIPPED: StatusCode.BUSY,
    Verdict.BAD_IMAGE: StatusCode.CONFIG_ERROR,
    Verdict.BAD_TARGET: StatusCode.CONFIG_ERROR,
    Verdict.NOT_PERMITTED: StatusCode.ACCESS_DENIED,
    Verdict.TARGET_OWNED: StatusCode.ACCESS_DENIED,
}

# The robot states (BRP workphases) in which a robot takes no motion command.
HALT_PHASES = ("STOP", "MANUAL", "EMERGENCY")

