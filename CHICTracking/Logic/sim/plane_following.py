"""The scan plane that follows the frame, end to end: a trajectory that leaves a fixed plane's range.

`run_plane_following(mode, ...)` runs `serve`'s `TrackingServer` (with `--scan-plane mode`) and the
scanner simulator over loopback, one slice at a time: the scanner images the frame on
`AxialTravel` -- it travels `travel_mm` along its own axis and tilts by `tilt_deg` while it does --
in the plane it was last given (PLANE_0), and waits for the server's answer before the next slice.
With ``off`` the plane stays the standard axial slice and the frame leaves its measurement range;
``transverse`` and ``best`` move the plane with the frame.

`run_travel_demo` is ``chic-track demo --travel``: the same runs with a table of every slice and a
summary per mode.

Reported (`PlaneRun`): the slices, the share with a published pose, the RMS error of the pose
(translation mm, rotation degrees) and of the target point (TargetToScanner's origin, mm) against
the truth, and -- with `predict` -- the Cramér–Rao bounds of the same in the planes actually
imaged (RMS over the tracked slices of the 1-σ error, ``core.crlb.pose_covariance``); each slice
as a `PlaneSlice` (`PlaneRun.rows`, and to `on_slice` as it comes: the demo's table).
"""
from __future__ import annotations

import sys
import threading
from dataclasses import dataclass

import numpy as np

from ..core.crlb import pose_covariance
from ..core.simulate import SimulationOptions, standard_geometry
from ..core.transforms import PoseDifference, exp_so3, invert_rigid, plane_to_scanner, pose_difference, skew
from ..igtl.messages import TransformMessage
from ..igtl.tracking_server import TrackingServer
from ..tracking.pipeline import TrackingOutput, TrackingPipeline
from ..tracking.scan_plane import PlaneCandidates, ScanPlaneFollower, ScanPlaneMode
from .demo import demo_poses
from .scanner_sim import ScannerSim


@dataclass(frozen=True)
class AxialTravel:
    """`start` (FiducialToScanner) moved `travel_mm` along the frame's own axis and turned by
    `tilt_deg` about its x axis, both in proportion to s in [0, 1]."""
    start: np.ndarray
    travel_mm: float = 40.0
    tilt_deg: float = 25.0

    def at(self, s: float) -> np.ndarray:
        move = np.eye(4)
        move[:3, :3] = exp_so3([np.radians(self.tilt_deg * s), 0.0, 0.0])
        move[2, 3] = self.travel_mm * s
        return np.asarray(self.start, float) @ move


@dataclass(frozen=True)
class PlaneSlice:
    """One slice of a run: its `index`, how far along the trajectory the frame was (`travelled_mm`
    along its axis, `tilted_deg`), the CHICStatus verdict (`status`, `status_text` its reason), the
    pose's `error` against the truth and the target point's (`target_error_mm`; None: no pose
    published), that point's 1-σ bound in the plane imaged (`target_crlb_mm`; None: not predicted
    or no pose), and what the scan plane did after it (`plane`: the CHICScanPlane text; "fixed"
    with ``off``)."""
    index: int
    travelled_mm: float
    tilted_deg: float
    status: str
    status_text: str
    error: PoseDifference | None
    target_error_mm: float | None
    target_crlb_mm: float | None
    plane: str


@dataclass(frozen=True)
class PlaneRun:
    mode: str
    slices: int
    tracked: int
    rms_mm: float | None          # pose translation error of the tracked slices
    rms_deg: float | None         # pose rotation error
    target_rms_mm: float | None   # the target point's error
    target_crlb_mm: float | None  # its Cramér–Rao bound in the planes imaged (None: not predicted)
    crlb_mm: float | None = None  # the bound of the pose translation (the F origin), RMS as above
    crlb_deg: float | None = None  # ... and of its rotation (RMS over the three axes' quadrature sum)
    rows: tuple = ()              # the PlaneSlice of every slice

    @property
    def fraction(self) -> float:
        return self.tracked / self.slices if self.slices else 0.0


def _rms(values) -> float | None:
    return float(np.sqrt(np.mean(np.square(values)))) if len(values) else None


def point_error_sigma_mm(covariance, fiducial_to_scanner, ijk_to_ras, point_ras) -> float:
    """1-σ error (mm, RMS over the three axes) of the F-fixed point at `point_ras` for a pose
    covariance about the slice's plane-frame origin (``core.crlb.pose_covariance``)."""
    q = (invert_rigid(plane_to_scanner(ijk_to_ras)) @ np.r_[np.asarray(point_ras, float), 1.0])[:3]
    jac = np.hstack([-skew(q), np.eye(3)])
    return float(np.sqrt(np.trace(jac @ covariance @ jac.T)))


def run_plane_following(mode: str, slices: int = 40, travel_mm: float = 40.0, tilt_deg: float = 25.0,
                        predict: bool = False, candidates: PlaneCandidates | None = None, seed: int = 0,
                        timeout_s: float = 10.0, on_slice=None) -> PlaneRun:
    """One run of `slices` slices over the trajectory (see the module docstring); `on_slice(PlaneSlice)`
    after each."""
    geometry = standard_geometry()
    poses = demo_poses(geometry)
    target = poses.target
    trajectory = AxialTravel(poses.start, travel_mm, tilt_deg)
    pipeline = TrackingPipeline()
    outputs: list[TrackingOutput] = []
    done = threading.Condition()

    def on_output(output, verdict):
        with done:
            outputs.append(output)
            done.notify_all()

    server = TrackingServer(pipeline, port=0, on_output=on_output)
    follower = (None if mode == ScanPlaneMode.OFF
                else ScanPlaneFollower(mode, pipeline.registrar.model, candidates=candidates))
    server.scan_plane = follower
    server.start()
    options = SimulationOptions()
    scanner = ScannerSim("127.0.0.1", server.port, trajectory=trajectory, geometry=geometry, options=options, seed=seed)
    errors_mm, errors_deg, target_errors, bounds, pose_bounds, rows = [], [], [], [], [], []
    try:
        scanner.connect()
        scanner.client.send(TransformMessage(target, device_name="TargetToScanner"))
        for k in range(slices):
            imaged_in = scanner.geometry
            s = k / max(slices - 1, 1)
            stamp = scanner.send_frame(s)
            truth = scanner.truth_at(stamp)
            with done:
                # B023: the wait ends before the loop moves on
                if not done.wait_for(lambda: len(outputs) > k, timeout_s):  # noqa: B023
                    raise TimeoutError(f"slice {k} was not tracked within {timeout_s} s")
            output = outputs[k]
            # the next slice is taken in the plane this one yielded
            if not _wait(lambda: scanner.planes_received >= server.stats.planes_sent, timeout_s):
                raise TimeoutError(f"PLANE_0 after slice {k} did not arrive within {timeout_s} s")
            difference, target_error, bound = None, None, None
            if output.pose is not None:
                difference = pose_difference(output.pose, truth)
                errors_mm.append(difference.distance_mm)
                errors_deg.append(difference.angle_deg)
                point_f = (invert_rigid(truth) @ np.r_[target[:3, 3], 1.0])
                target_error = float(np.linalg.norm((np.asarray(output.pose) @ point_f - truth @ point_f)[:3]))
                target_errors.append(target_error)
                if predict:
                    covariance = pose_covariance("chic", truth, imaged_in, options)
                    bound = point_error_sigma_mm(covariance, truth, imaged_in, target[:3, 3])
                    bounds.append(bound)
                    pose_bounds.append((point_error_sigma_mm(covariance, truth, imaged_in, truth[:3, 3]),
                                        float(np.degrees(np.sqrt(np.trace(covariance[:3, :3]))))))
            decision = None if follower is None else follower.last_decision
            row = PlaneSlice(k, travel_mm * s, tilt_deg * s, output.status_name, output.status_text, difference,
                             target_error, bound, "fixed" if decision is None else decision.reason)
            rows.append(row)
            if on_slice is not None:
                on_slice(row)
    finally:
        scanner.close()
        server.stop(flush_s=0.2)
    pose_sigmas = np.reshape(pose_bounds, (-1, 2))   # (mm, degrees) per tracked slice
    return PlaneRun(mode, slices, len(errors_mm), _rms(errors_mm), _rms(errors_deg), _rms(target_errors),
                    _rms(bounds) if predict else None, _rms(pose_sigmas[:, 0]) if predict else None,
                    _rms(pose_sigmas[:, 1]) if predict else None, tuple(rows))


def _wait(predicate, timeout_s: float) -> bool:
    event = threading.Event()
    for _ in range(int(timeout_s / 0.002)):
        if predicate():
            return True
        event.wait(0.002)
    return bool(predicate())


def run_travel_demo(modes=tuple(ScanPlaneMode), slices: int = 40, travel_mm: float = 40.0,
                    tilt_deg: float = 25.0, seed: int = 0, out=None) -> list[PlaneRun]:
    """`run_plane_following` for each of `modes`, printing one row per slice as it is tracked and a
    summary per mode (tracked share, pose and target RMS against the truth next to their bounds)."""
    out = out or sys.stdout
    print(f"CHICTracking demo, scan plane following: the frame travels {travel_mm:g} mm along its axis and "
          f"tilts {tilt_deg:g} deg over {slices} slices, through serve --scan-plane {'|'.join(modes)}", file=out)
    runs = []
    for mode in modes:
        print(f"\n--scan-plane {mode}", file=out)
        print(f"{'slice':>5} {'along mm':>8} {'tilt deg':>8} {'status':<10} {'pose err mm/deg':>16} "
              f"{'target err mm (CRLB)':>20}  scan plane", file=out, flush=True)
        run = run_plane_following(mode, slices, travel_mm, tilt_deg, predict=True, seed=seed,
                                  on_slice=lambda row: print(_travel_row(row), file=out, flush=True))
        runs.append(run)
    print("\nsummary:", file=out)
    for run in runs:
        print(f"  {run.mode:<10} {_travel_summary(run)}", file=out)
    return runs


def _travel_row(row: PlaneSlice) -> str:
    if row.error is None:   # no pose: why, after what the plane did
        errors, tail = f"{'-':>16} {'-':>20}", f"; {row.status_text[:70]}"
    else:
        errors, tail = (f"{row.error.distance_mm:8.3f}/{row.error.angle_deg:7.3f} "
                        f"{row.target_error_mm:12.3f} ({row.target_crlb_mm:.3f})"), ""
    return f"{row.index:5d} {row.travelled_mm:8.1f} {row.tilted_deg:8.1f} {row.status:<10} {errors}  {row.plane}{tail}"


def _travel_summary(run: PlaneRun) -> str:
    text = f"tracked {run.tracked}/{run.slices} ({run.fraction:.0%})"
    if run.tracked:
        text += (f", pose RMS {run.rms_mm:.3f} mm / {run.rms_deg:.3f} deg (CRLB {run.crlb_mm:.3f} mm / "
                 f"{run.crlb_deg:.3f} deg), target RMS {run.target_rms_mm:.3f} mm (CRLB {run.target_crlb_mm:.3f} mm)")
    lost = [row.index for row in run.rows if row.error is None]
    if lost:
        text += f"; lost from slice {lost[0]}" if lost == list(range(lost[0], run.slices)) else f"; lost slices {lost}"
    return text
