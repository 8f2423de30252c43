"""Properties of the pose arithmetic over generated inputs (hypothesis): the rigid-transform helpers
(core.transforms), the robot correction (core.correction.compute_correction) and the thesis
parameters (core.thesis_parameters) over the measurement range. Tolerances are floating point's:
nothing here is measured, every identity is exact in real arithmetic."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from CHICTracking.Logic.core.correction import compute_correction
from CHICTracking.Logic.core.errors import PoseError
from CHICTracking.Logic.core.thesis_parameters import (
    pose_from_thesis_parameters,
    rotation_angles,
    rotation_from_angles,
    thesis_parameters,
    wrap_deg,
)
from CHICTracking.Logic.core.transforms import (
    MAX_TRANSLATION_MM,
    exp_so3,
    invert_rigid,
    orthonormalize,
    pose_difference,
    require_rigid,
    rigid,
)

settings.register_profile("chic", max_examples=150, deadline=None)
settings.load_profile("chic")

ATOL = 1e-9          # mm and unit-free rotation entries, for values up to a few hundred mm
ANGLE_ATOL_DEG = 1e-6
# Near zero elevation direction and twist are each known only to (rounding / elevation) while the
# sum is exact; a pose rebuilt from them is right to about sqrt(1e-16) = 1e-8 (rotation entries).
EULER_ATOL = 1e-7


def _rotation_vector(max_angle=np.pi * 0.999):
    """Rotation vectors with angles up to `max_angle` (radians), every axis."""
    return st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1), st.floats(0, max_angle)).filter(
        lambda v: np.linalg.norm(v[:3]) > 1e-3).map(lambda v: np.asarray(v[:3]) / np.linalg.norm(v[:3]) * v[3])


translations = st.tuples(*[st.floats(-500, 500)] * 3).map(np.asarray)
rigids = st.builds(lambda w, t: rigid(exp_so3(w), t), _rotation_vector(), translations)


def assert_rigid_close(a, b, atol=ATOL):
    np.testing.assert_allclose(a, b, atol=atol, rtol=0)


# -- core.transforms ---------------------------------------------------------------------------

@given(rigids)
def test_inverse_undoes_the_transform_both_ways(t):
    assert_rigid_close(invert_rigid(t) @ t, np.eye(4))
    assert_rigid_close(t @ invert_rigid(t), np.eye(4))
    assert_rigid_close(invert_rigid(invert_rigid(t)), t)


@given(rigids, rigids)
def test_inverse_of_a_composition(a, b):
    assert_rigid_close(invert_rigid(a @ b), invert_rigid(b) @ invert_rigid(a))


@given(rigids, st.floats(1e-7, 1e-3), st.integers(0, 2 ** 32 - 1))
def test_orthonormalize_gives_the_nearest_rotation(t, noise, seed):
    noisy = t.copy()
    noisy[:3, :3] += np.random.default_rng(seed).normal(0, noise, (3, 3))
    r = orthonormalize(noisy)
    np.testing.assert_allclose(r[:3, :3].T @ r[:3, :3], np.eye(3), atol=1e-12)
    assert np.linalg.det(r[:3, :3]) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_array_equal(r[:3, 3], noisy[:3, 3])
    # the nearest rotation is at least as near as the one the noise was added to
    assert np.linalg.norm(r[:3, :3] - noisy[:3, :3]) <= np.linalg.norm(t[:3, :3] - noisy[:3, :3]) + 1e-12
    assert_rigid_close(orthonormalize(r), r, atol=1e-12)
    assert_rigid_close(orthonormalize(t), t, atol=1e-12)


@given(rigids)
def test_orthonormalize_never_returns_a_reflection(t):
    mirrored = t.copy()
    mirrored[:3, 0] *= -1.0
    assert np.linalg.det(orthonormalize(mirrored)[:3, :3]) == pytest.approx(1.0, abs=1e-12)


@given(rigids)
def test_require_rigid_accepts_poses_as_they_are(t):
    np.testing.assert_array_equal(require_rigid(t), t)


@given(rigids, st.sampled_from(["scaled", "sheared", "reflected", "nan", "last row", "far"]))
def test_require_rigid_refuses_what_is_not_a_pose(t, defect):
    bad = t.copy()
    if defect == "scaled":
        bad[:3, :3] *= 1.001
    elif defect == "sheared":
        bad[:3, 1] += 1e-3 * bad[:3, 0]
    elif defect == "reflected":
        bad[:3, 2] *= -1.0
    elif defect == "nan":
        bad[1, 3] = np.nan
    elif defect == "far":
        bad[:3, 3] += 1e12   # a target at 1e12 mm: finite, rigid, and no pose in any scanner room
    else:
        bad[3, 0] = 1e-3
    with pytest.raises(PoseError):
        require_rigid(bad)


@given(_rotation_vector(), st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda v: np.linalg.norm(v) > 1e-3))
def test_require_rigid_bounds_the_translation_at_10_m(w, direction):
    """Up to 10 m from the origin (in any direction) is a pose; a micrometre beyond is refused."""
    unit = np.asarray(direction) / np.linalg.norm(direction)
    inside = rigid(exp_so3(w), MAX_TRANSLATION_MM * unit * (1 - 1e-12))
    np.testing.assert_array_equal(require_rigid(inside), inside)
    with pytest.raises(PoseError, match="target translation is 1e\\+04 mm, beyond 10 m"):
        require_rigid(rigid(exp_so3(w), (MAX_TRANSLATION_MM + 1e-3) * unit), "target")


@given(rigids, _rotation_vector(np.pi * 0.99), translations, rigids)
def test_pose_difference_is_the_motion_between_poses(a, w, t, c):
    b = a @ rigid(exp_so3(w), t)
    d = pose_difference(a, b)
    assert d.distance_mm == pytest.approx(np.linalg.norm(t), abs=1e-8)
    assert d.angle_deg == pytest.approx(np.degrees(np.linalg.norm(w)), abs=ANGLE_ATOL_DEG)
    back = pose_difference(b, a)
    assert (back.distance_mm, back.angle_deg) == pytest.approx((d.distance_mm, d.angle_deg), abs=1e-8)
    moved = pose_difference(c @ a, c @ b)   # the same in any frame both poses are expressed in
    assert (moved.distance_mm, moved.angle_deg) == pytest.approx((d.distance_mm, d.angle_deg), abs=1e-7)
    same = pose_difference(a, a)
    assert same.distance_mm == pytest.approx(0.0, abs=1e-9) and same.angle_deg == pytest.approx(0.0, abs=1e-5)


# -- core.correction ---------------------------------------------------------------------------

@given(rigids, rigids)
def test_correction_takes_the_tracked_pose_to_the_target(track, target):
    c = compute_correction(track, target)
    assert_rigid_close(track @ c.matrix, target, atol=1e-8)
    d = pose_difference(track, target)
    assert c.distance_mm == pytest.approx(d.distance_mm, abs=1e-8)
    assert c.angle_deg == pytest.approx(d.angle_deg, abs=ANGLE_ATOL_DEG)
    assert np.linalg.norm(c.rotation_vector_deg) == pytest.approx(c.angle_deg, abs=ANGLE_ATOL_DEG)
    np.testing.assert_allclose(c.translation_mm, c.matrix[:3, 3], atol=0)
    np.testing.assert_allclose(rotation_from_angles(c.elevation_deg, c.direction_deg, c.twist_deg),
                               c.matrix[:3, :3], atol=EULER_ATOL)


@given(rigids)
def test_correction_to_the_tracked_pose_is_the_identity(track):
    c = compute_correction(track, track)
    assert_rigid_close(c.matrix, np.eye(4), atol=1e-9)
    assert c.distance_mm == pytest.approx(0.0, abs=1e-9)


@given(rigids, rigids, st.floats(1e-6, 1e-4), st.integers(0, 2 ** 32 - 1))
def test_correction_of_float32_matrices_is_rigid(track, target, noise, seed):
    # TRANSFORM carries float32: the inputs are re-orthonormalised, so the output is a pose
    rng = np.random.default_rng(seed)
    track32, target32 = track.copy(), target.copy()
    track32[:3, :3] += rng.normal(0, noise, (3, 3))
    target32[:3, :3] += rng.normal(0, noise, (3, 3))
    require_rigid(compute_correction(track32, target32).matrix, tolerance=1e-12)


# -- core.thesis_parameters over the measurement range -----------------------------------------

def _geometry(w, spacing_i, spacing_j, thickness, origin):
    r = exp_so3(w)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2] = r[:, 0] * spacing_i, r[:, 1] * spacing_j, r[:, 2] * thickness
    m[:3, 3] = origin
    return m


geometries = st.builds(_geometry, _rotation_vector(), st.floats(0.2, 2.0), st.floats(0.2, 2.0), st.floats(1.0, 5.0),
                       st.tuples(*[st.floats(-200, 200)] * 3).map(np.asarray))
# the measurement range of the CHIC frame (bench: tilt 0-40 degrees, the central 35 mm of the axis),
# any direction and twist, the axis crossing the plane anywhere in an 80 mm field
parameters = st.fixed_dictionaries({
    "depth_mm": st.floats(-17.5, 17.5), "elevation_deg": st.floats(0.0, 40.0),
    "direction_deg": st.floats(-180.0, 180.0), "twist_deg": st.floats(-180.0, 180.0),
    "centre_mm": st.tuples(st.floats(0.0, 80.0), st.floats(0.0, 80.0))})


def _pose(p, geometry):
    return pose_from_thesis_parameters(p["depth_mm"], p["elevation_deg"], p["direction_deg"], p["twist_deg"],
                                       p["centre_mm"], geometry)


@given(parameters, geometries)
def test_thesis_parameters_round_trip_the_pose(p, geometry):
    pose = _pose(p, geometry)
    t = thesis_parameters(pose, geometry)
    again = pose_from_thesis_parameters(t.depth_mm, t.elevation_deg, t.direction_deg, t.twist_deg, t.centre_mm,
                                        geometry)
    np.testing.assert_allclose(again[:3, :3], pose[:3, :3], atol=EULER_ATOL, rtol=0)
    np.testing.assert_allclose(again[:3, 3], pose[:3, 3], atol=EULER_ATOL * 100.0, rtol=0)   # x depth, centre (mm)


@given(st.floats(1e-12, 0.1), st.floats(-np.pi, np.pi))
def test_small_elevations_are_exact(tilt_rad, direction_rad):
    # arccos(r22) would carry 1e-8 rad of rounding here: all of a 1e-8 rad tilt
    axis = np.array([np.cos(direction_rad), np.sin(direction_rad), 0.0])
    angles = rotation_angles(exp_so3(axis * tilt_rad))
    assert angles.elevation_deg == pytest.approx(np.degrees(tilt_rad), rel=1e-9)


@given(parameters, geometries)
def test_thesis_parameters_are_the_ones_the_pose_was_made_of(p, geometry):
    t = thesis_parameters(_pose(p, geometry), geometry)
    assert t.depth_mm == pytest.approx(p["depth_mm"], abs=1e-8)
    np.testing.assert_allclose(t.centre_mm, p["centre_mm"], atol=1e-8)
    assert t.elevation_deg == pytest.approx(p["elevation_deg"], abs=1e-5)
    if p["elevation_deg"] > 0.01:   # at zero elevation only the twist is defined
        assert wrap_deg(t.direction_deg - p["direction_deg"]) == pytest.approx(0.0, abs=1e-4)
        assert wrap_deg(t.twist_deg - p["twist_deg"]) == pytest.approx(0.0, abs=1e-4)
