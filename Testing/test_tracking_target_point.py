"""The precision gate at the target point in the tracking pipeline (`serve`, `dicom-serve`, Slicer):
the point is the configured one (a tool's tip) or the TargetToScanner's origin; without either the
axis and spin standard errors decide; `recheck` judges again at a new target. Real registration
of simulated slices; the far point's distance from the noise injected (its predicted error there
is several times the limit)."""
import numpy as np
import pytest

from CHICTracking.Logic.core.registration import MAX_SE, MAX_TARGET_ERROR_MM
from CHICTracking.Logic.core.simulate import SimulationOptions, simulate_slice, standard_geometry
from CHICTracking.Logic.core.target_error import PointFrame, TargetPoint
from CHICTracking.Logic.core.thesis_parameters import pose_from_thesis_parameters
from CHICTracking.Logic.tracking.pipeline import PipelineConfig, TrackingPipeline

GEOMETRY = standard_geometry()
POSE = pose_from_thesis_parameters(0.0, 0.0, 0.0, 10.0, (39.75, 39.75), GEOMETRY)   # 0 deg tilt


def along_axis(pose, mm):
    """``pose`` moved ``mm`` along its own axis (F's z): a target whose origin is that far out."""
    shift = np.eye(4)
    shift[2, 3] = mm
    return pose @ shift


@pytest.fixture(scope="module")
def standard():
    """sigma 50: the axis's standard error about 0.35 deg, 1.2 mm at 200 mm along the axis."""
    return simulate_slice("chic", POSE, GEOMETRY, SimulationOptions(), np.random.default_rng(3))


@pytest.fixture(scope="module")
def noisy():
    """sigma 130: the axis's standard error past MAX_SE's 0.6 deg; the frame's origin still known
    to about 0.1 mm."""
    return simulate_slice("chic", POSE, GEOMETRY, SimulationOptions(sigma=130.0), np.random.default_rng(4))


def test_without_a_point_the_axis_and_spin_standard_errors_decide(noisy, standard):
    pipeline = TrackingPipeline()
    out = pipeline.process(noisy)
    assert pipeline.target_point() is None
    assert out.status_name == "NOT_FOUND" and out.pose is None and out.target_error is None
    assert out.verdict("registration").reason.startswith("pose too imprecise to use: standard error axis_deg")
    ok = TrackingPipeline().process(standard)
    assert ok.status_name == "OK" and ok.target_error is None and "predicted error" not in ok.status_text


def test_a_target_is_judged_at_its_origin(noisy):
    """A target half a millimetre from the frame: its origin is the point, the noisy slice's
    angles matter only through that short lever arm, and the correction goes out."""
    pipeline = TrackingPipeline()
    target = along_axis(POSE, 0.5)
    pipeline.set_target(target)
    out = pipeline.process(noisy)
    assert out.status_name == "OK" and out.robot_ok, out.status_text
    assert out.result.standard_errors["axis_deg"] > MAX_SE["axis_deg"]
    error = out.target_error
    assert error.point == TargetPoint(tuple(target[:3, 3]), PointFrame.SCANNER) == pipeline.target_point()
    assert error.rms_mm < MAX_TARGET_ERROR_MM / 3
    assert f"predicted error at the target {error.rms_mm:.2f} mm" in out.status_text


def test_a_far_target_refuses_by_the_error_at_it(standard):
    pipeline = TrackingPipeline()
    pipeline.set_target(along_axis(POSE, 200.0))
    out = pipeline.process(standard)
    assert out.status_name == "NOT_FOUND" and out.pose is None and not out.robot_ok
    assert out.target_error.rms_mm > 1.5 * MAX_TARGET_ERROR_MM
    assert out.status_text == (f"not tracked: pose too imprecise to use: predicted error at the target "
                               f"{out.target_error.rms_mm:.2f} mm > {MAX_TARGET_ERROR_MM:g} mm")


def test_a_configured_tool_tip_is_the_point_whatever_the_target(standard):
    tip = TargetPoint((0.0, 0.0, 200.0), PointFrame.FIDUCIAL)
    pipeline = TrackingPipeline(PipelineConfig(target_point=tip))
    pipeline.set_target(along_axis(POSE, 0.5))
    out = pipeline.process(standard)
    assert out.status_name == "NOT_FOUND" and out.target_error.point == tip == pipeline.target_point()
    assert "predicted error at the target" in out.status_text
    lenient = TrackingPipeline(PipelineConfig(target_point=tip, max_target_error_mm=5.0)).process(standard)
    assert lenient.status_name == "OK" and lenient.target_error.point == tip


def test_recheck_judges_the_precision_at_the_new_target(standard):
    """The Slicer module judges a written pose again when the target changes: a target far out
    along the axis refuses the pose as `process` would have, without its matrix; a near one
    gives the correction with the error at its origin."""
    pipeline = TrackingPipeline()
    first = pipeline.process(standard)
    assert first.status_name == "OK" and first.target_error is None
    pipeline.set_target(along_axis(POSE, 200.0))
    far = pipeline.recheck(first)
    assert far.status_name == "NOT_FOUND" and far.pose is None and not far.robot_ok and far.correction is None
    assert far.result.ok is False and far.result.fiducial_to_scanner is None
    assert far.verdict("registration").reason.startswith("pose too imprecise to use: predicted error at the target")
    assert first.result.ok and first.result.fiducial_to_scanner is not None    # the original is untouched
    near = along_axis(POSE, 0.5)
    pipeline.set_target(near)
    judged = pipeline.recheck(first)
    assert judged.status_name == "OK" and judged.robot_ok
    assert judged.target_error.point.position_mm == tuple(near[:3, 3])
