"""What the Slicer Extensions Index receives: CHICTracking.json, valid against the catalogue entry
schema it names (slicer-extension-catalog-entry-schema-v1.0.1.json, in Slicer/Slicer's Schemas/:
its required fields, property types and enums, no other property), and consistent with the top-level
CMakeLists.txt the Index's build reads; the licence files its checks look for; and what a user of the
catalogue meets first in Slicer: the module's help and acknowledgement (what it does, the thesis it
implements, links to documents that exist) and its sample data, registered at start-up."""
import json
import re
import textwrap
import tomllib
from pathlib import Path
from urllib.parse import urlsplit

import pytest
from support.slicer_subprocess import GUI_STUBS, SLICER_LIKE_LOADING, run_script
from test_docs import _anchor

ROOT = Path(__file__).resolve().parents[1]
ENTRY = ROOT / "CHICTracking.json"
SCHEMA_URL = "https://raw.githubusercontent.com/Slicer/Slicer/main/Schemas/slicer-extension-catalog-entry-schema-v1.0.1.json"

# The schema, v1.0.1: "required", and each property's type with its enum (None: any value of the type);
# "additionalProperties": false.
REQUIRED = ("$schema", "category", "scm_url")
PROPERTIES = {
    "$schema": (str, None),
    "category": (str, None),
    "scm_url": (str, None),
    "scm_revision": (str, None),
    "scm_type": (str, {"git", "local"}),
    "build_dependencies": (list, None),
    "build_subdirectory": (str, None),
    "enabled": (bool, None),
    "tier": (int, {1, 3, 5}),
}


def _entry() -> dict:
    return json.loads(ENTRY.read_text())


def _cmake() -> str:
    return (ROOT / "CMakeLists.txt").read_text()


def _cmake_field(name) -> str:
    return re.search(rf'set\({name} "([^"]*)"\)', _cmake()).group(1)


def test_the_entry_is_valid_against_the_schema_it_names():
    entry = _entry()
    assert entry["$schema"].split("#")[0] == SCHEMA_URL
    assert [field for field in REQUIRED if field not in entry] == []
    assert sorted(set(entry) - set(PROPERTIES)) == [], "the schema allows no other property"
    for field, value in entry.items():
        kind, allowed = PROPERTIES[field]
        # bool is an int in Python, not in JSON Schema
        assert isinstance(value, kind) and (kind is bool or not isinstance(value, bool)), (field, value)
        assert allowed is None or value in allowed, (field, value)
    assert all(isinstance(name, str) and name for name in entry["build_dependencies"])


def test_the_entry_agrees_with_the_extension_cmake_file():
    """The Index's checks: the file's name is the CMake project's, the category one it knows, the
    repository an https git URL; and it is the repository of EXTENSION_HOMEPAGE (whose raw URLs
    test_slicer_cmake checks)."""
    entry = _entry()
    assert re.search(r"^project\((\w+)\)", _cmake(), re.M).group(1) == ENTRY.stem
    assert entry["category"] == _cmake_field("EXTENSION_CATEGORY") == "IGT"
    url = urlsplit(entry["scm_url"])
    assert url.scheme == "https" and url.path.endswith(".git")
    homepage = urlsplit(_cmake_field("EXTENSION_HOMEPAGE"))
    assert (url.netloc, url.path.removesuffix(".git")) == (homepage.netloc, homepage.path)
    # EXTENSION_DEPENDS "NA": no other extension is needed to build (OpenIGTLinkIF is optional)
    assert _cmake_field("EXTENSION_DEPENDS") == "NA" and entry["build_dependencies"] == []
    assert entry["scm_revision"] == "main"   # the branch the CMake file's picture URLs read


def test_the_licence_files():
    """LICENSE at the root (the Index's check looks there) is the licence pyproject.toml names; the
    Z-frame sample data keeps its own licence, which LICENSE points to and the module installs."""
    licence = (ROOT / "LICENSE").read_text()
    assert tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["license"] == {"text": "BSD-3-Clause"}
    assert licence.startswith("BSD 3-Clause License\n") and "Copyright (c) 2026, CHICTracking developers" in licence
    sample = ROOT / "CHICTracking" / "Resources" / "SampleData"
    assert "3D Slicer Contribution and Software License Agreement" in (sample / "License.txt").read_text()
    assert "CHICTracking/Resources/SampleData/License.txt" in licence
    shipped = {p.name for p in sample.iterdir()} - {"License.txt"}
    assert shipped and all(name in licence for name in shipped), shipped
    assert "Resources/SampleData/License.txt" in (ROOT / "CHICTracking" / "CMakeLists.txt").read_text()


THESIS = ("Yunzhao Ma, “Passive Resonant Coil Based Fast Registration and Tracking System for Real-Time "
          "MRI-Guided Minimally Invasive Surgery”, M.S. thesis, Worcester Polytechnic Institute, 2013")

# The module class instantiated as Slicer does at start-up, then what it connected to startupCompleted()
# run, Slicer's SampleData module a stand-in that keeps each source registered.
MODULE_AT_STARTUP = textwrap.dedent("""
    connected, sources = [], []
    slicer.app.connect = lambda signal, slot: connected.append((signal, slot))
    sys.modules['SampleData'] = types.SimpleNamespace(SampleDataLogic=types.SimpleNamespace(
        registerCustomSampleDataSource=lambda **source: sources.append(source)))
    parent = Anything()
    module.CHICTracking(parent)
    for signal, slot in connected:
        if signal == 'startupCompleted()':
            slot()
    print(json.dumps({'help': parent.helpText, 'acknowledgement': parent.acknowledgementText,
                      'sources': [{**{k: v for k, v in s.items() if isinstance(v, str)},
                                   'loader': s['customDownloader'].__name__} for s in sources]}))
""")


@pytest.fixture(scope="module")
def module_at_startup():
    return run_script(SLICER_LIKE_LOADING + GUI_STUBS + MODULE_AT_STARTUP)


def test_the_help_says_what_the_module_does_and_links_documents_that_exist(module_at_startup):
    text = module_at_startup["help"]
    for feature in ("Registration", "Live tracking", "Reslice", "Gated corrections",
                    "BRP robot's procedure paced by the operator", "supervision page"):
        assert feature in text, feature
    links = re.findall(r'href="([^"]+)"', text)
    assert links
    homepage = urlsplit(_cmake_field("EXTENSION_HOMEPAGE"))
    for link in links:
        match = re.fullmatch(rf"https://{homepage.netloc}{homepage.path}/blob/main/([^#]+)(?:#(.+))?", link)
        assert match and (ROOT / match.group(1)).is_file(), link
        if match.group(2):
            headings = re.findall(r"^#+ (.+)$", (ROOT / match.group(1)).read_text(), re.M)
            assert match.group(2) in {_anchor(h) for h in headings}, link
    assert THESIS in module_at_startup["acknowledgement"]


def test_the_sample_data_is_registered_at_startup(module_at_startup):
    icons = ROOT / "CHICTracking" / "Resources" / "Icons"
    sources = {s["sampleName"]: s for s in module_at_startup["sources"]}
    assert set(sources) == {"CHICSimulatedSeries", "ZFrameCoverTemplate"}
    assert {s["category"] for s in sources.values()} == {"CHICTracking"}
    assert all(Path(s["thumbnailFileName"]).parent == icons and Path(s["thumbnailFileName"]).is_file()
               for s in sources.values())
    assert sources["ZFrameCoverTemplate"]["loader"] == "_load_zframe"
    assert sources["CHICSimulatedSeries"]["loader"] == "_load_simulated_series"
    assert (ROOT / "CHICTracking" / "Resources" / "SampleData" / sources["ZFrameCoverTemplate"]["fileNames"]).is_file()
