"""`chic-track scanner-sim`: stream simulated MR slices of the fiducial as OpenIGTLink IMAGEs.

Each frame renders the core's simulated slice (docs/design.md §4 image model, `simulate_slice`) of the
fiducial at its true pose in a fixed slice geometry (`standard_geometry`, scanner RAS, mm) and
sends it as a 2-D IMAGE (float32, RAS, centre origin) whose header timestamp is the time the
pose was sampled -- the acquisition time the tracker's image-age gate and pose timestamps use.

The true pose (FiducialToScanner) comes from either
- a `Trajectory`: a base pose plus a sinusoidal motion (`amplitude_mm` along scanner R,
  `amplitude_deg` about scanner S, period `period_s`), like a patient breathing; or
- the robot (`follow=(host, port)`): the latest TRANSFORM `CURRENT_POSITION` of a robot
  controller such as robot-sim, i.e. the fiducial is imaged where the robot really moved it
  after applying the corrections it received. This closes the loop. A BRP robot sends nothing
  unsolicited on connect, so each (re)connection polls with a STRING `CURRENT_POSITION`; the
  robot's reports while it moves then keep the pose current.

`truth_at(timestamp)` returns the true pose of the frame sent with that timestamp (the pose
TRANSFORMs the tracker sends carry it), for the demo's error column.

As a scanner bridge for interactive MRI does, it takes its next slice in the plane a TRANSFORM
``PLANE_0`` (or ``PLANE``) from the tracking server gives -- the plane's centre and orientation in
scanner RAS (``tracking.scan_plane``), same pixel size, slab and image size -- and stops and
starts imaging on STRING ``STOP_SEQUENCE`` / ``START_SEQUENCE``.
"""
from __future__ import annotations

import bisect
import logging
import threading
import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ..core.errors import ConfigurationError
from ..core.simulate import SimulationOptions, simulate_slice, standard_geometry
from ..core.transforms import exp_so3, orthonormalize
from ..igtl.messages import StringMessage, image_message_from_slice
from ..igtl.transport import IGTLClient
from ..tracking.scan_plane import plane_geometry

log = logging.getLogger(__name__)


class PoseTrajectory(Protocol):
    """What the scanner images: FiducialToScanner (4x4, mm) at `t` (seconds, or a fraction of a sweep)."""

    def at(self, t: float) -> np.ndarray: ...


@dataclass(frozen=True)
class Trajectory:
    """base (4x4 FiducialToScanner) moved by `amplitude_mm` sin(2 pi t / period_s) along R and
    rotated by `amplitude_deg` sin(...) about S through the base position."""
    base: np.ndarray
    amplitude_mm: float = 1.0
    amplitude_deg: float = 1.0
    period_s: float = 6.0

    def at(self, t: float) -> np.ndarray:
        s = np.sin(2.0 * np.pi * t / self.period_s)
        pose = np.array(self.base, dtype=float)
        pose[:3, :3] = exp_so3([0.0, 0.0, np.radians(self.amplitude_deg * s)]) @ pose[:3, :3]
        pose[0, 3] += self.amplitude_mm * s
        return pose


class ScannerSim:
    def __init__(self, host, port, rate_hz=5.0, trajectory: PoseTrajectory | None = None, follow=None,
                 geometry=None, options: SimulationOptions | None = None, fiducial="chic",
                 device_name="ScannerSlice", seed=0):
        self.address = (host, int(port))
        self.rate_hz = float(rate_hz)
        if self.rate_hz <= 0:
            raise ConfigurationError("rate must be > 0 images/s")
        self.options = options or SimulationOptions()
        self.geometry = standard_geometry(shape=self.options.shape) if geometry is None else np.asarray(geometry)
        self.trajectory = trajectory
        self.fiducial = fiducial
        self.device_name = device_name
        self._rng = np.random.default_rng(seed)
        self._truth_times: list[float] = []
        self._truth_poses: list[np.ndarray] = []
        self._robot_pose: np.ndarray | None = None   # the followed robot's CURRENT_POSITION
        self._robot_pose_event = threading.Event()
        self.sent = 0
        self.late = 0
        self.planes_received = 0
        self._imaging = threading.Event()
        self._imaging.set()
        # queue_size=0: what the server sends is handled as it arrives (_server_message), nothing is kept
        self.client = IGTLClient(on_message=self._server_message, queue_size=0)
        self.robot_client: IGTLClient | None = None
        self._follow: tuple[str, int] | None = None   # the robot's (host, port)
        if follow is not None:
            # queue_size=0: only the latest position matters and _robot_message keeps it
            self.robot_client = IGTLClient(on_message=self._robot_message, on_state=self._robot_state,
                                           queue_size=0, reconnect=True)
            self._follow = follow
        elif trajectory is None:
            raise ConfigurationError("give a trajectory or a robot to follow")
        self._stop = threading.Event()

    def _server_message(self, received):
        m = received.message
        if m.message_type == "TRANSFORM" and m.device_name in ("PLANE_0", "PLANE"):
            g = self.geometry
            pixel = float(np.linalg.norm(g[:3, 0]))
            slab = float(np.linalg.norm(g[:3, 2]))
            self.geometry = plane_geometry(orthonormalize(np.asarray(m.matrix, float)), self.options.shape, pixel, slab)
            self.planes_received += 1
        elif m.message_type == "STRING" and m.device_name in ("START_SEQUENCE", "STOP_SEQUENCE"):
            (self._imaging.set if m.device_name == "START_SEQUENCE" else self._imaging.clear)()
            log.info("%s received", m.device_name)

    @property
    def imaging(self) -> bool:
        """False after STOP_SEQUENCE until START_SEQUENCE: no slice is sent meanwhile."""
        return self._imaging.is_set()

    def _robot_message(self, received):
        m = received.message
        if m.message_type == "TRANSFORM" and m.device_name == "CURRENT_POSITION":
            self._robot_pose = np.asarray(m.matrix, dtype=float)
            self._robot_pose_event.set()

    def _robot_state(self, state, detail):
        if state == "connected" and self.robot_client is not None:
            self.robot_client.send(StringMessage("CURRENT_POSITION", device_name="CURRENT_POSITION"))

    def connect(self, timeout=5.0):
        self.client.connect(*self.address, timeout=timeout)
        if self.robot_client is not None:
            assert self._follow is not None   # set with robot_client
            self.robot_client.connect(*self._follow, timeout=timeout)
            if not self._robot_pose_event.wait(timeout):
                raise ConnectionError("robot sent no CURRENT_POSITION")

    def true_pose(self, t: float) -> np.ndarray:
        if self.robot_client is not None:
            assert self._robot_pose is not None   # connect() waited for the first CURRENT_POSITION
            return self._robot_pose.copy()
        assert self.trajectory is not None   # no robot to follow: a trajectory (checked at construction)
        return self.trajectory.at(t)

    def frame(self, t: float):
        """Render one slice at elapsed time `t` s; returns (SliceImage, true pose)."""
        pose = self.true_pose(t)
        image = simulate_slice(self.fiducial, pose, self.geometry, self.options, self._rng, source="scanner-sim")
        return image, pose

    def send_frame(self, t: float) -> float:
        # the acquisition time is when the pose was sampled: a robot that moved while the slice
        # was rendering must see this image as older than its move
        stamp = time.time()
        image, pose = self.frame(t)
        message = image_message_from_slice(image, device_name=self.device_name, timestamp=stamp)
        self._truth_times.append(stamp)
        self._truth_poses.append(pose)
        if len(self._truth_times) > 5000:
            del self._truth_times[:2500], self._truth_poses[:2500]
        if not self.client.send(message):
            raise ConnectionError("tracking server connection lost")
        self.sent += 1
        return stamp

    def truth_at(self, timestamp: float, tolerance_s: float = 1e-5):
        """True pose of the frame stamped `timestamp` (within `tolerance_s`), or None."""
        k = bisect.bisect_left(self._truth_times, timestamp - tolerance_s)
        if k < len(self._truth_times) and abs(self._truth_times[k] - timestamp) <= tolerance_s:
            return self._truth_poses[k]
        return None

    def run(self, duration_s=None, frames=None) -> int:
        """Stream at `rate_hz` until `duration_s`, `frames` or stop(); returns frames sent.
        A frame that cannot be rendered in time is counted in `late` and the clock moves on; while
        the sequence is stopped (STOP_SEQUENCE) the ticks pass without a slice."""
        period = 1.0 / self.rate_hz
        t0 = time.monotonic()
        next_tick = t0
        while not self._stop.is_set():
            now = time.monotonic()
            if duration_s is not None and now - t0 >= duration_s:
                break
            if frames is not None and self.sent >= frames:
                break
            if self._imaging.is_set():
                self.send_frame(now - t0)
            next_tick += period
            delay = next_tick - time.monotonic()
            if delay < 0:
                self.late += 1
                next_tick = time.monotonic()
            else:
                self._stop.wait(delay)
        return self.sent

    def stop(self):
        self._stop.set()

    def close(self):
        self.client.close()
        if self.robot_client is not None:
            self.robot_client.close()
