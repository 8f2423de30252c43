"""The module widget's scan-plane, plot, robot and plan controls are wired to the logic (issue 13 B, C; 24).

In a subprocess, the module is loaded as Slicer loads it (support.slicer_subprocess:
SLICER_LIKE_LOADING and GUI_STUBS) with the real scene logic; every widget of the .ui is a stand-in
that records the slots connected to it, so the test fires a signal as Qt would and reads what the
logic and the labels show.
"""
import textwrap

from support.slicer_subprocess import GUI_STUBS, SLICER_LIKE_LOADING, run_script

WIRED_WIDGET = textwrap.dedent("""
    class Control(Anything):
        # a widget of the .ui: remembers its connected slots, emit() calls them
        def connect(self, signal, slot):
            self.__dict__.setdefault('slots', {})[signal] = slot

        def emit(self, signal, *args):
            self.__dict__['slots'][signal](*args)

    slicer.util.childWidgetVariables = lambda widget: types.SimpleNamespace(**{n: Control() for n in UI_WIDGETS})
    import qt
    qt.Qt, qt.QTimer = Anything(), Anything
    status_messages = []
    slicer.util.showStatusMessage = lambda text, *args: status_messages.append(text)
    module.CHICTrackingWidget.initializeParameterNode = lambda self: None   # no parameter node without Slicer
    widget = module.CHICTrackingWidget()
    widget.setup()
    ui, logic = widget.ui, widget.logic
""")


def test_scan_plane_controls_set_the_mode_and_show_its_state():
    result = run_script(SLICER_LIKE_LOADING + GUI_STUBS + WIRED_WIDGET + textwrap.dedent("""
        ui.fiducialComboBox.currentText = 'chic'
        ui.scanPlaneModeComboBox.currentText = 'transverse'
        ui.scanPlaneCheckBox.checked = True
        ui.scanPlaneCheckBox.emit('toggled(bool)', True)
        on = [logic.scanPlaneState.mode, ui.scanPlaneStateLabel.text]
        ui.scanPlaneCheckBox.checked = False
        ui.scanPlaneCheckBox.emit('toggled(bool)', False)
        off = [logic.scanPlaneState.mode, ui.scanPlaneStateLabel.text]
        print(json.dumps({'on': on, 'off': off}))
        """))
    assert result["on"] == ["transverse", "transverse: waiting for a live slice"]
    assert result["off"] == ["off", "off"]


def test_show_plot_button_and_thesis_labels_with_standard_errors():
    result = run_script(SLICER_LIKE_LOADING + GUI_STUBS + WIRED_WIDGET + textwrap.dedent("""
        from CHICTracking.Logic.core.thesis_parameters import ThesisParameters
        ui.showPlotButton.emit('clicked()')
        se = {'depth_mm': 0.02, 'centre_x_mm': 0.01, 'centre_y_mm': 0.03, 'elevation_deg': 0.04,
              'direction_deg': 0.25, 'twist_deg': 0.06}
        logic.lastResult = types.SimpleNamespace(ok=True, qualityText='9 spots', standard_errors=se,
                                                 thesis=ThesisParameters(1.5, (39.75, 40.0), 12.0, 30.0, 20.0))
        widget.refreshStatus()
        print(json.dumps({'messages': status_messages, 'chart': slicer.mrmlScene.GetFirstNodeByName('CHICTracking plot')
                          is not None, 'labels': [ui.depthLabel.text, ui.centreLabel.text, ui.elevationLabel.text,
                                                  ui.directionLabel.text, ui.twistLabel.text]}))
        """))
    # no Plots module here: the button says where the chart is, and the chart node exists
    assert result["chart"] and result["messages"] and "CHICTracking plot" in result["messages"][0]
    assert result["labels"] == ["1.50 ± 0.02", "(39.75 ± 0.01, 40.00 ± 0.03)", "12.00 ± 0.04", "30.00 ± 0.25",
                                "20.00 ± 0.06"]


def test_the_robot_panel_says_what_each_button_does_and_highlights_the_one_awaited():
    result = run_script(SLICER_LIKE_LOADING + GUI_STUBS + WIRED_WIDGET + textwrap.dedent("""
        from CHICTracking.Logic.igtl.robot_reports import RobotProtocol, RobotView
        from CHICTracking.Widget.panel_text import AWAITED_STYLE
        pressed = []
        logic.robotCommand = lambda command: pressed.append(command) or f'{command} done'
        logic.robotLinkInfo = lambda: RobotView(RobotProtocol.BRP, 'PLANNING', pace='operator',
                                                awaiting='TARGETING', target_ras=(10.0, 20.5, 30.0),
                                                remaining_mm=12.25, last_reply='STATUS PLANNING 1')
        ui.brpStopButton.styleSheet = 'red'
        widget.refreshRobotPanel()
        for name in ('brpTargetingButton', 'brpMoveButton', 'brpStopButton', 'brpEmergencyButton'):
            ui.__dict__[name].emit('clicked()')
        print(json.dumps({'awaiting': ui.brpAwaitingLabel.text, 'targeting': ui.brpTargetingButton.text,
                          'lit': [n for n in ('brpStartUpButton', 'brpTargetingButton', 'brpMoveButton')
                                  if ui.__dict__[n].styleSheet == AWAITED_STYLE],
                          'stop': ui.brpStopButton.styleSheet, 'pressed': pressed, 'messages': status_messages}))
        """))
    assert result["awaiting"].startswith("AWAITING YOUR APPROVAL: TARGETING (travel: target R 10.0 A 20.5 S 30.0")
    assert result["targeting"] == "TARGETING\ntravel: target R 10.0 A 20.5 S 30.0; robot 12.2 mm from it"
    assert result["lit"] == ["brpTargetingButton"] and result["stop"] == "red"   # the halts keep their own style
    assert result["pressed"] == ["TARGETING", "MOVE_TO_TARGET", "STOP", "EMERGENCY"]
    assert result["messages"][0] == "BRP TARGETING: TARGETING done"


def test_the_plan_section_plans_into_the_target_node_and_shows_the_plan():
    result = run_script(SLICER_LIKE_LOADING + GUI_STUBS + WIRED_WIDGET + textwrap.dedent("""
        import vtk
        scene = slicer.mrmlScene
        points = {}
        for name, position in (('Target', (0.0, 0.0, 0.0)), ('Entry', (0.0, 0.0, -60.0))):
            points[name] = scene.AddNewNodeByClass('vtkMRMLMarkupsFiducialNode', name)
            points[name].AddControlPoint(vtk.vtkVector3d(*position))
        widget._parameterNode = types.SimpleNamespace(planTarget=points['Target'], planEntry=None, targetTransform=None,
                                                      correctionTransform=None, outputTransform=None)
        ui.planTargetSelector.emit('currentNodeChanged(vtkMRMLNode*)', points['Target'])
        before = logic.plan.state.status
        widget._parameterNode.planEntry = points['Entry']
        ui.planEntrySelector.emit('currentNodeChanged(vtkMRMLNode*)', points['Entry'])
        widget.onTimer()
        target = widget._parameterNode.targetTransform
        print(json.dumps({'before': before, 'target': target.GetName(), 'tool': ui.planToolLabel.text,
                          'correction': logic.correctionStatus.reason, 'length': ui.planLengthLabel.text,
                          'error': ui.planErrorLabel.text, 'status': ui.planStatusLabel.text,
                          'translation': [target.GetMatrixTransformToParent().GetElement(i, 3) for i in range(3)]}))
        """))
    assert result["before"] == "no plan: choose a target and an entry point list"
    assert result["target"] == "TargetToScanner" and result["tool"] == "chic_bore"
    # the Correction path took the planned target: it waits for a tracked pose
    assert "holds no pose" in result["correction"]
    assert result["length"] == "60.0 mm" and "no tracked pose" in result["error"]
    assert result["status"].startswith("TargetToScanner set for tool chic_bore")
    assert result["translation"] == [0.0, 0.0, 0.0]   # the tip (F's origin) on the target
