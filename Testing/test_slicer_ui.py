"""CHICTracking.ui against what the widget code reaches (PySide6 QUiLoader, offscreen).

Slicer's custom widgets (qMRMLWidget, qMRMLNodeComboBox, ctkCollapsibleButton,
qSlicerMarkupsPlaceWidget, qMRMLTableView) are registered
as stand-in classes of the same names, so the loader builds every widget the file declares and
a widget renamed or retyped in the .ui (or used under a new name in widget.py) fails here.
"""
import os
import re
from pathlib import Path

import pytest

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
QtWidgets = pytest.importorskip("PySide6.QtWidgets")
QtUiTools = pytest.importorskip("PySide6.QtUiTools")
QtCore = pytest.importorskip("PySide6.QtCore")

from CHICTracking.Widget.ui_contract import (  # noqa: E402
    EXPANDED_SECTIONS,
    PARAMETER_BINDINGS,
    SECTIONS,
    SESSION_ACTIONS_LAYOUT,
    UI_WIDGETS,
)

MODULE_DIR = Path(__file__).resolve().parents[1] / "CHICTracking"
UI_FILE = MODULE_DIR / "Resources" / "UI" / "CHICTracking.ui"
WIDGET_SOURCE = MODULE_DIR / "Widget" / "widget.py"
PARAMETER_SOURCE = MODULE_DIR / "CHICTracking.py"


class qMRMLWidget(QtWidgets.QWidget):
    pass


class qMRMLNodeComboBox(QtWidgets.QWidget):
    pass


class ctkCollapsibleButton(QtWidgets.QWidget):
    pass


class qSlicerMarkupsPlaceWidget(QtWidgets.QWidget):
    pass


class qMRMLTableView(QtWidgets.QTableView):
    pass


@pytest.fixture(scope="module")
def loaded_ui():
    app = QtWidgets.QApplication.instance() or QtWidgets.QApplication([])
    loader = QtUiTools.QUiLoader()
    for cls in (qMRMLWidget, qMRMLNodeComboBox, ctkCollapsibleButton, qSlicerMarkupsPlaceWidget, qMRMLTableView):
        loader.registerCustomWidget(cls)
    ui_file = QtCore.QFile(str(UI_FILE))
    assert ui_file.open(QtCore.QFile.ReadOnly)
    root = loader.load(ui_file)
    ui_file.close()
    assert root is not None, loader.errorString()
    yield root
    root.deleteLater()
    app.processEvents()


def _class_name(widget):
    # Stand-ins are Python classes; built-in widgets report their C++ class.
    return type(widget).__name__ if type(widget).__module__ == __name__ else widget.metaObject().className()


def test_root_is_a_mrml_widget(loaded_ui):
    assert _class_name(loaded_ui) == "qMRMLWidget"


def test_every_contract_widget_exists_with_its_class(loaded_ui):
    problems = []
    for name, expected in UI_WIDGETS.items():
        widget = loaded_ui.findChild(QtCore.QObject, name)
        if widget is None:
            problems.append(f"{name}: missing")
        elif _class_name(widget) != expected:
            problems.append(f"{name}: {_class_name(widget)}, expected {expected}")
    assert not problems, problems


def test_widget_code_uses_only_contract_widgets():
    used = set(re.findall(r"self\.ui\.(\w+)", WIDGET_SOURCE.read_text()))
    assert used, "widget.py reaches no widget through self.ui: the scan is broken"
    assert used <= set(UI_WIDGETS), sorted(used - set(UI_WIDGETS))


def test_sections_follow_the_procedure_and_advanced_is_collapsed(loaded_ui):
    top = loaded_ui.layout()
    sections = [top.itemAt(i).widget() for i in range(top.count()) if isinstance(top.itemAt(i).widget(),
                                                                                   ctkCollapsibleButton)]
    assert [s.property("text") for s in sections] == ["Connect", "Register", "Plan", "Move", "Verify", "Session",
                                                             "Advanced"]
    assert tuple(s.objectName() for s in sections) == SECTIONS
    assert {s.objectName() for s in sections if not s.property("collapsed")} == set(EXPANDED_SECTIONS)
    advanced = loaded_ui.findChild(ctkCollapsibleButton, "advancedCollapsibleButton")
    for name in ("methodComboBox", "roiSelector", "resliceModeComboBox", "resliceViewComboBox", "gatesLabel"):
        assert advanced.findChild(QtCore.QObject, name) is not None, name
    move = loaded_ui.findChild(ctkCollapsibleButton, "moveCollapsibleButton")
    assert move.findChild(QtCore.QObject, "brpAwaitingLabel") is not None
    assert move.findChild(QtCore.QObject, "correctionStatusLabel") is not None
    verify = loaded_ui.findChild(ctkCollapsibleButton, "verifyCollapsibleButton")
    assert verify.findChild(QtCore.QObject, "accuracyTableView") is not None


def test_load_session_button_sits_in_the_session_actions_layout(loaded_ui):
    layout = loaded_ui.findChild(QtWidgets.QHBoxLayout, SESSION_ACTIONS_LAYOUT)
    assert layout is not None
    in_layout = [layout.itemAt(i).widget() for i in range(layout.count())]
    assert loaded_ui.findChild(QtWidgets.QPushButton, "loadSessionButton") in in_layout


def test_parameter_bindings_match_the_ui_and_the_parameter_node(loaded_ui):
    fields = set(re.findall(r"^    (\w+): ", PARAMETER_SOURCE.read_text().split("class CHICTrackingParameterNode")[1]
                            .split("\nclass ")[0], flags=re.M))
    for widget_name, parameter in PARAMETER_BINDINGS.items():
        widget = loaded_ui.findChild(QtCore.QObject, widget_name)
        assert widget is not None, widget_name
        assert widget.property("SlicerParameterName") == parameter, widget_name
        assert parameter in fields, f"{parameter} is not a CHICTrackingParameterNode field"
    bound = {w.objectName() for w in loaded_ui.findChildren(QtCore.QObject) if w.property("SlicerParameterName")}
    assert bound == set(PARAMETER_BINDINGS), bound ^ set(PARAMETER_BINDINGS)


def test_choice_combo_boxes_offer_exactly_the_parameter_choices(loaded_ui):
    source = PARAMETER_SOURCE.read_text()
    for widget_name, parameter in PARAMETER_BINDINGS.items():
        match = re.search(rf"^    {parameter}: Annotated\[str, Choice\(\[([^\]]*)\]\)\]", source, flags=re.M)
        if match is None:
            continue
        choices = re.findall(r'"([^"]+)"', match.group(1))
        combo = loaded_ui.findChild(QtWidgets.QComboBox, widget_name)
        assert [combo.itemText(i) for i in range(combo.count())] == choices, widget_name


def test_widget_code_uses_only_parameter_node_fields():
    fields = set(re.findall(r"^    (\w+): ", PARAMETER_SOURCE.read_text().split("class CHICTrackingParameterNode")[1]
                            .split("\nclass ")[0], flags=re.M))
    source = WIDGET_SOURCE.read_text()
    used = set(re.findall(r"self\._parameterNode\.(\w+)", source)) - {"connectGui", "disconnectGui"}
    used |= {f"{role}{suffix}" for role in ("scanner", "robot") for suffix in re.findall(r'f"\{role\}(\w+)"', source)}
    assert used, "the scan found no parameter use in widget.py"
    assert used <= fields, sorted(used - fields)
