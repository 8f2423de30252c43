"""Every widget of Resources/UI/CHICTracking.ui that the module widget code uses, with its class.

Pure data, no Qt: the widget checks the loaded UI against it at setup, and
Testing/test_slicer_ui.py checks the .ui file against it (and that widget.py uses no other
`self.ui.<name>`), so a renamed or retyped widget fails a test instead of a clinician's session.
`SlicerParameterName` bindings are listed in PARAMETER_BINDINGS (widget -> parameter node field).
"""

UI_WIDGETS = {
    # Inputs
    "inputsCollapsibleButton": "ctkCollapsibleButton",
    "inputVolumeSelector": "qMRMLNodeComboBox",
    "sliceIndexSpinBox": "QSpinBox",
    "fiducialComboBox": "QComboBox",
    "fiducialFileButton": "QPushButton",
    "methodComboBox": "QComboBox",
    "roiSelector": "qMRMLNodeComboBox",
    # Tracking
    "trackingCollapsibleButton": "ctkCollapsibleButton",
    "outputTransformSelector": "qMRMLNodeComboBox",
    "registerButton": "QPushButton",
    "registerAllButton": "QPushButton",
    "trackLiveButton": "QPushButton",
    "showSpotsCheckBox": "QCheckBox",
    "showModelCheckBox": "QCheckBox",
    "statusLabel": "QLabel",
    "lastRefusalLabel": "QLabel",
    "liveStatsLabel": "QLabel",
    # Thesis parameters of the last pose
    "depthLabel": "QLabel",
    "centreLabel": "QLabel",
    "elevationLabel": "QLabel",
    "directionLabel": "QLabel",
    "twistLabel": "QLabel",
    # Reslice
    "resliceCollapsibleButton": "ctkCollapsibleButton",
    "resliceViewComboBox": "QComboBox",
    "resliceModeComboBox": "QComboBox",
    # Correction
    "correctionCollapsibleButton": "ctkCollapsibleButton",
    "targetTransformSelector": "qMRMLNodeComboBox",
    "correctionTransformSelector": "qMRMLNodeComboBox",
    "correctionStatusLabel": "QLabel",
    "targetOwnerLabel": "QLabel",
    "allowRemoteTargetCheckBox": "QCheckBox",
    # Plan
    "planCollapsibleButton": "ctkCollapsibleButton",
    "planTargetSelector": "qMRMLNodeComboBox",
    "planTargetPlaceWidget": "qSlicerMarkupsPlaceWidget",
    "planEntrySelector": "qMRMLNodeComboBox",
    "planEntryPlaceWidget": "qSlicerMarkupsPlaceWidget",
    "planToolLabel": "QLabel",
    "planToolButton": "QPushButton",
    "planLengthLabel": "QLabel",
    "planErrorLabel": "QLabel",
    "planStatusLabel": "QLabel",
    # Connections
    "connectionsCollapsibleButton": "ctkCollapsibleButton",
    "connectionKindLabel": "QLabel",
    "scannerHostLineEdit": "QLineEdit",
    "scannerPortSpinBox": "QSpinBox",
    "scannerServerCheckBox": "QCheckBox",
    "scannerConnectButton": "QPushButton",
    "scannerStateLabel": "QLabel",
    "robotHostLineEdit": "QLineEdit",
    "robotPortSpinBox": "QSpinBox",
    "robotServerCheckBox": "QCheckBox",
    "robotConnectButton": "QPushButton",
    "robotStateLabel": "QLabel",
    "scanPlaneCheckBox": "QCheckBox",
    "scanPlaneModeComboBox": "QComboBox",
    "scanPlaneStateLabel": "QLabel",
    "robotProtocolComboBox": "QComboBox",
    "brpPhaseLabel": "QLabel",
    "brpReplyLabel": "QLabel",
    "brpAwaitingLabel": "QLabel",
    "brpRetractButton": "QPushButton",
    "brpStartUpButton": "QPushButton",
    "brpPlanningButton": "QPushButton",
    "brpCalibrationButton": "QPushButton",
    "brpTargetingButton": "QPushButton",
    "brpMoveButton": "QPushButton",
    "brpManualButton": "QPushButton",
    "brpStopButton": "QPushButton",
    "brpEmergencyButton": "QPushButton",
    # Session
    "sessionCollapsibleButton": "ctkCollapsibleButton",
    "sessionRowsLabel": "QLabel",
    "exportCsvButton": "QPushButton",
    "clearSessionButton": "QPushButton",
    "loadSessionButton": "QPushButton",
    "showPlotButton": "QPushButton",
}

# The Session panel's row for actions on stored sessions; it holds loadSessionButton.
SESSION_ACTIONS_LAYOUT = "sessionActionsLayout"

PARAMETER_BINDINGS = {
    "inputVolumeSelector": "inputVolume",
    "sliceIndexSpinBox": "sliceIndex",
    "methodComboBox": "method",
    "roiSelector": "roi",
    "outputTransformSelector": "outputTransform",
    "showSpotsCheckBox": "showSpots",
    "showModelCheckBox": "showModel",
    "resliceViewComboBox": "resliceView",
    "resliceModeComboBox": "resliceMode",
    "targetTransformSelector": "targetTransform",
    "correctionTransformSelector": "correctionTransform",
    "planTargetSelector": "planTarget",
    "planEntrySelector": "planEntry",
    "scannerHostLineEdit": "scannerHost",
    "scannerPortSpinBox": "scannerPort",
    "scannerServerCheckBox": "scannerListen",
    "robotHostLineEdit": "robotHost",
    "robotPortSpinBox": "robotPort",
    "robotServerCheckBox": "robotListen",
    "robotProtocolComboBox": "robotProtocol",
    "scanPlaneCheckBox": "scanPlaneFollow",
    "scanPlaneModeComboBox": "scanPlaneMode",
}
