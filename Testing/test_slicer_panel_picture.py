"""The module panel as an operator sees it mid-procedure, rendered to a picture: docs/slicer-panel.png,
the first of the extension's screenshots (CMakeLists.txt's EXTENSION_SCREENSHOTURLS).

Two steps. In a subprocess, the module is loaded as Slicer loads it (support.slicer_subprocess) with
the real scene logic, every widget of the .ui a stand-in that keeps what is written to it; the
widget's own slots then run a session: a BRP robot-sim connected from the robot fields, a target,
fresh simulated images of the still frame registered with the Register button's slot, START_UP
approved, until the procedure awaits the operator's TARGETING. What the widget code wrote (labels,
button texts and styles) and the parameter node's values come back as JSON. Then the .ui is loaded
with PySide6's QUiLoader (offscreen, as test_slicer_ui does), that state applied to its widgets, and
the panel grabbed to a PNG; the picture is checked to show it.

CHIC_PANEL_SCREENSHOT=docs/slicer-panel.png python -m pytest Testing/test_slicer_panel_picture.py
regenerates the committed picture.
"""
import os
import shutil
import textwrap
from pathlib import Path

import pytest
from support.slicer_subprocess import GUI_STUBS, SLICER_LIKE_LOADING, run_script

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
QtWidgets = pytest.importorskip("PySide6.QtWidgets")
QtUiTools = pytest.importorskip("PySide6.QtUiTools")
QtCore = pytest.importorskip("PySide6.QtCore")
QtGui = pytest.importorskip("PySide6.QtGui")

from CHICTracking.Widget.panel_text import AWAITED_STYLE  # noqa: E402
from CHICTracking.Widget.ui_contract import PARAMETER_BINDINGS, UI_WIDGETS  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
UI_FILE = ROOT / "CHICTracking" / "Resources" / "UI" / "CHICTracking.ui"
# The operator opened Move to reach the robot's buttons; the other sections keep the .ui's state.
EXPANDED = {"moveCollapsibleButton"}
# For the plan's picture the operator opened Plan and Verify instead.
PLAN_EXPANDED = {"planCollapsibleButton", "verifyCollapsibleButton"}
# The accuracy table's columns the picture shows (the table node has all of history's CSV columns).
ACCURACY_SHOWN = ("move", "tracked_distance_mm", "tracked_angle_deg", "reported_distance_mm", "tracked_target_mm")

# The widget set up as Slicer sets it up, with the real scene logic, and the sample data's imports.
WIDGET_SETUP = textwrap.dedent(f"""
    sys.path.append({str(ROOT / "Testing")!r})
    from support import WAIT_S, rigid_about, wait_for
    import qt
    qt.Qt, qt.QTimer = Anything(), Anything
    slicer.app.layoutManager = lambda: None          # no slice views to drive here
    status_messages = []
    slicer.util.showStatusMessage = lambda text, *args: status_messages.append(text)
    module.CHICTrackingWidget.initializeParameterNode = lambda self: None   # no parameter node without Slicer
    widget = module.CHICTrackingWidget()
    widget.setup()
    ui, logic = widget.ui, widget.logic

    from CHICTracking.Logic.mrml.volume import update_volume_from_slice, vtk_matrix_from_array
    from CHICTracking.Logic.sim.robot_sim import RobotSim, RobotSimConfig
    from CHICTracking.Logic.sim.sample_data import simulated_slice
    import numpy as np
    ACCURACY_SHOWN = {list(ACCURACY_SHOWN)!r}
    truth = simulated_slice(seed=1).fiducial_to_scanner
    scene = slicer.mrmlScene
    seeds = iter(range(100, 10_000))
""")

# What the widget code wrote to each widget, and the parameter node's values, as the script's JSON.
REPORT = textwrap.dedent("""
    def shown(control):
        return {key: value for key, value in vars(control).items() if isinstance(value, (str, bool, int, float))}

    def as_shown(value):
        return value.GetName() if hasattr(value, 'GetName') else value

    print(json.dumps({'widgets': {name: shown(getattr(ui, name)) for name in UI_WIDGETS},
                      'parameters': {name: as_shown(value) for name, value in vars(widget._parameterNode).items()},
                      'errors': calls['error'], 'messages': status_messages, **globals().get('extra', {})}))
""")

SESSION = WIDGET_SETUP + textwrap.dedent("""
    robot = RobotSim(truth, port=0, config=RobotSimConfig(protocol='brp', ack_delay_s=0.02, completion_delay_s=0.05,
                                                          move_s=0.2, travel_s=0.3))
    robot.start()
    volume = scene.AddNewNodeByClass('vtkMRMLScalarVolumeNode', 'ScannerSlice')
    target = scene.AddNewNodeByClass('vtkMRMLLinearTransformNode', 'TargetToScanner')
    target.SetMatrixTransformToParent(vtk_matrix_from_array(truth @ rigid_about([0, 0, 1], 1.0, [1.0, 0.5, 0.0])))
    # the parameter node: its defaults, and what the operator chose in the panel
    fields = [name for name in module.CHICTrackingParameterNode.__annotations__]
    parameters = {name: getattr(module.CHICTrackingParameterNode, name, None) for name in fields}
    parameters.update(inputVolume=volume, targetTransform=target, robotHost='127.0.0.1', robotPort=robot.port,
                      robotProtocol='brp')
    widget._parameterNode = types.SimpleNamespace(**parameters)
    ui.fiducialComboBox.currentText = 'chic'

    def register_fresh():
        # a new image of the still frame (new noise), registered as the Register button does
        update_volume_from_slice(volume, simulated_slice(seed=next(seeds)).image)
        widget.onRegister()
        widget.onTimer()
        return logic.lastResult.ok

    def awaiting(phase):
        widget.onTimer()
        view = logic.robotLinkInfo()
        return view is not None and view.awaiting == phase

    widget.updateCorrectionNodes()
    widget.onConnect('robot', True)
    assert wait_for(lambda: awaiting('START_UP')), logic.robotLinkInfo()
    assert register_fresh(), logic.lastResult.reason
    widget.onRobotCommand('START_UP')
    assert wait_for(lambda: register_fresh() and awaiting('TARGETING'), 2 * WAIT_S), logic.robotLinkInfo()
    widget.refreshStatus()
    robot.stop()
    logic.cleanup()
""") + REPORT


# A plan and its moves: target and entry points in the scene, a plain robot-sim moving the frame by the
# Corrections, the frame imaged where the robot put it; the predicted error at the target, and the
# moves requested against reached.
PLAN_SESSION = WIDGET_SETUP + textwrap.dedent("""
    import vtk
    from CHICTracking.Logic.core.fiducial_model import FiducialModel
    from CHICTracking.Logic.core.simulate import SimulationOptions, simulate_slice, standard_geometry
    from CHICTracking.Logic.sim.demo import demo_poses
    from CHICTracking.Logic.sim.robot_sim import MotionModel
    geometry = standard_geometry()
    poses = demo_poses(geometry)
    # half of each step carried out: a few moves to show
    robot = RobotSim(poses.start, port=0, config=RobotSimConfig(
        motion=MotionModel(gain_error=-0.5, noise_mm=0.05, noise_deg=0.05), seed=5))
    robot.start()
    volume = scene.AddNewNodeByClass('vtkMRMLScalarVolumeNode', 'ScannerSlice')
    # the target where the demo's target pose puts the bore's tip, the entry 80 mm back along its axis
    target_ras, axis = poses.target[:3, 3], poses.target[:3, 2]
    points = {}
    for name, position in (('PlanTarget', target_ras), ('PlanEntry', target_ras - 80.0 * axis)):
        points[name] = scene.AddNewNodeByClass('vtkMRMLMarkupsFiducialNode', name)
        points[name].AddControlPoint(vtk.vtkVector3d(*position))
    fields = [name for name in module.CHICTrackingParameterNode.__annotations__]
    parameters = {name: getattr(module.CHICTrackingParameterNode, name, None) for name in fields}
    parameters.update(inputVolume=volume, planTarget=points['PlanTarget'], planEntry=points['PlanEntry'],
                      robotHost='127.0.0.1', robotPort=robot.port, robotProtocol='plain')
    widget._parameterNode = types.SimpleNamespace(**parameters)
    ui.fiducialComboBox.currentText = 'chic'
    widget.updatePlanNodes()
    widget.onConnect('robot', True)
    model, rng = FiducialModel.load('chic'), np.random.default_rng(5)

    def image_where_the_robot_is():
        update_volume_from_slice(volume, simulate_slice(model, robot.pose, geometry, SimulationOptions(), rng))
        widget.onRegister()
        widget.onTimer()
        return len(logic.accuracySamples) >= 2

    assert wait_for(image_where_the_robot_is, 3 * WAIT_S), (len(logic.accuracySamples), robot.moves)
    widget.refreshStatus()
    widget.onTimer()
    robot.stop()
    table = logic.accuracyTable.tableNode.GetTable()
    extra = {'accuracy': {name: [table.GetColumnByName(name).GetValue(row) for row in range(table.GetNumberOfRows())]
                          for name in ACCURACY_SHOWN}}
    logic.cleanup()
""") + REPORT

class qMRMLWidget(QtWidgets.QWidget):
    pass


class qMRMLNodeComboBox(QtWidgets.QComboBox):
    """Shows the selected node's name, as Slicer's node selector does."""


class qMRMLTableView(QtWidgets.QTableWidget):
    """Shows a table node's columns, as Slicer's table view does."""


class ctkCollapsibleButton(QtWidgets.QGroupBox):
    """A titled section; collapsed, only its title line (the .ui's `text` and `collapsed` properties)."""


def _apply_parameter(widget, value):
    """What the parameter node's GUI binding shows for `value` in `widget`."""
    if isinstance(widget, qMRMLNodeComboBox):
        widget.addItem(value or "None")
    elif isinstance(widget, QtWidgets.QComboBox):
        widget.setCurrentText(value)
    elif isinstance(widget, QtWidgets.QCheckBox):
        widget.setChecked(bool(value))
    elif isinstance(widget, QtWidgets.QSpinBox):
        widget.setValue(int(value))
    elif isinstance(widget, QtWidgets.QLineEdit):
        widget.setText(value)


def _apply_shown(widget, shown):
    """What the widget code wrote to `widget` (its `text`, `styleSheet`, `checked`, `enabled`)."""
    if "text" in shown and hasattr(widget, "setText"):
        widget.setText(shown["text"])
    if "styleSheet" in shown:
        widget.setStyleSheet(shown["styleSheet"])
    if "checked" in shown and hasattr(widget, "setChecked"):
        widget.setChecked(shown["checked"])
    if "enabled" in shown:
        widget.setEnabled(shown["enabled"])


def _apply_table(view, columns):
    """The table node's `columns` (name -> cells) in `view`, numbers to 0.01, sized to show them all."""
    rows = max((len(cells) for cells in columns.values()), default=0)
    view.setColumnCount(len(columns))
    view.setRowCount(rows)
    view.setHorizontalHeaderLabels(list(columns))
    for c, cells in enumerate(columns.values()):
        for r, cell in enumerate(cells):
            view.setItem(r, c, QtWidgets.QTableWidgetItem(cell if isinstance(cell, str) else f"{cell:.2f}"))
    view.resizeColumnsToContents()
    view.setHorizontalScrollBarPolicy(QtCore.Qt.ScrollBarAlwaysOff)
    view.setVerticalScrollBarPolicy(QtCore.Qt.ScrollBarAlwaysOff)
    frame = 2 * view.frameWidth()
    heights = sum(view.rowHeight(r) for r in range(rows))
    widths = sum(view.columnWidth(c) for c in range(len(columns)))
    view.setFixedHeight(view.horizontalHeader().sizeHint().height() + heights + frame)
    view.setMinimumWidth(view.verticalHeader().sizeHint().width() + widths + frame)


def render_panel(state, expanded=frozenset(EXPANDED), robot_connected=True) -> "QtGui.QImage":
    """The .ui with `state` (the session's JSON) applied, as an image: laid out at its minimum width
    (the narrowest that shows every widget unclipped; Slicer's module panel widens to it), and the
    height its word-wrapped labels need at that width. `expanded`: the sections the operator opened."""
    app = QtWidgets.QApplication.instance() or QtWidgets.QApplication([])  # noqa: F841 (kept while drawing)
    loader = QtUiTools.QUiLoader()
    for cls in (qMRMLWidget, qMRMLNodeComboBox, ctkCollapsibleButton, qMRMLTableView):
        loader.registerCustomWidget(cls)
    ui_file = QtCore.QFile(str(UI_FILE))
    assert ui_file.open(QtCore.QFile.ReadOnly)
    panel = loader.load(ui_file)
    ui_file.close()
    assert panel is not None, loader.errorString()
    for section in panel.findChildren(ctkCollapsibleButton):
        section.setTitle(section.property("text"))
        collapsed = bool(section.property("collapsed")) and section.objectName() not in expanded
        for child in section.findChildren(QtWidgets.QWidget, options=QtCore.Qt.FindDirectChildrenOnly):
            child.setVisible(not collapsed)
        if collapsed:   # the title line alone, as ctk draws a collapsed section
            section.setFlat(True)
            section.setMaximumHeight(section.fontMetrics().height() + 4)
    for name, parameter in PARAMETER_BINDINGS.items():
        _apply_parameter(panel.findChild(QtWidgets.QWidget, name), state["parameters"][parameter])
    # the robot's Connect button is a toggle: the connection is open
    panel.findChild(QtWidgets.QPushButton, "robotConnectButton").setChecked(robot_connected)
    for name, shown in state["widgets"].items():
        _apply_shown(panel.findChild(QtWidgets.QWidget, name), shown)
    _apply_table(panel.findChild(qMRMLTableView, "accuracyTableView"), state.get("accuracy", {}))
    panel.layout().activate()
    width = panel.minimumSizeHint().width()
    panel.resize(width, panel.heightForWidth(width))
    image = panel.grab().toImage()
    panel.deleteLater()
    return image


def test_the_panel_mid_procedure_renders_what_the_widget_shows(tmp_path):
    state = run_script(SLICER_LIKE_LOADING + GUI_STUBS + SESSION)
    assert state["errors"] == [], state["errors"]
    widgets = state["widgets"]
    # the widget code showed a tracked pose and the procedure awaiting the operator's TARGETING
    assert widgets["statusLabel"]["text"].startswith("Tracked: ")
    assert all(" ± " in widgets[name]["text"] for name in ("depthLabel", "elevationLabel", "twistLabel"))
    assert widgets["brpAwaitingLabel"]["text"].startswith("AWAITING YOUR APPROVAL: TARGETING")
    assert widgets["brpTargetingButton"]["styleSheet"] == AWAITED_STYLE
    assert widgets["robotConnectButton"]["text"] == "Disconnect"
    assert widgets["correctionStatusLabel"]["text"] == "Correction up to date"
    assert state["messages"] == ["BRP START_UP: START_UP sent: the robot initialises"]
    assert set(widgets) == set(UI_WIDGETS)

    image = render_panel(state)
    assert min(image.width(), image.height()) > 300
    # drawn, not blank: the highlighted button's amber (AWAITED_STYLE's #f9a825, hue 40 degrees; the style
    # shades it) is among the pixels, which the panel's greys and the halt buttons' red are not
    hues = {QtGui.QColor(image.pixel(x, y)).hsvHue() for x in range(0, image.width(), 2)
            for y in range(0, image.height(), 2) if QtGui.QColor(image.pixel(x, y)).hsvSaturation() > 100}
    assert any(30 <= hue <= 50 for hue in hues), sorted(hues)
    picture = tmp_path / "slicer-panel.png"
    assert image.save(str(picture))
    assert QtGui.QImage(str(picture)).size() == image.size()
    if os.environ.get("CHIC_PANEL_SCREENSHOT"):   # the extension's screenshot: docs/slicer-panel.png
        shutil.copy(picture, os.environ["CHIC_PANEL_SCREENSHOT"])


def test_the_panel_with_a_plan_renders_the_trajectory_the_predicted_error_and_the_moves(tmp_path):
    state = run_script(SLICER_LIKE_LOADING + GUI_STUBS + PLAN_SESSION)
    assert state["errors"] == [], state["errors"]
    widgets = state["widgets"]
    assert widgets["planLengthLabel"]["text"] == "80.0 mm"
    assert widgets["planErrorLabel"]["text"].startswith("1σ ") and " 3σ " in widgets["planErrorLabel"]["text"]
    assert widgets["planStatusLabel"]["text"].startswith("TargetToScanner set for tool chic_bore")
    assert state["parameters"]["targetTransform"] == "TargetToScanner"
    # the moves the robot made, requested against reached: the summary and the table's rows
    lines = widgets["accuracySummaryLabel"]["text"].split("\n")
    assert lines[0] == f"{len(state['accuracy']['move'])} moves" and lines[1].startswith("tracked vs requested: RMS ")
    assert len(state["accuracy"]["move"]) >= 2 and set(state["accuracy"]["move"]) == {"correction"}

    image = render_panel(state, expanded=PLAN_EXPANDED)
    assert min(image.width(), image.height()) > 300
    picture = tmp_path / "slicer-plan-verify.png"
    assert image.save(str(picture))
    if os.environ.get("CHIC_PLAN_SCREENSHOT"):   # the README's picture of the plan: docs/slicer-plan-verify.png
        shutil.copy(picture, os.environ["CHIC_PLAN_SCREENSHOT"])
