"""The logic is GUI-free, and the module's import mechanism adds no generic top-level names.

1. Every module of CHICTracking.Logic imports in a fresh interpreter in which importing qt, ctk,
   PythonQt, PySide or PyQt raises, and none of them ends up in sys.modules; no Logic source names
   a Slicer GUI helper (slicer.util, slicer.app, ScriptedLoadableModule, parameterNodeWrapper).
2. CHICTracking.py loaded the way Slicer loads a scripted module (its folder appended to sys.path,
   the file executed as the module "CHICTracking") makes CHICTracking.Logic importable under that
   one name and puts no top-level module named after anything in the module folder (Logic, Widget,
   mrml_logic, ...) into sys.modules. Slicer's GUI modules that the slicer-core wheel lacks (qt,
   ctk, slicer.ScriptedLoadableModule, slicer.parameterNodeWrapper) are given as empty stand-ins:
   only their import-time use matters here.
3. Loaded that way, the module's own CHICTrackingTest passes with slicer.mrmlScene a real scene.
"""
import ast
import json
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MODULE_DIR = ROOT / "CHICTracking"
LOGIC_DIR = MODULE_DIR / "Logic"
GUI_MODULES = ("qt", "ctk", "PythonQt", "PySide2", "PySide6", "PyQt5", "PyQt6")
GUI_HELPERS = ("slicer.util", "slicer.app", "slicer.ScriptedLoadableModule", "slicer.parameterNodeWrapper",
               "slicer.modules", "slicer.mrmlScene")


def _run(code: str) -> dict:
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_every_logic_module_imports_without_gui_toolkits():
    result = _run(f"""
        import importlib, json, pkgutil, sys
        GUI = {GUI_MODULES!r}
        class Block:
            def find_spec(self, name, path=None, target=None):
                if name.split('.')[0] in GUI:
                    raise ImportError('GUI module imported by the logic: ' + name)
        sys.meta_path.insert(0, Block())
        import CHICTracking.Logic as logic
        names = [m.name for m in pkgutil.iter_modules(logic.__path__, 'CHICTracking.Logic.')]
        for name in names:
            importlib.import_module(name)
        print(json.dumps({{'modules': names, 'gui': sorted(m for m in sys.modules if m.split('.')[0] in GUI)}}))
    """)
    assert "CHICTracking.Logic.mrml_logic" in result["modules"]
    assert result["gui"] == []


def test_logic_sources_name_no_slicer_gui_helper():
    offenders = []
    for path in sorted(LOGIC_DIR.glob("*.py")):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "slicer":
                names = [f"slicer.{node.attr}"]
            for name in names:
                if name.split(".")[0] in GUI_MODULES or any(name == h or name.startswith(h + ".") for h in GUI_HELPERS):
                    offenders.append(f"{path.name}:{node.lineno}: {name}")
    assert not offenders, offenders


# Slicer's Python path (the module folder, not its parent), stand-ins for the GUI modules the
# slicer-core wheel lacks, then CHICTracking.py executed as the module "CHICTracking", as Slicer's
# scripted-module factory does.
SLICER_LIKE_LOADING = f"""
import importlib.util, json, sys, types, unittest
module_dir = {str(MODULE_DIR)!r}
sys.path = [p for p in sys.path if p not in ('', {str(ROOT)!r})] + [module_dir]
for name in ('qt', 'ctk'):
    sys.modules[name] = types.ModuleType(name)
import slicer
slm = types.ModuleType('slicer.ScriptedLoadableModule')
for cls in ('ScriptedLoadableModule', 'ScriptedLoadableModuleWidget', 'ScriptedLoadableModuleLogic'):
    setattr(slm, cls, type(cls, (), {{}}))
slm.ScriptedLoadableModuleTest = type('ScriptedLoadableModuleTest', (unittest.TestCase,),
                                      {{'delayDisplay': lambda self, message: None}})
pnw = types.ModuleType('slicer.parameterNodeWrapper')
pnw.parameterNodeWrapper = lambda cls: cls
pnw.Choice = pnw.Minimum = lambda *a, **k: None
sys.modules.update({{'slicer.ScriptedLoadableModule': slm, 'slicer.parameterNodeWrapper': pnw}})
before = set(sys.modules)
spec = importlib.util.spec_from_file_location('CHICTracking', module_dir + '/CHICTracking.py')
module = importlib.util.module_from_spec(spec)
sys.modules['CHICTracking'] = module
spec.loader.exec_module(module)
"""


def test_slicer_style_loading_exposes_only_the_package_name():
    folder_names = sorted({p.stem for p in MODULE_DIR.iterdir() if p.suffix == ".py" or p.is_dir()}
                          | {p.stem for p in LOGIC_DIR.glob("*.py")} | {p.stem for p in (MODULE_DIR / "Widget").glob("*.py")})
    result = _run(SLICER_LIKE_LOADING + """
import CHICTracking.Logic.mrml_logic as ml
new = sorted(set(sys.modules) - before)
print(json.dumps({'new_top_level': sorted({n.split('.')[0] for n in new}),
                  'logic_file': ml.__file__, 'module_file': sys.modules['CHICTracking'].__file__,
                  'widget': hasattr(module, 'CHICTrackingWidget'),
                  'logic_class': hasattr(module, 'CHICTrackingLogic')}))
""")
    assert Path(result["module_file"]) == MODULE_DIR / "CHICTracking.py"
    assert Path(result["logic_file"]) == LOGIC_DIR / "mrml_logic.py"
    assert result["widget"] and result["logic_class"]
    generic = sorted(set(result["new_top_level"]) & set(folder_names) - {"CHICTracking"})
    assert generic == [], f"generic top-level modules from the module folder: {generic}"
    assert "CHICTracking" in result["new_top_level"]


def test_the_module_self_test_passes_on_a_real_scene():
    # CHICTrackingTest as Slicer runs it, with slicer.mrmlScene a real vtkMRMLScene.
    result = _run(SLICER_LIKE_LOADING + """
slicer.mrmlScene = slicer.vtkMRMLScene()
outcome = unittest.TextTestRunner(stream=sys.stderr).run(module.CHICTrackingTest('runTest'))
print(json.dumps({'run': outcome.testsRun, 'ok': outcome.wasSuccessful(),
                  'problems': [str(e[1])[-800:] for e in outcome.errors + outcome.failures]}))
""")
    assert result["run"] == 1 and result["ok"], result["problems"]


def test_module_folder_has_no_init_that_slicer_would_load_as_a_module():
    # Slicer registers every *.py at the top of a module path as a scripted module.
    assert sorted(p.name for p in MODULE_DIR.glob("*.py")) == ["CHICTracking.py"]
