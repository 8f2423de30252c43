"""Requested against reached (tracking.robot_accuracy): when the recorder takes a sample, the
differences it derives, a session's figures and the row of a sample.

The recorder is fed its events directly, with times chosen to fall on either side of each rule's
boundary; the differences are checked against motions whose effect is known in closed form."""
import math

import numpy as np
import pytest

from CHICTracking.Logic.core.target_error import PointFrame, TargetPoint
from CHICTracking.Logic.core.transforms import exp_so3, rigid
from CHICTracking.Logic.tracking.robot_accuracy import (
    ACCURACY_COLUMNS,
    AccuracyRecorder,
    AccuracySample,
    MoveKind,
    pose_offset,
    sample_from_record,
    sample_record,
    summarize,
)
from CHICTracking.Logic.tracking.robot_protocol import RobotProtocol

TARGET = rigid(exp_so3([0.1, -0.2, 0.3]), [10.0, -20.0, 30.0])
SETTLE = 0.05


def _recorder(point=None):
    samples = []
    return AccuracyRecorder(RobotProtocol.PLAIN, samples.append, target_point=point, settle_s=SETTLE), samples


def _shifted(pose, mm=(0.0, 0.0, 0.0), deg=(0.0, 0.0, 0.0)):
    """`pose` moved by `mm` (RAS) and turned by the RAS rotation vector `deg` about its origin."""
    out = np.array(pose, float)
    out[:3, :3] = exp_so3(np.radians(deg)) @ out[:3, :3]
    out[:3, 3] += mm
    return out


def test_a_sample_is_the_first_pose_acquired_after_the_move_settled():
    rec, samples = _recorder()
    reached = _shifted(TARGET, (0.3, 0.0, 0.0))
    rec.move_sent(TARGET, 100.0, MoveKind.CORRECTION, commanded=np.eye(4))
    assert rec.pending_move is MoveKind.CORRECTION
    assert rec.tracked(reached, 100.5) is None, "not done yet"
    rec.robot_position(reached, 100.9)
    rec.robot_done(101.0)
    assert rec.tracked(reached, 100.99) is None, "acquired before the robot said it was done"
    assert rec.tracked(reached, 101.0 + SETTLE) is None, "acquired before the settle time ran out"
    sample = rec.tracked(reached, 101.0 + 2 * SETTLE)
    assert samples == [sample] and rec.samples == 1 and not rec.pending and rec.pending_move is None
    assert sample.move is MoveKind.CORRECTION and sample.protocol is RobotProtocol.PLAIN
    assert sample.time_s == pytest.approx(101.1) and sample.done_s == 101.0
    np.testing.assert_allclose(sample.reported, reached)
    assert rec.tracked(reached, 102.0) is None, "one sample per move"


def test_a_robot_still_moving_after_done_delays_the_sample():
    """A BRP NPOS is acknowledged before the robot moves: its position reports that still change
    push the settle time on, and the last of them is the one reported."""
    rec, samples = _recorder()
    rec.robot_position(TARGET, 99.0)
    rec.move_sent(TARGET, 100.0, MoveKind.NPOS, name="NPOS_0001")
    rec.robot_done(100.1, name="NPOS_0002")   # another NPOS's ACK: not ours
    assert rec.tracked(TARGET, 101.0) is None
    rec.robot_done(100.2, name="NPOS_0001")
    step = _shifted(TARGET, (0.0, 0.5, 0.0))
    rec.robot_position(step, 100.3)            # moved: settles at 100.35
    rec.robot_position(step, 100.4)            # the same again: no motion
    assert rec.tracked(step, 100.34) is None
    sample = rec.tracked(step, 100.36)
    assert sample is not None and samples == [sample]
    np.testing.assert_allclose(sample.reported, step)


def test_the_robots_motion_error_is_its_report_against_the_commanded_motion_from_its_start():
    rec, _ = _recorder()
    start = _shifted(TARGET, (-1.0, 0.0, 0.0))
    rec.robot_position(start, 99.0)
    commanded = rigid(np.eye(3), [0.0, 2.0, 0.0])
    rec.move_sent(TARGET, 100.0, MoveKind.CORRECTION, commanded=commanded)
    went = start @ commanded
    went[:3, 3] += [0.0, 0.0, 0.1]
    rec.robot_position(went, 100.1)
    rec.robot_done(100.2)
    sample = rec.tracked(went, 101.0)
    np.testing.assert_allclose(sample.start, start)
    np.testing.assert_allclose(sample.motion_error.translation_mm, [0.0, 0.0, 0.1], atol=1e-12)
    assert summarize([sample]).motion.worst_mm == pytest.approx(0.1)


def test_a_move_measured_before_the_pending_one_settled_does_not_replace_it():
    """The robot ignores a move computed on an image taken before its last move settled (stale):
    so does the record; one measured after replaces it."""
    rec, _ = _recorder()
    rec.move_sent(TARGET, 100.0, MoveKind.MOVE_TO_TARGET)
    rec.robot_done(100.5)
    later = _shifted(TARGET, (1.0, 0.0, 0.0))
    rec.move_sent(later, 100.6, MoveKind.NPOS, measured_s=100.5 + SETTLE)   # on an image of the move
    assert rec.stale_moves == 1
    sample = rec.tracked(TARGET, 100.7)
    assert sample.move is MoveKind.MOVE_TO_TARGET
    rec.move_sent(TARGET, 101.0, MoveKind.CORRECTION)
    rec.robot_done(101.1)
    rec.move_sent(later, 101.2, MoveKind.NPOS, measured_s=101.2)          # after it settled: the robot acts
    assert rec.stale_moves == 1
    rec.robot_done(101.3)
    np.testing.assert_allclose(rec.tracked(later, 101.4).requested, later)


def test_with_report_required_a_move_settles_only_on_a_report_after_it_was_done():
    """BRP: an NPOS is acknowledged before the robot moves; a robot that ignored it reports nothing."""
    rec = AccuracyRecorder(RobotProtocol.BRP, settle_s=SETTLE, report_required=True)
    rec.robot_position(TARGET, 99.0)
    rec.move_sent(TARGET, 100.0, MoveKind.NPOS, name="NPOS_0001")
    rec.robot_position(TARGET, 100.05)           # before the ACK: not the move's end
    rec.robot_done(100.1, name="NPOS_0001")
    assert rec.tracked(TARGET, 101.0) is None
    rec.robot_position(TARGET, 101.1)
    assert rec.tracked(TARGET, 101.2).protocol is RobotProtocol.BRP


def test_a_report_before_the_move_is_not_the_robots_account_of_it():
    rec, _ = _recorder()
    rec.robot_position(_shifted(TARGET, (5.0, 0.0, 0.0)), 99.0)
    rec.move_sent(TARGET, 100.0, MoveKind.CORRECTION)
    rec.robot_done(100.1)
    assert rec.tracked(TARGET, 101.0).reported is None


def test_a_new_move_replaces_the_pending_one_and_cancel_drops_it():
    rec, samples = _recorder()
    rec.move_sent(TARGET, 100.0, MoveKind.CORRECTION)
    later = _shifted(TARGET, (1.0, 0.0, 0.0))
    rec.move_sent(later, 100.2, MoveKind.CORRECTION)
    rec.robot_done(100.3)
    np.testing.assert_allclose(rec.tracked(later, 101.0).requested, later)
    rec.move_sent(TARGET, 102.0, MoveKind.CORRECTION)
    rec.cancel()
    rec.robot_done(102.1)
    assert rec.tracked(TARGET, 103.0) is None and len(samples) == 1


def test_the_differences_in_scanner_ras_and_at_a_tool_tip():
    """A tool tip 80 mm along F's z: a turn of 1 deg about RAS x at F's origin moves it
    2·80·sin(0.5 deg) mm; a shift moves every point by the shift."""
    tip = TargetPoint((0.0, 0.0, 80.0), PointFrame.FIDUCIAL)
    requested = rigid(np.eye(3), [0.0, 0.0, 0.0])
    rec, _ = _recorder(tip)
    turned = _shifted(requested, deg=(1.0, 0.0, 0.0))
    reported = _shifted(requested, mm=(0.2, -0.1, 0.0))
    rec.move_sent(requested, 0.0, MoveKind.MOVE_TO_TARGET)
    rec.robot_position(reported, 0.5)
    rec.robot_done(1.0)
    sample = rec.tracked(turned, 2.0)
    np.testing.assert_allclose(sample.target_ras, [0.0, 0.0, 80.0])
    np.testing.assert_allclose(sample.point_fiducial, [0.0, 0.0, 80.0])
    t = sample.tracked_error
    assert t.distance_mm == pytest.approx(0.0, abs=1e-12) and t.angle_deg == pytest.approx(1.0)
    np.testing.assert_allclose(t.rotation_deg, [1.0, 0.0, 0.0], atol=1e-12)
    assert t.target_mm == pytest.approx(160.0 * math.sin(math.radians(0.5)))
    np.testing.assert_allclose(t.target_offset_mm, [0.0, -80.0 * math.sin(math.radians(1.0)),
                                                    80.0 * (math.cos(math.radians(1.0)) - 1.0)], atol=1e-12)
    r = sample.reported_error
    np.testing.assert_allclose(r.translation_mm, [0.2, -0.1, 0.0])
    assert r.target_mm == pytest.approx(math.hypot(0.2, 0.1)) and r.angle_deg == pytest.approx(0.0, abs=1e-9)
    assert sample.tracking_error.distance_mm == pytest.approx(math.hypot(0.2, 0.1))


def test_a_ras_target_point_is_the_point_the_requested_pose_puts_there():
    point = TargetPoint((12.0, -18.0, 35.0), PointFrame.SCANNER)
    rec, _ = _recorder(point)
    rec.move_sent(TARGET, 0.0, MoveKind.CORRECTION)
    rec.robot_done(0.1)
    sample = rec.tracked(_shifted(TARGET, (0.0, 0.0, 0.4)), 1.0)
    np.testing.assert_allclose(sample.target_ras, point.position_mm)
    assert sample.tracked_error.target_mm == pytest.approx(0.4)


def test_without_a_point_there_is_no_target_figure_and_without_covariance_no_prediction():
    rec, _ = _recorder()
    rec.move_sent(TARGET, 0.0, MoveKind.CORRECTION)
    rec.robot_done(0.1)
    sample = rec.tracked(TARGET, 1.0)
    assert sample.target_ras is None and sample.tracked_error.target_mm is None
    assert sample.predicted_mm is None and sample.predicted_target_mm is None
    assert sample.reported_error is None and sample.tracking_error is None


def test_the_prediction_is_the_tracked_poses_error_at_the_origin_and_at_the_target():
    """Translation variances only: every point's error is the translation's, √(sum of variances)."""
    rec, _ = _recorder(TargetPoint((0.0, 0.0, 80.0), PointFrame.FIDUCIAL))
    cov = np.diag([0.0, 0.0, 0.0, 0.01, 0.04, 0.04])
    rec.move_sent(TARGET, 0.0, MoveKind.CORRECTION)
    rec.robot_done(0.1)
    sample = rec.tracked(TARGET, 1.0, cov)
    assert sample.predicted_mm == pytest.approx(0.3) and sample.predicted_target_mm == pytest.approx(0.3)


def _sample(mm, deg=(0.0, 0.0, 0.0), reported_mm=None):
    tracked = _shifted(TARGET, mm, deg)
    reported = None if reported_mm is None else _shifted(TARGET, reported_mm)
    return AccuracySample(1.0, 0.9, RobotProtocol.BRP, MoveKind.NPOS, TARGET, tracked, reported,
                          target_ras=TARGET[:3, 3] + [0.0, 0.0, 10.0])


def test_a_sessions_bias_rms_and_worst():
    samples = [_sample((1.0, 0.0, 0.0), reported_mm=(0.5, 0.0, 0.0)), _sample((0.0, 1.0, 0.0)),
               _sample((-1.0, 0.0, 0.0), deg=(0.0, 0.0, 2.0)), _sample((0.0, 3.0, 0.0))]
    summary = summarize(samples)
    assert summary.count == 4
    t = summary.tracked
    np.testing.assert_allclose(t.bias_mm, [0.0, 1.0, 0.0], atol=1e-12)
    assert t.bias_norm_mm == pytest.approx(1.0)
    assert t.rms_mm == pytest.approx(math.sqrt((1 + 1 + 1 + 9) / 4))
    assert t.worst_mm == pytest.approx(3.0) and t.worst_deg == pytest.approx(2.0)
    np.testing.assert_allclose(t.bias_deg, [0.0, 0.0, 0.5], atol=1e-12)
    assert t.rms_deg == pytest.approx(1.0) and t.target_count == 4
    assert t.worst_target_mm >= 3.0
    assert summary.reported.count == 1 and summary.reported.bias_norm_mm == pytest.approx(0.5)
    assert summary.tracking.count == 1 and summary.tracking.worst_mm == pytest.approx(0.5)
    assert "n 4" in summary.describe() and "reported vs requested" in summary.describe()
    assert summarize([]).tracked is None and summarize([]).describe() == "accuracy: no sample"


def test_a_row_has_every_column_and_gives_the_sample_back():
    sample = _sample((0.1, 0.2, 0.3), reported_mm=(0.0, 0.1, 0.0))
    row = sample_record(sample)
    assert tuple(row) == ACCURACY_COLUMNS
    assert row["tracked_dz_mm"] == pytest.approx(0.3) and row["protocol"] == "brp" and row["move"] == "npos"
    again = sample_from_record(row)
    assert sample_record(again) == row
    bare = sample_record(AccuracySample(1.0, 0.9, RobotProtocol.PLAIN, MoveKind.CORRECTION, TARGET, TARGET))
    assert bare["reported_dx_mm"] is None and bare["tracking_distance_mm"] is None and bare["reported"] is None
    assert bare["motion_distance_mm"] is None and bare["start"] is None


def test_pose_offset_is_zero_for_the_same_pose():
    offset = pose_offset(TARGET, TARGET, [0.0, 0.0, 50.0])
    assert offset.distance_mm == 0.0 and offset.angle_deg == pytest.approx(0.0, abs=1e-6)
    assert offset.target_mm == pytest.approx(0.0, abs=1e-12)
