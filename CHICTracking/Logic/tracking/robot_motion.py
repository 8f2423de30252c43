"""What the loop knows of the robot's motion: corrections sent, motion reported, the latency.

The fusion (``pose_fusion``) may join slices only while the robot holds the frame still; a
correction is worth computing only from an image that already shows the last one's effect. A front
end tells `RobotMotion`:

* `correction_sent(acquired_time)` — a correction (plain: TRANSFORM Correction; BRP: NPOS) went
  to the robot, measured on the image acquired then; the time from that acquisition to now is a
  sample of the loop's latency (the median of the last 16 is `latency_s`);
* `position(matrix)` — the robot reported where it is (CURRENT_POSITION, FiducialToScanner or the
  robot's own frame, 4x4 mm): a report that differs from the previous one by more than
  `MOVED_MM` / `MOVED_DEG` is a motion;
* `moving_probe` — a callable that says the robot is moving now (BRP: travelling to its
  targeting position or the target), or None.

Each correction sent and each motion reported starts a new *epoch*. For an image acquired at t
(`state(t)`): it is *stale* when acquired no later than `settle_s` after the last correction went
out (it shows the frame before that correction acted: a correction from it would move the robot a
second time); it is *unsettled* when acquired no later than `settle_s` after the last motion
report (whoever moved the robot: a correction, a BRP travel or MOVE_TO_TARGET, a hand on a plain
robot: the pose it shows is no longer where the robot holds the frame); `MotionState.hold` says
which of the two keeps a correction from it from the robot. The frame is *moving* when the image was
acquired no later than `settle_s` after the last correction or motion report, or the probe says so
(the fusion and the prediction read `stale` and `moving` only). Times are seconds since the epoch on the
acquisition clock (the image timestamps and this host's clock: the image-age gate already asks
them to agree). Thread-safe: the robot link reports from its own threads.
"""
from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from ..core.transforms import pose_difference

MOVED_MM = 0.02
MOVED_DEG = 0.02


class MotionEvent(StrEnum):
    """What ended the last still period."""
    CORRECTION = "correction sent"
    MOVED = "robot moved"
    MOVING = "robot moving"


class MotionHold(StrEnum):
    """Why a correction measured on an image may not go to the robot: the image shows the frame
    where the robot no longer holds it."""
    CORRECTION = "measured before the last correction acted"
    MOTION = "measured before the robot's reported motion settled"


@dataclass(frozen=True)
class MotionState:
    """The robot's motion as seen by one image: the `epoch` (corrections sent and motions reported
    so far), the last `event` (None: none yet), whether the image is `stale` (acquired before the
    last correction acted) and whether the frame was `moving` then, and the loop's `latency_s`
    (None before the first correction went out)."""
    epoch: int
    event: MotionEvent | None
    stale: bool
    moving: bool
    latency_s: float | None
    since_correction_s: float | None = None   # image time after (−: before) the last correction went out
    correction_epoch: int = 0                 # the epoch the last correction sent began
    unsettled: bool = False                   # acquired no later than settle_s after the last motion report
    since_motion_s: float | None = None       # image time after (−: before) the last motion report

    @property
    def hold(self) -> MotionHold | None:
        """Why a correction from this image is held (the last correction's own effect first), or None."""
        if self.stale:
            return MotionHold.CORRECTION
        return MotionHold.MOTION if self.unsettled else None


class RobotMotion:
    """See the module docstring. `clock()` is now in seconds since the epoch."""

    def __init__(self, settle_s: float = 0.05, clock=time.time):
        self.settle_s = float(settle_s)
        self.moving_probe: Callable[[], bool] | None = None
        self._clock = clock
        self._lock = threading.Lock()
        self._epoch = 0
        self._event: MotionEvent | None = None
        self._corrected_at: float | None = None
        self._correction_epoch = 0
        self._moved_at: float | None = None
        self._reported_at: float | None = None   # the last position report that was a motion
        self._position: np.ndarray | None = None
        self._latencies: deque = deque(maxlen=16)

    def correction_sent(self, acquired_time: float, now: float | None = None) -> None:
        now = self._clock() if now is None else float(now)
        with self._lock:
            self._epoch += 1
            self._correction_epoch = self._epoch
            self._event = MotionEvent.CORRECTION
            self._corrected_at = self._moved_at = now
            self._latencies.append(max(now - float(acquired_time), 0.0))

    def position(self, matrix, now: float | None = None) -> bool:
        """A robot position report; True when it is a motion."""
        now = self._clock() if now is None else float(now)
        m = np.asarray(matrix, float)
        with self._lock:
            before, self._position = self._position, m
            if before is None:
                return False
            step = pose_difference(before, m)
            if step.distance_mm <= MOVED_MM and step.angle_deg <= MOVED_DEG:
                return False
            self._epoch += 1
            self._event = MotionEvent.MOVED
            self._moved_at = self._reported_at = now
            return True

    @property
    def latency_s(self) -> float | None:
        with self._lock:
            return float(np.median(self._latencies)) if self._latencies else None

    def state(self, acquired_time: float) -> MotionState:
        """How the robot's motion stands for an image acquired at `acquired_time` (s)."""
        probe = self.moving_probe
        moving_now = bool(probe()) if probe is not None else False
        with self._lock:
            if moving_now and self._event is not MotionEvent.MOVING:
                self._epoch += 1
                self._event = MotionEvent.MOVING
            corrected, moved, reported = self._corrected_at, self._moved_at, self._reported_at
            since = None if corrected is None else float(acquired_time) - corrected
            stale = since is not None and since <= self.settle_s
            since_motion = None if reported is None else float(acquired_time) - reported
            unsettled = since_motion is not None and since_motion <= self.settle_s
            moving = moving_now or (moved is not None and acquired_time <= moved + self.settle_s)
            latency = float(np.median(self._latencies)) if self._latencies else None
            return MotionState(self._epoch, self._event, stale, moving, latency, since, self._correction_epoch,
                               unsettled, since_motion)
