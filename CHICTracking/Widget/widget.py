"""CHICTrackingWidget: binds Resources/UI/CHICTracking.ui to the logic. No algorithm lives here.

The widgets listed in ui_contract.UI_WIDGETS are reached as `self.ui.<name>`; the ones in
PARAMETER_BINDINGS are bound to the parameter node by their `SlicerParameterName` property.
A timer calls `logic.processEvents()` (connection I/O, finished live results) and refreshes the
status, so nothing here waits on the network or on a registration.

Slicer imports this file with the module file, at start-up, before the Python packages the logic
needs may have been installed: at the top it imports only what Slicer bundles. The logic comes
from the module file's logicClass(), in setup(), after the dependency check.
"""
import os

import ctk  # noqa: F401  (ctk widgets in the .ui need the module loaded)
import qt
import slicer
from slicer.ScriptedLoadableModule import ScriptedLoadableModuleWidget
from slicer.util import VTKObservationMixin

from CHICTracking.Widget.panel_text import (
    AWAITED_STYLE,
    BRP_HALT_BUTTONS,
    BRP_PROCEDURE_BUTTONS,
    accuracy_text,
    gates_text,
    robot_panel_texts,
    thesis_texts,
)
from CHICTracking.Widget.ui_contract import UI_WIDGETS

REFRESH_INTERVAL_MS = 50


def default_audit_database():
    """Where the panel's operator commands are audited: CHICTracking/audit.sqlite beside Slicer's user
    settings (`chic-track history --db … --audit` lists it); None where Slicer has no such place."""
    settings = getattr(slicer.app, "slicerUserSettingsFilePath", None)
    if not isinstance(settings, str) or not settings:
        return None
    folder = os.path.join(os.path.dirname(settings), "CHICTracking")
    os.makedirs(folder, exist_ok=True)
    return os.path.join(folder, "audit.sqlite")


class CHICTrackingWidget(ScriptedLoadableModuleWidget, VTKObservationMixin):
    """The CHIC Tracking module panel."""

    def __init__(self, parent=None):
        ScriptedLoadableModuleWidget.__init__(self, parent)
        VTKObservationMixin.__init__(self)
        self.logic = None
        self._parameterNode = None
        self._parameterNodeGuiTag = None
        self._timer = None
        self._shownResult = None
        self._shownSamples = -1   # the accuracy samples the Verify section shows (-1: none shown yet)

    # ------------------------------------------------------------------ setup
    def setup(self):
        ScriptedLoadableModuleWidget.setup(self)
        uiWidget = slicer.util.loadUI(self.resourcePath("UI/CHICTracking.ui"))
        self.layout.addWidget(uiWidget)
        self.ui = slicer.util.childWidgetVariables(uiWidget)
        missing = sorted(name for name in UI_WIDGETS if not hasattr(self.ui, name))
        if missing:
            raise RuntimeError(f"CHICTracking.ui lacks widgets: {', '.join(missing)}")
        uiWidget.setMRMLScene(slicer.mrmlScene)

        from CHICTracking import logicClass  # the module file, loaded before any widget

        try:
            self.logic = logicClass()()
        except RuntimeError as exc:  # the user declined to install the required Python packages
            slicer.util.errorDisplay(str(exc))
            uiWidget.enabled = False
            return
        from CHICTracking.Logic.mrml.connections import openigtlinkif_available  # needs the packages checked above

        self.ui.connectionKindLabel.text = ("OpenIGTLinkIF connector nodes" if openigtlinkif_available()
                                            else "CHICTracking built-in OpenIGTLink (OpenIGTLinkIF not installed)")
        audit = default_audit_database()
        if audit is not None:   # the operator's approvals are kept beside Slicer's settings
            self.logic.setAuditDatabase(audit)

        self.ui.fiducialFileButton.connect("clicked()", self.onChooseFiducialFile)
        self.ui.registerButton.connect("clicked()", self.onRegister)
        self.ui.registerAllButton.connect("clicked()", self.onRegisterAll)
        self.ui.trackLiveButton.connect("toggled(bool)", self.onTrackLive)
        self.ui.resliceModeComboBox.connect("currentIndexChanged(int)", self.updateReslice)
        self.ui.resliceViewComboBox.connect("currentIndexChanged(int)", self.updateReslice)
        self.ui.targetTransformSelector.connect("currentNodeChanged(vtkMRMLNode*)", self.updateCorrectionNodes)
        self.ui.correctionTransformSelector.connect("currentNodeChanged(vtkMRMLNode*)", self.updateCorrectionNodes)
        self.ui.allowRemoteTargetCheckBox.connect("toggled(bool)", self.onAllowRemoteTarget)
        self.ui.targetTransformSelector.connect("currentNodeChanged(vtkMRMLNode*)", self.updatePlanNodes)
        self.ui.planTargetSelector.connect("currentNodeChanged(vtkMRMLNode*)", self.updatePlanNodes)
        self.ui.planEntrySelector.connect("currentNodeChanged(vtkMRMLNode*)", self.updatePlanNodes)
        self.ui.planToolButton.connect("clicked()", self.onChoosePlanTool)
        self.ui.planToolLabel.text = self.logic.plan.tool.name
        self.ui.gatesLabel.text = gates_text(self.logic.config)
        self.ui.outputTransformSelector.connect("currentNodeChanged(vtkMRMLNode*)", self.onOutputChanged)
        self.ui.inputVolumeSelector.connect("currentNodeChanged(vtkMRMLNode*)", self.onInputChanged)
        self.ui.scannerConnectButton.connect("toggled(bool)", lambda on: self.onConnect("scanner", on))
        self.ui.robotConnectButton.connect("toggled(bool)", lambda on: self.onConnect("robot", on))
        self.ui.scanPlaneCheckBox.connect("toggled(bool)", self.onScanPlaneChanged)
        self.ui.scanPlaneModeComboBox.connect("currentIndexChanged(int)", self.onScanPlaneChanged)
        for button, command in {**BRP_PROCEDURE_BUTTONS, **BRP_HALT_BUTTONS}.items():
            getattr(self.ui, button).connect("clicked()", lambda command=command: self.onRobotCommand(command))
        self.ui.showSpotsCheckBox.connect("toggled(bool)", self.onDisplayOptionChanged)
        self.ui.showModelCheckBox.connect("toggled(bool)", self.onDisplayOptionChanged)
        self.ui.exportCsvButton.connect("clicked()", self.onExportCsv)
        self.ui.clearSessionButton.connect("clicked()", self.onClearSession)
        self.ui.loadSessionButton.connect("clicked()", self.onLoadSession)
        self.ui.showPlotButton.connect("clicked()", self.onShowPlot)
        self.ui.showAccuracyPlotButton.connect("clicked()", self.onShowAccuracyPlot)
        self.ui.accuracyTableView.setMRMLTableNode(self.logic.accuracyTable.tableNode)

        self.addObserver(slicer.mrmlScene, slicer.mrmlScene.StartCloseEvent, self.onSceneStartClose)
        self.addObserver(slicer.mrmlScene, slicer.mrmlScene.EndCloseEvent, self.onSceneEndClose)

        self._timer = qt.QTimer()
        self._timer.setInterval(REFRESH_INTERVAL_MS)
        self._timer.connect("timeout()", self.onTimer)
        self._timer.start()
        self.initializeParameterNode()

    def cleanup(self):
        if self._timer is not None:
            self._timer.stop()
        self.removeObservers()
        if self.logic is not None:
            self.logic.cleanup()

    def enter(self):
        if self.logic is not None:
            self.initializeParameterNode()

    def exit(self):
        if self._parameterNode and self._parameterNodeGuiTag is not None:
            self._parameterNode.disconnectGui(self._parameterNodeGuiTag)
            self._parameterNodeGuiTag = None

    def onSceneStartClose(self, caller, event):
        self.ui.trackLiveButton.checked = False
        self.logic.cleanup()
        self.setParameterNode(None)

    def onSceneEndClose(self, caller, event):
        if self.parent.isEntered:
            self.initializeParameterNode()

    # ------------------------------------------------------------------ parameter node
    def initializeParameterNode(self):
        self.setParameterNode(self.logic.getParameterNode())
        if not self._parameterNode.inputVolume:
            self._parameterNode.inputVolume = slicer.mrmlScene.GetFirstNodeByClass("vtkMRMLScalarVolumeNode")

    def setParameterNode(self, inputParameterNode):
        if self._parameterNode and self._parameterNodeGuiTag is not None:
            self._parameterNode.disconnectGui(self._parameterNodeGuiTag)
        self._parameterNode = inputParameterNode
        if self._parameterNode:
            self._parameterNodeGuiTag = self._parameterNode.connectGui(self.ui)

    # ------------------------------------------------------------------ inputs
    def _fiducial(self):
        return self.ui.fiducialComboBox.currentText

    def onChooseFiducialFile(self):
        path = qt.QFileDialog.getOpenFileName(self.parent, "Fiducial model", "", "Fiducial model (*.json)")
        if not path:
            return
        with slicer.util.tryWithErrorDisplay("Could not load the fiducial model.", waitCursor=True):
            self.logic.fiducialModel(path)
            if self.ui.fiducialComboBox.findText(path) < 0:
                self.ui.fiducialComboBox.addItem(path)
            self.ui.fiducialComboBox.setCurrentText(path)

    def onInputChanged(self, node):
        slices = node.GetImageData().GetDimensions()[2] if node is not None and node.GetImageData() else 1
        self.ui.sliceIndexSpinBox.maximum = max(slices - 1, 0)
        self.ui.sliceIndexSpinBox.enabled = slices > 1
        self.ui.registerAllButton.enabled = slices > 1

    def _sliceIndex(self, volume):
        image = volume.GetImageData() if volume is not None else None
        if image is None or image.GetDimensions()[2] == 1:
            return None
        return self._parameterNode.sliceIndex

    def _outputNode(self):
        if not self._parameterNode.outputTransform:
            self._parameterNode.outputTransform = self.logic.outputTransformNode()
        return self._parameterNode.outputTransform

    def _syncDisplayOptions(self):
        self.logic.roiNode = self._parameterNode.roi

    def onAllowRemoteTarget(self, allowed):
        self.logic.allowRemoteTarget = bool(allowed)

    def onDisplayOptionChanged(self, *unused):
        if self._parameterNode is not None:
            self.logic.setDisplayVisibility(self._parameterNode.showSpots, self._parameterNode.showModel)

    # ------------------------------------------------------------------ registration
    def onRegister(self):
        volume = self._parameterNode.inputVolume
        if volume is None:
            slicer.util.errorDisplay("Select an input volume first.")
            return
        self._syncDisplayOptions()
        with slicer.util.tryWithErrorDisplay("Registration failed.", waitCursor=True):
            self.logic.register(volume, self._outputNode(), fiducial=self._fiducial(),
                                method=self._parameterNode.method, sliceIndex=self._sliceIndex(volume))
        self.updateReslice()
        self.refreshStatus()

    def onRegisterAll(self):
        volume = self._parameterNode.inputVolume
        if volume is None or volume.GetImageData() is None:
            slicer.util.errorDisplay("Select an input volume first.")
            return
        self._syncDisplayOptions()
        slices = volume.GetImageData().GetDimensions()[2]
        progress = slicer.util.createProgressDialog(parent=self.parent, maximum=slices,
                                                    labelText="Registering slices...")
        accepted = 0
        try:
            for k in range(slices):
                if progress.wasCanceled:
                    break
                progress.setValue(k)
                progress.setLabelText(f"Registering slice {k + 1} of {slices}")
                slicer.app.processEvents()
                with slicer.util.tryWithErrorDisplay(f"Registration of slice {k} failed."):
                    accepted += self.logic.register(volume, self._outputNode(), fiducial=self._fiducial(),
                                                    method=self._parameterNode.method, sliceIndex=k).ok
        finally:
            progress.close()
        self.refreshStatus()
        slicer.util.showStatusMessage(f"{accepted} of {slices} slices tracked; see the Session panel", 5000)

    def onTrackLive(self, on):
        if not on:
            self.logic.stopTracking()
            self.refreshStatus()
            return
        volume = self._parameterNode.inputVolume
        if volume is None:
            slicer.util.errorDisplay("Select the live input volume first (the scanner's IMAGE node).")
            self.ui.trackLiveButton.checked = False
            return
        self._syncDisplayOptions()
        with slicer.util.tryWithErrorDisplay("Could not start live tracking.", waitCursor=True):
            self.logic.startTracking(volume, self._outputNode(), fiducial=self._fiducial(),
                                     method=self._parameterNode.method, sliceIndex=self._sliceIndex(volume))
        self.ui.trackLiveButton.checked = self.logic.isTracking
        self.updateReslice()

    def onOutputChanged(self, node):
        self.updateReslice()
        self.updateCorrectionNodes()
        self.updatePlanNodes()

    # ------------------------------------------------------------------ reslice and correction
    def updateReslice(self, *unused):
        if self._parameterNode is None:
            return
        layoutManager = slicer.app.layoutManager()
        sliceWidget = layoutManager.sliceWidget(self.ui.resliceViewComboBox.currentText) if layoutManager else None
        if sliceWidget is None:
            return
        sliceNode = sliceWidget.mrmlSliceNode()
        for view in ("Red", "Yellow", "Green"):
            other = layoutManager.sliceWidget(view)
            if other is not None and other.mrmlSliceNode() is not sliceNode:
                self.logic.setResliceDriver(other.mrmlSliceNode(), None, "off")
        with slicer.util.tryWithErrorDisplay("Could not drive the slice view."):
            self.logic.setResliceDriver(sliceNode, self._parameterNode.outputTransform,
                                        self.ui.resliceModeComboBox.currentText, self._parameterNode.inputVolume)

    def updateCorrectionNodes(self, *unused):
        if self._parameterNode is None:
            return
        target = self._parameterNode.targetTransform
        if target is None:
            self.logic.clearCorrectionNodes()
            return
        if not self._parameterNode.correctionTransform:
            self._parameterNode.correctionTransform = self.logic.outputTransformNode("Correction")
        self.logic.setCorrectionNodes(self._outputNode(), target, self._parameterNode.correctionTransform)

    # ------------------------------------------------------------------ plan
    def updatePlanNodes(self, *unused):
        """Plan from the chosen point lists into the Plan section's target (TargetToScanner,
        created when none is chosen), with the roll of the output transform's pose."""
        if self._parameterNode is None:
            return
        target, entry = self._parameterNode.planTarget, self._parameterNode.planEntry
        self.ui.planTargetPlaceWidget.setCurrentNode(target)
        self.ui.planEntryPlaceWidget.setCurrentNode(entry)
        if target is None or entry is None:
            self.logic.plan.clear()
            return
        if not self._parameterNode.targetTransform:
            self._parameterNode.targetTransform = self.logic.outputTransformNode("TargetToScanner")
            self.updateCorrectionNodes()
        self.logic.plan.setNodes(target, entry, self._outputNode(), self._parameterNode.targetTransform)

    def onChoosePlanTool(self):
        path = qt.QFileDialog.getOpenFileName(self.parent, "Tool", "", "Tool (*.json)")
        if not path:
            return
        with slicer.util.tryWithErrorDisplay("Could not use the tool.", waitCursor=True):
            self.ui.planToolLabel.text = f"{self.logic.plan.setTool(path).name} ({os.path.basename(path)})"

    def refreshPlan(self):
        state = self.logic.plan.state
        self.ui.planLengthLabel.text = state.length_text
        self.ui.planErrorLabel.text = state.error_text
        self.ui.planStatusLabel.text = state.status

    # ------------------------------------------------------------------ connections
    def onConnect(self, role, on):
        button = self.ui.scannerConnectButton if role == "scanner" else self.ui.robotConnectButton
        if not on:
            self.logic.disconnect(role)
            button.text = "Connect"
            return
        host = getattr(self._parameterNode, f"{role}Host")
        port = getattr(self._parameterNode, f"{role}Port")
        listen = getattr(self._parameterNode, f"{role}Listen")
        protocol = self._parameterNode.robotProtocol if role == "robot" else "plain"
        try:
            with slicer.util.WaitCursor():
                self.logic.connect(role, host, port, server=listen, protocol=protocol)
        except Exception as exc:
            where = f"listen on port {port}" if listen else f"connect to {host}:{port}"
            slicer.util.errorDisplay(f"Could not {where} for the {role}.", detailedText=str(exc))
            button.checked = False
            return
        button.text = "Disconnect"

    def onScanPlaneChanged(self, *unused):
        # the widgets, not the parameter node: this slot may run before the binding updates it
        mode = self.ui.scanPlaneModeComboBox.currentText if self.ui.scanPlaneCheckBox.checked else "off"
        try:
            with slicer.util.WaitCursor():
                self.logic.setScanPlaneMode(mode, self._fiducial())
        except ValueError as exc:   # ConfigurationError: this model cannot have the mode; it stays off
            slicer.util.errorDisplay(f"Could not follow the frame with the {mode} scan plane: {exc}")
            self.ui.scanPlaneCheckBox.checked = False
        self.ui.scanPlaneStateLabel.text = self.logic.scanPlaneState.text

    def onRobotCommand(self, phase):
        slicer.util.showStatusMessage(f"BRP {phase}: {self.logic.robotCommand(phase)}", 3000)

    # ------------------------------------------------------------------ session
    def onExportCsv(self):
        path = qt.QFileDialog.getSaveFileName(self.parent, "Export session", "CHICTracking-session.csv", "CSV (*.csv)")
        if not path:
            return
        with slicer.util.tryWithErrorDisplay("Could not export the session.", waitCursor=True):
            self.logic.session.exportCsv(path)
            slicer.util.showStatusMessage(f"Session written to {os.path.basename(path)}", 3000)

    def onClearSession(self):
        if slicer.util.confirmOkCancelDisplay("Start a new session? The recorded poses are cleared."):
            self.logic.newSession()
            self.refreshStatus()

    def onLoadSession(self):
        path = qt.QFileDialog.getOpenFileName(self.parent, "Load session from a tracking database", "",
                                              "Tracking database (*.sqlite *.db)")
        if not path:
            return
        if self.logic.session.rowCount and not slicer.util.confirmOkCancelDisplay(
                "Replace the recorded poses with the latest session of this database?"):
            return
        try:
            with slicer.util.WaitCursor():
                rows = self.logic.loadSession(path)
        except RuntimeError as exc:  # dicom.schema.DatabaseError included: one-line reason
            slicer.util.errorDisplay(f"Could not load the session: {exc}")
            return
        self.refreshStatus()
        slicer.util.showStatusMessage(f"{rows} images loaded from {os.path.basename(path)}", 5000)

    def onShowPlot(self):
        if not self.logic.sessionPlot.show():
            slicer.util.showStatusMessage("No plot view here; the chart is the node 'CHICTracking plot'", 5000)

    def onShowAccuracyPlot(self):
        if not self.logic.accuracyTable.show():
            slicer.util.showStatusMessage("No plot view here; the chart is the node 'CHICRobotAccuracy plot'", 5000)

    # ------------------------------------------------------------------ status
    def onTimer(self):
        self.logic.processEvents()
        if self.logic.lastResult is not self._shownResult:
            self.refreshStatus()
        self.ui.targetOwnerLabel.text = "\n".join(filter(None, (self.logic.targetOwner or "-",
                                                                 self.logic.remoteTargetRefusal)))
        self.ui.scannerStateLabel.text = self.logic.connectionState("scanner")
        self.ui.robotStateLabel.text = self.logic.connectionState("robot")
        self.ui.scanPlaneStateLabel.text = self.logic.scanPlaneState.text
        self.refreshRobotPanel()
        self.refreshPlan()
        self.refreshAccuracy()
        if self.logic.isTracking:
            stats = self.logic.trackingStatistics()
            self.ui.liveStatsLabel.text = (f"{stats['frames']} images, {stats['processed']} registered, "
                                           f"{stats['skipped']} skipped (newer image arrived)")

    def refreshRobotPanel(self):
        """The BRP buttons say what each will do; the one awaiting approval stands out. The halt
        buttons keep their own (red) style and stay enabled whatever the state."""
        texts = robot_panel_texts(self.logic.robotLinkInfo())
        self.ui.brpPhaseLabel.text = texts.phase
        self.ui.brpReplyLabel.text = texts.reply
        self.ui.brpAwaitingLabel.text = texts.awaiting
        for name, text in texts.buttons:
            button = getattr(self.ui, name)
            button.text = text
            button.styleSheet = AWAITED_STYLE if name == texts.highlighted else ""

    def refreshAccuracy(self):
        """The Verify section: the record's figures; the table view shows the table node (a new one
        after the scene was closed)."""
        samples = len(self.logic.accuracySamples)
        if samples != self._shownSamples:
            self._shownSamples = samples
            self.ui.accuracySummaryLabel.text = accuracy_text(self.logic.accuracySummary())
            self.ui.accuracyTableView.setMRMLTableNode(self.logic.accuracyTable.tableNode)

    def refreshStatus(self):
        result = self.logic.lastResult
        self._shownResult = result
        if result is not None:
            if result.ok:
                self.ui.statusLabel.text = f"Tracked: {result.qualityText}"
            else:
                self.ui.statusLabel.text = f"Refused ({result.qualityText})"
                self.ui.lastRefusalLabel.text = f"{result.source or 'slice'}: {result.reason}"
            texts = thesis_texts(result.thesis, result.standard_errors) if result.ok else thesis_texts(None)
            self.ui.depthLabel.text = texts.depth
            self.ui.centreLabel.text = texts.centre
            self.ui.elevationLabel.text = texts.elevation
            self.ui.directionLabel.text = texts.direction
            self.ui.twistLabel.text = texts.twist
        status = self.logic.correctionStatus
        self.ui.correctionStatusLabel.text = ("Correction up to date" if status.ok else status.reason)
        self.ui.sessionRowsLabel.text = str(self.logic.session.rowCount)
