"""One received slice in, one tracking verdict out: the pipeline behind `chic-track serve`.

`TrackingPipeline.process(image, received_time, acquired_time, stream)` registers a `SliceImage`,
applies the quality gates,
keeps the robot's requested pose (`TargetToScanner`), computes the correction and judges it
against the robot gates. It returns a `TrackingOutput` carrying the registration result, the
STATUS to send (OpenIGTLink code + text), the pose to publish or None, the correction or None and
every gate verdict. It does no networking and no queueing: "latest image wins" is the server's
job; the DICOM server (``dicom.worker``) and the Slicer logic call the same class.

The previous pose has a scope. It is evidence only for the next slice of the same *stream* — a
hashable key the front end chooses: `serve` the connection and image device name, `dicom-serve`
the series and frame of reference, Slicer the input volume node; None (a lone slice) uses no
previous pose at all — and only while it is recent (`continuity_age_s` of image time and of
received time) and continuous with the new slice (``core.continuity``: exactly one symmetric
candidate within `continuity_mm` / `continuity_deg` of it). Then it is the fit's start, decides
the symmetry (``hint`` "continuity") and, when the stream's last slice was accepted, places the
valid tracking area (thesis §3.2, `TrackingArea`: the crop around the fiducial's predicted
footprint; a crop that gives no accepted pose is retried at full size, and `PipelineConfig.crop`
False always tracks the full image). Otherwise the slice is registered as `register` would on its
own, and ``reacquired`` says why the previous pose did not count. Only accepted poses renew a
stream's previous pose, so a refused slice never extends its life, and no stream can be refused
for longer than `continuity_age_s` what the slice alone would give.

Frames: every matrix is a 4x4 in scanner RAS, mm. `FiducialToScanner` maps fiducial coordinates
to RAS, `TargetToScanner` is the pose the robot should bring the fiducial to, and the correction
is `inv(FiducialToScanner) @ TargetToScanner` (expressed in the fiducial frame). Matrices leave
this module re-orthonormalized (docs/design.md §1).

Gates, in order (each yields a `GateVerdict`; the first failure sets the STATUS code):

pose gates -- a pose is published (`FiducialToScanner`) only if all pass:
  1. ``registration``  the registrar returned ok (else STATUS 4 NOT_FOUND with its reason). Its
                       precision check is judged at the target point when there is one
                       (`TrackingPipeline.target_point`: `PipelineConfig.target_point`, else where
                       the TargetToScanner puts the tool's tip while a target is set): the predicted 1σ error
                       there at most `max_target_error_mm` instead of the axis and spin standard
                       errors (``core.registration.precision_verdict``);
  2. ``quality``       `PoseGates`: RMS spot residual <= `max_rms_residual_mm` and at least
                       `min_spots` spots, capped at the model's tube count (else STATUS 5
                       ACCESS_DENIED).
correction -- computed when the pose gates pass and a target is set (sent to every client);
robot gates -- the correction may go to a robot only if these pass too:
  3. ``step``          `StepLimits`: translation <= `max_translation_mm` and rotation angle
                       <= `max_rotation_deg` (else STATUS 8 OVERFLOW: "cannot be reached");
  4. ``image_age``     now - acquisition time <= `max_image_age_s`, and the acquisition time
                       is not more than that in the future (clocks out of step) (else STATUS 7
                       TIME_OUT);
  5. ``deadband``      the correction is something to correct (``tracking.deadband``: outside
                       `deadband_sigma` standard deviations of zero, the robot's resolution
                       `min_step_mm` / `min_step_deg` counted in, and larger than that
                       resolution), and the image shows the effect of the last correction sent
                       (acquired more than `settle_s` after it went out) and of the robot's last
                       reported motion (more than `settle_s` after the last position report that
                       changed) (else STATUS 1 with the verdict HELD: nothing goes to the robot;
                       the correction still goes to the clients).
The robot's own workphase gate (BRP) is applied by the robot link, which knows the workphase.

The loop (``tracking.loop``): while the robot holds the frame still, the accepted poses of a stream
are fused (``tracking.pose_fusion``); while it moves, the pose is predicted ahead by the loop's
latency (``tracking.prediction``). The correction and the deadband use the fused pose when there
is one, else the prediction, else the slice's pose (`TrackingOutput.acting_pose`). The front end
says what the robot does (`motion`, ``tracking.robot_motion``): `motion.correction_sent` for each
correction the robot was sent, `motion.position` for each position it reports.
An exception in registration never escapes: it becomes STATUS 2 UNKNOWN_ERROR with its message.
"""
from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field, replace

import numpy as np

from ..core.continuity import ContinuityLimits
from ..core.correction import Correction, Gate, GateVerdict, PoseGates, StepLimits, compute_correction
from ..core.images import PixelBox
from ..core.pose_covariance import slice_standard_errors
from ..core.registration import (
    MAX_TARGET_ERROR_MM,
    Registrar,
    RegistrationMethod,
    RegistrationResult,
    precision_verdict,
)
from ..core.target_error import PointError, PointFrame, TargetPoint, point_error
from ..core.thesis_parameters import thesis_parameters
from ..core.transforms import orthonormalize, pose_difference, require_rigid
from .deadband import Deadband, DeadbandVerdict
from .loop import FusionReset, LoopEstimate, StreamLoop, next_estimate
from .pose_fusion import CHI2_RESET
from .robot_motion import MotionHold, MotionState, RobotMotion
from .status import StatusCode, Verdict
from .tracking_area import TrackingArea

log = logging.getLogger(__name__)

@dataclass(frozen=True)
class PipelineConfig:
    """Gate thresholds. Lengths mm, angles degrees, times seconds. The pose and step defaults are
    the core's (`PoseGates`, `StepLimits`): 0.3 mm RMS, 8 spots, 5 mm and 5 degrees per step; the
    deadband's are ``tracking.deadband.Deadband``'s (3 sigma, the robot's resolution 0.05 mm and
    0.05 degrees); `settle_s`: how long after a correction went out (or the robot reported motion)
    an image still counts as taken before it acted (``tracking.robot_motion``).
    ``target_point``: the point the precision is judged at (a tool's tip fixed to the fiducial, or
    a RAS point); None: the TargetToScanner's origin while a target is set, else no point (the
    axis and spin standard errors). ``max_target_error_mm``: the predicted 1σ error allowed there
    (``core.registration.MAX_TARGET_ERROR_MM``)."""
    fiducial: str = "chic"
    method: str = RegistrationMethod.MODEL   # a RegistrationMethod value (the Registrar takes it as one)
    max_rms_residual_mm: float = PoseGates.max_rms_residual_mm
    min_spots: int = PoseGates.min_spots
    max_translation_mm: float = StepLimits.max_translation_mm
    max_rotation_deg: float = StepLimits.max_rotation_deg
    max_image_age_s: float = 1.0
    crop: bool = True
    continuity_age_s: float = ContinuityLimits.max_age_s
    continuity_mm: float = ContinuityLimits.max_translation_mm
    continuity_deg: float = ContinuityLimits.max_rotation_deg
    hint_ras: tuple | None = None   # the lone-slice symmetry hint (RAS direction); None: the image normal
    deadband_sigma: float = Deadband.sigma
    min_step_mm: float = Deadband.min_step_mm
    min_step_deg: float = Deadband.min_step_deg
    settle_s: float = 0.05
    target_point: TargetPoint | None = None
    max_target_error_mm: float = MAX_TARGET_ERROR_MM

    def continuity(self) -> ContinuityLimits:
        return ContinuityLimits(max_translation_mm=self.continuity_mm, max_rotation_deg=self.continuity_deg,
                                max_age_s=self.continuity_age_s)

    def deadband(self) -> Deadband:
        return Deadband(sigma=self.deadband_sigma, min_step_mm=self.min_step_mm, min_step_deg=self.min_step_deg)


@dataclass
class TrackingOutput:
    """What one slice produced: built up by the pipeline's stages (registration, loop, gates), never
    changed once returned (a changed copy is ``dataclasses.replace``).

    `pose` is the orthonormalized FiducialToScanner when the pose gates passed, else None.
    `correction` is the core's `Correction` (inv(pose) @ target) when the pose
    gates passed and a target exists, else None. `robot_ok` is True only when the correction exists
    and every robot gate passed. `status_name` (a verdict of `tracking.status`), its
    `status_code` and `status_text` are the CHICStatus to send.
    Times: `received_time` and `acquired_time` in seconds since the epoch, `processing_ms` wall time.
    `crop_bounds` (a `PixelBox`): the tracking area the result came from, None for the full image;
    the result's thesis parameters are those of the full image. `stream`: the key it was tracked
    under; `previous_age_s`: how old that stream's previous pose was (None: there was none, or it
    was too old to count). `loop`: what the loop made of an accepted pose (``tracking.loop``: the
    fused pose, the prediction); `deadband`: the deadband's verdict on the correction (None: not
    judged); `motion_hold`: why the correction was held for the robot's motion before that test
    (``robot_motion.MotionHold``; None: it was not). The correction is computed from `acting_pose`.
    """
    result: RegistrationResult | None
    status_text: str
    status_name: Verdict
    pose: np.ndarray | None
    correction: Correction | None
    robot_ok: bool
    # the stages append their verdicts while the output is built up, before it is returned
    verdicts: list[GateVerdict] = field(default_factory=list)
    received_time: float = 0.0
    acquired_time: float = 0.0
    processing_ms: float = 0.0
    crop_bounds: PixelBox | None = None
    stream: object = None
    previous_age_s: float | None = None
    loop: LoopEstimate | None = None
    deadband: DeadbandVerdict | None = None
    motion_hold: MotionHold | None = None   # held for the robot's motion, before the deadband's test

    @property
    def status_code(self) -> StatusCode:
        return self.status_name.code

    @property
    def fused(self):
        """The fused estimate (``pose_fusion.FusedPose``: FiducialToScannerFused) or None."""
        return None if self.loop is None else self.loop.fused

    @property
    def predicted(self):
        """The pose predicted ahead while the frame moves (``prediction.PredictedPose``) or None."""
        return None if self.loop is None else self.loop.predicted

    @property
    def acting_pose(self) -> np.ndarray | None:
        """The pose the correction is computed from: fused, else predicted, else `pose`."""
        for estimate in (self.fused, self.predicted):
            if estimate is not None:
                return estimate.matrix
        return self.pose

    @property
    def acting_covariance(self) -> np.ndarray | None:
        """`acting_pose`'s covariance (6x6 in F, rad and mm; None when unknown)."""
        for estimate in (self.fused, self.predicted):
            if estimate is not None:
                return estimate.covariance
        return None if self.result is None else getattr(self.result, "covariance", None)

    @property
    def held(self) -> bool:
        """The deadband kept the correction from the robot (verdict HELD)."""
        return self.status_name == Verdict.HELD

    @property
    def target_error(self) -> PointError | None:
        """The predicted error at the target point the precision was judged at
        (``core.target_error``), None without a point or a pose."""
        return getattr(self.result, "target_error", None)

    def verdict(self, name: Gate) -> GateVerdict | None:
        return next((v for v in self.verdicts if v.name == name), None)


@dataclass
class _StreamState:
    """A stream's last accepted pose, the image and received times (s) of its slice, whether the
    stream's latest slice was accepted (the tracking area is lost until one is), whether it was
    re-acquired (the log says so once per loss of continuity, not for every slice) and its loop
    state (``tracking.loop``)."""
    pose: np.ndarray
    acquired_time: float
    received_time: float
    last_accepted: bool = True
    reacquired: bool = False
    loop: StreamLoop | None = None


@dataclass
class LoopStatistics:
    """The loop's counts: corrections `held` by the deadband (`stale`: of them, because measured
    before the last correction acted; `unsettled`: before the robot's reported motion settled),
    `predicted` poses, and the fusion's `resets` by reason (``loop.FusionReset`` values; a stream's
    first pose is not a reset)."""
    held: int = 0
    stale: int = 0
    unsettled: int = 0
    predicted: int = 0
    resets: dict = field(default_factory=dict)

    @property
    def outliers(self) -> int:
        return self.resets.get(FusionReset.OUTLIER.value, 0)

    @property
    def reset_count(self) -> int:
        return sum(self.resets.values())

    def describe(self) -> str:
        resets = ", ".join(f"{n} {reason}" for reason, n in sorted(self.resets.items()))
        return (f"held {self.held} ({self.stale} measured before the last correction acted, "
                f"{self.unsettled} before the robot's motion settled), "
                f"fusion resets {self.reset_count}{f' ({resets})' if resets else ''}")


class TrackingPipeline:
    """Registration + gates + correction for streams of slices. Thread-safe.

    `registrar` defaults to `Registrar(config.fiducial, method=config.method)` with the config's
    continuity limits; pass another object with `register(image, previous=None)` to use a
    different one. `clock` returns the current time in seconds since the epoch (the image-age
    gate's "now"). At most `max_streams` streams keep a previous pose (the least recently used is
    forgotten first); a front end calls `forget(stream)` when a stream ends. `motion` is the
    robot's motion as the front end reports it (``robot_motion.RobotMotion``, on the same clock);
    `loop_statistics` counts what the loop held and reset.
    """

    def __init__(self, config: PipelineConfig | None = None, registrar=None, clock=time.time,
                 max_streams: int = 64):
        self.config = config or PipelineConfig()
        self.continuity = self.config.continuity()
        self.registrar = registrar or Registrar(fiducial=self.config.fiducial, method=self.config.method,
                                                hint_ras=self.config.hint_ras, continuity=self.continuity,
                                                max_target_error_mm=self.config.max_target_error_mm)
        tubes = len(getattr(getattr(self.registrar, "model", None), "tubes", ())) or self.config.min_spots
        self.pose_gates = PoseGates(max_rms_residual_mm=self.config.max_rms_residual_mm,
                                    min_spots=self.config.min_spots).for_tubes(tubes)
        self.step_limits = StepLimits(max_translation_mm=self.config.max_translation_mm,
                                      max_rotation_deg=self.config.max_rotation_deg)
        self.deadband = self.config.deadband()
        self.motion = RobotMotion(self.config.settle_s, clock)
        self.loop_statistics = LoopStatistics()
        # The area needs the registrar's model to predict where the spots fall: a registrar
        # without one tracks full images.
        model = getattr(self.registrar, "model", None)
        self.area = TrackingArea(model) if self.config.crop and model is not None else None
        self.max_streams = max_streams
        self._clock = clock
        self._lock = threading.Lock()
        # Slices from several front ends (dicom-serve's worker and its OpenIGTLink clients) are
        # tracked one at a time, so a stream's state changes between its own slices only.
        self._serial = threading.Lock()
        self._target: np.ndarray | None = None
        self._tip = np.zeros(3)   # the tool's tip in F (mm), with the target
        self._streams: OrderedDict = OrderedDict()

    # -- state shared with the network side ---------------------------------------------------
    def set_target(self, target_to_scanner, tip_mm=(0.0, 0.0, 0.0)) -> None:
        """Keep the requested pose (4x4 RAS, mm); None forgets it. `tip_mm` (F, mm): the tool's tip,
        which the target puts at the point the precision is judged at (F's origin for a tool whose
        tip it is). Raises PoseError, keeping the previous target, if the matrix is not rigid
        (`require_rigid`): a target is never repaired."""
        if target_to_scanner is None:
            with self._lock:
                self._target = None
            return
        m = require_rigid(target_to_scanner, "TargetToScanner")
        with self._lock:
            self._target = m
            self._tip = np.asarray(tip_mm, dtype=float).reshape(3)

    @property
    def target(self) -> np.ndarray | None:
        with self._lock:
            return None if self._target is None else self._target.copy()

    def target_point(self) -> TargetPoint | None:
        """The point the precision is judged at now: the configured one, else where the current
        TargetToScanner puts the tool's tip (RAS; its origin for a tip at F's origin), else None."""
        return self._point_for(self.target)

    def _point_for(self, target) -> TargetPoint | None:
        """`target_point` for the TargetToScanner ``target`` (4x4 RAS, or None) read once."""
        if self.config.target_point is not None:
            return self.config.target_point
        if target is None:
            return None
        with self._lock:
            tip = self._tip.copy()
        return TargetPoint(tuple(float(v) for v in target[:3, :3] @ tip + target[:3, 3]), PointFrame.SCANNER)

    def previous_pose(self, stream) -> np.ndarray | None:
        """The last accepted FiducialToScanner of `stream` (however old), or None."""
        with self._lock:
            state = self._streams.get(stream)
            return None if state is None else state.pose.copy()

    def forget(self, stream) -> None:
        """End `stream`: its next slice, if any, is registered as a lone slice."""
        with self._lock:
            self._streams.pop(stream, None)

    def forget_where(self, predicate) -> None:
        """End every stream whose key satisfies `predicate` (e.g. all of one connection)."""
        with self._lock:
            for key in [k for k in self._streams if predicate(k)]:
                del self._streams[key]

    def reset(self) -> None:
        """Forget every stream's previous pose."""
        with self._lock:
            self._streams.clear()

    def _evidence(self, stream, received_time, acquired_time) -> tuple[_StreamState | None, float | None]:
        """The stream's state if its pose is recent enough to be evidence, and its age (s)."""
        if stream is None:
            return None, None
        with self._lock:
            state = self._streams.get(stream)
        if state is None:
            return None, None
        # Image time alone would let a sender that stamps every image 0 keep a pose for ever;
        # received time alone would let a fast replay join slices minutes apart.
        age = max(abs(acquired_time - state.acquired_time), received_time - state.received_time)
        if age > self.continuity.max_age_s:
            log.info("stream %s: previous pose %.1f s old, not used (limit %g s)", stream, age,
                     self.continuity.max_age_s)
            return None, None
        return state, age

    def _record(self, stream, output: TrackingOutput, loop: StreamLoop | None) -> bool:
        """Keep `output` as `stream`'s latest slice (with its loop state); True when it is the
        stream's first re-acquisition since a slice that was not re-acquired (what the log reports
        at INFO)."""
        if stream is None:
            return False
        reacquired = output.result is not None and bool(getattr(output.result, "reacquired", ""))
        with self._lock:
            before = self._streams.get(stream)
            first = reacquired and not (before is not None and before.reacquired)
            if output.pose is not None:
                self._streams[stream] = _StreamState(output.pose, output.acquired_time, output.received_time,
                                                     reacquired=reacquired, loop=loop)
                self._streams.move_to_end(stream)
                while len(self._streams) > self.max_streams:
                    self._streams.popitem(last=False)
            elif before is not None:
                before.last_accepted = False
                before.reacquired = reacquired
        return first

    # -- the pipeline --------------------------------------------------------------------------
    def process(self, image, received_time: float | None = None,
                acquired_time: float | None = None, stream=None, log_refusal: bool = True) -> TrackingOutput:
        """Track one `SliceImage` of `stream` (None: a lone slice). `acquired_time` defaults to
        `received_time`, which defaults to now (seconds since the epoch). A refusal is logged at
        INFO once per slice; a front end that logs its own line for every slice, naming the image
        (``dicom.worker``), passes `log_refusal` False so that a refused image is one line."""
        received_time = self._clock() if received_time is None else float(received_time)
        acquired_time = received_time if acquired_time is None else float(acquired_time)
        t0 = time.perf_counter()
        with self._serial:
            with self._lock:
                known = stream is not None and stream in self._streams
            state, age = self._evidence(stream, received_time, acquired_time)
            previous = None if state is None else state.pose
            target = self.target   # read once: the precision point and the correction agree
            crop = None
            if self.area is not None and state is not None and state.last_accepted:
                try:
                    crop = self.area.crop_for(image, previous)
                except Exception:  # a geometry the area cannot handle: the full image will do
                    log.exception("no tracking area for this slice")
            output = self._register(crop.image if crop else image, received_time, acquired_time, previous, target)
            if crop is not None and output.pose is None:
                log.debug("no pose in the tracking area, retrying the full image")
                crop = None
                output = self._register(image, received_time, acquired_time, previous, target)
            output.stream, output.previous_age_s = stream, age
            loop = None
            if output.pose is not None:
                if crop is not None:
                    # centre_mm is measured from pixel (0,0): the full image's, not the crop's
                    assert output.result is not None   # a pose comes with its result
                    output.result = replace(output.result, thesis=thesis_parameters(output.pose, image.ijk_to_ras))
                loop = self._estimate(output, stream, known, state, image.ijk_to_ras)
                output = self._judge(output, target)
                self._count(output)
            first_reacquisition = self._record(stream, output, loop)
        if output.result is not None and getattr(output.result, "reacquired", None):
            # a stream of unrelated slices re-acquires every slice: INFO when continuity is lost
            log.log(logging.INFO if first_reacquisition else logging.DEBUG, "stream %s re-acquired: %s", stream,
                    output.result.reacquired)
        if log_refusal:
            _log_refusal(output)
        if crop is not None:
            output.crop_bounds = crop.bounds
        output.processing_ms = (time.perf_counter() - t0) * 1e3
        return output

    def recheck(self, output: TrackingOutput) -> TrackingOutput:
        """`output` judged again against the current target, clock and robot motion: the correction,
        robot gates and deadband for its pose (its loop estimate as it was), the registration and
        pose gates as they were (they depend on none of these). For a front end whose target
        changes between images (the Slicer module). The precision is judged again at the new
        target point: a pose too imprecise there is refused as `process` would have refused it."""
        if output.pose is None:
            return output
        kept = [v for v in output.verdicts if v.name in (Gate.REGISTRATION, Gate.QUALITY)]
        t0 = time.perf_counter()
        target = self.target
        result = output.result
        precision = GateVerdict(Gate.PRECISION, True)
        covariance = getattr(result, "covariance", None)
        if covariance is not None:  # another registrar's result keeps the verdict it had
            assert result is not None and result.standard_errors is not None   # they come with the covariance
            point = self._point_for(target)
            error = None if point is None else point_error(output.pose, covariance, point)
            precision = precision_verdict(result.standard_errors, error, self.config.max_target_error_mm)
            # refused here, a copy without its matrix: what the registrar would have given
            result = (replace(result, target_error=error) if precision.ok else
                      replace(result, ok=False, reason=precision.reason, fiducial_to_scanner=None, target_error=error))
        if precision.ok:
            judged = replace(output, result=result, verdicts=kept, correction=None, robot_ok=False, deadband=None,
                             motion_hold=None)
            judged = self._judge(judged, target)
        else:
            judged = self._finish(Verdict.NOT_FOUND, f"not tracked: {precision.reason}",
                                  [GateVerdict(Gate.REGISTRATION, False, precision.reason)],
                                  output.received_time, output.acquired_time, t0, result)
            judged.stream, judged.previous_age_s, judged.crop_bounds = (output.stream, output.previous_age_s,
                                                                        output.crop_bounds)
        _log_refusal(judged)
        return judged

    def _estimate(self, output: TrackingOutput, stream, known: bool, state, ijk_to_ras) -> StreamLoop | None:
        """The loop's estimate for an accepted pose (``tracking.loop``), set on `output`; returns the
        stream's new loop state (None for a lone slice, which keeps none)."""
        result = output.result
        covariance = getattr(result, "covariance", None)
        if stream is None or state is None:
            discontinuity = FusionReset.SCOPE if known else FusionReset.FIRST
        elif getattr(result, "reacquired", ""):
            discontinuity = FusionReset.REACQUIRED
        elif not self.continuity.within(pose_difference(state.pose, output.pose)):
            discontinuity = FusionReset.SCOPE
        else:
            discontinuity = None
        step = next_estimate(None if state is None else state.loop, output.pose, covariance,
                             output.acquired_time, self.motion.state(output.acquired_time), discontinuity)
        estimate, loop = step.estimate, step.loop
        if estimate.fused is not None:
            fused = estimate.fused
            estimate = replace(estimate, thesis=thesis_parameters(fused.matrix, ijk_to_ras),
                               standard_errors=slice_standard_errors(fused.matrix, fused.covariance, ijk_to_ras))
        output.loop = estimate
        if estimate.reset is not None and estimate.reset is not FusionReset.FIRST:
            with self._lock:
                resets = self.loop_statistics.resets
                resets[estimate.reset.value] = resets.get(estimate.reset.value, 0) + 1
            if estimate.reset is FusionReset.OUTLIER:
                # news when a still frame's estimate goes; a frame that moves without the robot
                # (breathing) fails every slice or two: DEBUG, as a re-acquisition's repeats are
                held = state.loop.fused.slices
                log.log(logging.INFO if held >= 3 else logging.DEBUG, "stream %s: pose %.1f chi2 from the estimate "
                        "fused from %d slices (limit %.1f): fusion reset", stream, estimate.chi2, held, CHI2_RESET)
        return None if stream is None else loop

    def _count(self, output: TrackingOutput) -> None:
        with self._lock:
            stats = self.loop_statistics
            stats.predicted += output.predicted is not None
            if output.held:
                stats.held += 1
                stats.stale += output.motion_hold is MotionHold.CORRECTION
                stats.unsettled += output.motion_hold is MotionHold.MOTION

    def _finish(self, name, text, verdicts, received_time, acquired_time, t0, result=None) -> TrackingOutput:
        return TrackingOutput(result=result, status_name=name, status_text=text, pose=None, correction=None,
                              robot_ok=False, verdicts=verdicts, received_time=received_time,
                              acquired_time=acquired_time, processing_ms=(time.perf_counter() - t0) * 1e3)

    def _register(self, image, received_time, acquired_time, previous, target) -> TrackingOutput:
        """The registration (its precision judged at ``target``'s point, `_point_for`) and the pose
        gates: a refusal's output, or one with the pose (status still to be judged, `_judge`)."""
        t0 = time.perf_counter()
        verdicts: list[GateVerdict] = []
        times = (verdicts, received_time, acquired_time, t0)
        try:
            result = self.registrar.register(image, previous=previous, target=self._point_for(target))
        except Exception as exc:  # a bad slice must not stop the stream
            log.exception("registration raised")
            verdicts.append(GateVerdict(Gate.REGISTRATION, False, f"error: {exc}"))
            return self._finish(Verdict.ERROR, f"registration error: {exc}", *times)

        if not result.ok or result.fiducial_to_scanner is None:
            reason = result.reason or "registration refused"
            verdicts.append(GateVerdict(Gate.REGISTRATION, False, reason))
            return self._finish(Verdict.NOT_FOUND, f"not tracked: {reason}", *times, result)
        verdicts.append(GateVerdict(Gate.REGISTRATION, True))

        quality_verdict = self.pose_gates.check(result)
        verdicts.append(quality_verdict)
        if not quality_verdict.ok:
            return self._finish(Verdict.QUALITY, f"pose refused: {quality_verdict.reason}; {_quality_text(result)}",
                                *times, result)
        output = self._finish(Verdict.OK, "", *times, result)
        output.pose = orthonormalize(np.asarray(result.fiducial_to_scanner, dtype=float))
        return output

    def _judge(self, output: TrackingOutput, target) -> TrackingOutput:
        """The correction, robot gates and deadband for a pose the pose gates passed (`output`,
        changed in place and returned), against ``target`` (the TargetToScanner read once for the
        slice, or None)."""
        verdicts = output.verdicts
        tracked = _quality_text(output.result)
        loop_text = "" if output.loop is None else output.loop.describe()
        if loop_text:
            tracked += f"; {loop_text}"
        if target is None:
            verdicts.append(GateVerdict(Gate.TARGET, False, "no TargetToScanner received"))
            return _status(output, Verdict.OK, f"tracked; {tracked}; no target")
        verdicts.append(GateVerdict(Gate.TARGET, True))

        correction = compute_correction(output.acting_pose, target)
        output.correction = correction
        step = self.step_limits.check(correction)
        verdicts.append(step)
        age_verdict = self._image_age(output.acquired_time)
        verdicts.append(age_verdict)

        corr_text = f"correction {correction.distance_mm:.2f} mm {correction.angle_deg:.2f} deg"
        if not step.ok:
            return _status(output, Verdict.STEP_LIMIT, f"tracked; {tracked}; {corr_text} refused: {step.reason}")
        if not age_verdict.ok:
            return _status(output, Verdict.IMAGE_AGE, f"tracked; {tracked}; {corr_text} refused: {age_verdict.reason}")
        motion = self.motion.state(output.acquired_time)
        output.motion_hold = motion.hold
        if output.motion_hold is not None:
            verdict = GateVerdict(Gate.DEADBAND, False, _motion_hold_reason(motion, self.motion.settle_s))
        else:
            output.deadband = self.deadband.check(correction, output.acting_covariance)
            verdict = output.deadband.gate()
        verdicts.append(verdict)
        if not verdict.ok:
            return _status(output, Verdict.HELD, f"tracked; {tracked}; {corr_text} held: {verdict.reason}")
        output.robot_ok = True
        return _status(output, Verdict.OK, f"tracked; {tracked}; {corr_text}")

    def _image_age(self, acquired_time) -> GateVerdict:
        age = self._clock() - acquired_time
        limit = self.config.max_image_age_s
        if age > limit:
            return GateVerdict(Gate.IMAGE_AGE, False, f"image {age * 1e3:.0f} ms old > {limit * 1e3:.0f} ms")
        if age < -limit:
            return GateVerdict(Gate.IMAGE_AGE, False,
                               f"image time {-age * 1e3:.0f} ms in the future: clocks out of step")
        return GateVerdict(Gate.IMAGE_AGE, True)

def _motion_hold_reason(motion: MotionState, settle_s: float) -> str:
    """The deadband gate's reason for a correction held by the robot's motion (`motion.hold` set)."""
    if motion.hold is MotionHold.CORRECTION:
        since, event = motion.since_correction_s, "it went out"
    else:
        since, event = motion.since_motion_s, "the robot's last position change"
    assert since is not None   # held: that correction or motion report happened
    return (f"{motion.hold}: image acquired {abs(since) * 1e3:.0f} ms {'before' if since <= 0 else 'after'} "
            f"{event} (settle {settle_s * 1e3:.0f} ms)")


def _status(output: TrackingOutput, name: Verdict, text: str) -> TrackingOutput:
    output.status_name, output.status_text = name, text
    return output


def _log_refusal(output: TrackingOutput) -> None:
    # once per slice, for its final verdict: not for a tracking area that the full image then retried
    if output.status_code != StatusCode.OK:
        log.info("slice refused (%s): %s", output.status_name, output.status_text)


def _quality_text(result) -> str:
    """Spots, RMS and what decided the symmetry, for the STATUS text."""
    rms = result.rms_residual_mm
    rms_text = "n/a" if rms is None else f"{rms:.3f} mm"
    text = f"spots {result.spots}, rms {rms_text}"
    error = getattr(result, "target_error", None)
    if error is not None:
        text += f", predicted error at the target {error.rms_mm:.2f} mm"
    if getattr(result, "hint", ""):
        text += f", hint {result.hint}"
    if getattr(result, "reacquired", ""):
        text += f" (re-acquired: {result.reacquired})"
    return text
