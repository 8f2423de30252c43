"""Requested against reached: what each move the robot carried out achieved (the thesis's future
"robot calibration mode"; docs/robot-accuracy.md).

A robot link tells an `AccuracyRecorder` what happens, each event with its time (s since the epoch,
the clock of the image acquisition times, as ``robot_motion``'s):

* `move_sent(requested, time_s, move, commanded, name, measured_s)` — the robot was sent a move towards the
  requested pose `requested` (TargetToScanner, 4x4 scanner RAS mm): a plain TRANSFORM Correction,
  a BRP NPOS (`commanded`: the motion asked for, 4x4 in the fiducial frame F, ``inv(pose) ·
  target``; `name` the message, so that only its own ACK completes it), or the BRP phase
  MOVE_TO_TARGET (entered: the robot moves on its own, `commanded` None). The robot's last
  position report then is where the move starts (`start`). A new move replaces one still pending:
  only the last one is sampled -- but not one computed on an image acquired (`measured_s`) before
  the pending move, already done, settled: the robot ignores such a stale move (robot-sim does,
  ``sim.robot_sim``), and so does the record (`stale_moves` counts them);
* `robot_done(time_s, name)` — the robot says it carried it out: plain, STATUS CURRENT_STATUS OK
  after the Correction; BRP, the NPOS acknowledged or STATUS MOVE_TO_TARGET 1;
* `robot_position(matrix, time_s)` — a CURRENT_POSITION (4x4 RAS mm): the latest one since the move
  was sent is the robot's own account of where it went (`reported`); one that differs from the
  previous report by more than ``robot_motion.MOVED_MM`` / ``MOVED_DEG`` means the robot is still
  moving;
* `tracked(pose, acquired_s, covariance)` — an accepted FiducialToScanner (4x4 RAS mm) of an image
  acquired then, with its covariance (6x6 over the right perturbation in F, ``core.pose_covariance``);
* `cancel()` — the move will not be completed (link lost, halt, refusal, fault).

A move is *settled* `settle_s` after the later of its completion and the last position report that
was a motion -- with `report_required` (BRP, whose ACK comes before the robot moves) only once a
position report came after the completion; the first pose tracked on an image acquired after that
is its `AccuracySample`,
given to `on_sample` (called outside the recorder's lock, on the caller's thread) and returned.
A front end feeds `tracked` before it offers the same image's pose to the robot: a correction
sent from that image starts the next move.

The differences (`PoseOffset`, "reached" against a reference) are in scanner RAS: the translation
of the origin of F (mm, reached − reference), the rotation vector of ``R_reached · R_referenceᵀ``
(degrees) and, with a target point, the displacement of that point: the point of F that the
requested pose puts at the target, ``x_F = inv(requested) · target_ras``, carried by each pose
(``reached · x_F − reference · x_F``, mm). The robot's own motion error compares, by its own
account, where it went with where the commanded motion from where it started leads
(``reported`` against ``start · commanded``). `summarize` gives a session's figures: the bias (the
mean difference vector and its norm), the RMS and the worst of each, in mm, degrees and mm at the
target.
"""
from __future__ import annotations

import json
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from ..core.target_error import PointFrame, TargetPoint, point_error
from ..core.transforms import invert_rigid, log_so3, pose_difference
from .robot_motion import MOVED_DEG, MOVED_MM
from .robot_protocol import RobotProtocol


class MoveKind(StrEnum):
    """What the robot was asked to do."""
    CORRECTION = "correction"           # plain: TRANSFORM Correction, done at CURRENT_STATUS OK
    NPOS = "npos"                       # BRP: an image-measured pose, done when acknowledged
    MOVE_TO_TARGET = "move_to_target"   # BRP: the phase, done at STATUS MOVE_TO_TARGET 1


@dataclass(frozen=True)
class PoseOffset:
    """How far a pose is from a reference pose, in scanner RAS: `translation_mm` (3,) the origin of
    F's displacement (reached − reference), `distance_mm` its length; `rotation_deg` (3,) the
    rotation vector of R_reached·R_referenceᵀ (degrees), `angle_deg` its length; `target_offset_mm`
    (3,) the target point's displacement and `target_mm` its length, None without a target point."""
    translation_mm: np.ndarray
    distance_mm: float
    rotation_deg: np.ndarray
    angle_deg: float
    target_offset_mm: np.ndarray | None = None
    target_mm: float | None = None


def pose_offset(reference, reached, point_fiducial=None) -> PoseOffset:
    """`reached` (4x4 RAS mm) against `reference` (4x4 RAS mm); `point_fiducial` (3, mm in F or
    None) is the point of F whose displacement is `target_offset_mm`."""
    a = np.asarray(reference, float)
    b = np.asarray(reached, float)
    translation = b[:3, 3] - a[:3, 3]
    rotation = np.degrees(log_so3(b[:3, :3] @ a[:3, :3].T))
    target = None
    if point_fiducial is not None:
        x = np.r_[np.asarray(point_fiducial, float), 1.0]
        target = (b @ x - a @ x)[:3]
    return PoseOffset(translation, float(np.linalg.norm(translation)), rotation,
                      pose_difference(a, b).angle_deg, target,
                      None if target is None else float(np.linalg.norm(target)))


@dataclass(frozen=True)
class AccuracySample:
    """One move the robot carried out. `time_s`: the acquisition time of the image the `tracked`
    pose comes from (s since the epoch); `done_s` when the robot said it was done; `protocol` and
    `move` what it was; `requested` the TargetToScanner, `tracked` the FiducialToScanner measured
    after the move, `reported` the robot's last CURRENT_POSITION since the move was sent (None: it
    sent none) — all 4x4 scanner RAS mm; `commanded` the motion the robot was sent (4x4 in F; None
    for a phase); `target_ras` (3, mm) the target point where the requested pose puts it (None
    without a point); `predicted_mm` and `predicted_target_mm`: the tracked pose's predicted 1σ
    RMS 3-D error (``core.target_error``) at F's origin and at the target point (None when its
    covariance is unknown or there is no point).

    The differences: `tracked_error` (tracked against requested: what the closed loop achieved),
    `reported_error` (reported against requested: what the robot says it did) and
    `tracking_error` (tracked against reported: what the images say of the robot's account) and
    `motion_error` (reported against ``start · commanded``: the robot's execution of the motion it was
    sent, by its own account; None without a start, a report or a commanded motion). `start` is the
    robot's last CURRENT_POSITION when the move was sent (4x4 RAS mm, None: none yet)."""
    time_s: float
    done_s: float
    protocol: RobotProtocol
    move: MoveKind
    requested: np.ndarray
    tracked: np.ndarray
    reported: np.ndarray | None = None
    commanded: np.ndarray | None = None
    target_ras: np.ndarray | None = None
    predicted_mm: float | None = None
    predicted_target_mm: float | None = None
    start: np.ndarray | None = None

    @property
    def point_fiducial(self) -> np.ndarray | None:
        """The target point in F under the requested pose (mm), None without one."""
        if self.target_ras is None:
            return None
        return (invert_rigid(self.requested) @ np.r_[np.asarray(self.target_ras, float), 1.0])[:3]

    @property
    def tracked_error(self) -> PoseOffset:
        return pose_offset(self.requested, self.tracked, self.point_fiducial)

    @property
    def reported_error(self) -> PoseOffset | None:
        return None if self.reported is None else pose_offset(self.requested, self.reported, self.point_fiducial)

    @property
    def tracking_error(self) -> PoseOffset | None:
        return None if self.reported is None else pose_offset(self.reported, self.tracked, self.point_fiducial)

    @property
    def motion_error(self) -> PoseOffset | None:
        if self.start is None or self.reported is None or self.commanded is None:
            return None
        return pose_offset(self.start @ self.commanded, self.reported, self.point_fiducial)


@dataclass
class _Move:
    requested: np.ndarray
    move: MoveKind
    sent_s: float
    commanded: np.ndarray | None
    name: str
    start: np.ndarray | None
    done_s: float | None = None
    reported: np.ndarray | None = None
    reported_after_done: bool = False


class AccuracyRecorder:
    """The state machine of the module docstring, for one robot link speaking `protocol`.
    `on_sample(AccuracySample)` gets every sample; `target_point` (``core.target_error.TargetPoint``
    or None: the front end's configured point, a tool tip in F or a RAS point) gives the samples
    their target. `settle_s`: how long the robot's position must have been still (s);
    `report_required`: a move settles only after a position report that came once it was done.
    Thread-safe."""

    def __init__(self, protocol: RobotProtocol, on_sample: Callable[[AccuracySample], None] | None = None,
                 target_point: TargetPoint | None = None, settle_s: float = 0.05, report_required: bool = False):
        self.protocol = RobotProtocol(protocol)
        self.on_sample = on_sample or (lambda sample: None)
        self.target_point = target_point
        self.settle_s = float(settle_s)
        self.report_required = bool(report_required)
        self.stale_moves = 0
        self._lock = threading.Lock()
        self._pending: _Move | None = None
        self._position: np.ndarray | None = None
        self._moved_s: float | None = None
        self.samples = 0

    @property
    def pending(self) -> bool:
        """A move was sent and its sample is not taken yet."""
        with self._lock:
            return self._pending is not None

    @property
    def pending_move(self) -> MoveKind | None:
        """What the pending move is (None: none)."""
        with self._lock:
            return None if self._pending is None else self._pending.move

    def move_sent(self, requested, time_s: float, move: MoveKind, commanded=None, name: str = "",
                  measured_s: float | None = None) -> None:
        with self._lock:
            if measured_s is not None and self._before_settled(measured_s):
                self.stale_moves += 1
                return
            self._pending = _Move(np.array(requested, float), MoveKind(move), float(time_s),
                                  None if commanded is None else np.array(commanded, float), name, self._position)

    def robot_done(self, time_s: float, name: str = "") -> None:
        """The robot completed the move named `name` ("" : whichever is pending)."""
        with self._lock:
            p = self._pending
            if p is not None and p.done_s is None and (not name or not p.name or name == p.name):
                p.done_s = float(time_s)

    def robot_position(self, matrix, time_s: float) -> None:
        m = np.array(matrix, float)
        with self._lock:
            before, self._position = self._position, m
            if before is not None:
                step = pose_difference(before, m)
                if step.distance_mm > MOVED_MM or step.angle_deg > MOVED_DEG:
                    self._moved_s = float(time_s)
            if self._pending is not None:
                self._pending.reported = m
                self._pending.reported_after_done = self._pending.done_s is not None

    def cancel(self) -> None:
        with self._lock:
            self._pending = None

    def tracked(self, pose, acquired_s: float, covariance=None) -> AccuracySample | None:
        """The sample this pose completes, or None (no move done and settled before `acquired_s`)."""
        with self._lock:
            p = self._pending
            if p is None or p.done_s is None or (self.report_required and not p.reported_after_done):
                return None
            if float(acquired_s) <= self._settled(p):
                return None
            self._pending = None
            self.samples += 1
            point = self.target_point
        sample = _sample(self.protocol, p, np.array(pose, float), float(acquired_s), covariance, point)
        self.on_sample(sample)
        return sample

    def measured_before_settled(self, measured_s: float) -> bool:
        """A move is done and waits for its sample, and an image acquired at `measured_s` (s) is from
        before it settled: it shows the frame before that move."""
        with self._lock:
            return self._before_settled(measured_s)

    def _before_settled(self, measured_s: float) -> bool:
        p = self._pending
        return p is not None and p.done_s is not None and float(measured_s) <= self._settled(p)

    def _settled(self, p: _Move) -> float:
        """When the done move `p` settles (s; lock held)."""
        assert p.done_s is not None   # asked only of a move the robot said it carried out
        return (p.done_s if self._moved_s is None else max(p.done_s, self._moved_s)) + self.settle_s


def _sample(protocol, p: _Move, pose, acquired_s, covariance, point: TargetPoint | None) -> AccuracySample:
    target_ras = None
    if point is not None:
        target_ras = p.requested[:3, :3] @ point.in_fiducial(p.requested) + p.requested[:3, 3]
    predicted = predicted_target = None
    if covariance is not None:
        predicted = point_error(pose, covariance, TargetPoint((0.0, 0.0, 0.0), PointFrame.FIDUCIAL)).rms_mm
        if target_ras is not None:
            x_f = (invert_rigid(p.requested) @ np.r_[target_ras, 1.0])[:3]
            predicted_target = point_error(pose, covariance, TargetPoint(tuple(x_f), PointFrame.FIDUCIAL)).rms_mm
    assert p.done_s is not None   # a sample is made only of a move the robot carried out
    return AccuracySample(acquired_s, p.done_s, protocol, p.move, p.requested, pose, p.reported, p.commanded,
                          target_ras, predicted, predicted_target, p.start)


# -- a session's figures ------------------------------------------------------------------------------
@dataclass(frozen=True)
class OffsetStatistics:
    """One difference over a session's samples: `count`; the bias (mean) vectors and their
    norms, the RMS of the lengths and the worst length, in mm (F's origin), degrees and mm at the
    target point (the target figures None when no sample has a point)."""
    count: int
    bias_mm: np.ndarray
    bias_norm_mm: float
    rms_mm: float
    worst_mm: float
    bias_deg: np.ndarray
    bias_norm_deg: float
    rms_deg: float
    worst_deg: float
    target_count: int = 0
    bias_target_mm: np.ndarray | None = None
    bias_target_norm_mm: float | None = None
    rms_target_mm: float | None = None
    worst_target_mm: float | None = None

    def describe(self) -> str:
        """One line: n, bias (its length, and its vector in RAS mm), RMS, worst (mm, degrees, at the
        target)."""
        vector = ", ".join(f"{v:.2f}" for v in self.bias_mm)
        text = (f"n {self.count}, bias {self.bias_norm_mm:.2f} mm (RAS {vector}) {self.bias_norm_deg:.2f} deg, "
                f"RMS {self.rms_mm:.2f} mm {self.rms_deg:.2f} deg, "
                f"worst {self.worst_mm:.2f} mm {self.worst_deg:.2f} deg")
        if self.target_count:
            text += (f"; at the target bias {self.bias_target_norm_mm:.2f} mm, RMS {self.rms_target_mm:.2f} mm, "
                     f"worst {self.worst_target_mm:.2f} mm")
        return text


def offset_statistics(offsets: Iterable[PoseOffset]) -> OffsetStatistics | None:
    """The statistics of `offsets` (None when there are none)."""
    offsets = list(offsets)
    if not offsets:
        return None
    t = np.array([o.translation_mm for o in offsets])
    r = np.array([o.rotation_deg for o in offsets])
    d = np.array([o.distance_mm for o in offsets])
    a = np.array([o.angle_deg for o in offsets])
    bias_t, bias_r = t.mean(axis=0), r.mean(axis=0)
    at_target = [o for o in offsets if o.target_offset_mm is not None]
    target = {}
    if at_target:
        p = np.array([o.target_offset_mm for o in at_target])
        lengths = np.linalg.norm(p, axis=1)
        bias_p = p.mean(axis=0)
        target = dict(target_count=len(at_target), bias_target_mm=bias_p,
                      bias_target_norm_mm=float(np.linalg.norm(bias_p)),
                      rms_target_mm=float(np.sqrt(np.mean(lengths ** 2))), worst_target_mm=float(lengths.max()))
    return OffsetStatistics(len(offsets), bias_t, float(np.linalg.norm(bias_t)), float(np.sqrt(np.mean(d ** 2))),
                            float(d.max()), bias_r, float(np.linalg.norm(bias_r)), float(np.sqrt(np.mean(a ** 2))),
                            float(a.max()), **target)


@dataclass(frozen=True)
class AccuracySummary:
    """A session's figures: `count` samples; `tracked` (tracked against requested), `reported`
    (reported against requested) and `tracking` (tracked against reported) statistics, the last
    two over the samples with a report (None when none has one); `motion` (the robot's motion
    error) over the samples that have one."""
    count: int
    tracked: OffsetStatistics | None
    reported: OffsetStatistics | None
    tracking: OffsetStatistics | None
    motion: OffsetStatistics | None = None

    def describe(self) -> str:
        """The summary in a few clauses, `tracked` first."""
        if not self.count:
            return "accuracy: no sample"
        assert self.tracked is not None   # every sample has a tracked pose
        parts = [f"accuracy (tracked vs requested): {self.tracked.describe()}"]
        if self.reported is not None:
            parts.append(f"reported vs requested: {self.reported.describe()}")
        if self.tracking is not None:
            parts.append(f"tracked vs reported: {self.tracking.describe()}")
        if self.motion is not None:
            parts.append(f"robot motion error: {self.motion.describe()}")
        return "; ".join(parts)


def summarize(samples: Iterable[AccuracySample]) -> AccuracySummary:
    samples = list(samples)
    reported = [e for s in samples if (e := s.reported_error) is not None]
    tracking = [e for s in samples if (e := s.tracking_error) is not None]
    motion = [e for s in samples if (e := s.motion_error) is not None]
    return AccuracySummary(len(samples), offset_statistics(s.tracked_error for s in samples),
                           offset_statistics(reported), offset_statistics(tracking), offset_statistics(motion))


# -- one row per sample: the columns of `history --accuracy --csv` and of the Slicer table -------------
ACCURACY_COLUMNS = (
    "time_s", "done_s", "protocol", "move",
    "tracked_dx_mm", "tracked_dy_mm", "tracked_dz_mm", "tracked_distance_mm", "tracked_angle_deg", "tracked_target_mm",
    "reported_dx_mm", "reported_dy_mm", "reported_dz_mm", "reported_distance_mm", "reported_angle_deg",
    "reported_target_mm", "tracking_distance_mm", "tracking_angle_deg", "tracking_target_mm",
    "predicted_mm", "predicted_target_mm", "target_ras", "requested", "tracked", "reported", "commanded",
    "motion_distance_mm", "motion_angle_deg", "start",
)


def _offset_fields(prefix: str, offset: PoseOffset | None, vector: bool) -> dict:
    names = ["distance_mm", "angle_deg", "target_mm"]
    if offset is None:
        values = dict.fromkeys((["dx_mm", "dy_mm", "dz_mm"] if vector else []) + names)
    else:
        values = {"distance_mm": offset.distance_mm, "angle_deg": offset.angle_deg, "target_mm": offset.target_mm}
        if vector:
            values.update(zip(("dx_mm", "dy_mm", "dz_mm"), (float(v) for v in offset.translation_mm), strict=True))
    return {f"{prefix}_{k}": v for k, v in values.items()}


def _listed(matrix):
    return None if matrix is None else np.asarray(matrix, float).tolist()


def sample_record(sample: AccuracySample) -> dict:
    """The sample as one row, keyed by `ACCURACY_COLUMNS` (matrices row-major nested lists, RAS mm;
    None where unknown)."""
    row = {"time_s": sample.time_s, "done_s": sample.done_s, "protocol": str(sample.protocol),
           "move": str(sample.move)}
    row.update(_offset_fields("tracked", sample.tracked_error, True))
    row.update(_offset_fields("reported", sample.reported_error, True))
    row.update(_offset_fields("tracking", sample.tracking_error, False))
    motion = sample.motion_error
    row.update(motion_distance_mm=None if motion is None else motion.distance_mm,
               motion_angle_deg=None if motion is None else motion.angle_deg, start=_listed(sample.start))
    row.update(predicted_mm=sample.predicted_mm, predicted_target_mm=sample.predicted_target_mm,
               target_ras=_listed(sample.target_ras), requested=_listed(sample.requested),
               tracked=_listed(sample.tracked), reported=_listed(sample.reported),
               commanded=_listed(sample.commanded))
    return {k: row[k] for k in ACCURACY_COLUMNS}


def table_cells(row: dict) -> dict:
    """A `sample_record` row (or one with more keys, e.g. a database's ``session_id``) as table cells:
    numbers and words as they are, matrices and the target point as JSON text (row-major)."""
    return {k: json.dumps(v) if isinstance(v, list) else v for k, v in row.items()}


def sample_from_record(row: dict) -> AccuracySample:
    """The sample a `sample_record` row (or a database row with those keys) describes."""
    def matrix(key):
        value = row.get(key)
        return None if value is None else np.asarray(value, float)
    return AccuracySample(float(row["time_s"]), float(row["done_s"]), RobotProtocol(row["protocol"]),
                          MoveKind(row["move"]), matrix("requested"), matrix("tracked"), matrix("reported"),
                          matrix("commanded"), matrix("target_ras"), row.get("predicted_mm"),
                          row.get("predicted_target_mm"), matrix("start"))
