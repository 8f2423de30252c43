"""The live tracker: slices of volume nodes through `tracking.pipeline.TrackingPipeline`, and each
result into the scene (the output transform, FiducialToScannerFused, spots, tube model, CHICStatus).

Frames: poses are FiducialToScanner in world RAS (Slicer's world = scanner patient RAS), mm.

- `register()` tracks one slice now; `start()` re-registers on every ImageDataModifiedEvent of the
  volume (OpenIGTLinkIF fires it for each IMAGE message) on a worker thread, newest frame wins, and
  `process_results()` applies what the worker finished (scene thread).
- A pose is written to the output node only when the pipeline publishes it; a refusal leaves the
  last good pose in place and is remembered beside it (`written`), so the correction owner can tell
  a gated pose from one changed outside tracking. The previous pose is evidence only for the same
  input volume node, while it is live tracked or registered again with nothing else in between.
- Image age: the IMAGE timestamp when the image came over OpenIGTLink, else when this tracker first
  saw the volume's current image data.
- After each result `on_result(result, output node, live)` runs (scene thread): the facade's
  correction, robot, scan plane and session react to it.
"""
from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import slicer

from ..core.errors import CHICTrackingError, ConfigurationError, ImageError, StateError
from ..core.fiducial_model import FiducialModel
from ..core.transforms import orthonormalize
from ..tracking.latest_wins import LatestWinsWorker
from ..tracking.pipeline import PipelineConfig, TrackingOutput, TrackingPipeline
from ..tracking.pose_fusion import FUSED_NAME
from ..tracking.status import Verdict
from .connections import IMAGE_TIME_ATTRIBUTE
from .display import update_spot_markups, update_tube_model
from .status_node import write_status
from .tracking_result import TrackingResult
from .volume import crop_to_roi, node_named, set_world_matrix, slice_from_volume_node, world_matrix

OUTPUT_TRANSFORM_NAME = "FiducialToScanner"
FUSED_TRANSFORM_NAME = FUSED_NAME   # FiducialToScannerFused (on OpenIGTLink its first 20 bytes)
STATUS_NODE_NAME = "CHICStatus"
# A gated pose is recognised by the matrix this tracker wrote; float32 round trips stay below this.
SAME_POSE_TOLERANCE = 1e-6


@dataclass
class WrittenPose:
    """The last result whose pose went to an output node, and the refusal of a later slice ("" none)."""
    result: TrackingResult
    refusal: str = ""


@dataclass
class _PoseWritten:
    """A pose this tracker wrote to a node (world RAS) and its 6x6 covariance (right perturbation in F)."""
    matrix: np.ndarray
    covariance: np.ndarray | None


# (fiducial, method, volume node ID): the pipeline's stream key
StreamKey = tuple[str, str, str]


@dataclass
class _LiveSession:
    volume: slicer.vtkMRMLVolumeNode
    output: slicer.vtkMRMLLinearTransformNode
    stream: StreamKey
    slice_index: int | None
    worker: LatestWinsWorker
    observer_tag: int
    frames: int = 0


class LiveTracker:
    """Tracking on a scene (see the module docstring). `moving_probe()` says whether the robot may be
    travelling (the loop's probe); `on_result` is called after each result is in the scene."""

    def __init__(self, scene, config: PipelineConfig, moving_probe: Callable[[], bool],
                 on_result: Callable[[TrackingResult, object, bool], None]):
        self.scene = scene
        self.config = config
        self.show_spots = True
        self.show_model = True
        # a markups ROI: only the slice's pixels inside it are registered (None: the whole slice)
        self.roi_node: slicer.vtkMRMLMarkupsROINode | None = None
        self.last_result: TrackingResult | None = None
        self._moving_probe = moving_probe
        self._on_result = on_result
        self._pipelines: dict = {}      # (fiducial, method) -> TrackingPipeline
        self._lock = threading.Lock()
        self._stream: StreamKey | None = None       # tracked last
        self._target: np.ndarray | None = None      # TargetToScanner as the pipelines hold it (None: none)
        self._tip_mm: tuple[float, ...] = (0.0, 0.0, 0.0)  # the tool's tip in F (mm), where the target is judged
        self._first_seen: dict = {}     # volume node ID -> (image data MTime, time first seen)
        self._models: dict = {}
        self._written: dict = {}        # output node ID -> WrittenPose
        self._covariances: dict = {}    # node ID -> _PoseWritten (the output and the fused node)
        self._live: _LiveSession | None = None

    # ------------------------------------------------------------------ pipelines (any thread)
    def pipeline(self, fiducial, method) -> TrackingPipeline:
        with self._lock:
            key = (fiducial, method)
            if key not in self._pipelines:
                pipeline = TrackingPipeline(replace(self.config, fiducial=fiducial, method=method))
                pipeline.set_target(self._target, self._tip_mm)
                pipeline.motion.moving_probe = self._moving_probe
                self._pipelines[key] = pipeline
            return self._pipelines[key]

    def _all_pipelines(self) -> list:
        with self._lock:
            return list(self._pipelines.values())

    def set_target(self, target, tip_mm=(0.0, 0.0, 0.0)) -> None:
        """Every pipeline's TargetToScanner (rigid 4x4 world RAS, or None) and the tool's tip (F, mm)
        it puts at the target: the precision gate judges the predicted error there."""
        with self._lock:
            self._target, self._tip_mm = target, tuple(float(v) for v in tip_mm)
            for pipeline in self._pipelines.values():
                pipeline.set_target(target, self._tip_mm)

    def robot_position(self, matrix) -> None:
        """The robot's reported position (world RAS) to every pipeline's loop: a change is a motion."""
        for pipeline in self._all_pipelines():
            pipeline.motion.position(matrix)

    def correction_sent(self, result: TrackingResult) -> None:
        """Tell the loop of `result`'s pipeline that a correction from it went to the robot."""
        self.pipeline(result.fiducial, result.method).motion.correction_sent(result.time_s)

    def recheck(self, result: TrackingResult) -> TrackingOutput:
        """The pipeline's verdict on an accepted result against the current target and robot gates.
        StateError for a result without pipeline output (no slice was tracked: nothing to judge)."""
        if result.output is None:
            raise StateError(f"nothing to recheck: no slice was tracked ({result.error})")
        return self.pipeline(result.fiducial, result.method).recheck(result.output)

    def fiducial_model(self, fiducial: str) -> FiducialModel:
        """The FiducialModel for a built-in name or a JSON file path (cached)."""
        if fiducial not in self._models:
            self._models[fiducial] = FiducialModel.load(fiducial)
        return self._models[fiducial]

    def _begin_stream(self, volume_node, fiducial, method) -> StreamKey:
        """The stream key for tracking `volume_node`; a different stream than the last one ends
        every other (a pose of one volume is no evidence for another, nor for the same volume once
        another was registered in between)."""
        stream = (fiducial, method, volume_node.GetID())
        if stream != self._stream:
            for pipeline in self._all_pipelines():
                pipeline.reset()
            self._stream = stream
        return stream

    def track_image(self, image, stream, frame=None, time_s=None) -> TrackingResult:
        """One SliceImage of `stream` through the pipeline. Touches no MRML node (worker-safe)."""
        fiducial, method, _ = stream
        time_s = time.time() if time_s is None else time_s
        source = getattr(image, "source", "")
        try:
            pipeline = self.pipeline(fiducial, method)
        except CHICTrackingError as exc:   # an unknown fiducial or method: this slice's refusal
            return TrackingResult(None, frame=frame, source=source, time_s=time_s, fiducial=fiducial, method=method,
                                  error=str(exc), error_status=Verdict.NOT_FOUND)
        output = pipeline.process(image, acquired_time=time_s, stream=stream)
        return TrackingResult(output, frame=frame, source=source, time_s=time_s, fiducial=fiducial, method=method)

    # ------------------------------------------------------------------ the scene thread
    def output_node(self, name: str = OUTPUT_TRANSFORM_NAME):
        return node_named(self.scene, name, "vtkMRMLLinearTransformNode")

    def register(self, volume_node, output_node, fiducial: str, method: str,
                 slice_index: int | None = None) -> TrackingResult:
        """Register slice `slice_index` of `volume_node` (None: its only slice) into `output_node`."""
        if volume_node is None:
            result = TrackingResult(None, error="no input volume", time_s=time.time(), fiducial=fiducial, method=method)
        else:
            tracked = self._track_volume(volume_node, self._begin_stream(volume_node, fiducial, method), slice_index)
            assert tracked is not None, "without a worker the slice is tracked now"
            result = tracked
        self._apply(result, output_node)
        return result

    def _track_volume(self, volume_node, stream, slice_index, frame=None, worker=None) -> TrackingResult | None:
        """Take the slice (scene thread) and track it now, or on `worker` (None is returned then)."""
        taken = self._acquisition_time(volume_node)
        try:
            image = slice_from_volume_node(volume_node, slice_index)
            if self.roi_node is not None:
                image = crop_to_roi(image, self.roi_node)
        except ImageError as exc:
            return TrackingResult(None, frame=frame, source=volume_node.GetName(), time_s=taken,
                                  fiducial=stream[0], method=stream[1], error=str(exc))
        if worker is not None:
            worker.submit((image, stream, frame, taken))
            return None
        return self.track_image(image, stream, frame, taken)

    def _acquisition_time(self, volume_node) -> float:
        """The image's acquisition time (s since the epoch) when its connection recorded one (IMAGE
        timestamp); else its image data is as old as the first time this tracker saw it unchanged."""
        stamp = volume_node.GetAttribute(IMAGE_TIME_ATTRIBUTE)
        if stamp:
            return float(stamp)
        image_data = volume_node.GetImageData()
        modified = image_data.GetMTime() if image_data is not None else 0
        seen = self._first_seen.get(volume_node.GetID())
        if seen is None or seen[0] != modified:
            seen = self._first_seen[volume_node.GetID()] = (modified, time.time())
        return seen[1]

    def _apply(self, result: TrackingResult, output_node, live: bool = False) -> None:
        """Put one result into the scene: pose, fused pose, spots, tube model, CHICStatus; then `on_result`."""
        self.last_result = result
        previous = self._written.get(output_node.GetID())
        matrix = result.matrix   # not None exactly when the result is ok
        if matrix is not None:
            self._write_fused(result)
            # Recorded before the write: the correction observer runs inside SetMatrixTransformToParent.
            self._written[output_node.GetID()] = WrittenPose(result)
            self._covariances[output_node.GetID()] = _PoseWritten(matrix, result.covariance)
            output_node.SetAttribute(IMAGE_TIME_ATTRIBUTE, repr(result.time_s))
            set_world_matrix(output_node, matrix)
        elif previous is not None:
            self._written[output_node.GetID()] = WrittenPose(previous.result, result.reason)
        model = None
        if result.fiducial:
            try:
                model = self.fiducial_model(result.fiducial)
            except (ValueError, OSError):
                model = None
        if model is not None and self.show_spots and result.spot_positions_ras is not None:
            update_spot_markups(self.scene, model, result.spot_positions_ras, result.spot_tubes)
        if model is not None and self.show_model and result.ok:
            update_tube_model(self.scene, model, output_node)
        write_status(self.scene, STATUS_NODE_NAME, result.status_code, result.status_name, result.status_text)
        self._on_result(result, output_node, live)

    def _write_fused(self, result: TrackingResult) -> None:
        """The fused pose of an accepted slice into FiducialToScannerFused (world RAS), when there is one."""
        fused = None if result.output is None else result.output.fused
        if fused is None:
            return
        node = self.output_node(FUSED_TRANSFORM_NAME)
        matrix = orthonormalize(fused.matrix)
        # Recorded before the write: the plan's observer asks for the covariance inside it.
        self._covariances[node.GetID()] = _PoseWritten(matrix, fused.covariance)
        node.SetAttribute(IMAGE_TIME_ATTRIBUTE, repr(result.time_s))
        set_world_matrix(node, matrix)

    def written(self, track_node) -> WrittenPose | None:
        """The pose this tracker wrote to `track_node` last (None: never)."""
        return self._written.get(track_node.GetID())

    def holds_written_pose(self, track_node) -> bool:
        """`track_node` still holds the pose this tracker wrote (not changed outside tracking)."""
        written = self.written(track_node)
        matrix = None if written is None else written.result.matrix   # a written result is ok: it has one
        return matrix is not None and np.allclose(world_matrix(track_node), matrix, atol=SAME_POSE_TOLERANCE)

    def tracked_covariance(self, track_node):
        """The pose covariance (6x6, right perturbation in F) of the pose `track_node` holds, when
        this tracker wrote it (the slice's in the output node, the fused one in FiducialToScannerFused);
        None otherwise (nothing tracked, or changed outside tracking)."""
        written = self._covariances.get(track_node.GetID())
        if written is None or not np.allclose(world_matrix(track_node), written.matrix, atol=SAME_POSE_TOLERANCE):
            return None
        return written.covariance

    # ------------------------------------------------------------------ live
    def start(self, volume_node, output_node, fiducial: str, method: str, slice_index: int | None = None) -> None:
        """Register `volume_node` on each change of its image data (newest image wins)."""
        if volume_node is None:
            raise ConfigurationError("no input volume to track")
        self.stop()
        stream = self._begin_stream(volume_node, fiducial, method)
        worker = LatestWinsWorker(lambda job: self.track_image(*job))
        tag = volume_node.AddObserver(slicer.vtkMRMLVolumeNode.ImageDataModifiedEvent, self._on_image_modified)
        self._live = _LiveSession(volume_node, output_node, stream, slice_index, worker, tag)

    @property
    def is_tracking(self) -> bool:
        return self._live is not None

    @property
    def live_volume(self):
        """The volume node tracked live (None: not tracking)."""
        return None if self._live is None else self._live.volume

    def _on_image_modified(self, caller, event):
        live = self._live
        if live is None:
            return
        self.process_results()
        live.frames += 1
        unusable = self._track_volume(live.volume, live.stream, live.slice_index, live.frames, worker=live.worker)
        if unusable is not None:
            self._apply(unusable, live.output, live=True)

    def process_results(self) -> int:
        """Apply every finished live result to the scene (scene thread); returns how many."""
        live = self._live
        if live is None:
            return 0
        results = live.worker.take_results()
        for result in results:
            if isinstance(result, Exception):   # the worker hands back what the registration raised
                result = TrackingResult(None, error=f"registration error: {result}", error_status=Verdict.ERROR,
                                        time_s=time.time(), fiducial=live.stream[0], method=live.stream[1])
            self._apply(result, live.output, live=True)
        return len(results)

    def wait(self, timeout_s: float = 30.0) -> bool:
        """Wait until the live worker is idle, then apply its results. False on timeout."""
        if self._live is None:
            return True
        idle = self._live.worker.wait_idle(timeout_s)
        self.process_results()
        return idle

    def statistics(self) -> dict:
        """{'frames', 'submitted', 'processed', 'skipped'} of the current live session (zeros if none)."""
        live = self._live
        if live is None:
            return {"frames": 0, "submitted": 0, "processed": 0, "skipped": 0}
        w = live.worker
        return {"frames": live.frames, "submitted": w.submitted, "processed": w.processed, "skipped": w.skipped}

    def stop(self) -> None:
        """Stop observing the volume; frames already submitted are finished and applied."""
        live = self._live
        if live is None:
            return
        live.volume.RemoveObserver(live.observer_tag)
        live.worker.wait_idle()
        self.process_results()
        self._live = None
