"""The closed loop on a virtual clock: simulated slices, the tracking pipeline, robot-sim's motion.

What `serve` does between a scanner and a plain robot, without sockets or waiting, so that a run
of 40 frames takes a couple of seconds and its outcome depends on the seed only: each frame is the
core's simulated slice of the frame's true pose (``SimulationOptions(jitter=True)``: the renderer's
own error is noise, not a bias the fusion would keep), tracked by `TrackingPipeline.process` on a
virtual clock; a correction every gate and the deadband pass is executed by robot-sim's
`MotionModel` (its gain and noise errors) `latency_s` after the image's acquisition, and reported to
the pipeline as `serve` reports it (``robot_motion``: the correction sent, then the robot's new
CURRENT_POSITION). Each move is recorded as the robot links record it (``tracking.robot_accuracy``:
the correction sent, the robot's report and completion at once, the sample from the next tracked
slice), the robot's report being its own pose, without the disturbance it does not know of.

A `LoopScenario` says where the frame starts and what moves it besides the robot: a drift of
`drift_mm_s` along scanner R (the robot's base or the patient creeping) and a step of `step_mm`
along R before frame `step_frame` (the base knocked). The true pose is ``Drift(t) · RobotPose``,
the target the demo's (``demo.demo_poses``). Poses FiducialToScanner (4x4, RAS mm), times seconds
from the first frame.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..core.fiducial_model import FiducialModel
from ..core.pose_covariance import tangent
from ..core.simulate import SimulationOptions, simulate_slice, standard_geometry
from ..core.transforms import PoseDifference, pose_difference
from ..tracking.pipeline import PipelineConfig, TrackingPipeline
from ..tracking.robot_accuracy import AccuracyRecorder, MoveKind
from ..tracking.robot_protocol import RobotProtocol
from .demo import demo_poses
from .robot_sim import MotionModel

# How close the frame must stay to the target to count as there (mm, degrees): the demo's goal.
SETTLED_MM = 0.15
SETTLED_DEG = 0.2
STREAM = "scanner"


@dataclass(frozen=True)
class LoopScenario:
    """One run: `frames` at `rate_hz`, the robot starting `start_mm` / `start_deg` off the target
    (as in the demo; 0, 0: exactly at it, so that any move is one too many), a drift (mm/s) and
    a step (mm, before frame `step_frame`) along scanner R, and the loop's latency from an image's
    acquisition to the robot's move (s)."""
    name: str
    frames: int = 40
    rate_hz: float = 5.0
    start_mm: float = 0.0
    start_deg: float = 0.0
    drift_mm_s: float = 0.0
    step_mm: float = 0.0
    step_frame: int | None = None
    latency_s: float = 0.03

    def disturbance(self, t: float, frame: int) -> np.ndarray:
        """Drift(t): the motion of the robot's base in scanner RAS at time `t` (s) of `frame`."""
        shift = self.drift_mm_s * t + (self.step_mm if self.step_frame is not None and frame >= self.step_frame else 0.0)
        out = np.eye(4)
        out[0, 3] = shift
        return out


@dataclass(frozen=True)
class LoopFrame:
    """One frame: its acquisition `time_s`, the `truth` imaged, the single-slice `pose` (None:
    refused), the `fused` pose and how many `fused_slices` it holds (None, 0: not fused), the
    CHICStatus verdict, whether a correction was `sent`, why fusion started again (`reset`, "" when
    it went on), the truth's distance `to_target`, and the fused pose's error in F (`fused_error`:
    rotation vector rad, translation mm) with its covariance (6x6 in F)."""
    index: int
    time_s: float
    truth: np.ndarray
    pose: np.ndarray | None
    fused: np.ndarray | None
    fused_slices: int
    status: str
    sent: bool
    reset: str
    to_target: PoseDifference
    fused_error: np.ndarray | None = None
    fused_covariance: np.ndarray | None = None


@dataclass
class LoopRun:
    """A scenario's frames, the robot's moves (frame indices), the frame's end pose and its
    distance to the target, the pipeline's loop statistics and the moves' accuracy samples
    (``tracking.robot_accuracy.AccuracySample``)."""
    scenario: LoopScenario
    frames: list = field(default_factory=list)
    moves: list = field(default_factory=list)
    final: PoseDifference = PoseDifference(0.0, 0.0)
    statistics: object = None
    accuracy: list = field(default_factory=list)

    @property
    def robot_moves(self) -> int:
        return len(self.moves)

    def settle_time_s(self, after_frame: int = 0) -> float | None:
        """From frame `after_frame`'s acquisition to the first frame after which the truth stays
        within SETTLED_MM / SETTLED_DEG of the target to the end (s); None when it never does."""
        inside = [f.to_target.distance_mm <= SETTLED_MM and f.to_target.angle_deg <= SETTLED_DEG
                  for f in self.frames] + [self.final.distance_mm <= SETTLED_MM and self.final.angle_deg <= SETTLED_DEG]
        if not inside[-1]:
            return None
        first = len(inside) - 1
        while first > after_frame and inside[first - 1]:
            first -= 1
        end = self.frames[-1].time_s + 1.0 / self.scenario.rate_hz
        when = self.frames[first].time_s if first < len(self.frames) else end
        return max(when - self.frames[after_frame].time_s, 0.0)


def run_closed_loop(scenario: LoopScenario, seed: int = 0, motion: MotionModel | None = None,
                    config: PipelineConfig | None = None, registrar=None,
                    options: SimulationOptions | None = None) -> LoopRun:
    """Run `scenario` (module docstring) with robot-sim's `motion` model (default: its defaults)
    through a new pipeline of `config` (default: serve's defaults) around `registrar` (default: the
    config's; pass one to reuse its warm kernels), slices of `options` (default: the standard slice,
    jittered)."""
    motion = motion or MotionModel()
    options = options or SimulationOptions(jitter=True)
    geometry = standard_geometry(options.shape)
    poses = demo_poses(geometry, options.shape, scenario.start_mm, scenario.start_deg)
    clock = _VirtualClock()
    pipeline = TrackingPipeline(config or PipelineConfig(), registrar=registrar, clock=clock)
    pipeline.set_target(poses.target)
    model = FiducialModel.load(pipeline.config.fiducial)
    image_rng = np.random.default_rng(seed)
    robot_rng = np.random.default_rng((seed, 1))
    robot = poses.start.copy()
    run = LoopRun(scenario)
    recorder = AccuracyRecorder(RobotProtocol.PLAIN, run.accuracy.append, pipeline.config.target_point,
                                pipeline.config.settle_s)
    recorder.robot_position(robot, 0.0)
    period = 1.0 / scenario.rate_hz
    for k in range(scenario.frames):
        t = k * period
        truth = scenario.disturbance(t, k) @ robot
        clock.now = t + scenario.latency_s
        output = pipeline.process(simulate_slice(model, truth, geometry, options, image_rng),
                                  received_time=t, acquired_time=t, stream=STREAM)
        fused = output.fused
        if output.pose is not None:
            recorder.tracked(output.pose, t, getattr(output.result, "covariance", None))
        if output.robot_ok:
            recorder.move_sent(poses.target, clock.now, MoveKind.CORRECTION, commanded=output.correction.matrix,
                               measured_s=t)
            robot = robot @ motion.execute(output.correction.matrix, robot_rng)
            pipeline.motion.correction_sent(t, now=clock.now)
            pipeline.motion.position(robot, now=clock.now)
            recorder.robot_position(robot, clock.now)
            recorder.robot_done(clock.now)
            run.moves.append(k)
        loop = output.loop
        run.frames.append(LoopFrame(
            k, t, truth, output.pose, None if fused is None else fused.matrix, 0 if fused is None else fused.slices,
            output.status_name, output.robot_ok, "" if loop is None or loop.reset is None else loop.reset.value,
            pose_difference(truth, poses.target),
            None if fused is None else tangent(truth, fused.matrix), None if fused is None else fused.covariance))
    end = scenario.frames * period
    run.final = pose_difference(scenario.disturbance(end, scenario.frames) @ robot, poses.target)
    run.statistics = pipeline.loop_statistics
    return run


class _VirtualClock:
    """The pipeline's "now" (s): set before each frame."""

    def __init__(self):
        self.now = 0.0

    def __call__(self) -> float:
        return self.now

