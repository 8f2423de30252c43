"""The scan plane that follows the frame: where the next slice should be taken, from the last pose.

A scan plane is a 4x4 in scanner RAS (mm): columns the in-plane x and y directions, the unit normal
(x × y) and the plane's centre -- what a scanner bridge takes as TRANSFORM ``PLANE_0``.

Modes (`ScanPlaneFollower`):
- ``transverse``: perpendicular to the frame's axis (normal along F's +z, x and y along F's x and
  y), through the axis point at F-z = `depth_mm` (default: the middle of the tubes' common extent);
- ``best``: among candidate planes fixed in F (depths, tilts and tilt directions,
  `PlaneCandidates`), the one that minimises the predicted error of what matters: the Cramér–Rao
  covariance of the pose (``core.crlb.pose_covariance``, computed once per candidate) propagated
  to the target point (TargetToScanner's origin, in F) or, without a target, to the frame centre;
  only candidates whose every tube stays cut inside its extent when the plane moves by
  `margin_mm` (the motion between two slices) either way count. A candidate is kept until another
  one predicts an error smaller by `hysteresis` (the plane does not flicker between equals).

The plane is placed by the pose the loop acts on (``TrackingOutput.acting_pose``): the fused pose
while the frame is still, the pose predicted ahead by the loop's latency while it moves
(``tracking.loop``), else the slice's.

Safety: a plane comes only from an accepted pose that is continuous with its stream's previous one
(``hint`` "continuity") or is the stream's first; the plane moves at most `PlaneStep` per update
towards the one wanted; a refused slice, a re-acquired pose or a stream without a pose holds the
last plane, and the decision says why (`PlaneDecision.reason`).
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from ..core.crlb import pose_covariance
from ..core.errors import ConfigurationError
from ..core.fiducial_model import FiducialModel
from ..core.registration import SymmetryHint
from ..core.simulate import SimulationOptions
from ..core.transforms import exp_so3, invert_rigid, log_so3, orthonormalize, plane_to_scanner, rigid


class ScanPlaneMode(StrEnum):
    """How the scan plane follows the frame (``serve --scan-plane``; see the module docstring)."""
    OFF = "off"                 # it does not: the scanner keeps its own plane
    TRANSVERSE = "transverse"   # perpendicular to the frame's axis, through its point at F-z = depth_mm
    BEST = "best"               # the candidate plane in F predicting the smallest error at the target


MODES = tuple(m.value for m in ScanPlaneMode)


def plane_matrix(centre, x_axis, normal) -> np.ndarray:
    """The scan plane through `centre` (RAS mm) with unit `normal`, x along `x_axis` (made
    perpendicular to the normal) and y = normal × x."""
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    x = np.asarray(x_axis, float) - n * (n @ np.asarray(x_axis, float))
    x /= np.linalg.norm(x)
    out = np.eye(4)
    out[:3, 0], out[:3, 1], out[:3, 2], out[:3, 3] = x, np.cross(n, x), n, centre
    return out


def transverse_plane(fiducial_to_scanner, depth_mm: float) -> np.ndarray:
    """The plane perpendicular to the frame's axis through the axis point at F-z = `depth_mm`."""
    f2s = np.asarray(fiducial_to_scanner, float)
    centre = f2s[:3, :3] @ [0.0, 0.0, depth_mm] + f2s[:3, 3]
    return plane_matrix(centre, f2s[:3, 0], f2s[:3, 2])


def plane_geometry(plane, shape, pixel_mm: float, slab_mm: float) -> np.ndarray:
    """The IJKToRAS of a slice of `shape` (rows, cols) centred on `plane` (i along its x, j along
    its y), pixels of `pixel_mm`, slab `slab_mm` thick."""
    p = np.asarray(plane, float)
    rows, cols = shape
    x, y, n = p[:3, 0], p[:3, 1], p[:3, 2]
    origin = p[:3, 3] - x * pixel_mm * (cols - 1) / 2 - y * pixel_mm * (rows - 1) / 2
    return np.column_stack([np.r_[x * pixel_mm, 0], np.r_[y * pixel_mm, 0], np.r_[n * slab_mm, 0], np.r_[origin, 1]])


@dataclass(frozen=True)
class PlaneStep:
    """How far the plane may move per update: its centre `max_mm`, its orientation `max_deg`."""
    max_mm: float = 5.0
    max_deg: float = 5.0


def step_towards(current, wanted, step: PlaneStep) -> np.ndarray:
    """`wanted`, or the plane that far along the way from `current` that no limit of `step` is
    passed (the centre moves on the straight line, the orientation about one axis)."""
    if current is None:
        return np.asarray(wanted, float)
    current, wanted = np.asarray(current, float), np.asarray(wanted, float)
    rotation = log_so3(wanted[:3, :3] @ current[:3, :3].T)
    shift = wanted[:3, 3] - current[:3, 3]
    distance, angle = float(np.linalg.norm(shift)), float(np.degrees(np.linalg.norm(rotation)))
    fraction = min(1.0, step.max_mm / distance if distance > 0 else 1.0, step.max_deg / angle if angle > 0 else 1.0)
    if fraction >= 1.0:
        return wanted
    return orthonormalize(rigid(exp_so3(rotation * fraction) @ current[:3, :3], current[:3, 3] + shift * fraction))




class PlaneState(StrEnum):
    """The CHICScanPlane status names (docs/design.md §5)."""
    FOLLOWED = "FOLLOWED"   # the plane moved with this slice's pose (or is where it should be)
    HELD = "HELD"           # the last plane stays: this slice may not move it


FOLLOWED, HELD = PlaneState.FOLLOWED, PlaneState.HELD


@dataclass(frozen=True)
class PlaneDecision:
    """What to do after one slice: `plane` to send (None: nothing new), `held` when the last plane
    stays because this slice may not move it, and why (`reason`, for the STATUS text)."""
    plane: np.ndarray | None
    held: bool
    reason: str

    @property
    def state(self) -> PlaneState:
        """The CHICScanPlane status name: HELD or FOLLOWED."""
        return HELD if self.held else FOLLOWED


class PlaneCandidates:
    """Candidate planes fixed in F, each with its pose covariance bound (6x6, left perturbation of
    FiducialToPlane about the origin of its slice's plane frame; the slice is centred where the plane
    crosses the axis), and the
    feasible ones (every tube cut inside its extent with the plane moved `margin_mm` either way).

    Depths `depths_mm` (F-z of the axis crossing), tilts `tilts_deg` from the transverse plane,
    `directions` tilt directions; the covariance of a slice of `options` (by default the standard
    slice, 96x96, or the smallest multiple of 32 pixels square that holds the model's spots) with
    `pixel_mm` pixels and a `slab_mm` slab. A candidate whose spots do not all lie inside its slice is
    left out: a spot off the image carries no information, and the bound would be singular. With no
    candidate left, ConfigurationError.
    """

    def __init__(self, model: FiducialModel, depths_mm=(-8.0, 0.0, 8.0), tilts_deg=(0.0, 15.0, 30.0),
                 directions: int = 8, margin_mm: float = 3.0, options: SimulationOptions | None = None,
                 pixel_mm: float = 0.5, slab_mm: float = 2.0):
        self.model = model
        cut = [plane_f for depth in depths_mm for tilt in tilts_deg for k in range(directions if tilt > 0 else 1)
               for plane_f in [_tilted_plane(depth, np.radians(tilt), 2 * np.pi * k / directions)]
               if self._feasible(plane_f, margin_mm + slab_mm / 2)]
        reach = np.array([self._spot_reach_mm(plane_f, slab_mm) for plane_f in cut])
        if options is None:
            needed = 2 * (float(reach.max(initial=0.0)) + pixel_mm) / pixel_mm
            options = SimulationOptions(shape=(max(96, 32 * int(np.ceil(needed / 32))),) * 2)
        half_mm = (np.array(options.shape[::-1]) - 1) / 2 * pixel_mm   # (x, y) from the slice centre
        planes, frames, covariances = [], [], []
        for plane_f, (reach_x, reach_y) in zip(cut, reach.reshape(-1, 2), strict=True):
            if reach_x + pixel_mm > half_mm[0] or reach_y + pixel_mm > half_mm[1]:
                continue
            geometry = plane_geometry(plane_f, options.shape, pixel_mm, slab_mm)
            planes.append(plane_f)
            frames.append(invert_rigid(plane_to_scanner(geometry)))
            covariances.append(pose_covariance(model, np.eye(4), geometry, options))
        if not planes:
            raise ConfigurationError(
                f"no 'best' scan plane candidate for this {len(model.names)}-tube model: "
                + ("no candidate plane cuts every tube inside its extent" if not cut else
                   f"its spots reach {reach.max(axis=1).min():.0f} mm or more from the axis, past the "
                   f"{options.shape[1]}x{options.shape[0]} slice of {pixel_mm:g} mm pixels; "
                   "use a larger slice (options.shape)"))
        self.slice_shape = tuple(options.shape)   # (rows, cols) of the slice each bound is of
        self.planes = np.array(planes)            # (C, 4, 4): PlaneToFiducial of each candidate
        self._to_plane_frame = np.array(frames)   # (C, 4, 4): F -> its slice's plane frame (pixel (0,0))
        self.covariances = np.array(covariances)  # (C, 6, 6), about that plane frame's origin

    def _spot_reach_mm(self, plane_f, slab_mm) -> np.ndarray:
        """(x, y): how far (mm) the farthest spot's slab profile reaches from the slice centre along
        the plane's x and y, at the candidate PlaneToFiducial `plane_f`."""
        n, c = plane_f[:3, 2], plane_f[:3, 3]
        crossing = self.model.intersect_plane(n, float(n @ c))
        tangents = crossing.tangents / np.linalg.norm(crossing.tangents, axis=1, keepdims=True)
        dz = np.clip(np.abs(tangents @ n), 0.15, 1.0)
        extent = self.model.tube_radius_mm / dz + 0.5 * slab_mm * np.sqrt(1 - dz ** 2) / dz
        offset = np.abs((crossing.points - c) @ plane_f[:3, :2])
        return (offset + extent[:, None]).max(axis=0)

    def _feasible(self, plane_f, margin_mm) -> bool:
        n, c = plane_f[:3, 2], plane_f[:3, 3]
        return all(bool(np.all(self.model.intersect_plane(n, float(n @ c) + d).inside))
                   for d in (-margin_mm, 0.0, margin_mm))

    def predicted_error_mm(self, point_f) -> np.ndarray:
        """(C,) the 1-σ error (mm, RMS over the three axes) of `point_f` (F, mm) seen in each candidate."""
        q = np.einsum("cij,j->ci", self._to_plane_frame, np.r_[np.asarray(point_f, float), 1.0])[:, :3]
        # δq = δθ × q + δt for a left perturbation (δθ, δt) about the plane origin
        jac = np.zeros((len(q), 3, 6))
        jac[:, :, :3] = -_skew_batch(q)
        jac[:, :, 3:] = np.eye(3)
        return np.sqrt(np.einsum("cij,cjk,cik->c", jac, self.covariances, jac))


def _skew_batch(v) -> np.ndarray:
    out = np.zeros((len(v), 3, 3))
    out[:, 0, 1], out[:, 0, 2], out[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    out[:, 1, 0], out[:, 2, 0], out[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    return out


def _tilted_plane(depth_mm, tilt, direction) -> np.ndarray:
    """PlaneToFiducial: through the axis point at F-z = `depth_mm`, its normal tilted by `tilt` (rad)
    from F's z towards `direction` (rad, from F's x)."""
    normal = np.array([np.sin(tilt) * np.cos(direction), np.sin(tilt) * np.sin(direction), np.cos(tilt)])
    return plane_matrix([0.0, 0.0, depth_mm], [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0], normal)


class ScanPlaneFollower:
    """Chooses the next scan plane after each slice (see the module docstring). Not thread-safe: one
    tracker thread calls `update`."""

    def __init__(self, mode: str, model: FiducialModel, depth_mm: float | None = None, step: PlaneStep | None = None,
                 candidates: PlaneCandidates | None = None, hysteresis: float = 0.1):
        if mode not in MODES or mode == ScanPlaneMode.OFF:
            raise ValueError(f"scan plane mode {mode!r}: one of transverse, best")
        self.mode = ScanPlaneMode(mode)
        extent = model.axial_extent_mm()
        self.depth_mm = float((extent[:, 0].max() + extent[:, 1].min()) / 2) if depth_mm is None else float(depth_mm)
        self.step = step or PlaneStep()
        if candidates is None and self.mode is ScanPlaneMode.BEST:
            candidates = PlaneCandidates(model)
        self.candidates = candidates
        self.hysteresis = hysteresis
        self.plane: np.ndarray | None = None   # the last plane sent
        self.last_decision: PlaneDecision | None = None   # what the last `update` said
        self._choice: int | None = None
        self._streams: set = set()

    def update(self, output, target=None) -> PlaneDecision:
        """After one `TrackingOutput`; `target` the TargetToScanner (4x4) or None."""
        self.last_decision = self._decide(output, target)
        return self.last_decision

    def _decide(self, output, target) -> PlaneDecision:
        result = output.result
        if output.pose is None:
            return self._hold("no accepted pose" if result is None or not result.ok else "pose refused by the gates")
        continuous = getattr(result, "hint", None) == SymmetryHint.CONTINUITY
        if not continuous and output.stream in self._streams:
            return self._hold("pose not continuous with the stream's previous one")
        self._streams.add(output.stream)
        # the pose the loop acts on: fused while the frame is still, predicted ahead while it moves
        wanted = self._wanted(np.asarray(output.acting_pose, float), target)
        self.plane = step_towards(self.plane, wanted, self.step)
        moved = "" if np.allclose(self.plane, wanted) else " (step-limited)"
        return PlaneDecision(self.plane, False, f"scan plane {self.mode}{moved}")

    def _hold(self, why: str) -> PlaneDecision:
        if self.plane is None:
            return PlaneDecision(None, True, f"no scan plane yet: {why}")
        return PlaneDecision(None, True, f"scan plane held: {why}")

    def _wanted(self, f2s, target) -> np.ndarray:
        if self.mode is ScanPlaneMode.TRANSVERSE:
            return transverse_plane(f2s, self.depth_mm)
        assert self.candidates is not None   # every mode but transverse has its candidate planes
        point_f = np.zeros(3) if target is None else (invert_rigid(f2s) @ np.r_[np.asarray(target)[:3, 3], 1.0])[:3]
        errors = self.candidates.predicted_error_mm(point_f)
        best = int(np.argmin(errors))
        if self._choice is None or errors[best] < (1 - self.hysteresis) * errors[self._choice]:
            self._choice = best
        return f2s @ self.candidates.planes[self._choice]
