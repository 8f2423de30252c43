"""The pose covariance in the fiducial frame and the predicted error at a point (core.pose_covariance,
core.target_error), and the precision verdict that uses it (core.registration.precision_verdict).

The propagation is checked against an independent derivation in the plane frame and against
sampled perturbations pushed through the exact rigid motion; the tolerance of the sampled check is
what its number of samples gives."""
import numpy as np
import pytest

from CHICTracking.Logic.core.pose_covariance import (
    fiducial_frame_covariance,
    plane_frame_covariance,
    retract,
    slice_standard_errors,
    tangent,
)
from CHICTracking.Logic.core.registration import MAX_SE, MAX_TARGET_ERROR_MM, TARGET_TOLERANCE_MM, precision_verdict
from CHICTracking.Logic.core.target_error import PointFrame, TargetPoint, point_error
from CHICTracking.Logic.core.thesis_parameters import thesis_standard_errors
from CHICTracking.Logic.core.transforms import exp_so3, perturb, rigid, skew

POINT = TargetPoint((10.0, -5.0, 80.0), PointFrame.FIDUCIAL)


@pytest.fixture
def pose():
    """A FiducialToPlane tilted 25 deg, 30 mm off the plane origin; a PlaneToScanner turned and
    shifted; a plane-frame covariance with correlations (rad, mm) as the fit gives one."""
    rng = np.random.default_rng(4)
    f2p = rigid(exp_so3([0.2, -0.35, 1.1]), [30.0, 42.0, 3.0])
    p2s = rigid(exp_so3([1.0, 0.4, -0.7]), [-80.0, 120.0, 15.0])
    a = rng.normal(size=(6, 6)) * np.r_[[2e-3] * 3, [0.05] * 3][:, None]
    return f2p, p2s, a @ a.T + np.diag([1e-7] * 3 + [1e-4] * 3)


def test_the_point_covariance_is_the_plane_frame_propagation(pose):
    """Derived again in the plane frame, where the fit's perturbation lives: the point p = F2P x
    moves by dθ x p + dt, its covariance rotated into RAS by PlaneToScanner."""
    f2p, p2s, plane_cov = pose
    p = (f2p @ np.r_[POINT.position_mm, 1.0])[:3]
    j = np.hstack([-skew(p), np.eye(3)])
    expected = p2s[:3, :3] @ j @ plane_cov @ j.T @ p2s[:3, :3].T
    error = point_error(p2s @ f2p, fiducial_frame_covariance(f2p, plane_cov), POINT)
    assert np.allclose(error.covariance_ras_mm2, expected, rtol=1e-9, atol=1e-15)
    assert np.allclose(error.point_ras_mm, (p2s @ f2p @ np.r_[POINT.position_mm, 1.0])[:3])


def test_sampled_perturbations_scatter_the_point_as_predicted(pose):
    """20000 draws of the fit's left perturbation applied exactly (exp) to FiducialToPlane: the
    point's RAS scatter matches the prediction; a trace over 20000 draws of a 3-D Gaussian is known
    to about sqrt(2/20000) = 1 %, the band is 5 of those."""
    f2p, p2s, plane_cov = pose
    rng = np.random.default_rng(5)
    draws = rng.multivariate_normal(np.zeros(6), plane_cov, size=20000)
    x = np.r_[POINT.position_mm, 1.0]
    moved = np.array([(p2s @ perturb(f2p, d) @ x)[:3] for d in draws])
    sample = np.cov(moved.T)
    error = point_error(p2s @ f2p, fiducial_frame_covariance(f2p, plane_cov), POINT)
    assert np.trace(sample) == pytest.approx(error.rms_mm ** 2, rel=0.05)
    # the largest axis: its direction and length
    values, vectors = np.linalg.eigh(sample)
    assert abs(vectors[:, -1] @ error.axis_directions_ras[0]) > 0.99
    assert np.sqrt(values[-1]) == pytest.approx(error.axes_mm[0], rel=0.05)


def test_one_convention_for_the_target_error_and_the_loop(pose):
    """The fiducial-frame covariance is over the same right perturbation that `tangent` / `retract`
    (the fusion's) measure: a small ξ retracted moves a point of F by ξθ × x + ξt, as `point_error`
    assumes; the conversion back to the plane frame gives the registration's standard errors again."""
    f2p, p2s, plane_cov = pose
    f2s = p2s @ f2p
    xi = np.r_[np.radians([0.02, -0.03, 0.01]), 0.01, 0.02, -0.015]
    moved = retract(f2s, xi)
    assert np.allclose(tangent(f2s, moved), xi, atol=1e-12)
    x = np.r_[POINT.position_mm, 1.0]
    shift_f = (np.linalg.inv(f2s) @ moved @ x)[:3] - POINT.position_mm
    # to first order: the second, |ξθ|² |x| / 2, is 2e-5 mm here
    assert np.allclose(shift_f, np.cross(xi[:3], POINT.position_mm) + xi[3:], atol=5e-5)
    cov = fiducial_frame_covariance(f2p, plane_cov)
    assert np.allclose(plane_frame_covariance(f2p, cov), plane_cov, rtol=1e-9, atol=1e-15)
    geometry = p2s @ np.diag([0.5, 0.5, 1.0, 1.0])   # a slice of 0.5 mm pixels whose plane frame is p2s
    assert slice_standard_errors(f2s, cov, geometry) == pytest.approx(thesis_standard_errors(f2p, plane_cov))


def test_a_ras_point_is_the_fiducial_point_the_pose_puts_there(pose):
    f2p, p2s, plane_cov = pose
    f2s = p2s @ f2p
    cov = fiducial_frame_covariance(f2p, plane_cov)
    ras = (f2s @ np.r_[POINT.position_mm, 1.0])[:3]
    by_ras = point_error(f2s, cov, TargetPoint(tuple(ras), PointFrame.SCANNER))
    by_f = point_error(f2s, cov, POINT)
    assert np.allclose(by_ras.point_fiducial_mm, POINT.position_mm)
    assert np.allclose(by_ras.covariance_ras_mm2, by_f.covariance_ras_mm2)
    assert by_ras.rms_mm == pytest.approx(by_f.rms_mm)


def test_the_ellipsoid_axes_are_largest_first_and_make_up_the_rms(pose):
    f2p, p2s, plane_cov = pose
    error = point_error(p2s @ f2p, fiducial_frame_covariance(f2p, plane_cov), POINT)
    assert list(error.axes_mm) == sorted(error.axes_mm, reverse=True)
    assert np.hypot.reduce(error.axes_mm) == pytest.approx(error.rms_mm)
    for length, direction in zip(error.axes_mm, error.axis_directions_ras, strict=True):
        assert np.allclose(error.covariance_ras_mm2 @ direction, length ** 2 * direction, atol=1e-12)
    assert error.as_dict() == {"target_error_mm": round(error.rms_mm, 4),
                               "target_error_axes_mm": [round(a, 4) for a in error.axes_mm]}


def test_a_lever_arm_scales_the_rotation_error():
    """A rotation error alone (0.5 deg about F's x) moves a point 100 mm along F's axis by
    100 mm x 0.5 deg, across the axis; the origin not at all."""
    cov = np.zeros((6, 6))
    cov[0, 0] = np.radians(0.5) ** 2
    far = point_error(np.eye(4), cov, TargetPoint((0.0, 0.0, 100.0), PointFrame.FIDUCIAL))
    assert far.rms_mm == pytest.approx(100 * np.radians(0.5))
    assert abs(far.axis_directions_ras[0][1]) == pytest.approx(1.0)
    assert point_error(np.eye(4), cov, TargetPoint((0.0, 0.0, 0.0), PointFrame.FIDUCIAL)).rms_mm == 0.0


def test_a_covariance_that_is_not_finite_is_an_infinite_error_and_refused():
    error = point_error(np.eye(4), np.full((6, 6), np.inf), POINT)
    assert error.rms_mm == np.inf and error.axes_mm == (np.inf,) * 3
    precise = {k: 0.0 for k in MAX_SE}
    assert not precision_verdict(precise, error).ok


SE_OK = {"depth_mm": 0.05, "centre_x_mm": 0.02, "centre_y_mm": 0.02, "axis_deg": 0.2, "spin_deg": 0.1}


def _error(rms):
    """A PointError of ``rms`` mm (isotropic)."""
    cov = np.zeros((6, 6))
    cov[3:, 3:] = np.eye(3) * rms ** 2 / 3
    return point_error(np.eye(4), cov, POINT)


def test_precision_without_a_point_is_the_standard_errors():
    assert precision_verdict(SE_OK, None).ok
    loose = precision_verdict({**SE_OK, "axis_deg": 0.8}, None)
    assert not loose.ok and loose.name == "precision"
    assert loose.reason == "pose too imprecise to use: standard error axis_deg 0.80"


def test_with_a_point_its_error_replaces_the_axis_and_spin_standard_errors():
    loose_angles = {**SE_OK, "axis_deg": 0.9, "spin_deg": 0.8}
    assert precision_verdict(loose_angles, _error(0.3)).ok
    far = precision_verdict(SE_OK, _error(0.82), 0.6)
    assert not far.ok and far.reason == "pose too imprecise to use: predicted error at the target 0.82 mm > 0.6 mm"
    # depth and centre still count: the point's error does not stand for them
    deep = precision_verdict({**SE_OK, "depth_mm": 0.4}, _error(0.3))
    assert not deep.ok and deep.reason == "pose too imprecise to use: standard error depth_mm 0.40"


def test_the_default_makes_the_tolerance_a_three_sigma_event():
    assert 3 * MAX_TARGET_ERROR_MM == pytest.approx(TARGET_TOLERANCE_MM, abs=0.03)
    assert precision_verdict(SE_OK, _error(MAX_TARGET_ERROR_MM - 1e-6)).ok
    assert not precision_verdict(SE_OK, _error(MAX_TARGET_ERROR_MM + 1e-3)).ok


def test_a_fiducial_point_does_not_depend_on_the_pose():
    p = TargetPoint((1.0, 2.0, 3.0), PointFrame.FIDUCIAL)
    assert np.allclose(p.in_fiducial(rigid(exp_so3([0.3, 0.1, 0.2]), [5.0, 6.0, 7.0])), (1.0, 2.0, 3.0))
    ras = TargetPoint((5.0, 6.0, 7.0), PointFrame.SCANNER)
    assert np.allclose(ras.in_fiducial(rigid(exp_so3([0.3, 0.1, 0.2]), [5.0, 6.0, 7.0])), 0.0)
    assert ras.as_dict() == {"frame": "scanner", "position_mm": [5.0, 6.0, 7.0]}


def test_the_bench_compares_the_gates_on_the_harder_conditions():
    """`chic-track bench --sections target`: every slice judged by each gate once; the farther the
    point, the fewer accepted (the lever arm grows the error), and the counts add up."""
    from CHICTracking.Logic.bench.accuracy import HARDER_CONDITIONS, target_gates
    out = target_gates(2 * len(HARDER_CONDITIONS), np.random.default_rng(3))
    every = out["all"]
    assert {h["n"] for h in every.values()} == {2 * len(HARDER_CONDITIONS)}
    assert {h["n"] for h in out["all combined"].values()} == {2}
    near, middle, far = (every[f"point {arm} mm"]["ok"] for arm in (20, 80, 120))
    assert far <= middle <= near <= every["axis/spin"]["n"] and far > 0
