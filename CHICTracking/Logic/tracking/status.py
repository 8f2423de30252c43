"""OpenIGTLink STATUS codes and the verdict names `CHICStatus` carries: the one place they are set.

`CHICStatus` goes out after every image (docs/design.md §5): its code is an
OpenIGTLink status code (``igtl_status.h``) and its error-name field says which verdict chose the
code. :data:`VERDICT_CODES` pairs each verdict of the pipeline with its code, so a name is never
sent with another code. A robot link that refuses a slice every tracking gate passed sends its own
gate's name instead (``ROBOT`` for the plain link, ``WORKPHASE`` for BRP), with the code its
verdict's kind gives (``igtl.robot_reports.RobotVerdict.code``: 14 halted, else 13).
"""
from __future__ import annotations

from enum import IntEnum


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


VERDICT_CODES = {
    "OK": StatusCode.OK,                      # tracked (with or without a correction)
    "HELD": StatusCode.OK,                    # tracked; the correction is nothing to correct (the deadband)
    "NOT_FOUND": StatusCode.NOT_FOUND,        # the registration refused the slice
    "QUALITY": StatusCode.ACCESS_DENIED,      # the pose gates refused the pose
    "STEP_LIMIT": StatusCode.OVERFLOW,        # the correction is larger than one step may be
    "IMAGE_AGE": StatusCode.TIME_OUT,         # the image is too old (or from the future)
    "ERROR": StatusCode.UNKNOWN_ERROR,        # the registration raised
    "SKIPPED": StatusCode.BUSY,               # a newer image replaced this one before it was tracked
    "BAD_IMAGE": StatusCode.CONFIG_ERROR,     # an IMAGE message that is not a usable slice
    "BAD_TARGET": StatusCode.CONFIG_ERROR,    # a TargetToScanner that cannot be a pose
    "NOT_PERMITTED": StatusCode.ACCESS_DENIED,  # a message outside its sender's role (docs/security.md)
    "TARGET_OWNED": StatusCode.ACCESS_DENIED,   # a target (or release) from a peer that does not own it
}

# The robot states (BRP workphases) in which a robot takes no motion command.
HALT_PHASES = ("STOP", "MANUAL", "EMERGENCY")

