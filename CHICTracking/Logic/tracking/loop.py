"""What the loop acts on for each accepted pose of a stream: the fused pose, a prediction, or the slice.

For every pose the pose gates passed, `next_estimate` decides, from the stream's loop state and the
robot's motion (``robot_motion.MotionState``):

* the image is *stale* (acquired before the last correction acted): nothing is fused or predicted;
* the frame is *moving* (a correction went out or the robot reported motion just before the image,
  or the robot says it moves): nothing is fused; when the stream's previous accepted pose was
  taken while moving too (and not stale), the pose is predicted ahead by the loop's latency at the
  velocity between the two (``prediction``: a jump seen between a still or stale image and a
  moving one is never extrapolated);
* the frame is *still*: the pose joins the stream's fused estimate (``pose_fusion``) when there is
  one of the same motion epoch and the pose continues the previous one (same scope, not
  re-acquired, within the continuity limits); otherwise a new estimate starts with it and
  `LoopEstimate.reset` says why (`FusionReset`). A pose the χ² test throws out starts one too
  (keeping the part of the old one that agreed: `LoopEstimate.kept`).

The correction and the deadband then use the fused pose when there is one, else the prediction,
else the slice's own pose (``TrackingOutput.acting_pose``). Poses FiducialToScanner (4x4, RAS,
mm), covariances 6x6 in F (rad, mm), times acquisition times (s). Pure: the pipeline keeps the state.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from .pose_fusion import CHI2_RESET, FusedPose, fuse, start_fusion
from .prediction import PredictedPose, TimedPose, predict_constant_velocity
from .robot_motion import MotionEvent, MotionState


class FusionReset(StrEnum):
    """Why a pose starts a new fused estimate rather than joining the last one."""
    FIRST = "first pose of the stream"
    SCOPE = "previous pose out of scope"
    REACQUIRED = "re-acquired"
    CORRECTION = "correction sent"
    MOVED = "robot moved"
    MOVING = "robot moving"
    OUTLIER = "χ² outlier"


_AFTER_MOTION: dict[MotionEvent | None, FusionReset] = {
    MotionEvent.CORRECTION: FusionReset.CORRECTION, MotionEvent.MOVED: FusionReset.MOVED,
    MotionEvent.MOVING: FusionReset.MOVING}


@dataclass(frozen=True)
class StreamLoop:
    """A stream's loop state after its last accepted pose: the fused estimate (None while moving or
    without covariances), the motion epoch of the stream's last still pose (None: none yet), the
    last pose and whether it was taken moving (and not stale)."""
    fused: FusedPose | None
    still_epoch: int | None
    last: TimedPose
    last_moving: bool


@dataclass(frozen=True)
class LoopEstimate:
    """For one accepted pose: the `fused` estimate (None: not fused), the `predicted` pose (None:
    not predicted), why fusion started again with it (`reset`, None when it joined or nothing was
    fused), the χ² of its test (`chi2`), the robot `motion` it was taken in, and the fused pose's
    thesis parameters (`thesis`, ``core.thesis_parameters.ThesisParameters``) and `standard_errors`
    (the registration's keys, mm and degrees), both in this slice; None without fusion."""
    fused: FusedPose | None
    predicted: PredictedPose | None
    reset: FusionReset | None
    chi2: float | None
    motion: MotionState
    thesis: object = field(default=None, compare=False)
    standard_errors: dict | None = field(default=None, compare=False)
    kept: str = ""   # after a chi2 outlier: the part of the old estimate that agreed and was kept

    def describe(self) -> str:
        """The loop's part of CHICStatus ("" when there is nothing to say)."""
        if self.predicted is not None:
            p = self.predicted
            return (f"predicted {p.horizon_s * 1e3:.0f} ms ahead ({p.speed_mm_s:.2f} mm/s, "
                    f"{p.turn_deg_s:.2f} deg/s)")
        if self.fused is None:
            return "moving: not fused" if self.motion.moving else ""
        if self.reset is FusionReset.OUTLIER:
            kept = f", its {self.kept} kept" if self.kept else ""
            return f"fusion reset: chi2 {self.chi2:.1f} > {CHI2_RESET:.1f}{kept}"
        if self.fused.slices < 2:
            return ""
        se = self.standard_errors or {}
        sigma = ""
        if "depth_mm" in se and "axis_deg" in se:
            sigma = f" (sd depth {se['depth_mm']:.3f} mm, axis {se['axis_deg']:.3f} deg)"
        return f"fused {self.fused.slices} slices{sigma}"


@dataclass(frozen=True)
class LoopStep:
    """What `next_estimate` gives for one accepted pose: its `estimate` and the stream's new loop
    state (`loop`, for the next pose of the stream)."""
    estimate: LoopEstimate
    loop: StreamLoop


def next_estimate(loop: StreamLoop | None, pose, covariance, acquired_time: float, motion: MotionState,
                  discontinuity: FusionReset | None) -> LoopStep:
    """The estimate for one accepted pose (FiducialToScanner, its covariance in F or None) of a
    stream whose loop state is `loop` (None: none kept), and the stream's new loop state.
    `discontinuity` is why the pose does not continue the previous one (None: it does)."""
    timed = TimedPose(np.asarray(pose, float), None if covariance is None else np.asarray(covariance, float),
                      float(acquired_time))
    still_epoch = None if loop is None else loop.still_epoch
    if motion.stale:
        # taken before the last correction acted: of a still period that is over, and no velocity
        # may be read across that correction's jump
        return LoopStep(LoopEstimate(None, None, None, None, motion), StreamLoop(None, still_epoch, timed, False))
    if motion.moving:
        predicted = None
        if (loop is not None and loop.last_moving and discontinuity is None and motion.latency_s is not None):
            predicted = predict_constant_velocity(loop.last, timed, motion.latency_s)
        return LoopStep(LoopEstimate(None, predicted, None, None, motion), StreamLoop(None, still_epoch, timed, True))
    if timed.covariance is None:
        return LoopStep(LoopEstimate(None, None, None, None, motion), StreamLoop(None, motion.epoch, timed, False))
    reset = discontinuity
    if reset is None and (still_epoch is None or loop is None or loop.fused is None or still_epoch != motion.epoch):
        if still_epoch is None:
            reset = FusionReset.FIRST
        elif motion.correction_epoch > still_epoch:
            reset = FusionReset.CORRECTION   # whatever the robot reported after the correction
        else:
            reset = _AFTER_MOTION.get(motion.event, FusionReset.SCOPE)
    if reset is not None:
        fused, chi2 = start_fusion(timed.matrix, timed.covariance, acquired_time), None
    else:
        assert loop is not None and loop.fused is not None   # no reset: the still period's fusion goes on
        update = fuse(loop.fused, timed.matrix, timed.covariance, acquired_time)
        fused, chi2, kept = update.fused, update.chi2, update.kept
        reset = FusionReset.OUTLIER if update.outlier else None
        return LoopStep(LoopEstimate(fused, None, reset, chi2, motion, kept=kept),
                        StreamLoop(fused, motion.epoch, timed, False))
    return LoopStep(LoopEstimate(fused, None, reset, chi2, motion), StreamLoop(fused, motion.epoch, timed, False))
