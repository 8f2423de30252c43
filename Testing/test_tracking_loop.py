"""The loop: the deadband's rule, the fused pose's honesty and resets, a step corrected, a stale
image held.

The deadband is judged on corrections of known size and covariance (pure). The rest runs real
registrations of simulated slices: the closed loop on a virtual clock (``sim.closed_loop``, robot-sim's
gain and noise errors) for the step, seeded still frames for the fused standard errors. Nothing here
is timed: figures come from ``chic-track bench-loop``.
"""
import numpy as np
import pytest

from CHICTracking.Logic.core.correction import Gate, compute_correction
from CHICTracking.Logic.core.errors import ConfigurationError
from CHICTracking.Logic.core.pose_covariance import retract, tangent
from CHICTracking.Logic.core.registration import Registrar
from CHICTracking.Logic.core.simulate import SimulationOptions, simulate_slice, standard_geometry
from CHICTracking.Logic.core.transforms import log_so3
from CHICTracking.Logic.sim.closed_loop import SETTLED_MM, LoopScenario, run_closed_loop
from CHICTracking.Logic.sim.demo import demo_poses
from CHICTracking.Logic.tracking.deadband import Deadband, correction_covariance
from CHICTracking.Logic.tracking.pipeline import TrackingPipeline
from CHICTracking.Logic.tracking.pose_fusion import fuse, start_fusion

SHAPE = (96, 96)
GEOMETRY = standard_geometry(SHAPE)
TARGET = demo_poses(GEOMETRY, SHAPE).target


@pytest.fixture(scope="module")
def registrar():
    reg = Registrar("chic")
    reg.warm_up()
    return reg


def _correction(translation_mm=(0, 0, 0), rotation_deg=(0, 0, 0)):
    """The correction that moves the target by `rotation_deg` (rotation vector, F) and
    `translation_mm` (F) from the pose."""
    pose = retract(TARGET, np.r_[np.radians(rotation_deg), translation_mm])
    return compute_correction(pose, TARGET)


def _cov(rotation_deg=0.0, translation_mm=0.0):
    return np.diag([np.radians(rotation_deg) ** 2] * 3 + [translation_mm ** 2] * 3)


def test_deadband_rule():
    """Held when both parts are nothing to correct: within 3 sigma of zero, the robot's resolution
    (0.05 mm, 0.05 deg per axis) counted as a standard deviation, or smaller than that resolution."""
    band = Deadband()
    assert band.check(_correction((0.04, 0, 0))).held                  # below the resolution
    assert band.check(_correction((0.12, 0, 0))).held                  # 2.4 sigma of the resolution
    assert not band.check(_correction((0.2, 0, 0))).held               # 4 sigma: sent
    assert not band.check(_correction((0.02, 0, 0), (0.2, 0, 0))).held  # the rotation alone is enough
    # the pose's own uncertainty widens it: 0.25 mm against sqrt(0.1^2 + 0.05^2) = 0.11 mm
    loose = _cov(0.01, 0.1)
    verdict = band.check(_correction((0.25, 0, 0)), loose)
    assert verdict.held and verdict.translation_sigmas == pytest.approx(0.25 / np.hypot(0.1, 0.05), rel=0.02)
    assert not Deadband(sigma=2.0).check(_correction((0.25, 0, 0)), loose).held
    # with no sigma test left, the resolution alone decides
    assert Deadband(sigma=0.0).check(_correction((0.049, 0, 0), (0.049, 0, 0))).held
    assert not Deadband(sigma=0.0).check(_correction((0.051, 0, 0))).held
    assert not Deadband(sigma=0.0).check(_correction(rotation_deg=(0.051, 0, 0))).held
    gate = band.check(_correction((0.04, 0, 0))).gate()
    assert gate.name == "deadband" and not gate.ok and "within tolerance" in gate.reason
    with pytest.raises(ConfigurationError):
        Deadband(min_step_mm=-1)


def test_correction_covariance_is_the_scatter_of_corrections():
    """The correction's covariance (first order) against the scatter of corrections from poses drawn
    about a pose 1 mm and 1 deg off the target."""
    rng = np.random.default_rng(3)
    pose = retract(TARGET, np.r_[np.radians([0.6, -0.5, 0.6]), 0.5, -0.7, 0.5])
    cov = np.diag(np.r_[np.radians([0.2, 0.3, 0.05]), 0.01, 0.02, 0.05] ** 2)
    draws = rng.multivariate_normal(np.zeros(6), cov, 4000)
    parts = np.array([np.r_[log_so3(c.matrix[:3, :3]), c.matrix[:3, 3]]
                      for c in (compute_correction(retract(pose, d), TARGET) for d in draws)])
    predicted = correction_covariance(compute_correction(pose, TARGET), cov)
    sd = np.sqrt(np.diag(predicted))
    assert np.allclose(np.sqrt(np.diag(np.cov(parts.T))), sd, rtol=0.08)
    assert np.allclose(np.corrcoef(parts.T), predicted / np.outer(sd, sd), atol=0.08)


def test_a_pose_the_chi2_test_throws_out_keeps_the_part_that_agrees():
    """Pure fusion on a known covariance: 20 poses of a still frame, then one moved 2 mm (its rotation
    agrees: the rotation is kept, the translation is the new pose's), one turned 2 deg about F's
    origin (the translation is kept), one moved and turned (nothing is kept)."""
    rng = np.random.default_rng(7)
    cov = np.diag(np.r_[np.radians([0.12, 0.15, 0.03]), 0.004, 0.004, 0.04] ** 2)
    estimate = start_fusion(retract(TARGET, rng.multivariate_normal(np.zeros(6), cov)), cov, 0.0)
    for k in range(1, 20):
        estimate = fuse(estimate, retract(TARGET, rng.multivariate_normal(np.zeros(6), cov)), cov, 0.2 * k).fused
    assert estimate.slices == 20
    for disturbance, kept in (([0, 0, 0, 2.0, 0, 0], "rotation"), ([np.radians(2.0), 0, 0, 0, 0, 0], "translation"),
                              ([np.radians(2.0), 0, 0, 2.0, 0, 0], "")):
        moved = retract(TARGET, disturbance)
        pose = retract(moved, rng.multivariate_normal(np.zeros(6), cov))
        update = fuse(estimate, pose, cov, 4.0)
        assert update.outlier and update.kept == kept and update.fused.slices == 1
        error = tangent(moved, update.fused.matrix)
        if kept:
            part = slice(0, 3) if kept == "rotation" else slice(3, 6)
            # the kept part as precise as the 20 slices made it, not as one slice's
            sd = np.sqrt(np.diag(update.fused.covariance))[part]
            assert np.all(sd < 0.5 * np.sqrt(np.diag(cov))[part])
            assert np.all(np.abs(error[part]) < 4 * sd), (kept, error, sd)
        else:
            np.testing.assert_allclose(update.fused.matrix, pose)


def test_two_mm_step_is_corrected_within_three_frames(registrar):
    """A still frame at the target, knocked 2 mm along R before frame 8: no move before the step (the
    still frame is held), the fused estimate thrown out by the chi2 test at the step, a correction
    on the step's own frame, and three frames later the frame within 0.15 mm of the target, and
    turned by no more than one slice's measurement (the corrections after the step come from single
    slices: 3 sigma of its rotation) and the robot's own noise (3 sigma of robot-sim's 0.05 deg per
    axis) allow."""
    step = 8
    run = run_closed_loop(LoopScenario("step", frames=step + 4, step_mm=2.0, step_frame=step), seed=0,
                          registrar=registrar, options=SimulationOptions(shape=SHAPE, jitter=True))
    before, after = run.frames[:step], run.frames[step:]
    assert not any(f.sent for f in before) and all(f.status == "HELD" for f in before[1:])
    assert before[-1].fused_slices == step
    assert after[0].reset == "χ² outlier" and after[0].sent
    assert 1 <= run.robot_moves <= 3
    back = after[3].to_target
    single_deg = np.degrees(np.sqrt(np.trace(after[0].fused_covariance[:3, :3])))
    assert back.distance_mm <= SETTLED_MM and back.angle_deg <= 3 * single_deg + 3 * np.sqrt(3) * 0.05, back


def test_fused_standard_errors_match_the_scatter(registrar):
    """Calibration: 8 still frames of the demo's target, 12 seeded slices each, fused by the
    pipeline; the fused pose's error whitened by its covariance has an RMS (per degree of freedom)
    within 0.7-1.4 of 1, over all six parameters and over the rotation and the translation apart
    (48 and 24 degrees of freedom: known to about 10 % and 15 %)."""
    options = SimulationOptions(shape=SHAPE, jitter=True)
    whitened = {"all": [], "rotation": [], "translation": []}
    for run in range(8):
        rng = np.random.default_rng(500 + run)
        pipeline = TrackingPipeline(registrar=registrar)
        for k in range(12):
            output = pipeline.process(simulate_slice("chic", TARGET, GEOMETRY, options, rng), stream="scanner",
                                      acquired_time=1000.0 + 0.2 * k, received_time=1000.0 + 0.2 * k)
        fused = output.fused
        assert fused is not None and fused.slices == 12, output.status_text
        error, cov = tangent(TARGET, fused.matrix), fused.covariance
        whitened["all"].append(error @ np.linalg.solve(cov, error) / 6)
        whitened["rotation"].append(error[:3] @ np.linalg.solve(cov[:3, :3], error[:3]) / 3)
        whitened["translation"].append(error[3:] @ np.linalg.solve(cov[3:, 3:], error[3:]) / 3)
    for part, values in whitened.items():
        ratio = float(np.sqrt(np.mean(values)))
        assert 0.7 < ratio < 1.4, (part, ratio)


def test_an_image_from_before_the_last_correction_is_held(registrar):
    """A correction measured on an image acquired before the last correction went out would move the
    robot a second time: held, however large; the next image acquired after it is judged again."""
    rng = np.random.default_rng(1)
    now = [100.0]
    pipeline = TrackingPipeline(registrar=registrar, clock=lambda: now[0])
    pipeline.set_target(retract(TARGET, [0, 0, 0, 1.0, 0, 0]))
    options = SimulationOptions(shape=SHAPE)
    first = pipeline.process(simulate_slice("chic", TARGET, GEOMETRY, options, rng), stream="s",
                             acquired_time=100.0, received_time=100.0)
    assert first.robot_ok and first.status_name == "OK"
    pipeline.motion.correction_sent(100.0, now=100.3)
    now[0] = 100.6
    older = pipeline.process(simulate_slice("chic", TARGET, GEOMETRY, options, rng), stream="s",
                             acquired_time=100.2, received_time=100.2)
    assert older.status_name == "HELD" and not older.robot_ok and "before the last correction" in older.status_text
    assert older.fused is None   # the frame may be moving: nothing is fused
    later = pipeline.process(simulate_slice("chic", TARGET, GEOMETRY, options, rng), stream="s",
                             acquired_time=100.5, received_time=100.5)
    assert later.robot_ok and later.loop.reset.value == "correction sent"
    assert pipeline.loop_statistics.held == 1 and pipeline.loop_statistics.stale == 1


def test_an_image_from_before_the_robots_own_motion_settled_is_held(registrar):
    """The robot moved by itself (a BRP travel, MOVE_TO_TARGET, a hand on a plain robot: its
    CURRENT_POSITION changed, no correction went out): a correction measured on an image acquired
    before the last change + settle_s describes where the robot was: held (the deadband gate, the
    verdict HELD); a report within the robot's resolution is no motion; an image after the settle acts."""
    rng = np.random.default_rng(2)
    now = [100.0]
    pipeline = TrackingPipeline(registrar=registrar, clock=lambda: now[0])
    pipeline.set_target(retract(TARGET, [0, 0, 0, 1.0, 0, 0]))
    options = SimulationOptions(shape=SHAPE)

    def image(acquired):
        now[0] = acquired + 0.1
        return pipeline.process(simulate_slice("chic", TARGET, GEOMETRY, options, rng), stream="s",
                                acquired_time=acquired, received_time=acquired)

    motion = pipeline.motion
    assert not motion.position(TARGET, now=99.0)   # the first report: where the robot is
    for k, at in enumerate((100.2, 100.3, 100.4)):  # the robot travels 0.5 mm a report
        assert motion.position(retract(TARGET, [0, 0, 0, 0, 0.5 * (k + 1), 0]), now=at)
    during = image(100.35)
    assert during.status_name == "HELD" and not during.robot_ok and during.deadband is None
    assert during.fused is None   # the frame moves: nothing fused, as before
    gate = during.verdict(Gate.DEADBAND)
    assert not gate.ok and gate.reason.startswith("measured before the robot's reported motion settled")
    assert "50 ms before the robot's last position change" in gate.reason
    assert image(100.44).status_name == "HELD"          # within settle_s (50 ms) of the last change
    assert not motion.position(retract(TARGET, [0, 0, 0, 0, 1.51, 0]), now=100.5)   # 0.01 mm: no motion
    after = image(100.52)
    assert after.robot_ok and after.status_name == "OK" and after.fused is not None   # still again: fused
    stats = pipeline.loop_statistics
    assert (stats.held, stats.stale, stats.unsettled) == (2, 0, 2)
