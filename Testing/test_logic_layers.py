"""The logic's layers, and the module's import mechanism adds no generic top-level names.

1. Imports point one way (DEVELOPERS.md, "Layout"): every import of every CHICTracking.Logic
   module, read from its source (ast), targets only the packages below its own; slicer, vtk, qt
   and ctk are imported only in ``mrml``; argparse only in ``cli``; ``core`` imports nothing but the
   standard library and its numeric stack; inside Logic every import of the project is relative.
   The checker itself is shown to catch each kind of violation.
2. Every module of CHICTracking.Logic imports in a fresh interpreter in which importing qt, ctk,
   PythonQt, PySide or PyQt raises, and none of them ends up in sys.modules; no Logic source names
   a Slicer GUI helper (slicer.util, slicer.app, ScriptedLoadableModule, parameterNodeWrapper).
3. CHICTracking.py loaded the way Slicer loads a scripted module (its folder appended to sys.path,
   the file executed as the module "CHICTracking") makes CHICTracking.Logic importable under that
   one name and puts no top-level module named after anything in the module folder (Logic, Widget,
   core, mrml, ...) into sys.modules. Slicer's GUI modules that the slicer-core wheel lacks (qt,
   ctk, slicer.ScriptedLoadableModule, slicer.parameterNodeWrapper) are given as empty stand-ins:
   only their import-time use matters here.
4. Loaded that way, the module's own CHICTrackingTest passes with slicer.mrmlScene a real scene.
"""
import ast
import sys
import textwrap
from pathlib import Path

from support.slicer_subprocess import SLICER_LIKE_LOADING, run_script

ROOT = Path(__file__).resolve().parents[1]
MODULE_DIR = ROOT / "CHICTracking"
LOGIC_DIR = MODULE_DIR / "Logic"
GUI_MODULES = ("qt", "ctk", "PythonQt", "PySide2", "PySide6", "PyQt5", "PyQt6")
GUI_HELPERS = ("slicer.util", "slicer.app", "slicer.ScriptedLoadableModule", "slicer.parameterNodeWrapper",
               "slicer.modules", "slicer.mrmlScene")

# Each package and the packages it may import (itself included): core <- tracking <- igtl <- dicom
# <- sim <- bench <- cli, mrml beside sim on top of dicom, and web (the supervision page) on top of
# dicom below cli. Nothing imports mrml but the module file and the Widget.
LAYERS = {
    "core": {"core"},
    "tracking": {"core", "tracking"},
    "igtl": {"core", "tracking", "igtl"},
    "dicom": {"core", "tracking", "igtl", "dicom"},
    "mrml": {"core", "tracking", "igtl", "dicom", "mrml"},
    "sim": {"core", "tracking", "igtl", "dicom", "sim"},
    "bench": {"core", "tracking", "igtl", "dicom", "sim", "bench"},
    "web": {"core", "tracking", "igtl", "dicom", "web"},
    "cli": {"core", "tracking", "igtl", "dicom", "sim", "bench", "web", "cli"},
}
# Third-party packages each layer may import beyond those of the layers it builds on.
THIRD_PARTY = {
    "core": {"numpy", "scipy", "numba", "skimage", "pydicom", "nrrd"},
    "igtl": {"pyigtl"},
    "dicom": {"pynetdicom"},
    "mrml": {"slicer", "vtk"},
    "bench": {"matplotlib"},
    "web": {"starlette", "uvicorn"},
}
ONLY_IN = {"slicer": "mrml", "vtk": "mrml", "qt": "mrml", "ctk": "mrml", "argparse": "cli"}


def _allowed_third_party(package: str) -> set:
    allowed = set()
    for below in LAYERS[package]:
        allowed |= THIRD_PARTY.get(below, set())
    return allowed


def _imports(tree: ast.Module, module: str):
    """(line, absolute target, is_relative) of every import in ``module``'s source."""
    package_parts = module.split(".")[:-1]   # a package's __init__ imports relative to the package
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name, False
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package_parts[:len(package_parts) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
                if node.module is None:
                    for alias in node.names:
                        yield node.lineno, f"{target}.{alias.name}", True
                else:
                    yield node.lineno, target, True
            elif node.module:
                yield node.lineno, node.module, False


def layer_violations(sources: dict) -> list:
    """Every import that breaks the layering, for ``sources`` {path relative to Logic: text}."""
    found = []
    for rel, text in sorted(sources.items()):
        parts = Path(rel).with_suffix("").parts
        module = ".".join(("CHICTracking", "Logic") + parts)
        package = parts[0] if len(parts) > 1 else None
        tree = ast.parse(text, filename=rel)
        for line, target, relative in _imports(tree, module):
            where = f"{rel}:{line}: {target}"
            top = target.split(".")[0]
            if package is None:
                found.append(f"{where}: CHICTracking/Logic/__init__.py must import nothing")
            elif target.startswith("CHICTracking.Logic.") and not relative:
                found.append(f"{where}: import the project relatively inside Logic")
            elif target.startswith("CHICTracking.Logic."):
                imported = target.split(".")[2]
                if imported not in LAYERS[package]:
                    found.append(f"{where}: {package} may not import {imported}")
            elif top == "CHICTracking":
                found.append(f"{where}: Logic may not import the module file or the Widget")
            elif top in ONLY_IN and ONLY_IN[top] != package:
                found.append(f"{where}: {top} is imported only in {ONLY_IN[top]}")
            elif top not in sys.stdlib_module_names and top not in _allowed_third_party(package):
                found.append(f"{where}: {package} may not depend on {top}")
    return found


def _logic_sources() -> dict:
    return {p.relative_to(LOGIC_DIR).as_posix(): p.read_text() for p in LOGIC_DIR.rglob("*.py")
            if "__pycache__" not in p.parts}


def test_imports_point_one_way():
    sources = _logic_sources()
    assert {"core/registration.py", "mrml/logic.py", "cli/main.py"} <= set(sources)
    assert layer_violations(sources) == []


def test_the_layer_checker_catches_each_kind_of_violation():
    bad = {
        "__init__.py": "from .core import registration\n",
        "core/bad.py": textwrap.dedent("""
            import argparse
            import slicer
            import pyigtl
            from ..igtl.messages import StatusMessage
            from CHICTracking.Logic.core.transforms import rigid
            from CHICTracking.Widget import widget
            """),
        "tracking/bad.py": "from .. import mrml\n",
        "mrml/ok.py": "import vtk\nimport slicer\nfrom ..dicom.schema import connect\nfrom . import volume\n",
        "cli/ok.py": "import argparse\nfrom ..bench.accuracy import run_bench\n",
    }
    found = layer_violations(bad)
    expected = ["__init__.py:1", "core/bad.py:2: argparse", "core/bad.py:3: slicer", "core/bad.py:4: pyigtl",
                "core/bad.py:5: CHICTracking.Logic.igtl.messages", "core/bad.py:6: CHICTracking.Logic.core.transforms",
                "core/bad.py:7: CHICTracking.Widget", "tracking/bad.py:1: CHICTracking.Logic.mrml"]
    assert len(found) == len(expected), found
    for prefix, message in zip(expected, found, strict=True):
        assert message.startswith(prefix), (prefix, message)


def test_every_logic_module_imports_without_gui_toolkits():
    result = run_script(f"""
        import importlib, json, pkgutil, sys
        GUI = {GUI_MODULES!r}
        class Block:
            def find_spec(self, name, path=None, target=None):
                if name.split('.')[0] in GUI:
                    raise ImportError('GUI module imported by the logic: ' + name)
        sys.meta_path.insert(0, Block())
        import CHICTracking.Logic as logic
        names = [m.name for m in pkgutil.walk_packages(logic.__path__, 'CHICTracking.Logic.')
                 if not m.name.endswith('__main__')]
        for name in names:
            importlib.import_module(name)
        print(json.dumps({{'modules': names, 'gui': sorted(m for m in sys.modules if m.split('.')[0] in GUI)}}))
    """)
    assert "CHICTracking.Logic.mrml.logic" in result["modules"]
    assert result["gui"] == []


def test_logic_sources_name_no_slicer_gui_helper():
    offenders = []
    for path in sorted(LOGIC_DIR.rglob("*.py")):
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
                    offenders.append(f"{path.relative_to(LOGIC_DIR)}:{node.lineno}: {name}")
    assert not offenders, offenders


def test_slicer_style_loading_exposes_only_the_package_name():
    folder_names = sorted({p.stem for p in MODULE_DIR.rglob("*") if (p.suffix == ".py" or p.is_dir())
                           and "__pycache__" not in p.parts})
    result = run_script(SLICER_LIKE_LOADING + """
import CHICTracking.Logic.mrml.logic as ml
new = sorted(set(sys.modules) - before)
print(json.dumps({'new_top_level': sorted({n.split('.')[0] for n in new}),
                  'logic_file': ml.__file__, 'module_file': sys.modules['CHICTracking'].__file__,
                  'widget': hasattr(module, 'CHICTrackingWidget'),
                  'logic_class': hasattr(module, 'CHICTrackingLogic')}))
""")
    assert Path(result["module_file"]) == MODULE_DIR / "CHICTracking.py"
    assert Path(result["logic_file"]) == LOGIC_DIR / "mrml" / "logic.py"
    assert result["widget"] and result["logic_class"]
    generic = sorted(set(result["new_top_level"]) & set(folder_names) - {"CHICTracking"})
    assert generic == [], f"generic top-level modules from the module folder: {generic}"
    assert "CHICTracking" in result["new_top_level"]


def test_the_module_self_test_passes_on_a_real_scene():
    # CHICTrackingTest as Slicer runs it, with slicer.mrmlScene a real vtkMRMLScene.
    result = run_script(SLICER_LIKE_LOADING + """
slicer.mrmlScene = slicer.vtkMRMLScene()
outcome = unittest.TextTestRunner(stream=sys.stderr).run(module.CHICTrackingTest('runTest'))
print(json.dumps({'run': outcome.testsRun, 'ok': outcome.wasSuccessful(),
                  'problems': [str(e[1])[-800:] for e in outcome.errors + outcome.failures]}))
""")
    assert result["run"] == 1 and result["ok"], result["problems"]


def test_module_folder_has_no_init_that_slicer_would_load_as_a_module():
    # Slicer registers every *.py at the top of a module path as a scripted module.
    assert sorted(p.name for p in MODULE_DIR.glob("*.py")) == ["CHICTracking.py"]


def test_every_error_the_logic_defines_has_one_base():
    import importlib
    import inspect
    import pkgutil

    import CHICTracking.Logic as logic
    from CHICTracking.Logic.core.errors import CHICTrackingError
    defined = {}
    for info in pkgutil.walk_packages(logic.__path__, "CHICTracking.Logic."):
        if info.name.endswith("__main__"):
            continue
        module = importlib.import_module(info.name)
        for name, cls in inspect.getmembers(module, inspect.isclass):
            if issubclass(cls, BaseException) and cls.__module__ == module.__name__:
                defined[f"{module.__name__}.{name}"] = cls
    assert {"CHICTracking.Logic.core.errors.ImageError", "CHICTracking.Logic.igtl.messages.ProtocolError",
            "CHICTracking.Logic.dicom.schema.DatabaseError"} <= set(defined)
    assert [name for name, cls in defined.items() if not issubclass(cls, CHICTrackingError)] == []
