"""One received slice in, one tracking verdict out: the pipeline behind `chic-track serve`.

`TrackingPipeline.process(image, received_time, acquired_time)` registers a `SliceImage`
(the previous accepted pose is the symmetry hint and start value), applies the quality gates,
keeps the robot's requested pose (`TargetToScanner`), computes the correction and judges it
against the robot gates. It returns a `TrackingOutput` carrying the registration result, the
STATUS to send (OpenIGTLink code + text), the pose to publish or None, the correction or None and
every gate verdict. After an accepted pose the next slice is registered in the valid tracking
area (thesis §3.2, `TrackingArea`: the crop around the fiducial's predicted footprint); a crop
that gives no accepted pose is retried at full size, so a crop never loses a slice the full image
would track (`PipelineConfig.crop` False: always the full image). It does no networking and no queueing: "latest image wins" is the server's
job; the DICOM server (issue 5) calls the same class.

Frames: every matrix is a 4x4 in scanner RAS, mm. `FiducialToScanner` maps fiducial coordinates
to RAS, `TargetToScanner` is the pose the robot should bring the fiducial to, and the correction
is `inv(FiducialToScanner) @ TargetToScanner` (expressed in the fiducial frame). Matrices leave
this module re-orthonormalized (DESIGN §1).

Gates, in order (each yields a `GateVerdict`; the first failure sets the STATUS code):

pose gates -- a pose is published (`FiducialToScanner`) only if all pass:
  1. ``registration``  the registrar returned ok (else STATUS 4 NOT_FOUND with its reason);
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
from dataclasses import dataclass, field

import numpy as np

from CHICTracking.Logic.correction import PoseGates, StepLimits, compute_correction, orthonormalize
from CHICTracking.Logic.registration import Registrar
from CHICTracking.Logic.thesis_parameters import thesis_parameters
from CHICTracking.Logic.tracking_area import TrackingArea

log = logging.getLogger(__name__)

# OpenIGTLink STATUS codes (igtl_status.h) used by the gates.
STATUS_OK = 1
STATUS_UNKNOWN_ERROR = 2
STATUS_NOT_FOUND = 4
STATUS_ACCESS_DENIED = 5
STATUS_BUSY = 6
STATUS_TIME_OUT = 7
STATUS_OVERFLOW = 8
STATUS_NOT_READY = 13
STATUS_MANUAL_MODE = 14


@dataclass(frozen=True)
class GateVerdict:
    """One gate's decision: `name` (registration, quality, target, step, image_age, workphase)."""
    name: str
    ok: bool
    reason: str = ""


@dataclass(frozen=True)
class PipelineConfig:
    """Gate thresholds. Lengths mm, angles degrees, times seconds. The pose and step defaults are
    the core's (`PoseGates`, `StepLimits`): 0.3 mm RMS, 8 spots, 5 mm and 5 degrees per step."""
    fiducial: str = "chic"
    method: str = "model"
    max_rms_residual_mm: float = PoseGates.max_rms_residual_mm
    min_spots: int = PoseGates.min_spots
    max_translation_mm: float = StepLimits.max_translation_mm
    max_rotation_deg: float = StepLimits.max_rotation_deg
    max_image_age_s: float = 1.0
    crop: bool = True


def add_gate_arguments(parser, defaults: PipelineConfig) -> None:
    """The fiducial, method, gate and crop options of `serve` and `dicom-serve`, with `defaults`."""
    parser.add_argument("--fiducial", default=defaults.fiducial, help="chic, zframe or a model JSON file")
    parser.add_argument("--method", choices=["model", "thesis"], default=defaults.method)
    parser.add_argument("--max-rms-mm", type=float, default=defaults.max_rms_residual_mm,
                        help="pose gate: RMS spot residual (mm, %(default)s)")
    parser.add_argument("--min-spots", type=int, default=defaults.min_spots,
                        help="pose gate: spots needed (%(default)s)")
    parser.add_argument("--max-step-mm", type=float, default=defaults.max_translation_mm,
                        help="robot gate: correction translation (mm, %(default)s)")
    parser.add_argument("--max-step-deg", type=float, default=defaults.max_rotation_deg,
                        help="robot gate: correction rotation (degrees, %(default)s)")
    parser.add_argument("--max-image-age-ms", type=float, default=defaults.max_image_age_s * 1e3,
                        help="robot gate: acquisition time to tracked (ms, %(default)s)")
    parser.add_argument("--no-crop", action="store_true",
                        help="always track the full image (default: the valid tracking area after a pose)")


def config_from_arguments(args) -> PipelineConfig:
    """The `PipelineConfig` of options added by `add_gate_arguments`."""
    return PipelineConfig(fiducial=args.fiducial, method=args.method, max_rms_residual_mm=args.max_rms_mm,
                          min_spots=args.min_spots, max_translation_mm=args.max_step_mm,
                          max_rotation_deg=args.max_step_deg, max_image_age_s=args.max_image_age_ms / 1e3,
                          crop=not args.no_crop)


@dataclass
class TrackingOutput:
    """What one slice produced.

    `pose` is the orthonormalized FiducialToScanner when the pose gates passed, else None.
    `correction` is the core's `Correction` (inv(pose) @ target) when the pose
    gates passed and a target exists, else None. `robot_ok` is True only when the correction exists
    and every robot gate passed. `status_code`/`status_text` are the CHICStatus to send.
    Times: `received_time` and `acquired_time` in seconds since the epoch, `processing_ms` wall time.
    `crop_bounds` (i0, i1, j0, j1), half-open pixel indices: the tracking area the result came
    from, None for the full image; the result's thesis parameters are those of the full image.
    """
    result: object | None
    status_code: int
    status_text: str
    status_name: str
    pose: np.ndarray | None
    correction: object | None
    robot_ok: bool
    verdicts: list[GateVerdict] = field(default_factory=list)
    received_time: float = 0.0
    acquired_time: float = 0.0
    processing_ms: float = 0.0
    crop_bounds: tuple | None = None

    def verdict(self, name: str) -> GateVerdict | None:
        return next((v for v in self.verdicts if v.name == name), None)


class TrackingPipeline:
    """Registration + gates + correction for a stream of slices. Thread-safe.

    `registrar` defaults to `Registrar(config.fiducial, method=config.method)`; pass another
    object with `register(image, previous=None)` to use a different one.
    `clock` returns the current time in seconds since the epoch (the image-age gate's "now").
    """

    def __init__(self, config: PipelineConfig | None = None, registrar=None, clock=time.time):
        self.config = config or PipelineConfig()
        self.registrar = registrar or Registrar(fiducial=self.config.fiducial, method=self.config.method)
        tubes = len(getattr(getattr(self.registrar, "model", None), "tubes", ())) or self.config.min_spots
        self.pose_gates = PoseGates(max_rms_residual_mm=self.config.max_rms_residual_mm,
                                    min_spots=self.config.min_spots).for_tubes(tubes)
        self.step_limits = StepLimits(max_translation_mm=self.config.max_translation_mm,
                                      max_rotation_deg=self.config.max_rotation_deg)
        # The area needs the registrar's model to predict where the spots fall: a registrar
        # without one tracks full images.
        model = getattr(self.registrar, "model", None)
        self.area = TrackingArea(model) if self.config.crop and model is not None else None
        self._clock = clock
        self._lock = threading.Lock()
        # Slices from several front ends (dicom-serve's worker and its OpenIGTLink clients) are
        # tracked one at a time: each accepted pose is the next one's hint, start and crop.
        self._serial = threading.Lock()
        self._target: np.ndarray | None = None
        self._previous: np.ndarray | None = None

    # -- state shared with the network side ---------------------------------------------------
    def set_target(self, target_to_scanner) -> None:
        """Keep the requested pose (4x4 RAS, mm); None forgets it. Raises ValueError if not 4x4 finite."""
        if target_to_scanner is None:
            with self._lock:
                self._target = None
            return
        m = np.asarray(target_to_scanner, dtype=float)
        if m.shape != (4, 4) or not np.all(np.isfinite(m)):
            raise ValueError("TargetToScanner must be a finite 4x4 matrix")
        m = orthonormalize(m)
        with self._lock:
            self._target = m

    @property
    def target(self) -> np.ndarray | None:
        with self._lock:
            return None if self._target is None else self._target.copy()

    @property
    def previous_pose(self) -> np.ndarray | None:
        with self._lock:
            return None if self._previous is None else self._previous.copy()

    def reset(self) -> None:
        """Forget the previous pose (the next slice is registered without a hint)."""
        with self._lock:
            self._previous = None

    # -- the pipeline --------------------------------------------------------------------------
    def process(self, image, received_time: float | None = None,
                acquired_time: float | None = None) -> TrackingOutput:
        """Track one `SliceImage`. `acquired_time` defaults to `received_time`, which defaults to now."""
        received_time = self._clock() if received_time is None else float(received_time)
        acquired_time = received_time if acquired_time is None else float(acquired_time)
        t0 = time.perf_counter()
        with self._serial:
            crop = None
            if self.area is not None:
                try:
                    crop = self.area.crop_for(image, self.previous_pose)
                except Exception:  # a geometry the area cannot handle: the full image will do
                    log.exception("no tracking area for this slice")
            output = self._process(crop.image if crop else image, received_time, acquired_time)
            if crop is not None and output.pose is None:
                log.info("no pose in the tracking area, retrying the full image")
                crop = None
                output = self._process(image, received_time, acquired_time)
            if self.area is not None:
                self.area.update(output.pose is not None)
        if crop is not None:
            output.crop_bounds = crop.bounds
            # centre_mm is measured from pixel (0,0): the full image's, not the crop's
            output.result.thesis = thesis_parameters(output.pose, image.ijk_to_ras)
        output.processing_ms = (time.perf_counter() - t0) * 1e3
        return output

    def _process(self, image, received_time, acquired_time) -> TrackingOutput:
        t0 = time.perf_counter()
        with self._lock:
            previous = self._previous
            target = self._target
        verdicts: list[GateVerdict] = []

        def finish(code, name, text, result=None, pose=None, correction=None, robot_ok=False):
            out = TrackingOutput(result=result, status_code=code, status_name=name, status_text=text,
                                 pose=pose, correction=correction, robot_ok=robot_ok, verdicts=verdicts,
                                 received_time=received_time, acquired_time=acquired_time,
                                 processing_ms=(time.perf_counter() - t0) * 1e3)
            if code != STATUS_OK:
                log.info("slice refused (%s): %s", name, text)
            return out

        try:
            result = self.registrar.register(image, previous=previous)
        except Exception as exc:  # a bad slice must not stop the stream
            log.exception("registration raised")
            verdicts.append(GateVerdict("registration", False, f"error: {exc}"))
            return finish(STATUS_UNKNOWN_ERROR, "ERROR", f"registration error: {exc}")

        if not result.ok or result.fiducial_to_scanner is None:
            reason = result.reason or "registration refused"
            verdicts.append(GateVerdict("registration", False, reason))
            return finish(STATUS_NOT_FOUND, "NOT_FOUND", f"not tracked: {reason}", result)
        verdicts.append(GateVerdict("registration", True))

        ok, reason = self.pose_gates.check(result)
        verdicts.append(GateVerdict("quality", bool(ok), reason or ""))
        quality = _quality_text(result)
        if not ok:
            return finish(STATUS_ACCESS_DENIED, "QUALITY", f"pose refused: {reason}; {quality}", result)

        pose = orthonormalize(np.asarray(result.fiducial_to_scanner, dtype=float))
        with self._lock:
            self._previous = pose

        if target is None:
            verdicts.append(GateVerdict("target", False, "no TargetToScanner received"))
            return finish(STATUS_OK, "OK", f"tracked; {quality}; no target", result, pose)
        verdicts.append(GateVerdict("target", True))

        correction = compute_correction(pose, target)
        step_ok, step_reason = self.step_limits.check(correction)
        verdicts.append(GateVerdict("step", bool(step_ok), step_reason or ""))

        age = self._clock() - acquired_time
        limit = self.config.max_image_age_s
        if age > limit:
            verdicts.append(GateVerdict("image_age", False, f"image {age * 1e3:.0f} ms old > {limit * 1e3:.0f} ms"))
        elif age < -limit:
            verdicts.append(GateVerdict("image_age", False,
                                        f"image time {-age * 1e3:.0f} ms in the future: clocks out of step"))
        else:
            verdicts.append(GateVerdict("image_age", True))

        corr_text = (f"correction {correction.distance_mm:.2f} mm {correction.angle_deg:.2f} deg")
        if not step_ok:
            return finish(STATUS_OVERFLOW, "STEP_LIMIT",
                          f"tracked; {quality}; {corr_text} refused: {step_reason}", result, pose, correction)
        age_verdict = verdicts[-1]
        if not age_verdict.ok:
            return finish(STATUS_TIME_OUT, "IMAGE_AGE",
                          f"tracked; {quality}; {corr_text} refused: {age_verdict.reason}",
                          result, pose, correction)
        return finish(STATUS_OK, "OK", f"tracked; {quality}; {corr_text}", result, pose, correction, True)


def _quality_text(result) -> str:
    rms = result.rms_residual_mm
    rms_text = "n/a" if rms is None else f"{rms:.3f} mm"
    return f"spots {result.spots}, rms {rms_text}"
