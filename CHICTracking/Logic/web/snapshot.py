"""What the supervision page shows of one tracked slice, as JSON-able dicts (no I/O, no threads).

`frame_view(image, output, published, model, frame)` turns the full `SliceImage` that was tracked,
its `TrackingOutput` and what `TrackingServer.publish` sent (None where nothing was published:
dicom-serve without OpenIGTLink) into the page's view of that frame:
- ``spots``: the detected spot centres with their tube labels, and ``predicted``: where the fitted
  pose puts each tube's centreline in the slab's mid-plane (``FiducialModel.intersect_plane``), both
  as pixel coordinates (i along a row, j down the columns; pixel (0, 0)'s centre is (0, 0)) of the
  full image, also when a tracking-area crop was registered;
- the thesis parameters and their standard errors (mm, degrees), with ``direction_defined`` False
  when the elevation is within 2σ of 0 (``core.direction_rule.direction_defined``: the page then
  shows the direction and its error as undefined), the RMS residual (mm), the predicted 1σ error at
  the target point (``target_error_mm``, mm; None without a point), the CHICStatus verdict as sent
  and every gate's verdict with its reason and its label (`GATE_LABELS`), the correction (mm,
  degrees);
- ``fused``: the still frame's fused pose beside the slice's (``tracking.loop``): how many slices,
  its thesis parameters and standard errors in this slice (with its own ``direction_defined``), why
  fusion started again with this slice; None when nothing was fused (the frame moving, a refused
  slice);
- ``image``: rows, columns, pixel spacing (mm), the tube radius (mm) and the default display window
  (the 1st and 99.8th percentiles of the pixels, so that the bright tubes do not wash out the
  background).
`history_point(output, published, frame)` is the small record of one frame that the page's time
plots and refusal list keep: ``t`` is the image's acquisition time (the plots' time axis), the
direction is None where it is undefined, and the fused pose's thesis parameters are
``fused_depth_mm`` … (None without one). `accuracy_point(sample)` is one move the robot carried
out as the page's "Robot accuracy" table shows it (``tracking.robot_accuracy.AccuracySample``):
when, which move, how far the tracked and the reported poses are from the requested one (mm at F's
origin, degrees, mm at the target point) and the tracked pose's predicted error.
`scan_plane_view(mode, decision, plane)` is the scan plane after a frame (``serve --scan-plane``):
FOLLOWED or HELD and why, and the last plane sent (its centre, unit normal, and tilt from the
frame's axis).
Times are seconds since the epoch.
"""
from __future__ import annotations

import math

import numpy as np

from ..core.direction_rule import direction_defined
from ..core.fiducial_model import FiducialModel
from ..core.image_io import SliceImage
from ..core.transforms import angle_between_deg, orthonormalize
from ..tracking.tracking_area import ras_to_pixels, slice_crossings

THESIS_KEYS = ("depth_mm", "centre_x_mm", "centre_y_mm", "elevation_deg", "direction_deg", "twist_deg")
# What the page calls each gate (`GateVerdict.name`, and `RobotVerdict.gate` of the robot links):
# the one table of the gates' labels.
GATE_LABELS = {"registration": "registration", "quality": "pose quality", "target": "target",
               "step": "step limit", "image_age": "image age", "deadband": "deadband", "robot": "robot link",
               "workphase": "robot workphase"}


def _number(value, digits: int = 4):
    """A float for JSON: rounded, None for a missing or non-finite value."""
    if value is None:
        return None
    value = float(value)
    return round(value, digits) if math.isfinite(value) else None


def predicted_crossings(model: FiducialModel, fiducial_to_scanner: np.ndarray, ijk_to_ras: np.ndarray) -> list:
    """Where ``fiducial_to_scanner`` puts each tube that crosses the slice's mid-plane inside its
    extent: [{"tube", "i", "j"}] in pixel coordinates."""
    crossings = slice_crossings(model, fiducial_to_scanner, ijk_to_ras)
    if len(crossings.tubes) == 0:
        return []
    ij = ras_to_pixels(crossings.points_ras, ijk_to_ras)
    return [{"tube": model.names[k], "i": _number(i), "j": _number(j)} for k, (i, j) in zip(crossings.tubes, ij)]


def display_window(pixels: np.ndarray) -> list:
    """[low, high] of the default grey-level window of a slice, from every other pixel of every other
    row (a display default: a quarter of the pixels gives the same window in a quarter of the time)."""
    sample = np.asarray(pixels)[::2, ::2]
    finite = sample[np.isfinite(sample)]
    if finite.size == 0:
        return [0.0, 1.0]
    low, high = np.percentile(finite, [1.0, 99.8])
    return [_number(low, 3), _number(max(high, low + 1e-6), 3)]


def _thesis(result) -> dict | None:
    return _thesis_values(getattr(result, "thesis", None))


def _thesis_values(t) -> dict | None:
    if t is None:
        return None
    values = (t.depth_mm, t.centre_mm[0], t.centre_mm[1], t.elevation_deg, t.direction_deg, t.twist_deg)
    return {key: _number(v) for key, v in zip(THESIS_KEYS, values)}


def fused_view(output) -> dict | None:
    """The fused pose of one frame as the page shows it beside the slice's (module docstring)."""
    loop = getattr(output, "loop", None)
    if loop is None or loop.fused is None:
        return None
    errors = loop.standard_errors
    return {"slices": int(loop.fused.slices), "thesis": _thesis_values(loop.thesis),
            "standard_errors": None if errors is None else {k: _number(v) for k, v in errors.items()},
            "direction_defined": loop.thesis is None or direction_defined(loop.thesis.elevation_deg, errors),
            "reset": "" if loop.reset is None else loop.reset.value}


def _fused_history(output) -> dict:
    """The fused pose's thesis parameters for the time plots (None each without one)."""
    view = fused_view(output) or {}
    thesis = dict(view.get("thesis") or {})
    if not view.get("direction_defined", True):
        thesis["direction_deg"] = None
    return {f"fused_{key}": thesis.get(key) for key in ("depth_mm", "elevation_deg", "direction_deg", "twist_deg")}


def _correction(correction) -> dict | None:
    if correction is None:
        return None
    return {"distance_mm": _number(correction.distance_mm), "angle_deg": _number(correction.angle_deg),
            "translation_mm": [_number(v) for v in correction.translation_mm],
            "rotation_vector_deg": [_number(v) for v in correction.rotation_vector_deg]}


def _gate(name: str, ok: bool, reason: str) -> dict:
    return {"name": name, "label": GATE_LABELS.get(name, name), "ok": bool(ok), "reason": reason}


def _direction_defined(result) -> bool:
    thesis = getattr(result, "thesis", None)
    return thesis is None or direction_defined(thesis.elevation_deg, getattr(result, "standard_errors", None))


def status_of(output, published) -> dict:
    """The CHICStatus as sent: the robot's answer is part of it when there is a robot link."""
    if published is not None and published.status_name:
        return {"code": int(published.status_code), "name": published.status_name, "text": published.status_text}
    return {"code": int(output.status_code), "name": output.status_name, "text": output.status_text}


def frame_view(image: SliceImage, output, published, model: FiducialModel, frame: int, observed_time: float) -> dict:
    """The page's view of one tracked frame (see the module docstring)."""
    result = output.result
    fitted = None if result is None else getattr(result, "fiducial_to_scanner", None)
    pose = output.pose if output.pose is not None else fitted
    spots = []
    if result is not None and len(getattr(result, "spot_tubes", [])):
        ij = ras_to_pixels(result.spot_positions_ras, image.ijk_to_ras)
        spots = [{"tube": tube, "i": _number(i), "j": _number(j)} for tube, (i, j) in zip(result.spot_tubes, ij)]
    errors = None if result is None else getattr(result, "standard_errors", None)
    rows, cols = image.pixels.shape
    crop = output.crop_bounds
    robot = None if published is None else published.robot_verdict
    return {
        "frame": frame,
        "acquired_time": _number(output.acquired_time, 4),
        "received_time": _number(output.received_time, 4),
        "observed_time": _number(observed_time, 4),
        "processing_ms": _number(output.processing_ms, 2),
        "status": status_of(output, published),
        "verdicts": [_gate(v.name, v.ok, v.reason) for v in output.verdicts]
                    + ([_gate(robot.gate, robot.ok, robot.reason)] if robot else []),
        "published": output.pose is not None,
        "registered": bool(result is not None and result.ok),
        "reason": "" if result is None else result.reason,
        "spots_found": 0 if result is None else int(result.spots),
        "rms_mm": None if result is None else _number(result.rms_residual_mm),
        "hint": "" if result is None else getattr(result, "hint", ""),
        "reacquired": "" if result is None else getattr(result, "reacquired", ""),
        "thesis": _thesis(result),
        "standard_errors": None if errors is None else {k: _number(v) for k, v in errors.items()},
        "target_error_mm": None if output.target_error is None else _number(output.target_error.rms_mm),
        "direction_defined": _direction_defined(result),
        "correction": _correction(output.correction),
        "fused": fused_view(output),
        "pose": None if output.pose is None else [[_number(v, 6) for v in row] for row in output.pose],
        "image": {"rows": int(rows), "cols": int(cols), "spacing_mm": [_number(s) for s in image.spacing_mm],
                  "window": display_window(image.pixels), "source": image.source,
                  "tube_radius_mm": _number(model.tube_radius_mm),
                  "crop": None if crop is None else crop.as_bounds()},
        "spots": spots,
        "predicted": [] if pose is None else predicted_crossings(model, pose, image.ijk_to_ras),
    }


def history_point(output, published, frame: int) -> dict:
    """The time plots' and refusal list's record of one frame: cheap enough for the tracker thread
    (a few attributes, no image work). The thesis parameters only of a published pose."""
    status = status_of(output, published)
    thesis = _thesis(output.result) if output.pose is not None else None
    thesis = thesis or {}
    direction = thesis.get("direction_deg") if _direction_defined(output.result) else None
    correction = output.correction
    return {"frame": frame, "t": _number(output.acquired_time, 4), "ok": status["code"] == 1,
            "published": output.pose is not None, "status": status["name"], "text": status["text"],
            "depth_mm": thesis.get("depth_mm"), "elevation_deg": thesis.get("elevation_deg"),
            "direction_deg": direction, "twist_deg": thesis.get("twist_deg"),
            "correction_mm": None if correction is None else _number(correction.distance_mm),
            "correction_deg": None if correction is None else _number(correction.angle_deg),
            **_fused_history(output)}


def accuracy_point(sample) -> dict:
    """One accuracy sample as the page's table shows it (module docstring); None where unknown."""
    tracked, reported = sample.tracked_error, sample.reported_error
    return {"t": _number(sample.time_s, 4), "protocol": str(sample.protocol), "move": str(sample.move),
            "tracked_mm": _number(tracked.distance_mm), "tracked_deg": _number(tracked.angle_deg),
            "tracked_target_mm": _number(tracked.target_mm),
            "reported_mm": None if reported is None else _number(reported.distance_mm),
            "reported_deg": None if reported is None else _number(reported.angle_deg),
            "predicted_mm": _number(sample.predicted_mm)}


def scan_plane_view(mode: str | None, decision, plane) -> dict | None:
    """The scan plane after one frame, None when it does not follow the frame. `decision` is that
    frame's `tracking.scan_plane.PlaneDecision`; `plane` the last plane sent, (PLANE_0 4x4 in scanner
    RAS, the FiducialToScanner it was chosen from, its frame), or None before the first. The page gets
    ``state`` FOLLOWED or HELD, ``reason`` (CHICScanPlane's text), ``moved`` (this frame sent a
    plane), and ``plane``: ``centre_mm`` (RAS), ``normal`` (unit, RAS) as PLANE_0 carried them, and
    ``tilt_deg``, the angle between the normal and the frame's axis (F's +z) at that pose."""
    if decision is None:
        return None
    view = {"mode": mode, "state": decision.state, "reason": decision.reason,
            "moved": decision.plane is not None, "plane": None}
    if plane is not None:
        matrix, pose, frame = plane
        sent = orthonormalize(np.asarray(matrix, float))   # what PLANE_0 carried
        normal = sent[:3, 2]
        tilt = None
        if pose is not None:
            tilt = angle_between_deg(normal, np.asarray(pose, float)[:3, 2])
        view["plane"] = {"centre_mm": [_number(v, 3) for v in sent[:3, 3]], "normal": [_number(v, 5) for v in normal],
                         "tilt_deg": _number(tilt, 3), "frame": int(frame)}
    return view
