"""The extension's CMake files: every module file is listed, the extension fields are set, and the
icon and screenshot URLs name committed files of this repository.

Slicer installs only the files listed in slicerMacroBuildScriptedModule, so a Logic module (in any
of its packages) or a resource missing from CHICTracking/CMakeLists.txt works from the source tree
and breaks in the Extensions Manager build. Compared with the committed files (a file not yet added to git is not
part of a release).
"""
import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MODULE_DIR = ROOT / "CHICTracking"


def _cmake_list(text, variable):
    match = re.search(rf"set\({variable}\s+(.*?)\)", text, flags=re.S)
    assert match, variable
    return {item.replace("${MODULE_NAME}", "CHICTracking") for item in match.group(1).split()}


def _committed():
    """Files of the module folder that git tracks (what a release ships); None outside a checkout."""
    try:
        out = subprocess.run(["git", "ls-files", "-z", "CHICTracking"], cwd=ROOT, capture_output=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return None
    return {Path(name).relative_to("CHICTracking").as_posix() for name in out.stdout.decode().split("\0") if name}


def _tree(*patterns):
    tracked = _committed()
    return {p.relative_to(MODULE_DIR).as_posix() for pattern in patterns for p in MODULE_DIR.glob(pattern)
            if p.is_file() and "__pycache__" not in p.parts
            and (tracked is None or p.relative_to(MODULE_DIR).as_posix() in tracked)}


def test_every_script_and_resource_is_listed():
    text = (MODULE_DIR / "CMakeLists.txt").read_text()
    scripts = _cmake_list(text, "MODULE_PYTHON_SCRIPTS")
    resources = _cmake_list(text, "MODULE_PYTHON_RESOURCES")
    for listed, present, variable in ((scripts, _tree("CHICTracking.py", "Logic/**/*.py", "Widget/*.py"), "SCRIPTS"),
                                      (resources, _tree("Resources/**/*", "Logic/**/*.json", "Logic/web/static/*"),
                                       "RESOURCES")):
        assert listed == present, (f"MODULE_PYTHON_{variable}: add {sorted(present - listed)}, "
                                   f"remove {sorted(listed - present)}")
    assert all((MODULE_DIR / f).is_file() for f in scripts | resources)
    assert "WITH_GENERIC_TESTS" in text and "slicer_add_python_unittest(SCRIPT ${MODULE_NAME}.py)" in text


def test_extension_fields():
    text = (ROOT / "CMakeLists.txt").read_text()
    for field in ("EXTENSION_HOMEPAGE", "EXTENSION_CATEGORY", "EXTENSION_CONTRIBUTORS", "EXTENSION_DESCRIPTION",
                  "EXTENSION_ICONURL", "EXTENSION_SCREENSHOTURLS", "EXTENSION_DEPENDS"):
        assert re.search(rf'set\({field} "[^"]+"\)', text), field
    assert 'set(EXTENSION_CATEGORY "IGT")' in text
    assert "find_package(Slicer REQUIRED)" in text and "add_subdirectory(CHICTracking)" in text


def _repository_files():
    """Every committed file of the repository (what raw.githubusercontent.com serves from main once
    pushed); outside a checkout, the files on disk."""
    try:
        out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return {p.relative_to(ROOT).as_posix() for p in ROOT.rglob("*") if p.is_file()}
    return {name for name in out.stdout.decode().split("\0") if name}


def test_every_url_into_this_repository_names_a_committed_file():
    """The Extensions Index's checks download the icon and each screenshot: a URL to a file that was
    never committed (Documentation/Screenshot.png, once) is a broken picture in the catalogue."""
    text = (ROOT / "CMakeLists.txt").read_text()
    owner_repo = re.search(r'EXTENSION_HOMEPAGE "https://github\.com/([\w.-]+/[\w.-]+)', text).group(1)
    urls = re.findall(r"https://raw\.githubusercontent\.com/[^\s\"]+", text)
    icon = re.search(r'set\(EXTENSION_ICONURL "([^"]+)"\)', text).group(1).split()
    # one line, URLs separated by spaces: how Slicer and the Index's check read the list
    screenshots = re.search(r'set\(EXTENSION_SCREENSHOTURLS "([^"]+)"\)', text).group(1).split()
    assert len(icon) == 1 and screenshots and set(icon + screenshots) <= set(urls)
    files = _repository_files()
    for url in urls:
        match = re.fullmatch(rf"https://raw\.githubusercontent\.com/{re.escape(owner_repo)}/main/(.+)", url)
        assert match, f"{url}: not a file of {owner_repo} on main"
        assert match.group(1) in files, f"{url}: {match.group(1)} is not committed"
    assert all(url.endswith(".png") for url in icon + screenshots), "the Index accepts PNG, JPEG or GIF pictures"
