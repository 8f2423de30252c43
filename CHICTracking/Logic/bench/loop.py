"""`chic-track bench-loop`: the closed loop's figures — how often the robot moves, where it ends, and
what fusing the slices of a still frame is worth (docs/benchmarks.md quotes them).

Three cases on the virtual-clock loop (``sim.closed_loop``: serve's pipeline, slices of the demo's
target at 5 images/s, robot-sim's `MotionModel` with its gain and noise errors executing every
correction the gates and the deadband let through, 30 ms after the image):

* ``still``: the frame held still exactly at the target (every move is one too many), 40 frames,
  repeated over `still_runs` seeds; the fused pose after 30 slices is compared with one slice, and
  its standard errors with its scatter;
* ``drift``: the robot's base creeps 0.2 mm/s along scanner R, 40 frames;
* ``step``: the base is knocked 2 mm along R before frame 20 of 40.

Per case: robot moves, the frame's final distance from the target (mm, degrees), the time to
settle (s, from the start or the step: to the first frame after which it stays within 0.15 mm and
0.2 deg), the RMS of the single-slice and of the fused pose against the truth (mm, degrees; fused:
the frames that have a fused pose) and the fusion's resets (χ² outliers among them). Over every
move of every case, requested against reached (``tracking.robot_accuracy``: the pose tracked after
each move against the target): how many moves, the bias, RMS and worst (mm, degrees).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from ..core.pose_covariance import tangent
from ..core.registration import Registrar
from ..sim.closed_loop import SETTLED_DEG, SETTLED_MM, LoopRun, LoopScenario, run_closed_loop
from ..sim.robot_sim import MotionModel
from ..tracking.pipeline import PipelineConfig
from ..tracking.robot_accuracy import AccuracySummary, summarize

FUSED_SLICES = 30   # the still frame's fused pose is judged after this many slices


@dataclass(frozen=True)
class LoopBenchOptions:
    frames: int = 40
    still_runs: int = 4
    drift_mm_s: float = 0.2
    step_mm: float = 2.0
    seed: int = 0


@dataclass(frozen=True)
class CaseFigures:
    """One case's figures (module docstring); mm and degrees, seconds; `settle_s` None: never."""
    name: str
    runs: int
    frames: int
    robot_moves: int
    final_mm: float
    final_deg: float
    settle_s: float | None
    single_rms_mm: float
    single_rms_deg: float
    fused_rms_mm: float
    fused_rms_deg: float
    resets: int
    outliers: int


@dataclass(frozen=True)
class StillFusion:
    """The still frame after `slices` fused, over `runs` runs: the fused RMS error and one slice's
    (mm, degrees), their ratios, and the fused standard errors' calibration over every fused pose
    of the still runs: RMS error over the RMS the covariance predicts, for the translation, the
    rotation and the whitened 6-vector."""
    runs: int
    slices: int
    fused_rms_mm: float
    fused_rms_deg: float
    single_rms_mm: float
    single_rms_deg: float
    ratio_mm: float
    ratio_deg: float
    calibration_mm: float
    calibration_deg: float
    calibration_6d: float


@dataclass
class LoopBenchReport:
    options: LoopBenchOptions
    motion: MotionModel
    config: PipelineConfig
    cases: list = field(default_factory=list)
    still: StillFusion | None = None
    accuracy: AccuracySummary | None = None

    def as_dict(self) -> dict:
        return {"options": asdict(self.options), "motion": asdict(self.motion),
                "deadband": {"sigma": self.config.deadband_sigma, "min_step_mm": self.config.min_step_mm,
                             "min_step_deg": self.config.min_step_deg},
                "cases": [asdict(c) for c in self.cases], "still_fusion": None if self.still is None else asdict(self.still),
                "accuracy": _accuracy_dict(self.accuracy)}

    @property
    def text(self) -> str:
        m, c = self.motion, self.config
        lines = [f"bench-loop: robot-sim's motion (gain error {m.gain_error:.0%}, noise {m.noise_mm:g} mm / "
                 f"{m.noise_deg:g} deg per axis), deadband {c.deadband_sigma:g} sigma, robot resolution "
                 f"{c.min_step_mm:g} mm / {c.min_step_deg:g} deg; 5 images/s; settled: within {SETTLED_MM:g} mm "
                 f"and {SETTLED_DEG:g} deg",
                 f"{'case':<22} {'frames':>6} {'moves':>5} {'final mm/deg':>13} {'settle s':>8} "
                 f"{'single RMS mm/deg':>17} {'fused RMS mm/deg':>16} {'resets (chi2)':>13}"]
        for f in self.cases:
            settle = "never" if f.settle_s is None else f"{f.settle_s:.1f}"
            lines.append(f"{f.name:<22} {f.frames:>6} {f.robot_moves:>5} {f.final_mm:>6.3f}/{f.final_deg:<6.3f} "
                         f"{settle:>8} {f.single_rms_mm:>8.4f}/{f.single_rms_deg:<8.4f} "
                         f"{f.fused_rms_mm:>7.4f}/{f.fused_rms_deg:<8.4f} {f.resets:>6} ({f.outliers})")
        s = self.still
        if s is not None:
            lines.append(f"still frame, {s.slices} slices fused ({s.runs} runs): RMS {s.fused_rms_mm:.4f} mm / "
                         f"{s.fused_rms_deg:.4f} deg = {s.ratio_mm:.2f}x / {s.ratio_deg:.2f}x one slice's "
                         f"({s.single_rms_mm:.4f} mm / {s.single_rms_deg:.4f} deg); fused standard errors: RMS "
                         f"error / predicted {s.calibration_mm:.2f} (mm), {s.calibration_deg:.2f} (deg), "
                         f"{s.calibration_6d:.2f} (6-D)")
        else:
            lines.append(f"still frame: no run fused {FUSED_SLICES} slices")
        tracked = None if self.accuracy is None else self.accuracy.tracked
        lines.append("requested vs reached, every move (tracked after it): "
                     + ("no move" if tracked is None else tracked.describe()))
        return "\n".join(lines)


def run_loop_bench(options: LoopBenchOptions | None = None, config: PipelineConfig | None = None,
                   motion: MotionModel | None = None, progress=None) -> LoopBenchReport:
    """The three cases (module docstring); `progress(done, total)` after each run."""
    options = options or LoopBenchOptions()
    config = config or PipelineConfig()
    motion = motion or MotionModel()
    registrar = Registrar(config.fiducial, method=config.method, continuity=config.continuity())
    registrar.warm_up()
    report = LoopBenchReport(options, motion, config)
    total = options.still_runs + 2
    still = []
    for k in range(options.still_runs):
        still.append(run_closed_loop(LoopScenario("still", frames=options.frames), seed=options.seed + k,
                                     motion=motion, config=config, registrar=registrar))
        _tick(progress, k + 1, total)
    report.cases.append(_figures(f"still ({options.still_runs} runs)", still))
    report.still = _still_fusion(still)
    drift = run_closed_loop(LoopScenario("drift", frames=options.frames, drift_mm_s=options.drift_mm_s),
                            seed=options.seed, motion=motion, config=config, registrar=registrar)
    _tick(progress, total - 1, total)
    report.cases.append(_figures(f"drift {options.drift_mm_s:g} mm/s", [drift]))
    step_frame = options.frames // 2
    step = run_closed_loop(LoopScenario("step", frames=options.frames, step_mm=options.step_mm, step_frame=step_frame),
                           seed=options.seed, motion=motion, config=config, registrar=registrar)
    _tick(progress, total, total)
    report.cases.append(_figures(f"step {options.step_mm:g} mm at frame {step_frame}", [step], after=step_frame))
    report.accuracy = summarize(sample for run in still + [drift, step] for sample in run.accuracy)
    return report


def _accuracy_dict(summary: AccuracySummary | None) -> dict | None:
    """Requested against reached in the JSON: moves sampled, bias, RMS, worst (mm, degrees)."""
    t = None if summary is None else summary.tracked
    if t is None:
        return None
    return {"moves": t.count, "bias_mm": t.bias_norm_mm, "rms_mm": t.rms_mm, "worst_mm": t.worst_mm,
            "bias_deg": t.bias_norm_deg, "rms_deg": t.rms_deg, "worst_deg": t.worst_deg}


def _tick(progress, done, total):
    if progress is not None:
        progress(done, total)


def _figures(name: str, runs: list[LoopRun], after: int = 0) -> CaseFigures:
    """A case's figures over its runs: moves and frames summed, the worst final distance and
    settle time, RMS over every frame of every run."""
    def rms(which):
        pairs = [e for run in runs for e in _errors(run, which)]
        if not pairs:
            return float("nan"), float("nan")
        return (float(np.sqrt(np.mean([d ** 2 for d, _ in pairs]))), float(np.sqrt(np.mean([a ** 2 for _, a in pairs]))))
    settles = [run.settle_time_s(after) for run in runs]
    single, fused = rms("pose"), rms("fused")
    return CaseFigures(name, len(runs), sum(len(r.frames) for r in runs), sum(r.robot_moves for r in runs),
                       max(r.final.distance_mm for r in runs), max(r.final.angle_deg for r in runs),
                       None if any(s is None for s in settles) else max(settles), *single, *fused,
                       sum(r.statistics.reset_count for r in runs), sum(r.statistics.outliers for r in runs))


def _errors(run: LoopRun, which: str) -> list:
    out = []
    for f in run.frames:
        pose = getattr(f, which)
        if pose is not None:
            xi = tangent(f.truth, pose)
            out.append((float(np.linalg.norm(xi[3:])), float(np.degrees(np.linalg.norm(xi[:3])))))
    return out


def _still_fusion(runs: list[LoopRun]) -> StillFusion | None:
    """The still runs' fused poses: the RMS error of those holding FUSED_SLICES slices against one
    slice's; the calibration over every fused pose of two slices or more, each error against its own
    covariance (the nested estimates of one run are not independent, but each is an honest draw)."""
    picked = [f for run in runs for f in run.frames if f.fused_slices == FUSED_SLICES]
    fused = [f for run in runs for f in run.frames if f.fused_slices >= 2]
    if not picked:
        return None
    errors = np.array([f.fused_error for f in picked])
    single = np.array([tangent(f.truth, f.pose) for run in runs for f in run.frames if f.pose is not None])
    all_errors = np.array([f.fused_error for f in fused])
    covariances = np.array([f.fused_covariance for f in fused])
    fused_mm, fused_rad = _rms_parts(errors)
    single_mm, single_rad = _rms_parts(single)
    all_mm, all_rad = _rms_parts(all_errors)
    predicted_mm = float(np.sqrt(np.mean(np.trace(covariances[:, 3:, 3:], axis1=1, axis2=2))))
    predicted_rad = float(np.sqrt(np.mean(np.trace(covariances[:, :3, :3], axis1=1, axis2=2))))
    whitened = np.mean([e @ np.linalg.solve(c, e) for e, c in zip(all_errors, covariances)])
    return StillFusion(len(picked), FUSED_SLICES, fused_mm, float(np.degrees(fused_rad)), single_mm,
                       float(np.degrees(single_rad)), fused_mm / single_mm, fused_rad / single_rad,
                       all_mm / predicted_mm, all_rad / predicted_rad, float(np.sqrt(whitened / 6)))


def _rms_parts(errors) -> tuple[float, float]:
    """RMS length of the translations (mm) and the rotation vectors (rad) of (N, 6) errors in F."""
    return (float(np.sqrt(np.mean(np.sum(errors[:, 3:] ** 2, axis=1)))),
            float(np.sqrt(np.mean(np.sum(errors[:, :3] ** 2, axis=1)))))
