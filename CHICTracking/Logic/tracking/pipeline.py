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
                       (`TrackingPipeline.target_point`: `PipelineConfig.target_point`, else the
                       TargetToScanner's origin while a target is set): the predicted 1σ error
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
                       TIME_OUT).
The robot's own workphase gate (BRP) is applied by the robot link, which knows the workphase.
An exception in registration never escapes: it becomes STATUS 2 UNKNOWN_ERROR with its message.
"""
from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, replace

import numpy as np

from ..core.continuity import ContinuityLimits
from ..core.correction import Gate, GateVerdict, PoseGates, StepLimits, compute_correction
from ..core.images import PixelBox
from ..core.registration import MAX_TARGET_ERROR_MM, Registrar, precision_verdict
from ..core.target_error import PointError, PointFrame, TargetPoint, point_error
from ..core.thesis_parameters import thesis_parameters
from ..core.transforms import orthonormalize, require_rigid
from .status import StatusCode, Verdict
from .tracking_area import TrackingArea

log = logging.getLogger(__name__)

@dataclass(frozen=True)
class PipelineConfig:
    """Gate thresholds. Lengths mm, angles degrees, times seconds. The pose and step defaults are
    the core's (`PoseGates`, `StepLimits`): 0.3 mm RMS, 8 spots, 5 mm and 5 degrees per step.
    ``target_point``: the point the precision is judged at (a tool's tip fixed to the fiducial, or
    a RAS point); None: the TargetToScanner's origin while a target is set, else no point (the
    axis and spin standard errors). ``max_target_error_mm``: the predicted 1σ error allowed there
    (``core.registration.MAX_TARGET_ERROR_MM``)."""
    fiducial: str = "chic"
    method: str = "model"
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
    target_point: TargetPoint | None = None
    max_target_error_mm: float = MAX_TARGET_ERROR_MM

    def continuity(self) -> ContinuityLimits:
        return ContinuityLimits(max_translation_mm=self.continuity_mm, max_rotation_deg=self.continuity_deg,
                                max_age_s=self.continuity_age_s)


@dataclass(frozen=True)
class TrackingOutput:
    """What one slice produced; never changed once returned (a changed copy is ``dataclasses.replace``).

    `pose` is the orthonormalized FiducialToScanner when the pose gates passed, else None.
    `correction` is the core's `Correction` (inv(pose) @ target) when the pose
    gates passed and a target exists, else None. `robot_ok` is True only when the correction exists
    and every robot gate passed. `status_name` (a verdict of `tracking.status`), its
    `status_code` and `status_text` are the CHICStatus to send.
    Times: `received_time` and `acquired_time` in seconds since the epoch, `processing_ms` wall time.
    `crop_bounds` (a `PixelBox`): the tracking area the result came from, None for the full image;
    the result's thesis parameters are those of the full image. `stream`: the key it was tracked
    under; `previous_age_s`: how old that stream's previous pose was (None: there was none, or it
    was too old to count).
    """
    result: object | None
    status_text: str
    status_name: Verdict
    pose: np.ndarray | None
    correction: object | None
    robot_ok: bool
    verdicts: tuple[GateVerdict, ...] = ()
    received_time: float = 0.0
    acquired_time: float = 0.0
    processing_ms: float = 0.0
    crop_bounds: PixelBox | None = None
    stream: object = None
    previous_age_s: float | None = None

    @property
    def status_code(self) -> StatusCode:
        return self.status_name.code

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
    stream's latest slice was accepted (the tracking area is lost until one is) and whether it was
    re-acquired (the log says so once per loss of continuity, not for every slice)."""
    pose: np.ndarray
    acquired_time: float
    received_time: float
    last_accepted: bool = True
    reacquired: bool = False


class TrackingPipeline:
    """Registration + gates + correction for streams of slices. Thread-safe.

    `registrar` defaults to `Registrar(config.fiducial, method=config.method)` with the config's
    continuity limits; pass another object with `register(image, previous=None)` to use a
    different one. `clock` returns the current time in seconds since the epoch (the image-age
    gate's "now"). At most `max_streams` streams keep a previous pose (the least recently used is
    forgotten first); a front end calls `forget(stream)` when a stream ends.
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
        self._streams: OrderedDict = OrderedDict()

    # -- state shared with the network side ---------------------------------------------------
    def set_target(self, target_to_scanner) -> None:
        """Keep the requested pose (4x4 RAS, mm); None forgets it. Raises PoseError, keeping the
        previous target, if the matrix is not rigid (`require_rigid`): a target is never repaired."""
        if target_to_scanner is None:
            with self._lock:
                self._target = None
            return
        m = require_rigid(target_to_scanner, "TargetToScanner")
        with self._lock:
            self._target = m

    @property
    def target(self) -> np.ndarray | None:
        with self._lock:
            return None if self._target is None else self._target.copy()

    def target_point(self) -> TargetPoint | None:
        """The point the precision is judged at now: the configured one, else the current
        TargetToScanner's origin (RAS), else None."""
        return self._point_for(self.target)

    def _point_for(self, target) -> TargetPoint | None:
        """`target_point` for the TargetToScanner ``target`` (4x4 RAS, or None) read once."""
        if self.config.target_point is not None:
            return self.config.target_point
        return None if target is None else TargetPoint(tuple(float(v) for v in target[:3, 3]), PointFrame.SCANNER)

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

    def _record(self, stream, output: TrackingOutput) -> bool:
        """Keep `output` as `stream`'s latest slice; True when it is the stream's first
        re-acquisition since a slice that was not re-acquired (what the log reports at INFO)."""
        if stream is None:
            return False
        reacquired = output.result is not None and bool(getattr(output.result, "reacquired", ""))
        with self._lock:
            before = self._streams.get(stream)
            first = reacquired and not (before is not None and before.reacquired)
            if output.pose is not None:
                self._streams[stream] = _StreamState(output.pose, output.acquired_time, output.received_time,
                                                     reacquired=reacquired)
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
            state, age = self._evidence(stream, received_time, acquired_time)
            previous = None if state is None else state.pose
            crop = None
            if self.area is not None and state is not None and state.last_accepted:
                try:
                    crop = self.area.crop_for(image, previous)
                except Exception:  # a geometry the area cannot handle: the full image will do
                    log.exception("no tracking area for this slice")
            output = self._process(crop.image if crop else image, received_time, acquired_time, previous)
            if crop is not None and output.pose is None:
                log.debug("no pose in the tracking area, retrying the full image")
                crop = None
                output = self._process(image, received_time, acquired_time, previous)
            output = replace(output, stream=stream, previous_age_s=age)
            first_reacquisition = self._record(stream, output)
        if output.result is not None and getattr(output.result, "reacquired", ""):
            # a stream of unrelated slices re-acquires every slice: INFO when continuity is lost
            log.log(logging.INFO if first_reacquisition else logging.DEBUG, "stream %s re-acquired: %s", stream,
                    output.result.reacquired)
        if log_refusal:
            _log_refusal(output)
        if crop is not None:
            # centre_mm is measured from pixel (0,0): the full image's, not the crop's
            output = replace(output, crop_bounds=crop.bounds,
                             result=replace(output.result, thesis=thesis_parameters(output.pose, image.ijk_to_ras)))
        return replace(output, processing_ms=(time.perf_counter() - t0) * 1e3)

    def recheck(self, output: TrackingOutput) -> TrackingOutput:
        """`output` judged again against the current target and clock: the correction and robot
        gates for its pose, the registration and pose gates as they were (they depend on neither).
        For a front end whose target changes between images (the Slicer module). The precision
        is judged again at the new target point: a pose too imprecise there is refused as
        `process` would have refused it."""
        if output.pose is None:
            return output
        kept = [v for v in output.verdicts if v.name in (Gate.REGISTRATION, Gate.QUALITY)]
        t0 = time.perf_counter()
        target = self.target
        result = output.result
        precision = GateVerdict(Gate.PRECISION, True)
        covariance = getattr(result, "covariance", None)
        if covariance is not None:  # another registrar's result keeps the verdict it had
            point = self._point_for(target)
            error = None if point is None else point_error(output.pose, covariance, point)
            precision = precision_verdict(result.standard_errors, error, self.config.max_target_error_mm)
            # refused here, a copy without its matrix: what the registrar would have given
            result = (replace(result, target_error=error) if precision.ok else
                      replace(result, ok=False, reason=precision.reason, fiducial_to_scanner=None, target_error=error))
        if precision.ok:
            judged = self._judge(result, output.pose, kept, output.received_time, output.acquired_time, t0, target)
        else:
            judged = self._finish(Verdict.NOT_FOUND, f"not tracked: {precision.reason}",
                                  [GateVerdict(Gate.REGISTRATION, False, precision.reason)],
                                  output.received_time, output.acquired_time, t0, result)
        judged = replace(judged, stream=output.stream, previous_age_s=output.previous_age_s,
                         crop_bounds=output.crop_bounds)
        _log_refusal(judged)
        return judged

    def _finish(self, name, text, verdicts, received_time, acquired_time, t0, result=None, pose=None,
                correction=None, robot_ok=False) -> TrackingOutput:
        return TrackingOutput(result=result, status_name=name, status_text=text,
                              pose=pose, correction=correction, robot_ok=robot_ok, verdicts=tuple(verdicts),
                              received_time=received_time, acquired_time=acquired_time,
                              processing_ms=(time.perf_counter() - t0) * 1e3)

    def _process(self, image, received_time, acquired_time, previous) -> TrackingOutput:
        t0 = time.perf_counter()
        verdicts: list[GateVerdict] = []
        times = (verdicts, received_time, acquired_time, t0)
        target = self.target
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
        pose = orthonormalize(np.asarray(result.fiducial_to_scanner, dtype=float))
        return self._judge(result, pose, verdicts, received_time, acquired_time, t0, target)

    def _judge(self, result, pose, verdicts, received_time, acquired_time, t0, target) -> TrackingOutput:
        """The correction and robot gates for a pose the pose gates passed, against ``target``
        (the TargetToScanner read once for the slice, or None)."""
        times = (verdicts, received_time, acquired_time, t0)
        quality = _quality_text(result)
        if target is None:
            verdicts.append(GateVerdict(Gate.TARGET, False, "no TargetToScanner received"))
            return self._finish(Verdict.OK, f"tracked; {quality}; no target", *times, result, pose)
        verdicts.append(GateVerdict(Gate.TARGET, True))

        correction = compute_correction(pose, target)
        step = self.step_limits.check(correction)
        verdicts.append(step)
        age_verdict = self._image_age(acquired_time)
        verdicts.append(age_verdict)

        corr_text = f"correction {correction.distance_mm:.2f} mm {correction.angle_deg:.2f} deg"
        if not step.ok:
            return self._finish(Verdict.STEP_LIMIT, f"tracked; {quality}; {corr_text} refused: {step.reason}",
                                *times, result, pose, correction)
        if not age_verdict.ok:
            return self._finish(Verdict.IMAGE_AGE, f"tracked; {quality}; {corr_text} refused: {age_verdict.reason}",
                                *times, result, pose, correction)
        return self._finish(Verdict.OK, f"tracked; {quality}; {corr_text}", *times, result, pose, correction, True)

    def _image_age(self, acquired_time) -> GateVerdict:
        age = self._clock() - acquired_time
        limit = self.config.max_image_age_s
        if age > limit:
            return GateVerdict(Gate.IMAGE_AGE, False, f"image {age * 1e3:.0f} ms old > {limit * 1e3:.0f} ms")
        if age < -limit:
            return GateVerdict(Gate.IMAGE_AGE, False, f"image time {-age * 1e3:.0f} ms in the future: clocks out of step")
        return GateVerdict(Gate.IMAGE_AGE, True)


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
