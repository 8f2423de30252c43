"""`chic-track demo`: the closed loop on loopback -- scanner-sim -> serve -> robot-sim.

The robot simulator holds the fiducial, starting off the target by `start_offset_mm` /
`start_offset_deg`; the scanner simulator images it where the robot put it; the tracking server
tracks each slice and sends the correction (plain) or the measured pose (BRP, NPOS) to the robot
through the gates and the deadband; an operator client sends the TargetToScanner. A live table
shows, per tracked frame (`COLUMNS`, the one list every row is formatted from): the pose error
against the simulator's truth, the fused pose's error (``tracking.pose_fusion``: the still frame's
slices, what the correction is computed from), the true remaining distance to the target, the
correction, the robot's phase, what became of the frame (`FrameFate`: sent, held by the deadband
or the robot link and why, refused by a tracking gate and why) and the robot's last answer; then a
summary counting the same, the robot's moves and those after the frame first came within 0.15 mm
and 0.2 deg of the target (`CONVERGED_MM`, `CONVERGED_DEG`), the end distance, the loop's counts,
requested against reached over the moves the robot carried out (``tracking.robot_accuracy``: n,
bias, RMS, worst of the pose tracked after each move against the target) and the robot link's
states without repeats. The scanner renders with jittered sub-samples
(``SimulationOptions.jitter``) so that its own error is noise, not a bias the fusion would keep.
It ends by itself after `duration_s`.
(``chic-track demo --travel``, the scan plane following a travelling frame, is
``sim.plane_following.run_travel_demo``.)
"""
from __future__ import annotations

import collections
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from ..core.simulate import SimulationOptions, standard_geometry
from ..core.thesis_parameters import pose_from_thesis_parameters
from ..core.transforms import PoseDifference, exp_so3, pose_difference
from ..igtl.brp_procedure import Pace
from ..igtl.brp_session import BRPSettings
from ..igtl.messages import TransformMessage
from ..igtl.robot_link import RobotLinkSpec
from ..igtl.robot_reports import RobotVerdict
from ..igtl.tracking_server import TrackingServer
from ..igtl.transport import IGTLClient
from ..tracking.pipeline import PipelineConfig, TrackingPipeline
from ..tracking.robot_accuracy import AccuracySample, AccuracySummary, summarize
from ..tracking.robot_motion import MotionHold
from ..tracking.status import Verdict
from .robot_sim import RobotSim, RobotSimConfig
from .scanner_sim import ScannerSim


@dataclass(frozen=True)
class DemoPoses:
    """The demo's FiducialToScanner poses (4x4, RAS mm): the robot's ``target`` and its ``start``."""
    target: np.ndarray
    start: np.ndarray


def demo_poses(geometry, shape=(160, 160), offset_mm=3.0, offset_deg=2.0) -> DemoPoses:
    """Target crossing the middle of the slice (`shape` rows, columns), tilted 10 degrees, and a
    start pose `offset_mm` / `offset_deg` off it."""
    spacing_i, spacing_j = np.linalg.norm(geometry[:3, 0]), np.linalg.norm(geometry[:3, 1])
    centre = [(shape[1] - 1) * spacing_i / 2, (shape[0] - 1) * spacing_j / 2]
    target = pose_from_thesis_parameters(0.0, 10.0, 30.0, 10.0, centre, geometry)
    offset = np.eye(4)
    offset[:3, :3] = exp_so3(np.radians([offset_deg, 0.0, 0.0]))
    offset[:3, 3] = [offset_mm * 0.6, -offset_mm * 0.8, 0.0]
    return DemoPoses(target, target @ offset)


# The frame is "there" (for the moves counted after convergence) within these (mm, degrees).
CONVERGED_MM = 0.15
CONVERGED_DEG = 0.2


class Outcome(StrEnum):
    """What became of a tracked frame's pose."""
    SENT = "sent"          # to the robot (plain: Correction, BRP: NPOS)
    HELD = "held"          # the deadband or the robot link kept it from the robot (or no target yet)
    REFUSED = "refused"    # a tracking gate refused it: never meant for the robot


class LoopHold(StrEnum):
    """Why the deadband (``tracking.deadband``) held a correction: the `why` of its `FrameFate`."""
    WITHIN_TOLERANCE = "within tolerance"            # nothing to correct
    NOT_SETTLED = "last correction not acted"       # imaged before the last correction acted
    ROBOT_MOVED = "robot motion not settled"        # imaged before the robot's reported motion settled


@dataclass(frozen=True)
class FrameFate:
    """A frame's `outcome` and `why`: what was sent, the deadband's `LoopHold`, the robot link's
    `RobotRefusal`, or the CHICStatus verdict of the tracking gate that refused it."""
    outcome: Outcome
    why: str

    def __str__(self) -> str:
        return f"{self.outcome} {self.why}" if self.outcome is Outcome.SENT else f"{self.outcome}: {self.why}"


def frame_fate(output, verdict: RobotVerdict, sends: str) -> FrameFate:
    """What happened to `output` (a `TrackingOutput`) given the robot link's `verdict` on it;
    `sends` is what the link sends (Correction, NPOS)."""
    if verdict.ok:
        return FrameFate(Outcome.SENT, sends)
    if output.held:
        holds = {MotionHold.CORRECTION: LoopHold.NOT_SETTLED, MotionHold.MOTION: LoopHold.ROBOT_MOVED}
        hold = output.motion_hold
        return FrameFate(Outcome.HELD, LoopHold.WITHIN_TOLERANCE if hold is None else holds[hold])
    if output.status_name != Verdict.OK:
        return FrameFate(Outcome.REFUSED, output.status_name)
    if not output.robot_ok:   # tracked, but no correction: no TargetToScanner yet
        return FrameFate(Outcome.HELD, "no target")
    return FrameFate(Outcome.HELD, str(verdict.kind))


@dataclass(frozen=True)
class DemoRow:
    """One tracked frame as the table shows it: the pose error and the fused pose's error against
    the simulator's truth, the true distance to the target and the correction (mm / degrees; None:
    none), the robot's phase
    when the frame was offered (None: plain, no phases), what became of the frame, and the robot's
    last answer by then."""
    frame: int
    pose_error: PoseDifference | None
    fused_error: PoseDifference | None
    to_target: PoseDifference | None
    correction: PoseDifference | None
    phase: str | None
    fate: FrameFate
    robot_reply: str


@dataclass(frozen=True)
class Column:
    """A column of the table: its `header`, its `width` in characters (0: the last column, as wide
    as its text), how a row fills it, and the alignment (a format-spec character)."""
    header: str
    width: int
    cell: Callable[[DemoRow], str]
    align: str = ">"


def _fmt(difference: PoseDifference | None) -> str:
    return "-" if difference is None else f"{difference.distance_mm:8.3f}/{difference.angle_deg:7.3f}"


# The table, left to right: every row and the header are formatted from this one list.
COLUMNS = (
    Column("frame", 5, lambda r: str(r.frame)),
    Column("pose err mm/deg", 16, lambda r: _fmt(r.pose_error)),
    Column("fused err mm/deg", 16, lambda r: _fmt(r.fused_error)),
    Column("to target mm/deg", 16, lambda r: _fmt(r.to_target)),
    Column("correction mm/deg", 17, lambda r: _fmt(r.correction)),
    Column("phase", 14, lambda r: r.phase or "-", "<"),
    Column("status", 34, lambda r: str(r.fate), "<"),   # "held: last correction not acted"
    Column("robot's last answer", 0, lambda r: r.robot_reply or "-", "<"),
)


def table_line(cells) -> str:
    """One line of the table from its cells, in `COLUMNS` order."""
    return " ".join(f"{cell:{column.align}{column.width}}" if column.width else cell
                    for column, cell in zip(COLUMNS, cells, strict=True)).rstrip()


def header_line() -> str:
    return table_line(column.header for column in COLUMNS)


def row_line(row: DemoRow) -> str:
    return table_line(column.cell(row) for column in COLUMNS)


def link_history(names) -> list[str]:
    """The robot link's states in order, each run of one state once (a phase reports its entry,
    its transfer and its travel: one step of the procedure)."""
    return [name for k, name in enumerate(names) if k == 0 or name != names[k - 1]]


@dataclass
class DemoSummary:
    """What the demo's summary says: frames `fates`, `robot_moves` the robot made and
    `moves_after_convergence` of them once the truth first came within CONVERGED_MM /
    CONVERGED_DEG of the target, errors mm and degrees (fused: the frames that had a fused pose),
    `loop` the loop's counts (``pipeline.LoopStatistics.describe``)."""
    frames_sent: int = 0
    tracked: int = 0
    skipped: int = 0
    fates: collections.Counter = field(default_factory=collections.Counter)   # FrameFate -> frames
    robot_moves: int = 0
    moves_after_convergence: int = 0
    pose_errors_mm: list = field(default_factory=list)
    pose_errors_deg: list = field(default_factory=list)
    fused_errors_mm: list = field(default_factory=list)
    fused_errors_deg: list = field(default_factory=list)
    start_distance: PoseDifference = PoseDifference(0.0, 0.0)
    final_distance: PoseDifference = PoseDifference(0.0, 0.0)
    link_states: list = field(default_factory=list)
    loop: str = ""
    accuracy: AccuracySummary | None = None

    def count(self, outcome: Outcome) -> int:
        return sum(n for fate, n in self.fates.items() if fate.outcome is outcome)


def run_demo(duration_s=10.0, rate_hz=5.0, protocol="plain", seed=0, out=None) -> DemoSummary:
    out = out or sys.stdout
    geometry = standard_geometry()
    poses = demo_poses(geometry)
    target, start = poses.target, poses.start
    summary = DemoSummary()
    # A brisk robot: the demo shows the closed loop, not how long a BRP handshake may take (it
    # still travels to its targeting position, for 1 s).
    robot = RobotSim(start, port=0, config=RobotSimConfig(protocol=protocol, seed=seed, ack_delay_s=0.02,
                                                          completion_delay_s=0.05, move_s=0.3, travel_s=1.0))
    robot.start()
    summary.start_distance = pose_difference(robot.pose, target)
    # a simulation: nobody approves the BRP phases, so they are paced automatically (and it says so)
    link = RobotLinkSpec(protocol, "127.0.0.1", robot.port, BRPSettings(pace=Pace.AUTO))
    lock = threading.Lock()
    scanner_holder: dict[str, ScannerSim] = {}
    server_holder: dict[str, TrackingServer] = {}
    rows = [0]
    converged_at = [None]   # the acquisition time the truth first came within the convergence limits

    def row(output, verdict):
        scanner = scanner_holder.get("scanner")
        truth = scanner.truth_at(output.acquired_time) if scanner else None
        err = pose_difference(output.pose, truth) if (truth is not None and output.pose is not None) else None
        fused = _fused_error(output, truth)
        dist = pose_difference(truth, target) if truth is not None else None
        corr = output.correction
        step = None if corr is None else PoseDifference(corr.distance_mm, corr.angle_deg)
        robot_link = server_holder["server"].robot
        assert robot_link is not None   # the demo's server always has its robot link
        fate = frame_fate(output, verdict, robot_link.sends)
        with lock:
            if err is not None:
                summary.pose_errors_mm.append(err.distance_mm)
                summary.pose_errors_deg.append(err.angle_deg)
            if fused is not None:
                summary.fused_errors_mm.append(fused.distance_mm)
                summary.fused_errors_deg.append(fused.angle_deg)
            if dist is not None and converged_at[0] is None and _converged(dist):
                converged_at[0] = output.acquired_time
            summary.fates[fate] += 1
            rows[0] += 1
            print(row_line(DemoRow(rows[0], err, fused, dist, step, robot_link.phase, fate,
                                   robot_link.view().last_reply)), file=out, flush=True)

    pipeline = TrackingPipeline(PipelineConfig())
    server = TrackingServer(pipeline, port=0, robot=link, on_output=row)
    samples: list[AccuracySample] = []
    server.accuracy_observers.append(samples.append)
    server_holder["server"] = server
    server.start()
    operator = IGTLClient(on_message=lambda r: _link_message(r, summary))
    operator.connect("127.0.0.1", server.port)
    operator.send(TransformMessage(target, device_name="TargetToScanner"))
    scanner = ScannerSim("127.0.0.1", server.port, rate_hz=rate_hz, follow=("127.0.0.1", robot.port),
                         geometry=geometry, options=SimulationOptions(jitter=True), seed=seed)
    scanner.connect()
    scanner_holder["scanner"] = scanner
    pace = "; BRP pace auto (a simulation: no operator approves the phases)" if protocol == "brp" else ""
    print(f"CHICTracking demo: {protocol} robot, {rate_hz:g} images/s for {duration_s:g} s{pace}; "
          f"start {summary.start_distance.distance_mm:.2f} mm / {summary.start_distance.angle_deg:.2f} deg off target",
          file=out)
    print(header_line(), file=out)
    try:
        scanner.run(duration_s=duration_s)
        time.sleep(0.3)   # let the last slice through
    finally:
        scanner.close()
        operator.close()
        server.stop()
        robot.stop()
    summary.frames_sent = scanner.sent
    summary.tracked = server.stats.tracked
    summary.skipped = server.stats.skipped
    summary.robot_moves = robot.moves
    summary.moves_after_convergence = _moves_after(robot, converged_at[0])
    summary.final_distance = pose_difference(robot.pose, target)
    summary.loop = pipeline.loop_statistics.describe()
    summary.accuracy = summarize(samples)
    _print_summary(summary, out)
    return summary


def _link_message(received, summary):
    m = received.message
    if m.message_type == "STATUS" and m.device_name == "CHICRobotLink":
        summary.link_states.append((m.code, m.error_name, m.status_string))


def _fused_error(output, truth) -> PoseDifference | None:
    """The fused pose's error against the truth (None: no fused pose, or no truth)."""
    fused = output.fused
    return None if fused is None or truth is None else pose_difference(fused.matrix, truth)


def _converged(distance: PoseDifference) -> bool:
    return distance.distance_mm <= CONVERGED_MM and distance.angle_deg <= CONVERGED_DEG


def _moves_after(robot, converged_at: float | None) -> int:
    """The robot's moves after the acquisition time the frame first came within the limits."""
    if converged_at is None:
        return 0
    return sum(1 for e in robot.events_of("move") if e.time > converged_at)


def _reasons(s: DemoSummary, outcome: Outcome) -> str:
    reasons = [f"{fate.why} {n}" for fate, n in s.fates.most_common() if fate.outcome is outcome]
    return f" ({', '.join(reasons)})" if reasons else ""


def _print_summary(s: DemoSummary, out):
    errs = np.array(s.pose_errors_mm) if s.pose_errors_mm else np.array([np.nan])
    errd = np.array(s.pose_errors_deg) if s.pose_errors_deg else np.array([np.nan])
    print("summary:", file=out)
    print(f"  frames sent {s.frames_sent}, tracked {s.tracked}, skipped {s.skipped}; robot moves {s.robot_moves}, "
          f"{s.moves_after_convergence} after convergence (within {CONVERGED_MM:g} mm and {CONVERGED_DEG:g} deg)",
          file=out)
    print(f"  tracked frames: sent {s.count(Outcome.SENT)}, held {s.count(Outcome.HELD)}{_reasons(s, Outcome.HELD)}, "
          f"refused {s.count(Outcome.REFUSED)}{_reasons(s, Outcome.REFUSED)}", file=out)
    print(f"  pose error vs truth: median {np.median(errs):.3f} mm / {np.median(errd):.3f} deg, "
          f"max {np.max(errs):.3f} mm / {np.max(errd):.3f} deg", file=out)
    if s.fused_errors_mm:
        print(f"  fused pose error vs truth: median {np.median(s.fused_errors_mm):.3f} mm / "
              f"{np.median(s.fused_errors_deg):.3f} deg", file=out)
    print(f"  distance to target: start {s.start_distance.distance_mm:.3f} mm / {s.start_distance.angle_deg:.3f} deg, "
          f"end {s.final_distance.distance_mm:.3f} mm / {s.final_distance.angle_deg:.3f} deg", file=out)
    if s.loop:
        print(f"  loop: {s.loop}", file=out)
    if s.accuracy is not None:
        tracked = s.accuracy.tracked
        print("  requested vs reached (tracked after each move): "
              + ("no move sampled" if tracked is None else tracked.describe()), file=out)
    phases = link_history([name for code, name, _ in s.link_states])
    if phases:
        print(f"  robot link: {' -> '.join(phases)}", file=out)
