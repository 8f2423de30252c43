"""The module loads in a fresh Slicer, which bundles numpy, vtk and pydicom but none of the other
packages the logic needs (issue 10, "A module that loads in a fresh Slicer").

In a subprocess, an import hook makes numba, scipy, skimage, nrrd, pyigtl and pynetdicom (and
their submodules) unimportable, as in a Slicer where they were never installed; then
CHICTracking.py is loaded the way Slicer loads a scripted module (support.slicer_subprocess:
SLICER_LIKE_LOADING, then GUI_STUBS, stand-ins with the little behaviour the module class and the
widget's setup() use). Checked:
- loading the module file (and with it the widget module) imports none of them, and no package
  beyond the standard library and what Slicer bundles; the module class and the widget class are
  defined; the module class is instantiated, and what it connects to Slicer's startupCompleted() (the
  sample data's registration, with Slicer's SampleData module as a stand-in) runs without one either;
- the widget's setup() reaches the dependency check without importing one of them, and the check
  names exactly them, by their pip requirement, when the user declines, when pip fails and when
  they are still missing after the install; the panel is then disabled, without a logic;
- missingPythonRequirements() reports exactly them; without the hook it reports nothing, asks
  nothing, and logicClass() then imports the scene logic.
"""
import sys
import textwrap

from support.slicer_subprocess import GUI_STUBS, SLICER_LIKE_LOADING, run_script

# Not bundled with Slicer (issue 10): top-level import names.
BLOCKED = ("numba", "scipy", "skimage", "nrrd", "pyigtl", "pynetdicom")
# What Slicer bundles that module discovery may import, besides the standard library.
BUNDLED = {"numpy", "vtk", "vtkmodules", "pydicom", "slicer", "qt", "ctk", "CHICTracking"}
LOGIC = "CHICTracking.Logic.mrml.logic"

BLOCK_HOOK = f"""
import sys
BLOCKED = {BLOCKED!r}
assert not [m for m in sys.modules if m.split('.')[0] in BLOCKED], 'a blocked package is imported at start-up'
imports = []  # blocked names something tried to import (not mere importlib.util.find_spec look-ups)

def _looked_up_only():
    frame = sys._getframe(2)
    while frame is not None:
        if frame.f_code.co_name == 'find_spec' and frame.f_globals.get('__name__') == 'importlib.util':
            return True
        frame = frame.f_back
    return False

class BlockNotBundled:
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] not in BLOCKED:
            return None
        if not _looked_up_only():
            imports.append(name)
        raise ModuleNotFoundError(f'No module named {{name!r}} (blocked: Slicer does not bundle it)', name=name)

sys.meta_path.insert(0, BlockNotBundled())
"""

def _expected_missing(requirements) -> list:
    return [requirement for name, requirement in requirements if name in BLOCKED]


def test_module_and_widget_set_up_without_the_packages_slicer_lacks():
    result = run_script(BLOCK_HOOK + SLICER_LIKE_LOADING + GUI_STUBS + textwrap.dedent("""
        parent = Anything()
        connected = []
        slicer.app.connect = lambda signal, slot: connected.append((signal, slot))
        sys.modules['SampleData'] = types.SimpleNamespace(SampleDataLogic=types.SimpleNamespace(
            registerCustomSampleDataSource=lambda **source: None))
        module.CHICTracking(parent)
        for signal, slot in connected:
            slot()
        outcomes = []
        # The user declines the install; accepts and pip fails; accepts and the packages stay unimportable.
        for ok, pip_fails in ((False, False), (True, True), (True, False)):
            answer.update(ok=ok, pip_fails=pip_fails)
            widget = module.CHICTrackingWidget()
            widget.setup()
            outcomes.append({'logic': widget.logic is not None, 'enabled': loaded_ui[-1].enabled is not False})
        print(json.dumps({
            'discovery': discovery, 'title': parent.title, 'widget_class': module.CHICTrackingWidget.__name__,
            'module_class': module.CHICTracking.__name__, 'requirements': [list(r) for r in module.PYTHON_REQUIREMENTS],
            'connected': [signal for signal, _ in connected],
            'missing': module.missingPythonRequirements(), 'calls': calls, 'outcomes': outcomes,
            'imports': imports, 'logic_loaded': 'CHICTracking.Logic.mrml.logic' in sys.modules,
            'blocked_loaded': sorted(m for m in sys.modules if m.split('.')[0] in BLOCKED)}))
        """))
    discovery = result["discovery"]
    assert discovery["imports"] == [], f"module discovery imports what Slicer lacks: {discovery['imports']}"
    extra = set(discovery["new_top_level"]) - BUNDLED - set(sys.stdlib_module_names)
    assert not extra, f"module discovery imports packages Slicer does not bundle: {sorted(extra)}"
    assert LOGIC not in discovery["logic_modules"]
    assert (result["module_class"], result["widget_class"]) == ("CHICTracking", "CHICTrackingWidget")
    assert result["title"] == "CHIC Tracking"
    assert result["connected"] == ["startupCompleted()"]

    # The one list of non-bundled packages is exactly what a fresh Slicer lacks.
    assert sorted(name for name, _ in result["requirements"]) == sorted(BLOCKED)
    expected = _expected_missing(result["requirements"])
    assert result["missing"] == expected

    # setup() got to the dependency check without importing a blocked package, and the check named them.
    assert result["imports"] == [] and result["blocked_loaded"] == []
    assert not result["logic_loaded"]
    calls = result["calls"]
    assert [text.splitlines()[1:] for text in calls["confirm"]] == [expected] * 3
    assert calls["pip"] == [expected] * 2
    declined, pip_failed, still_missing = calls["error"]
    assert declined == "CHIC Tracking cannot run without: " + ", ".join(expected)
    assert pip_failed.startswith(f"CHIC Tracking could not install {', '.join(expected)}: ")
    assert still_missing == "CHIC Tracking could not install: " + ", ".join(expected)
    assert result["outcomes"] == [{"logic": False, "enabled": False}] * 3


def test_nothing_is_missing_when_the_packages_are_installed():
    result = run_script(SLICER_LIKE_LOADING + GUI_STUBS + textwrap.dedent("""
        missing = module.missingPythonRequirements()
        module.ensurePythonDependencies()
        logic_class = module.logicClass()
        print(json.dumps({'missing': missing, 'calls': calls, 'discovery': discovery,
                          'logic_loaded': 'CHICTracking.Logic.mrml.logic' in sys.modules,
                          'logic_class': logic_class.__name__}))
        """))
    assert result["missing"] == []
    assert result["calls"] == {"confirm": [], "error": [], "pip": []}
    assert LOGIC not in result["discovery"]["logic_modules"]
    assert result["logic_loaded"] and result["logic_class"] == "CHICTrackingLogic"
