"""The Cramér–Rao bound of the pose near a perpendicular cut: continuous in the plane's tilt, and
reached by the fit (seeded draws)."""
import numpy as np
import pytest

from CHICTracking.Logic.core.crlb import pose_covariance
from CHICTracking.Logic.core.registration import Registrar
from CHICTracking.Logic.core.simulate import SimulationOptions, simulate_slice, standard_geometry
from CHICTracking.Logic.core.transforms import invert_rigid, log_so3, plane_to_scanner
from CHICTracking.Logic.sim.demo import demo_poses
from CHICTracking.Logic.sim.plane_following import AxialTravel
from CHICTracking.Logic.tracking.scan_plane import plane_geometry, plane_matrix

OPTIONS = SimulationOptions()
# A pose of the travel demo (`bench-plane`), 29 of 39 slices along.
TRUTH = AxialTravel(demo_poses(standard_geometry()).start, 40, 25).at(29 / 39)


def _slice(tilt_deg: float) -> np.ndarray:
    """IJKToRAS of the standard slice through F's origin, its normal tilted by `tilt_deg` from F's
    axis about F's x (the way the transverse plane of a lagging pose is off)."""
    t = np.radians(tilt_deg)
    plane_f = plane_matrix([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, -np.sin(t), np.cos(t)])
    return plane_geometry(TRUTH @ plane_f, OPTIONS.shape, 0.5, 2.0)


def _rotation_bound_f_deg(geometry) -> np.ndarray:
    """(3,) 1-σ bound (degrees) of the rotation about F's x, y, z."""
    r = (invert_rigid(plane_to_scanner(geometry)) @ TRUTH)[:3, :3]
    return np.degrees(np.sqrt(np.diag(r.T @ pose_covariance("chic", TRUTH, geometry, OPTIONS)[:3, :3] @ r)))


def test_the_bound_is_continuous_in_the_tilt_near_a_perpendicular_cut():
    # The spots' shapes swing with the tube's in-plane direction, 1/tilt per radian near 0°: counted
    # as information it took the rotation bound from 0.21° at 0° to 0.014° at 0.05° (15x). What the
    # centres say changes slowly with the tilt (0.21° at 0° and at 0.64°, 0.19° at 2°): within 10 %.
    at = {tilt: _rotation_bound_f_deg(_slice(tilt)) for tilt in (0.0, 0.05, 0.64)}
    for tilt in (0.05, 0.64):
        np.testing.assert_allclose(at[tilt], at[0.0], rtol=0.1, err_msg=f"tilt {tilt}")


def test_the_fit_reaches_the_bound_at_a_small_tilt():
    """RMS over 30 seeded draws of the rotation error about F's x, y, z over its bound: 0.6-1.5.
    These draws give 1.05, 1.25, 1.25 (the protocol's fit is 1.06-1.24x its bound); an RMS of 30
    Gaussian draws is within ±35 % of its σ but for a chance of ~1e-4. Counting the spots' shapes,
    the bound across the axis was 0.097° here and the ratio 2.8."""
    geometry = _slice(0.64)
    bound = _rotation_bound_f_deg(geometry)
    registrar = Registrar("chic")
    rng = np.random.default_rng(11)
    errors = []
    for _ in range(30):
        result = registrar.register(simulate_slice("chic", TRUTH, geometry, OPTIONS, rng))
        assert result.fiducial_to_scanner is not None, result.reason
        errors.append(np.degrees(log_so3(TRUTH[:3, :3].T @ result.fiducial_to_scanner[:3, :3])))
    ratio = np.sqrt(np.mean(np.square(errors), axis=0)) / bound
    assert np.all((ratio > 0.6) & (ratio < 1.5)), (ratio, bound)
    assert bound[:2] == pytest.approx([0.21, 0.21], rel=0.1)   # the rotations across the axis
