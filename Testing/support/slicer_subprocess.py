"""The module loaded in a subprocess the way Slicer loads a scripted module, with stand-ins for
the GUI the slicer-core wheel lacks (test_logic_layers, test_slicer_fresh_load, test_slicer_widget)."""
import json
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
MODULE_DIR = ROOT / "CHICTracking"
# numba's cache, slicer-core and the logic imported afresh on a loaded machine
SCRIPT_S = 180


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


# After SLICER_LIKE_LOADING: what the module file's loading brought in, then the GUI behaviour the
# module class, setup() and the dependency check use.
GUI_STUBS = """
import contextlib, os, types
imports = globals().get('imports', [])
discovery = {'imports': list(imports), 'new_top_level': sorted({n.split('.')[0] for n in set(sys.modules) - before}),
             'logic_modules': sorted(n for n in sys.modules if n.startswith('CHICTracking.Logic'))}

class Anything:
    # A Qt widget or Slicer object: every missing attribute and every call gives another one.
    def __getattr__(self, name):
        if name.startswith('__'):
            raise AttributeError(name)
        value = Anything()
        setattr(self, name, value)
        return value

    def __call__(self, *args, **kwargs):
        return Anything()

calls = {'confirm': [], 'error': [], 'pip': []}
answer = {'ok': False, 'pip_fails': False}
loaded_ui = []

def load_ui(path):
    assert os.path.isfile(path), path
    loaded_ui.append(Anything())
    return loaded_ui[-1]

def confirm(text, *args, **kwargs):
    calls['confirm'].append(text)
    return answer['ok']

from CHICTracking.Widget.ui_contract import UI_WIDGETS
import slicer.util
slicer.app = Anything()
slicer.app.testingEnabled = lambda: False
slicer.mrmlScene = slicer.vtkMRMLScene()
slicer.util.loadUI = load_ui
slicer.util.childWidgetVariables = lambda widget: types.SimpleNamespace(**{n: Anything() for n in UI_WIDGETS})
slicer.util.confirmOkCancelDisplay = confirm
slicer.util.errorDisplay = lambda text, *args, **kwargs: calls['error'].append(text)
slicer.util.WaitCursor = contextlib.nullcontext

def pip_install(requirements):
    calls['pip'].append(list(requirements))
    if answer['pip_fails']:
        import subprocess
        raise subprocess.CalledProcessError(1, ['pip', 'install'])

slicer.util.pip_install = pip_install

def _set_parent(self, parent=None):
    self.parent = parent

def _widget_setup(self):
    self.layout = Anything()

slm.ScriptedLoadableModule.__init__ = _set_parent
slm.ScriptedLoadableModuleWidget.__init__ = _set_parent
slm.ScriptedLoadableModuleWidget.setup = _widget_setup
slm.ScriptedLoadableModuleWidget.resourcePath = lambda self, relative: os.path.join(module_dir, 'Resources', relative)
"""


def run_script(code: str) -> dict:
    """Run Python `code` (dedented) in a fresh interpreter from the repository root; the JSON
    object its last line of output prints. The test fails with its stderr if it fails."""
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=ROOT, capture_output=True, text=True,
                         timeout=SCRIPT_S)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])
