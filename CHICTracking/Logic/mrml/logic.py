"""CHICTrackingLogic: the Slicer module's logic on a vtkMRMLScene (MRML + vtk only, no Qt).

Everything here works on a plain `slicer.vtkMRMLScene`, inside Slicer or headless with the
`slicer-core` wheel. Frames: all matrices are 4x4 in world RAS (Slicer's world = scanner patient
RAS), mm; `FiducialToScanner` maps fiducial coordinates to RAS (docs/design.md §1). Nodes under parent
transforms are read and written in world coordinates (see ``volume``).

What the logic does with the scene:

- `register()` tracks one slice of a volume node through `tracking.pipeline.TrackingPipeline` —
  the same registration, gates, tracking area and previous-pose scope as `chic-track serve` — and
  writes the pose to the output transform only when the pipeline publishes it. A refusal leaves
  the last good pose in place and says why (`TrackingResult.reason`, the CHICStatus node, the
  session). The previous pose is evidence only for the same input volume node, while it is live
  tracked or registered again with nothing else registered in between.
- `startTracking()` re-registers on every ImageDataModifiedEvent of the volume (OpenIGTLinkIF
  fires it for each IMAGE message). Registration runs on a worker thread, newest frame wins;
  finished results are applied to the scene by `processEvents()` (the module widget calls it from
  a timer) and, in scripts, at every new image or by `waitForTracking()`.
- Spots as markups point lists, the fiducial's tube model under the output transform (``display``).
- `setResliceDriver()` makes a slice view follow a transform (``reslice``).
- `setCorrectionNodes()` keeps `Correction = inv(pose) · TargetToScanner` up to date, written only
  when the pipeline's robot gates and its deadband pass (step limits, image age, something to
  correct) for the pose this logic wrote and the current target (a target that is not rigid is
  refused, `BAD_TARGET`); otherwise the node keeps its last value and `correctionStatus` says why
  (HELD: within tolerance). The gate sits before the node because OpenIGTLinkIF sends an outgoing
  node on every modification. The pose is the loop's (``tracking.loop``): while the robot holds the
  frame still, the slices are fused and the node `FiducialToScannerFused` holds the fused pose (world
  RAS, beside FiducialToScanner, which stays the slice's); the correction is computed from it.
  The loop hears of the robot from here: a Correction written while a plain robot connection is
  open, or an NPOS the BRP link sent, is a correction sent; a change of the robot's
  CURRENT_POSITION node (`processEvents`) is a motion; a BRP robot travelling is moving.
- `connect()` opens the scanner or robot connection (``connections``) with the docs/design.md §5 names.
- `targetOwner` says who set the Correction panel's target node last: ``operator`` (changed in the
  scene) or ``IP:port (robot connection)`` (a TargetToScanner the built-in connection received). A
  remote TRANSFORM for that node is refused while the operator's own target is set, unless
  `allowRemoteTarget`; `remoteTargetRefusal` says what was refused last. (With OpenIGTLinkIF the
  connector node writes the node itself, so this check is the built-in connection's only.)
- `session` records every pose with time, quality and the correction sent (``session``);
  `loadSession()` fills it instead from a session stored in the tracking database. `sessionPlot`
  plots its accepted poses (thesis parameters, correction size) in a plot chart (``plot``);
  `newSession()` empties both.
- `setScanPlaneMode()` (``off`` by default, ``transverse``, ``best``): after each live result the
  next scan plane goes to the scanner connection as PLANE_0, with CHICScanPlane saying FOLLOWED or
  HELD and why (``scan_plane_link``); `scanPlaneState` is the last of these.
- `plan` (``plan.TrajectoryPlanner``): target and entry point lists and a tool give the requested
  TargetToScanner, written to the target node; the trajectory and the 3σ ellipsoid of the predicted
  error at the target (from the tracked pose's covariance) are shown as models.

Gate thresholds come from `tracking.pipeline.PipelineConfig`, so the module, the server and the
CLI refuse the same poses. Image age: the IMAGE timestamp when the image came over OpenIGTLink,
else when this logic first saw the volume's current image data.
"""
from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, replace

import numpy as np
import slicer

from ..core.errors import CHICTrackingError, ConfigurationError, ImageError, PoseError, StateError
from ..core.fiducial_model import FiducialModel
from ..core.transforms import orthonormalize, require_rigid
from ..dicom.audit_store import AuditSession
from ..igtl.audit import AuditTrail
from ..igtl.brp_procedure import OperatorCommand, Pace
from ..tracking.latest_wins import LatestWinsWorker
from ..tracking.pipeline import PipelineConfig, TrackingOutput, TrackingPipeline
from ..tracking.pose_fusion import FUSED_NAME
from ..tracking.status import VERDICT_CODES
from .brp_link import BRPConnection
from .connections import (
    IMAGE_TIME_ATTRIBUTE,
    SENDER_ATTRIBUTE,
    STATUS_CODE_ATTRIBUTE,
    STATUS_NAME_ATTRIBUTE,
    make_connection,
)
from .display import set_display_visibility, update_spot_markups, update_tube_model
from .plan import TrajectoryPlanner
from .plot import SessionPlot
from .reslice import MODES as RESLICE_MODES
from .reslice import apply_reslice, show_volume_in_slice_view
from .scan_plane_link import ScanPlaneLink
from .session import SessionEntry, SessionRecord, read_session_entries
from .volume import (
    crop_to_roi,
    node_named,
    set_world_matrix,
    slice_from_volume_node,
    vtk_matrix_from_array,
    world_matrix,
)

log = logging.getLogger(__name__)

OUTPUT_TRANSFORM_NAME = "FiducialToScanner"
FUSED_TRANSFORM_NAME = FUSED_NAME   # FiducialToScannerFused (on OpenIGTLink its first 20 bytes)
ROBOT_POSITION_NAME = "CURRENT_POSITION"
TARGET_TRANSFORM_NAME = "TargetToScanner"
CORRECTION_TRANSFORM_NAME = "Correction"
STATUS_NODE_NAME = "CHICStatus"
CONNECTOR_NAMES = {"scanner": "CHICScanner", "robot": "CHICRobot"}
OPERATOR = "operator"   # `targetOwner` of a target changed in the scene, not by a connection
# A gated pose is recognised by the matrix this logic wrote; float32 round trips stay below this.
_SAME_POSE_TOLERANCE = 1e-6


@dataclass
class TrackingResult:
    """The verdict on one slice: the pipeline's `TrackingOutput` and where the slice came from.

    `ok` is True only when the pipeline published the pose (registration and pose gates passed)
    and it was written to the output transform; then `matrix` is that FiducialToScanner (world
    RAS, orthonormalized), otherwise None and `reason` says why. `spots`, `rms_residual_mm`,
    `thesis`, `spot_positions_ras`/`spot_tubes`, `standard_errors` (1-sigma, mm and degrees) and
    `hint` describe the registration even when the gates refused it. `status_name`/`status_code`/
    `status_text` are the CHICStatus. `time_s` is the image's acquisition time in seconds since
    the epoch; `error` says why no slice could be taken from the volume (no `output` then).
    """
    output: TrackingOutput | None
    frame: int | None = None
    source: str = ""
    time_s: float = 0.0
    fiducial: str = ""
    method: str = ""
    error: str = ""
    error_status: str = "BAD_IMAGE"

    @property
    def _registration(self):
        return None if self.output is None else self.output.result

    @property
    def ok(self) -> bool:
        return self.output is not None and self.output.pose is not None

    @property
    def matrix(self) -> np.ndarray | None:
        return self.output.pose if self.ok else None

    @property
    def reason(self) -> str:
        if self.output is None:
            return self.error
        if self.ok:
            return ""
        failed = next((v for v in self.output.verdicts if not v.ok), None)
        if self.output.status_name == "QUALITY" and failed is not None:
            return f"pose refused: {failed.reason}"
        if self.output.status_name == "NOT_FOUND" and failed is not None:
            return failed.reason
        return self.output.status_text

    @property
    def status_name(self) -> str:
        return self.error_status if self.output is None else self.output.status_name

    @property
    def status_code(self) -> int:
        return int(VERDICT_CODES[self.status_name])

    @property
    def status_text(self) -> str:
        return f"not tracked: {self.error}" if self.output is None else self.output.status_text

    @property
    def processing_ms(self) -> float:
        return 0.0 if self.output is None else self.output.processing_ms

    def _field(self, name, default=None):
        registration = self._registration
        return default if registration is None else getattr(registration, name)

    spots = property(lambda self: int(self._field("spots", 0)))
    thesis = property(lambda self: self._field("thesis"))
    timings_ms = property(lambda self: dict(self._field("timings_ms", None) or {}))
    spot_positions_ras = property(lambda self: self._field("spot_positions_ras"))
    spot_tubes = property(lambda self: list(self._field("spot_tubes", None) or []))
    standard_errors = property(lambda self: self._field("standard_errors"))
    covariance = property(lambda self: self._field("covariance"))
    hint = property(lambda self: self._field("hint", ""))

    @property
    def rms_residual_mm(self) -> float:
        rms = self._field("rms_residual_mm")
        return float("nan") if rms is None else float(rms)

    @property
    def qualityText(self) -> str:
        return f"{self.spots} spots, RMS {self.rms_residual_mm:.3f} mm, {self.processing_ms:.0f} ms"


def _fused_thesis(result: TrackingResult):
    """The fused pose's thesis parameters of an accepted result (None: not fused)."""
    loop = None if result.output is None else result.output.loop
    return None if loop is None or loop.fused is None else loop.thesis


@dataclass
class CorrectionStatus:
    """Whether the Correction node holds the correction for the current poses, and why not."""
    ok: bool
    reason: str = ""
    correction: object = None  # the core's Correction when computed (even if a gate held it back)


@dataclass
class _LiveSession:
    volume: object
    output: object
    stream: tuple       # (fiducial, method, volume node ID): the pipeline's stream key
    slice_index: int | None
    worker: LatestWinsWorker
    observer_tag: int
    frames: int = 0


class CHICTrackingLogic:
    """Tracking of the CHIC (or any modelled) fiducial on a vtkMRMLScene. See the module docstring."""

    def __init__(self, scene, config: PipelineConfig | None = None):
        self.scene = scene
        self.config = config or PipelineConfig()
        self.showSpots = True
        self.showModel = True
        self.roiNode = None  # a markups ROI: only the slice's pixels inside it are registered
        self.session = SessionRecord(scene)
        self.sessionPlot = SessionPlot(scene)
        self._scan_plane = ScanPlaneLink(scene, self._write_status, self.fiducialModel)
        self.lastResult: TrackingResult | None = None
        self.correctionStatus = CorrectionStatus(False, "no correction nodes set")
        self._pipelines: dict = {}      # (fiducial, method) -> TrackingPipeline
        self._pipeline_lock = threading.Lock()
        self._stream = None             # (fiducial, method, volume node ID) tracked last
        self._target = None             # TargetToScanner as the pipelines hold it (None: none)
        self._first_seen: dict = {}     # volume node ID -> (image data MTime, time first seen)
        self._models: dict = {}
        self._written_poses: dict = {}  # output node ID -> (result written, refusal since or "")
        self._live: _LiveSession | None = None
        self._reslice: dict = {}        # slice node ID -> (transform node, observer tag, mode)
        self._correction_nodes = None
        self._correction_tags: list = []
        self._connections: dict = {}
        self.allowRemoteTarget = False  # may a connection's TargetToScanner replace the operator's?
        self.targetOwner = ""           # who set the target node last ("" without correction nodes)
        self.remoteTargetRefusal = ""   # the last remote target refused, and why
        self._remote_writers: dict = {}  # node name -> the connection peer that wrote it last
        self.audit = AuditTrail()       # the operator's commands (the log; a database with setAuditDatabase)
        self._audit_session = None
        self.brpPace = Pace.OPERATOR    # who paces a BRP robot's motion phases (auto: simulations only)
        self.plan = TrajectoryPlanner(scene, self._tracked_covariance)

    # ------------------------------------------------------------------ nodes
    def outputTransformNode(self, name: str = OUTPUT_TRANSFORM_NAME):
        """The linear transform node `name`, created when missing."""
        return node_named(self.scene, name, "vtkMRMLLinearTransformNode")

    def statusNode(self, name: str = STATUS_NODE_NAME):
        """CHICStatus (or `name`, e.g. CHICRobotLink): an OpenIGTLinkIF status node when that
        extension is loaded, else a text node whose text is the status string and whose
        attributes hold the code and its name."""
        class_name = "vtkMRMLIGTLStatusNode" if hasattr(slicer, "vtkMRMLIGTLStatusNode") else "vtkMRMLTextNode"
        return node_named(self.scene, name, class_name)

    def _write_status(self, node_name, code, name, text) -> None:
        node = self.statusNode(node_name)
        if node.IsA("vtkMRMLIGTLStatusNode"):
            node.SetStatus(int(code), 0, name, text)
            return
        was_modifying = node.StartModify()
        node.SetAttribute(STATUS_CODE_ATTRIBUTE, str(int(code)))
        node.SetAttribute(STATUS_NAME_ATTRIBUTE, name)
        node.SetText(text)
        node.EndModify(was_modifying)

    def fiducialModel(self, fiducial: str):
        """The FiducialModel for a built-in name or a JSON file path (cached)."""
        if fiducial not in self._models:
            self._models[fiducial] = FiducialModel.load(fiducial)
        return self._models[fiducial]

    def setDisplayVisibility(self, showSpots: bool, showModel: bool) -> None:
        """Show or hide the spot point lists and the tube model, now and for the next results."""
        self.showSpots, self.showModel = bool(showSpots), bool(showModel)
        set_display_visibility(self.scene, self.showSpots, self.showModel)

    # ------------------------------------------------------------------ registration (any thread)
    def _pipeline(self, fiducial, method) -> TrackingPipeline:
        with self._pipeline_lock:
            key = (fiducial, method)
            if key not in self._pipelines:
                pipeline = TrackingPipeline(replace(self.config, fiducial=fiducial, method=method))
                pipeline.set_target(self._target)
                pipeline.motion.moving_probe = self._robot_travelling
                self._pipelines[key] = pipeline
            return self._pipelines[key]

    def _begin_stream(self, volume_node, fiducial, method) -> tuple:
        """The stream key for tracking `volume_node`; a different stream than the last one ends
        every other (a pose of one volume is no evidence for another, nor for the same volume once
        another was registered in between)."""
        stream = (fiducial, method, volume_node.GetID())
        if stream != self._stream:
            with self._pipeline_lock:
                pipelines = list(self._pipelines.values())
            for pipeline in pipelines:
                pipeline.reset()
            self._stream = stream
        return stream

    def _track_image(self, image, stream, frame=None, time_s=None) -> TrackingResult:
        """One SliceImage of `stream` through the pipeline. Touches no MRML node (worker-safe)."""
        fiducial, method, _ = stream
        time_s = time.time() if time_s is None else time_s
        try:
            pipeline = self._pipeline(fiducial, method)
        except CHICTrackingError as exc:   # an unknown fiducial or method: this slice's refusal
            return TrackingResult(None, frame=frame, source=getattr(image, "source", ""), time_s=time_s,
                                  fiducial=fiducial, method=method, error=str(exc), error_status="NOT_FOUND")
        output = pipeline.process(image, acquired_time=time_s, stream=stream)
        return TrackingResult(output, frame=frame, source=getattr(image, "source", ""), time_s=time_s,
                              fiducial=fiducial, method=method)

    # ------------------------------------------------------------------ registration (scene thread)
    def register(self, volumeNode, outputTransformNode=None, fiducial: str = "chic", method: str = "model",
                 sliceIndex: int | None = None) -> TrackingResult:
        """Register slice `sliceIndex` of `volumeNode` (None: its only slice) and set the pose.

        `outputTransformNode` (created as FiducialToScanner when None) receives FiducialToScanner in
        world RAS only when the result is ok; otherwise it keeps its last good pose."""
        if outputTransformNode is None:
            outputTransformNode = self.outputTransformNode()
        if volumeNode is None:
            result = TrackingResult(None, error="no input volume", time_s=time.time(), fiducial=fiducial, method=method)
        else:
            result = self._track_volume(volumeNode, self._begin_stream(volumeNode, fiducial, method), sliceIndex)
        self._apply(result, outputTransformNode)
        return result

    def _track_volume(self, volume_node, stream, slice_index, frame=None, worker=None) -> TrackingResult:
        """Take the slice (scene thread) and track it now, or on `worker` (None is returned then)."""
        taken = self._acquisition_time(volume_node)
        try:
            image = self._slice(volume_node, slice_index)
        except ImageError as exc:
            return TrackingResult(None, frame=frame, source=volume_node.GetName(), time_s=taken,
                                  fiducial=stream[0], method=stream[1], error=str(exc))
        if worker is not None:
            worker.submit((image, stream, frame, taken))
            return None
        return self._track_image(image, stream, frame, taken)

    def _acquisition_time(self, volume_node) -> float:
        """The image's acquisition time (s since the epoch) when its connection recorded one (IMAGE
        timestamp); else its image data is as old as the first time this logic saw it unchanged."""
        stamp = volume_node.GetAttribute(IMAGE_TIME_ATTRIBUTE)
        if stamp:
            return float(stamp)
        image_data = volume_node.GetImageData()
        modified = image_data.GetMTime() if image_data is not None else 0
        seen = self._first_seen.get(volume_node.GetID())
        if seen is None or seen[0] != modified:
            seen = self._first_seen[volume_node.GetID()] = (modified, time.time())
        return seen[1]

    def _slice(self, volume_node, slice_index):
        image = slice_from_volume_node(volume_node, slice_index)
        return crop_to_roi(image, self.roiNode) if self.roiNode is not None else image

    def _apply(self, result: TrackingResult, output_node, live: bool = False) -> None:
        """Put one result into the scene: pose, spots, tube model, CHICStatus, session row and plot,
        and after a `live` one the scan plane."""
        self.lastResult = result
        previous = self._written_poses.get(output_node.GetID())
        if result.ok:
            self._write_fused(result)
            # Recorded before the write: the correction observer runs inside SetMatrixTransformToParent.
            self._written_poses[output_node.GetID()] = (result, "")
            output_node.SetAttribute(IMAGE_TIME_ATTRIBUTE, repr(result.time_s))
            set_world_matrix(output_node, result.matrix)
        elif previous is not None:
            self._written_poses[output_node.GetID()] = (previous[0], result.reason)
        if not result.ok and self._correction_nodes is not None:
            self._update_correction()
        model = None
        if result.fiducial:
            try:
                model = self.fiducialModel(result.fiducial)
            except (ValueError, OSError):
                model = None
        if model is not None and self.showSpots and result.spot_positions_ras is not None:
            update_spot_markups(self.scene, model, result.spot_positions_ras, result.spot_tubes)
        if model is not None and self.showModel and result.ok:
            update_tube_model(self.scene, model, output_node)
        self._update_status(result)
        self._offer_to_brp_robot(result)
        if live:
            self._scan_plane.update(result, self._target)
        correction = self.correctionStatus if result.ok and self._correction_nodes is not None else None
        sent = correction is not None and correction.ok
        corr = correction.correction if sent else None
        entry = SessionEntry(
            time_s=result.time_s, frame=result.frame if result.frame is not None else -1, source=result.source,
            ok=result.ok, reason=result.reason, spots=result.spots, rms_residual_mm=result.rms_residual_mm,
            processing_ms=result.processing_ms, thesis=result.thesis, pose=result.matrix, correction_sent=sent,
            correction=corr.matrix if corr is not None else None,
            correction_distance_mm=corr.distance_mm if corr is not None else float("nan"),
            correction_angle_deg=corr.angle_deg if corr is not None else float("nan"),
            standard_errors=result.standard_errors, fused_thesis=_fused_thesis(result))
        self.session.append(entry)
        self.sessionPlot.append(entry)

    def _write_fused(self, result: TrackingResult) -> None:
        """The fused pose of an accepted slice into FiducialToScannerFused (world RAS), when there is one."""
        fused = result.output.fused
        if fused is None:
            return
        node = self.outputTransformNode(FUSED_TRANSFORM_NAME)
        node.SetAttribute(IMAGE_TIME_ATTRIBUTE, repr(result.time_s))
        set_world_matrix(node, orthonormalize(fused.matrix))

    def _offer_to_brp_robot(self, result: TrackingResult) -> None:
        """A BRP robot gets each slice as `serve` offers it: the pipeline's verdict against the
        current target (the session keeps the pose for CALIBRATION, sends NPOS in MOVE_TO_TARGET);
        an NPOS sent is a correction sent for the loop."""
        robot = self._connections.get("robot")
        if not isinstance(robot, BRPConnection) or result.output is None:
            return
        output = result.output
        pipeline = self._pipeline(result.fiducial, result.method) if result.ok else None
        if pipeline is not None:
            output = pipeline.recheck(output)
        verdict = robot.offer(output)
        if pipeline is not None and verdict is not None and verdict.ok:
            pipeline.motion.correction_sent(output.acquired_time)

    def _robot_travelling(self) -> bool:
        """The BRP robot may be on its way (the loop's `moving_probe`); False for a plain robot."""
        robot = self._connections.get("robot")
        session = robot.session if isinstance(robot, BRPConnection) else None
        return session is not None and session.travelling

    def _robot_position(self) -> None:
        """The robot's CURRENT_POSITION node, as the robot connection last wrote it, to every pipeline's
        loop (a change is a motion)."""
        node = self.scene.GetFirstNodeByName(ROBOT_POSITION_NAME)
        if node is None or not node.IsA("vtkMRMLLinearTransformNode") or "robot" not in self._connections:
            return
        matrix = world_matrix(node)
        with self._pipeline_lock:
            pipelines = list(self._pipelines.values())
        for pipeline in pipelines:
            pipeline.motion.position(matrix)

    def _update_status(self, result: TrackingResult) -> None:
        self._write_status(STATUS_NODE_NAME, result.status_code, result.status_name, result.status_text)

    # ------------------------------------------------------------------ live tracking
    def startTracking(self, volumeNode, outputTransformNode=None, fiducial: str = "chic", method: str = "model",
                      sliceIndex: int | None = None) -> None:
        """Register `volumeNode` on each change of its image data (newest image wins).

        Results are applied by `processEvents()` / `waitForTracking()` and before each new image is
        taken; `trackingStatistics()` counts submitted, processed and skipped frames."""
        if volumeNode is None:
            raise ConfigurationError("no input volume to track")
        self.stopTracking()
        if outputTransformNode is None:
            outputTransformNode = self.outputTransformNode()
        stream = self._begin_stream(volumeNode, fiducial, method)
        self._scan_plane.prepare(fiducial)
        worker = LatestWinsWorker(lambda job: self._track_image(*job))
        tag = volumeNode.AddObserver(slicer.vtkMRMLVolumeNode.ImageDataModifiedEvent, self._on_image_modified)
        self._live = _LiveSession(volumeNode, outputTransformNode, stream, sliceIndex, worker, tag)

    @property
    def isTracking(self) -> bool:
        return self._live is not None

    def _on_image_modified(self, caller, event):
        live = self._live
        if live is None:
            return
        self.processTrackingResults()
        live.frames += 1
        unusable = self._track_volume(live.volume, live.stream, live.slice_index, live.frames, worker=live.worker)
        if unusable is not None:
            self._apply(unusable, live.output, live=True)

    def processTrackingResults(self) -> int:
        """Apply every finished live result to the scene (scene thread); returns how many."""
        live = self._live
        if live is None:
            return 0
        results = live.worker.take_results()
        for result in results:
            if isinstance(result, Exception):
                result = TrackingResult(None, error=f"registration error: {result}", error_status="ERROR",
                                        time_s=time.time(), fiducial=live.stream[0], method=live.stream[1])
            self._apply(result, live.output, live=True)
        return len(results)

    def waitForTracking(self, timeoutS: float = 30.0) -> bool:
        """Wait until the live worker is idle, then apply its results. False on timeout."""
        if self._live is None:
            return True
        idle = self._live.worker.wait_idle(timeoutS)
        self.processTrackingResults()
        return idle

    def trackingStatistics(self) -> dict:
        """{'frames', 'submitted', 'processed', 'skipped'} of the current live session (zeros if none)."""
        live = self._live
        if live is None:
            return {"frames": 0, "submitted": 0, "processed": 0, "skipped": 0}
        w = live.worker
        return {"frames": live.frames, "submitted": w.submitted, "processed": w.processed, "skipped": w.skipped}

    def stopTracking(self) -> None:
        """Stop observing the volume; frames already submitted are finished and applied."""
        live = self._live
        if live is None:
            return
        live.volume.RemoveObserver(live.observer_tag)
        live.worker.wait_idle()
        self.processTrackingResults()
        self._live = None

    def processEvents(self) -> None:
        """Periodic work on the scene thread: connections' I/O, then finished live results."""
        for connection in self._connections.values():
            connection.poll()
        self._robot_position()
        self.processTrackingResults()

    # ------------------------------------------------------------------ reslice
    def setResliceDriver(self, sliceNode, transformNode, mode: str = "transverse", volumeNode=None) -> None:
        """Make `sliceNode` follow `transformNode`'s world pose in `mode` (see ``reslice.MODES``).

        ``off`` (or no transform) releases the view. `volumeNode` (default: the tracked volume) is
        shown as the view's background so the live image appears in it."""
        if mode not in RESLICE_MODES:
            raise ConfigurationError(f"unknown reslice mode {mode!r}; expected one of {RESLICE_MODES}")
        driver = self._reslice.pop(sliceNode.GetID(), None)
        if driver is not None:
            driver[0].RemoveObserver(driver[1])
        if mode == "off" or transformNode is None:
            return

        def follow(caller=None, event=None):
            apply_reslice(sliceNode, world_matrix(transformNode), mode)

        tag = transformNode.AddObserver(slicer.vtkMRMLTransformableNode.TransformModifiedEvent, follow)
        self._reslice[sliceNode.GetID()] = (transformNode, tag, mode)
        follow()
        if volumeNode is None and self._live is not None:
            volumeNode = self._live.volume
        if volumeNode is not None:
            show_volume_in_slice_view(self.scene, sliceNode, volumeNode)

    def resliceMode(self, sliceNode) -> str:
        driver = self._reslice.get(sliceNode.GetID())
        return driver[2] if driver is not None else "off"

    # ------------------------------------------------------------------ correction
    def setCorrectionNodes(self, trackNode=None, targetNode=None, correctionNode=None) -> None:
        """Keep `correctionNode` = inv(track) · target (both world) whenever either changes.

        Defaults: FiducialToScanner, TargetToScanner and Correction (created when missing)."""
        self.clearCorrectionNodes()
        trackNode = trackNode or self.outputTransformNode()
        targetNode = targetNode or self.outputTransformNode(TARGET_TRANSFORM_NAME)
        correctionNode = correctionNode or self.outputTransformNode(CORRECTION_TRANSFORM_NAME)
        self._correction_nodes = (trackNode, targetNode, correctionNode)
        self.targetOwner = self._remote_writers.get(targetNode.GetName(), OPERATOR)
        event = slicer.vtkMRMLTransformableNode.TransformModifiedEvent
        self._correction_tags.append((trackNode, trackNode.AddObserver(event, self._update_correction)))
        self._correction_tags.append((targetNode, targetNode.AddObserver(event, self._target_modified)))
        self._update_correction()

    def _tracked_covariance(self, trackNode):
        """The pose covariance (6x6, right perturbation in F) of the pose `trackNode` holds, when
        this logic wrote it; None otherwise (nothing tracked, or changed outside tracking)."""
        written = self._written_poses.get(trackNode.GetID())
        if written is None or not np.allclose(world_matrix(trackNode), written[0].matrix, atol=_SAME_POSE_TOLERANCE):
            return None
        return written[0].covariance

    def clearCorrectionNodes(self) -> None:
        for node, tag in self._correction_tags:
            node.RemoveObserver(tag)
        self._correction_tags = []
        self._correction_nodes = None
        self.targetOwner = ""
        self.correctionStatus = CorrectionStatus(False, "no correction nodes set")

    def _target_modified(self, caller, event) -> None:
        # a change that no connection is writing is the operator's
        sender = caller.GetAttribute(SENDER_ATTRIBUTE)
        self.targetOwner = sender or OPERATOR
        if not sender:
            self._remote_writers.pop(caller.GetName(), None)
        self._update_correction()

    def _accept_remote_transform(self, role, name, peer) -> str | None:
        """The built-in connection asks before it writes a received TRANSFORM into node `name`:
        the sender's name for the node, or None (refused)."""
        source = f"{peer} ({role} connection)"
        target_node = self._correction_nodes[1] if self._correction_nodes is not None else None
        if (target_node is not None and target_node.GetName() == name and self.targetOwner == OPERATOR
                and not self.allowRemoteTarget):
            self.remoteTargetRefusal = (f"{name} from {source} refused at {time.strftime('%H:%M:%S')}: "
                                        "the operator's target is set")
            log.warning("%s", self.remoteTargetRefusal)
            return None
        self._remote_writers[name] = source
        return source

    def _update_correction(self, caller=None, event=None) -> None:
        track_node, target_node, correction_node = self._correction_nodes
        self.correctionStatus = self._correction_for(track_node, target_node)
        if self.correctionStatus.ok:
            correction_node.SetAttribute(IMAGE_TIME_ATTRIBUTE, track_node.GetAttribute(IMAGE_TIME_ATTRIBUTE) or "")
            # The correction is expressed in the fiducial frame, so it is the node's own matrix.
            correction_node.SetMatrixTransformToParent(vtk_matrix_from_array(
                orthonormalize(np.asarray(self.correctionStatus.correction.matrix, dtype=float))))
            robot = self._connections.get("robot")
            if robot is not None and not isinstance(robot, BRPConnection) and robot.state != "disconnected":
                # a plain robot's connection sends the node as it changes: the robot was sent it
                result = self._written_poses[track_node.GetID()][0]
                self._pipeline(result.fiducial, result.method).motion.correction_sent(result.time_s)

    def _set_target(self, matrix) -> None:
        """Give every pipeline the target (None: none). Raises PoseError, leaving none, if not rigid."""
        try:
            self._target = None if matrix is None else require_rigid(matrix, "TargetToScanner")
        except PoseError:
            self._target = None
            raise
        finally:
            with self._pipeline_lock:
                for pipeline in self._pipelines.values():
                    pipeline.set_target(self._target)
            robot = self._connections.get("robot")
            if isinstance(robot, BRPConnection):
                robot.on_target(self._target)

    def _correction_for(self, track_node, target_node) -> CorrectionStatus:
        """The pipeline's verdict on the written pose and the current target: its correction and
        robot gates (step limits, image age), as `serve` judges a correction before a robot."""
        try:
            self._set_target(world_matrix(target_node))
        except PoseError as exc:
            return CorrectionStatus(False, f"{target_node.GetName()} refused (BAD_TARGET): {exc}")
        written = self._written_poses.get(track_node.GetID())
        if written is None:
            return CorrectionStatus(False, f"{track_node.GetName()} holds no pose that passed the quality gates")
        result, refusal = written
        if refusal:
            return CorrectionStatus(False, f"last slice refused ({refusal})")
        if not np.allclose(world_matrix(track_node), result.matrix, atol=_SAME_POSE_TOLERANCE):
            return CorrectionStatus(False, f"{track_node.GetName()} was changed outside tracking")
        judged = self._pipeline(result.fiducial, result.method).recheck(result.output)
        if judged.robot_ok:
            return CorrectionStatus(True, "", judged.correction)
        failed = next((v for v in judged.verdicts if not v.ok), None)
        return CorrectionStatus(False, f"correction held back: {failed.reason if failed else judged.status_text}",
                                judged.correction)

    # ------------------------------------------------------------------ connections
    def connect(self, role: str, host: str, port: int, outgoingNodes=None, server: bool = False,
                protocol: str = "plain"):
        """Open the `role` ('scanner' or 'robot') connection: a client of host:port, or with
        `server` a server listening on port (0: any free port, see the returned connection's port).

        The robot gets FiducialToScanner, FiducialToScannerFused, Correction and CHICStatus as outgoing nodes unless
        `outgoingNodes` says otherwise; the scanner bridge sends images and gets CHICStatus.
        `protocol` 'brp' (robot only): the BRP session of ``brp_link`` instead, which commands the
        robot's phases itself (`robotCommand` for the operator's) and needs the correction nodes
        for its target (`setCorrectionNodes`)."""
        if role not in CONNECTOR_NAMES:
            raise ConfigurationError(f"unknown connection {role!r}; expected one of {tuple(CONNECTOR_NAMES)}")
        if protocol not in ("plain", "brp") or (protocol == "brp" and role != "robot"):
            raise ConfigurationError(f"protocol {protocol!r} for the {role} connection; BRP is for the robot")
        if role == "robot" and (protocol == "brp") != isinstance(self._connections.get(role), BRPConnection):
            old = self._connections.pop(role, None)
            if old is not None:
                old.disconnect()
        if protocol == "brp":
            connection = self._connections.get(role)
            if connection is None:
                connection = self._connections[role] = BRPConnection(self.scene, self._write_status, self.audit)
            connection.settings = replace(connection.settings, pace=Pace(self.brpPace))
            connection.connect(host, int(port), server=server)
            connection.on_target(self._target)
            return connection
        if outgoingNodes is None:
            if role == "robot":
                outgoingNodes = [self.outputTransformNode(), self.outputTransformNode(FUSED_TRANSFORM_NAME),
                                 self.outputTransformNode(CORRECTION_TRANSFORM_NAME), self.statusNode()]
            else:
                outgoingNodes = [self.statusNode()]
        connection = self._connections.get(role)
        if connection is None:
            connection = self._connections[role] = make_connection(self.scene, CONNECTOR_NAMES[role])
            if hasattr(connection, "accept_transform"):
                connection.accept_transform = lambda name, peer, role=role: self._accept_remote_transform(role, name,
                                                                                                          peer)
        connection.connect(host, int(port), outgoingNodes, server=server)
        if role == "scanner":
            self._register_scan_plane_nodes()
        return connection

    # ------------------------------------------------------------------ scan plane
    def setScanPlaneMode(self, mode: str, fiducial: str | None = None) -> None:
        """Follow the frame with the scan plane in `mode` (``off``, ``transverse``, ``best``; see
        ``tracking.scan_plane``) after each live result, through the scanner connection (PLANE_0 and
        CHICScanPlane become its outgoing nodes). A new mode starts without a plane. With `fiducial`,
        its follower is built now (``best`` takes a few seconds) rather than at the first live slice;
        ConfigurationError, and the mode left off, when that model cannot have the mode."""
        self._scan_plane.set_mode(mode)
        if mode != "off":
            self._register_scan_plane_nodes()
            if fiducial is not None:
                try:
                    self._scan_plane.follower(fiducial)
                except ConfigurationError:
                    self._scan_plane.set_mode("off")
                    raise

    @property
    def scanPlaneState(self):
        """The scan plane after the last live slice (``scan_plane_link.ScanPlaneState``; `text` for the panel)."""
        return self._scan_plane.state

    def _register_scan_plane_nodes(self) -> None:
        scanner = self._connections.get("scanner")
        if scanner is not None and self._scan_plane.mode != "off":
            for node in self._scan_plane.nodes():
                scanner.add_outgoing(node)

    def disconnect(self, role: str) -> None:
        connection = self._connections.get(role)
        if connection is not None:
            connection.disconnect()

    def connectionState(self, role: str) -> str:
        connection = self._connections.get(role)
        return "disconnected" if connection is None else connection.state

    def robotCommand(self, command: str) -> str:
        """The operator's command from the panel (a BRP phase: START_UP … MOVE_TO_TARGET; a halt:
        STOP, EMERGENCY, MANUAL; RETRACT_NEEDLE): what happened, in words. Audited (`audit`)."""
        robot = self._connections.get("robot")
        if not isinstance(robot, BRPConnection):
            return "the robot connection is not BRP"
        return robot.command(OperatorCommand.parse(command)).text

    def robotLinkInfo(self):
        """The BRP link for the panel (``igtl.robot_reports.RobotView``), None when not BRP."""
        robot = self._connections.get("robot")
        return robot.view() if isinstance(robot, BRPConnection) else None

    def setAuditDatabase(self, path) -> None:
        """Also write the audit trail (the operator's commands: who, when, what, the target and the
        pose in use) to the tracking database `path` (SQLite, created if missing; `chic-track
        history --audit --db path` lists it); None: the log only."""
        if self._audit_session is not None:
            self.audit.sink = None
            self._audit_session.close()
            self._audit_session = None
        if path:
            self._audit_session = AuditSession(path, "Slicer CHICTracking", self.config.fiducial, self.config.method)
            self.audit.sink = self._audit_session.store

    # ------------------------------------------------------------------ stored sessions
    def loadSession(self, dbPath, sessionId: int | None = None) -> int:
        """Replace the session table (pose sequence, plot) with session `sessionId` (None: the latest)
        of the tracking database `dbPath`: one row per stored image, in received order, with the
        columns the live session fills (see `session.entry_from_history`). Returns the row count.

        Raises `dicom.database.DatabaseError` (missing or unreadable file, unknown session) and
        StateError during live tracking, whose rows would interleave with the stored ones; in
        both cases the session is left as it was. Poses, transforms and connections are untouched:
        this is a record to review or export, not a pose to act on.
        """
        if self.isTracking:
            raise StateError("stop live tracking before loading a stored session")
        entries = read_session_entries(dbPath, sessionId)
        self.sessionPlot.replace(entries)
        return self.session.replace(entries)

    def newSession(self) -> None:
        """Empty the session table, its pose sequence and its plot."""
        self.session.clear()
        self.sessionPlot.clear()

    # ------------------------------------------------------------------ teardown
    def cleanup(self) -> None:
        """Stop tracking, drop every observer and close the connections."""
        self.stopTracking()
        for slice_id in list(self._reslice):
            transform_node, tag, _ = self._reslice.pop(slice_id)
            transform_node.RemoveObserver(tag)
        self.clearCorrectionNodes()
        self.plan.clear()
        for role in list(self._connections):
            self._connections.pop(role).disconnect()
        self.setAuditDatabase(None)
