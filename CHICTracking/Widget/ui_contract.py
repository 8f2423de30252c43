"""Every widget of Resources/UI/CHICTracking.ui that the module widget code uses, with its class.

Pure data, no Qt: the widget checks the loaded UI against it at setup, and
Testing/test_slicer_ui.py checks the .ui file against it (and that widget.py uses no other
`self.ui.<name>`), so a renamed or retyped widget fails a test instead of a clinician's session.
`SlicerParameterName` bindings are listed in PARAMETER_BINDINGS (widget -> parameter node field).
"""

# The sections in the order a procedure runs; the advanced settings last, collapsed by default.
SECTIONS = ("connectCollapsibleButton", "registerCollapsibleButton", "planCollapsibleButton",
            "moveCollapsibleButton", "verifyCollapsibleButton", "sessionCollapsibleButton",
            "advancedCollapsibleButton")
EXPANDED_SECTIONS = ("connectCollapsibleButton", "registerCollapsibleButton")

UI_WIDGETS = {
    # Connect: the scanner and the robot
    "connectCollapsibleButton": "ctkCollapsibleButton",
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
    "robotProtocolComboBox": "QComboBox",
    "scanPlaneCheckBox": "QCheckBox",
    "scanPlaneModeComboBox": "QComboBox",
    "scanPlaneStateLabel": "QLabel",
    # Register: the fiducial, live tracking, the pose ± standard errors
    "registerCollapsibleButton": "ctkCollapsibleButton",
    "inputVolumeSelector": "qMRMLNodeComboBox",
    "sliceIndexSpinBox": "QSpinBox",
    "fiducialComboBox": "QComboBox",
    "fiducialFileButton": "QPushButton",
    "outputTransformSelector": "qMRMLNodeComboBox",
    "registerButton": "QPushButton",
    "registerAllButton": "QPushButton",
    "trackLiveButton": "QPushButton",
    "showSpotsCheckBox": "QCheckBox",
    "showModelCheckBox": "QCheckBox",
    "statusLabel": "QLabel",
    "lastRefusalLabel": "QLabel",
    "liveStatsLabel": "QLabel",
    "depthLabel": "QLabel",
    "centreLabel": "QLabel",
    "elevationLabel": "QLabel",
    "directionLabel": "QLabel",
    "twistLabel": "QLabel",
    # Plan: target, entry, the predicted error at the target, the requested TargetToScanner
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
    "targetTransformSelector": "qMRMLNodeComboBox",
    # Move: the BRP phases (what awaits approval) or the plain corrections
    "moveCollapsibleButton": "ctkCollapsibleButton",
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
    "correctionTransformSelector": "qMRMLNodeComboBox",
    "correctionStatusLabel": "QLabel",
    "targetOwnerLabel": "QLabel",
    "allowRemoteTargetCheckBox": "QCheckBox",
    # Verify: requested against reached, a table and a plot
    "verifyCollapsibleButton": "ctkCollapsibleButton",
    "accuracySummaryLabel": "QLabel",
    "accuracyTableView": "qMRMLTableView",
    "showAccuracyPlotButton": "QPushButton",
    # Session
    "sessionCollapsibleButton": "ctkCollapsibleButton",
    "sessionRowsLabel": "QLabel",
    "exportCsvButton": "QPushButton",
    "clearSessionButton": "QPushButton",
    "loadSessionButton": "QPushButton",
    "showPlotButton": "QPushButton",
    # Advanced (collapsed): method, ROI, reslice, the gates
    "advancedCollapsibleButton": "ctkCollapsibleButton",
    "methodComboBox": "QComboBox",
    "roiSelector": "qMRMLNodeComboBox",
    "resliceViewComboBox": "QComboBox",
    "resliceModeComboBox": "QComboBox",
    "gatesLabel": "QLabel",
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
