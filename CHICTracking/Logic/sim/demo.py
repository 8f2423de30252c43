"""`chic-track demo`: the closed loop on loopback -- scanner-sim -> serve -> robot-sim.

The robot simulator holds the fiducial, starting off the target by `start_offset_mm` /
`start_offset_deg`; the scanner simulator images it where the robot put it; the tracking server
tracks each slice and sends the correction (plain) or the measured pose (BRP, NPOS) to the robot
through the gates and the deadband; an operator client sends the TargetToScanner. A live table
shows, per tracked frame: the pose error against the simulator's truth, the fused pose's error
(``tracking.pose_fusion``: the still frame's slices, what the correction is computed from), the
true remaining distance to the target, the correction, the verdict and whether the correction was
sent or held; then a summary with the robot's moves, those after the frame first came within
0.15 mm and 0.2 deg of the target (`CONVERGED_MM`, `CONVERGED_DEG`), and the end distance. The
scanner renders with jittered sub-samples (``SimulationOptions.jitter``) so that its own error is
noise, not a bias the fusion would keep. It ends by itself after `duration_s`.
(``chic-track demo --travel``, the scan plane following a travelling frame, is
``sim.plane_following.run_travel_demo``.)
"""
from __future__ import annotations

import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from ..core.simulate import SimulationOptions, standard_geometry
from ..core.thesis_parameters import pose_from_thesis_parameters
from ..core.transforms import PoseDifference, exp_so3, pose_difference
from ..igtl.messages import TransformMessage
from ..igtl.brp_procedure import Pace
from ..igtl.brp_session import BRPSettings
from ..igtl.robot_link import RobotLinkSpec
from ..igtl.tracking_server import TrackingServer
from ..igtl.transport import IGTLClient
from ..tracking.pipeline import PipelineConfig, TrackingPipeline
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


@dataclass
class DemoSummary:
    """`robot_moves` the robot made, `moves_after_convergence` of them once the truth first came
    within CONVERGED_MM / CONVERGED_DEG of the target; `held` corrections the deadband kept;
    errors mm and degrees (fused: the frames that had a fused pose)."""
    frames_sent: int = 0
    tracked: int = 0
    skipped: int = 0
    refused: int = 0
    held: int = 0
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
    scanner_holder = {}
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
        with lock:
            if err is not None:
                summary.pose_errors_mm.append(err.distance_mm)
                summary.pose_errors_deg.append(err.angle_deg)
            if fused is not None:
                summary.fused_errors_mm.append(fused.distance_mm)
                summary.fused_errors_deg.append(fused.angle_deg)
            if dist is not None and converged_at[0] is None and _converged(dist):
                converged_at[0] = output.acquired_time
            rows[0] += 1
            print(f"{rows[0]:5d} {_fmt(err)} {_fmt(fused)} {_fmt(dist)} {_fmt(step)} "
                  f"{output.status_name:<10} {_robot_column(output, verdict)[:40]}",
                  file=out, flush=True)

    pipeline = TrackingPipeline(PipelineConfig())
    server = TrackingServer(pipeline, port=0, robot=link, on_output=row)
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
          f"start {summary.start_distance.distance_mm:.2f} mm / {summary.start_distance.angle_deg:.2f} deg off target", file=out)
    print(f"{'frame':>5} {'pose err mm/deg':>16} {'fused err mm/deg':>16} {'to target mm/deg':>16} "
          f"{'correction mm/deg':>17} {'status':<10} robot", file=out)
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
    summary.refused = server.stats.refused
    summary.held = server.stats.held
    summary.robot_moves = robot.moves
    summary.moves_after_convergence = _moves_after(robot, converged_at[0])
    summary.final_distance = pose_difference(robot.pose, target)
    summary.loop = pipeline.loop_statistics.describe()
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


def _robot_column(output, verdict) -> str:
    """What went to the robot: sent, held (the deadband), or why not."""
    if verdict is None:
        return "-"
    if verdict.ok:
        return "sent"
    return "held" if output.held else verdict.reason


def _moves_after(robot, converged_at: float | None) -> int:
    """The robot's moves after the acquisition time the frame first came within the limits."""
    if converged_at is None:
        return 0
    return sum(1 for e in robot.events_of("move") if e.time > converged_at)


def _fmt(difference: PoseDifference | None) -> str:
    return f"{'-':>16}" if difference is None else f"{difference.distance_mm:8.3f}/{difference.angle_deg:7.3f}"


def _print_summary(s: DemoSummary, out):
    errs = np.array(s.pose_errors_mm) if s.pose_errors_mm else np.array([np.nan])
    errd = np.array(s.pose_errors_deg) if s.pose_errors_deg else np.array([np.nan])
    print("summary:", file=out)
    print(f"  frames sent {s.frames_sent}, tracked {s.tracked}, skipped {s.skipped}, refused {s.refused}, "
          f"held {s.held}; robot moves {s.robot_moves}, {s.moves_after_convergence} after convergence "
          f"(within {CONVERGED_MM:g} mm and {CONVERGED_DEG:g} deg)", file=out)
    print(f"  pose error vs truth: median {np.median(errs):.3f} mm / {np.median(errd):.3f} deg, "
          f"max {np.max(errs):.3f} mm / {np.max(errd):.3f} deg", file=out)
    _print_fused(s, out)
    print(f"  distance to target: start {s.start_distance.distance_mm:.3f} mm / {s.start_distance.angle_deg:.3f} deg, "
          f"end {s.final_distance.distance_mm:.3f} mm / {s.final_distance.angle_deg:.3f} deg", file=out)
    if s.loop:
        print(f"  loop: {s.loop}", file=out)
    phases = [name for code, name, _ in s.link_states]
    if phases:
        print(f"  robot link: {' -> '.join(phases)}", file=out)


def _print_fused(s: DemoSummary, out) -> None:
    if s.fused_errors_mm:
        print(f"  fused pose error vs truth: median {np.median(s.fused_errors_mm):.3f} mm / "
              f"{np.median(s.fused_errors_deg):.3f} deg", file=out)
