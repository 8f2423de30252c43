"""CHICTrackingLogic: the Slicer module's logic on a vtkMRMLScene (MRML + vtk only, no Qt).

Everything here works on a plain `slicer.vtkMRMLScene`, inside Slicer or headless with the
`slicer-core` wheel. Frames: all matrices are 4x4 in world RAS (Slicer's world = scanner patient
RAS), mm; `FiducialToScanner` maps fiducial coordinates to RAS (docs/design.md §1). Nodes under parent
transforms are read and written in world coordinates (see ``volume``).

The logic is a facade over parts, each a module with one job:

- ``live_tracker``: `register()` and `startTracking()` (slices through `tracking.pipeline`, the
  same gates as `chic-track serve`; a worker thread for live images, newest frame wins; results
  applied by `processEvents()` / `waitForTracking()`), the pose in FiducialToScanner and the fused
  one in FiducialToScannerFused, spots and tube model (``display``), CHICStatus.
- ``correction_owner``: `setCorrectionNodes()` keeps Correction = inv(pose) · TargetToScanner,
  written only when the robot gates pass (`correctionStatus` says why not); `targetOwner`,
  `allowRemoteTarget` and `remoteTargetRefusal` for targets received over a connection.
- ``robot_connection``: `connect()` opens the scanner or robot connection with the docs/design.md §5
  names; the robot, plain or BRP, behind one interface (`robotCommand`, `robotLinkInfo`).
- ``plan``: `plan` (``plan.TrajectoryPlanner``): target and entry point lists and a tool give the
  requested TargetToScanner; the trajectory and the 3σ ellipsoid of the predicted error at the target.
- ``session`` / ``plot``: `session` records every pose with time, quality and the correction sent;
  `loadSession()` fills it from the tracking database, `sessionPlot` plots it, `newSession()` empties both.
- ``accuracy``: `accuracySamples` (this session's moves the robot carried out, requested against
  reached, from the robot's connection, plain or BRP), `accuracyTable` (the CHICRobotAccuracy table
  and its chart), `accuracySummary()`.
- ``reslice`` (`setResliceDriver`) and ``scan_plane_link`` (`setScanPlaneMode`, `scanPlaneState`).

The loop (``tracking.loop``) hears of the robot from here: a Correction written while a plain robot
connection is open, or an NPOS the BRP link sent, is a correction sent; a change of the robot's
CURRENT_POSITION node (`processEvents`) is a motion; a BRP robot travelling is moving.
Gate thresholds come from `tracking.pipeline.PipelineConfig`, so the module, the server and the
CLI refuse the same poses.
"""
from __future__ import annotations

from ..core.errors import ConfigurationError, StateError
from ..core.target_error import PointFrame, TargetPoint
from ..dicom.audit_store import AuditSession
from ..igtl.audit import AuditTrail
from ..igtl.brp_procedure import OperatorCommand, Pace
from ..tracking.pipeline import PipelineConfig
from ..tracking.robot_accuracy import AccuracySample, AccuracySummary, summarize
from ..tracking.robot_protocol import RobotProtocol
from .accuracy import AccuracyTable
from .correction_owner import OPERATOR, CorrectionOwner, CorrectionStatus
from .display import set_display_visibility
from .live_tracker import FUSED_TRANSFORM_NAME, OUTPUT_TRANSFORM_NAME, STATUS_NODE_NAME, LiveTracker
from .plan import TrajectoryPlanner
from .plot import SessionPlot
from .reslice import ResliceDrivers
from .robot_connection import CONNECTOR_NAMES, NOT_BRP, ROBOT_POSITION_NAME, Connections
from .scan_plane_link import ScanPlaneLink
from .session import SessionRecord, entry_from_result, read_session_entries
from .status_node import status_node, write_status
from .tracking_result import TrackingResult
from .volume import node_named, world_matrix

__all__ = ["CHICTrackingLogic", "CorrectionStatus", "TrackingResult", "OPERATOR", "CONNECTOR_NAMES",
           "OUTPUT_TRANSFORM_NAME", "FUSED_TRANSFORM_NAME", "STATUS_NODE_NAME", "ROBOT_POSITION_NAME",
           "TARGET_TRANSFORM_NAME", "CORRECTION_TRANSFORM_NAME"]

TARGET_TRANSFORM_NAME = "TargetToScanner"
CORRECTION_TRANSFORM_NAME = "Correction"


class CHICTrackingLogic:
    """Tracking of the CHIC (or any modelled) fiducial on a vtkMRMLScene. See the module docstring."""

    def __init__(self, scene, config: PipelineConfig | None = None):
        self.scene = scene
        self.config = config or PipelineConfig()
        self.session = SessionRecord(scene)
        self.sessionPlot = SessionPlot(scene)
        self.audit = AuditTrail()       # the operator's commands (the log; a database with setAuditDatabase)
        self._audit_session: AuditSession | None = None   # the audit's database (None: the log only)
        self.brpPace = Pace.OPERATOR    # who paces a BRP robot's motion phases (auto: simulations only)
        self.tracker = LiveTracker(scene, self.config, self._robot_travelling, self._after_result)
        self.accuracyTable = AccuracyTable(scene)
        self.accuracySamples: list[AccuracySample] = []   # this session's moves, requested against reached
        self.links = Connections(scene, self._write_status, self.audit, self._accept_remote_transform,
                                 self._accuracy_sample)
        self.correction = CorrectionOwner(self.tracker, lambda: self.links.robot, lambda: self.plan.tool.tip_mm,
                                          self._accuracy_point)
        self._scan_plane = ScanPlaneLink(scene, self._write_status, self.fiducialModel)
        self._reslice = ResliceDrivers(scene)
        self.plan = TrajectoryPlanner(scene, self.tracker.tracked_covariance)

    # ------------------------------------------------------------------ the parts' state, by the old names
    showSpots = property(lambda self: self.tracker.show_spots)
    showModel = property(lambda self: self.tracker.show_model)
    isTracking = property(lambda self: self.tracker.is_tracking)
    correctionStatus = property(lambda self: self.correction.status)
    targetOwner = property(lambda self: self.correction.target_owner)
    remoteTargetRefusal = property(lambda self: self.correction.remote_target_refusal)

    @property
    def lastResult(self) -> TrackingResult | None:
        """The result of the last slice tracked (the panel shows it)."""
        return self.tracker.last_result

    @lastResult.setter
    def lastResult(self, result) -> None:
        self.tracker.last_result = result

    @property
    def roiNode(self):
        """A markups ROI: only the slice's pixels inside it are registered (None: the whole slice)."""
        return self.tracker.roi_node

    @roiNode.setter
    def roiNode(self, node) -> None:
        self.tracker.roi_node = node

    @property
    def allowRemoteTarget(self) -> bool:
        """May a connection's TargetToScanner replace the operator's?"""
        return self.correction.allow_remote_target

    @allowRemoteTarget.setter
    def allowRemoteTarget(self, allow: bool) -> None:
        self.correction.allow_remote_target = bool(allow)

    # ------------------------------------------------------------------ nodes
    def outputTransformNode(self, name: str = OUTPUT_TRANSFORM_NAME):
        """The linear transform node `name`, created when missing."""
        return node_named(self.scene, name, "vtkMRMLLinearTransformNode")

    def statusNode(self, name: str = STATUS_NODE_NAME):
        """CHICStatus (or `name`, e.g. CHICRobotLink): an OpenIGTLinkIF status node when that
        extension is loaded, else a text node whose text is the status string and whose
        attributes hold the code and its name."""
        return status_node(self.scene, name)

    def _write_status(self, node_name, code, name, text) -> None:
        write_status(self.scene, node_name, code, name, text)

    def fiducialModel(self, fiducial: str):
        """The FiducialModel for a built-in name or a JSON file path (cached)."""
        return self.tracker.fiducial_model(fiducial)

    def setDisplayVisibility(self, showSpots: bool, showModel: bool) -> None:
        """Show or hide the spot point lists and the tube model, now and for the next results."""
        self.tracker.show_spots, self.tracker.show_model = bool(showSpots), bool(showModel)
        set_display_visibility(self.scene, self.showSpots, self.showModel)

    # ------------------------------------------------------------------ tracking
    def register(self, volumeNode, outputTransformNode=None, fiducial: str = "chic", method: str = "model",
                 sliceIndex: int | None = None) -> TrackingResult:
        """Register slice `sliceIndex` of `volumeNode` (None: its only slice) and set the pose.

        `outputTransformNode` (created as FiducialToScanner when None) receives FiducialToScanner in
        world RAS only when the result is ok; otherwise it keeps its last good pose."""
        return self.tracker.register(volumeNode, outputTransformNode or self.outputTransformNode(), fiducial, method,
                                     sliceIndex)

    def startTracking(self, volumeNode, outputTransformNode=None, fiducial: str = "chic", method: str = "model",
                      sliceIndex: int | None = None) -> None:
        """Register `volumeNode` on each change of its image data (newest image wins).

        Results are applied by `processEvents()` / `waitForTracking()` and before each new image is
        taken; `trackingStatistics()` counts submitted, processed and skipped frames."""
        if volumeNode is None:
            raise ConfigurationError("no input volume to track")
        self.tracker.start(volumeNode, outputTransformNode or self.outputTransformNode(), fiducial, method, sliceIndex)
        self._scan_plane.prepare(fiducial)

    def processTrackingResults(self) -> int:
        """Apply every finished live result to the scene (scene thread); returns how many."""
        return self.tracker.process_results()

    def waitForTracking(self, timeoutS: float = 30.0) -> bool:
        """Wait until the live worker is idle, then apply its results. False on timeout."""
        return self.tracker.wait(timeoutS)

    def trackingStatistics(self) -> dict:
        """{'frames', 'submitted', 'processed', 'skipped'} of the current live session (zeros if none)."""
        return self.tracker.statistics()

    def stopTracking(self) -> None:
        """Stop observing the volume; frames already submitted are finished and applied."""
        self.tracker.stop()

    def processEvents(self) -> None:
        """Periodic work on the scene thread: connections' I/O, then finished live results."""
        self.links.poll()
        self._robot_position()
        self.tracker.process_results()

    def _after_result(self, result: TrackingResult, output_node, live: bool) -> None:
        """What follows each result in the scene: the correction, the robot, the scan plane, the session."""
        if not result.ok:
            self.correction.refresh()
        robot = self.links.robot
        if robot is not None and robot.offer_slice(result.output, lambda: self.tracker.recheck(result)):
            self.tracker.correction_sent(result)
        if live:
            self._scan_plane.update(result, self.correction.target)
        status = self.correctionStatus if result.ok and self.correction.nodes is not None else None
        entry = entry_from_result(result, status.correction if status is not None and status.ok else None)
        self.session.append(entry)
        self.sessionPlot.append(entry)

    def _accuracy_sample(self, sample: AccuracySample) -> None:
        """A move the robot carried out (from its connection, on the scene thread): into the record."""
        self.accuracySamples.append(sample)
        self.accuracyTable.append(sample)

    def _accuracy_point(self) -> TargetPoint:
        """Where the accuracy samples are measured: the configured point, else where a target puts
        the tool's tip."""
        return self.config.target_point or TargetPoint(tuple(self.plan.tool.tip_mm), PointFrame.FIDUCIAL)

    def accuracySummary(self) -> AccuracySummary:
        """This session's requested-against-reached figures (bias, RMS, worst; ``tracking.robot_accuracy``)."""
        return summarize(self.accuracySamples)

    def _robot_travelling(self) -> bool:
        """The robot may be on its way (the loop's `moving_probe`)."""
        robot = self.links.robot
        return robot is not None and robot.travelling

    def _robot_position(self) -> None:
        """The robot's CURRENT_POSITION node, as the robot connection last wrote it, to every pipeline's
        loop (a change is a motion)."""
        node = self.scene.GetFirstNodeByName(ROBOT_POSITION_NAME)
        if node is not None and node.IsA("vtkMRMLLinearTransformNode") and self.links.has("robot"):
            self.tracker.robot_position(world_matrix(node))

    # ------------------------------------------------------------------ reslice
    def setResliceDriver(self, sliceNode, transformNode, mode: str = "transverse", volumeNode=None) -> None:
        """Make `sliceNode` follow `transformNode`'s world pose in `mode` (see ``reslice.MODES``).

        ``off`` (or no transform) releases the view. `volumeNode` (default: the tracked volume) is
        shown as the view's background so the live image appears in it."""
        self._reslice.drive(sliceNode, transformNode, mode, volumeNode or self.tracker.live_volume)

    def resliceMode(self, sliceNode) -> str:
        return self._reslice.mode(sliceNode)

    # ------------------------------------------------------------------ correction
    def setCorrectionNodes(self, trackNode=None, targetNode=None, correctionNode=None) -> None:
        """Keep `correctionNode` = inv(track) · target (both world) whenever either changes.

        Defaults: FiducialToScanner, TargetToScanner and Correction (created when missing)."""
        self.correction.set_nodes(trackNode or self.outputTransformNode(),
                                  targetNode or self.outputTransformNode(TARGET_TRANSFORM_NAME),
                                  correctionNode or self.outputTransformNode(CORRECTION_TRANSFORM_NAME))

    def clearCorrectionNodes(self) -> None:
        self.correction.clear()

    def _accept_remote_transform(self, role, name, peer) -> str | None:
        return self.correction.accept_remote_transform(role, name, peer)

    # ------------------------------------------------------------------ connections
    def connect(self, role: str, host: str, port: int, outgoingNodes=None, server: bool = False,
                protocol: str = "plain"):
        """Open the `role` ('scanner' or 'robot') connection: a client of host:port, or with
        `server` a server listening on port (0: any free port, see the returned connection's port).

        The robot gets FiducialToScanner, FiducialToScannerFused, Correction and CHICStatus as outgoing nodes unless
        `outgoingNodes` says otherwise; the scanner bridge sends images and gets CHICStatus.
        `protocol` 'brp' (robot only): the BRP session of ``brp_link`` instead, which commands the
        robot's phases itself (`robotCommand` for the operator's) and needs the correction nodes
        for its target (`setCorrectionNodes`). ConfigurationError for another protocol."""
        try:
            robot_protocol = RobotProtocol(protocol)   # the panel and scripts give its name
        except ValueError:
            raise ConfigurationError(f"protocol {protocol!r} for the {role} connection") from None
        if outgoingNodes is None:
            outgoingNodes = [self.statusNode()]
            if role == "robot":
                outgoingNodes = [self.outputTransformNode(), self.outputTransformNode(FUSED_TRANSFORM_NAME),
                                 self.outputTransformNode(CORRECTION_TRANSFORM_NAME), self.statusNode()]
        connection = self.links.connect(role, host, port, outgoingNodes, server, robot_protocol, Pace(self.brpPace))
        if role == "robot":
            connection.on_target(self.correction.target)
            connection.accuracy.target_point = self._accuracy_point()
        else:
            self._register_scan_plane_nodes()
        return connection

    def disconnect(self, role: str) -> None:
        self.links.disconnect(role)

    def connectionState(self, role: str) -> str:
        return self.links.state(role)

    def robotCommand(self, command: str) -> str:
        """The operator's command from the panel (a BRP phase: START_UP … MOVE_TO_TARGET; a halt:
        STOP, EMERGENCY, MANUAL; RETRACT_NEEDLE): what happened, in words. Audited (`audit`)."""
        robot = self.links.robot
        return NOT_BRP if robot is None else robot.command(OperatorCommand.parse(command)).text

    def robotLinkInfo(self):
        """The BRP link for the panel (``igtl.robot_reports.RobotView``), None when not BRP."""
        robot = self.links.robot
        return None if robot is None else robot.view()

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
        scanner = self.links.scanner
        if scanner is not None and self._scan_plane.mode != "off":
            for node in self._scan_plane.nodes():
                scanner.add_outgoing(node)

    # ------------------------------------------------------------------ stored sessions
    def loadSession(self, dbPath, sessionId: int | None = None) -> int:
        """Replace the session table (pose sequence, plot) with session `sessionId` (None: the latest)
        of the tracking database `dbPath`: one row per stored image, in received order, with the
        columns the live session fills (see `session.entry_from_history`). Returns the row count.

        Raises `dicom.schema.DatabaseError` (missing or unreadable file, unknown session) and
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
        """Empty the session table, its pose sequence and its plot, and the accuracy record."""
        self.session.clear()
        self.sessionPlot.clear()
        self.accuracySamples.clear()
        self.accuracyTable.clear()

    # ------------------------------------------------------------------ teardown
    def cleanup(self) -> None:
        """Stop tracking, drop every observer and close the connections."""
        self.stopTracking()
        self._reslice.clear()
        self.clearCorrectionNodes()
        self.plan.clear()
        self.links.close()
        self.setAuditDatabase(None)
