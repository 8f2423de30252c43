"""CHICTracking: 3D Slicer scripted module (IGT category).

Tracks the CHIC MRI fiducial frame (or the Z-frame) from single MR slices into a
`FiducialToScanner` transform node, drives slice views from it, computes the robot correction
and talks OpenIGTLink to the scanner and the robot. The algorithm lives in `CHICTracking.Logic`
(pure Python); this file holds the Slicer module class, the parameter node, the sample data and
the self-test. The widget is in `CHICTracking.Widget`.
"""
import importlib.util
import os
import subprocess

# How the logic is imported without generic top-level names.
# Slicer adds this folder to sys.path and runs this file as the module "CHICTracking". Importing
# "Logic" from here would make a top-level package "Logic" that every other extension's "Logic"
# folder would collide with. Instead, giving this module a __path__ makes Python treat it as the
# package "CHICTracking": "CHICTracking.Logic" and "CHICTracking.Widget" are then found in this
# folder, exactly the names they have under plain Python (where CHICTracking/ is a namespace
# package, without an __init__.py that Slicer would mistake for a module). Must come before any
# CHICTracking.* import.
__path__ = [os.path.dirname(os.path.abspath(__file__))]

from typing import Annotated  # noqa: E402

import slicer  # noqa: E402
from slicer.parameterNodeWrapper import Choice, Minimum, parameterNodeWrapper  # noqa: E402
from slicer.ScriptedLoadableModule import (  # noqa: E402
    ScriptedLoadableModule,
    ScriptedLoadableModuleLogic,
    ScriptedLoadableModuleTest,
)

# Slicer looks the widget class up here, at start-up: the widget module imports only what Slicer bundles.
from CHICTracking.Widget.widget import CHICTrackingWidget  # noqa: E402,F401

MODULE_DIR = os.path.dirname(os.path.abspath(__file__))
DESIGN_URL = "https://github.com/CHICTracking/CHICTracking/blob/main/docs/design.md"
USER_GUIDE_URL = "https://github.com/CHICTracking/CHICTracking/blob/main/docs/user-guide.md"


class CHICTracking(ScriptedLoadableModule):
    """Module description shown in Slicer."""

    def __init__(self, parent):
        ScriptedLoadableModule.__init__(self, parent)
        self.parent.title = "CHIC Tracking"
        self.parent.categories = ["IGT"]
        self.parent.dependencies = []
        self.parent.contributors = ["CHICTracking developers"]
        self.parent.helpText = (
            "Single-slice 6-DOF tracking of the CHIC MRI fiducial frame (or the 7-rod Z-frame) for MRI-guided "
            "robots:<ul>"
            "<li><b>Registration</b> of a slice, or of every slice of a stack, into the FiducialToScanner "
            "transform: the detected spots, the frame model on them, and the thesis parameters (depth, centre, "
            "elevation, direction, twist) with their standard errors; a slice that fails a check is refused "
            "and the last good pose kept;</li>"
            "<li><b>Live tracking</b> of every new OpenIGTLink image (the newest wins), the scan plane "
            "optionally following the frame;</li>"
            "<li><b>Reslice</b>: a slice view across or along the frame's axis;</li>"
            "<li><b>Gated corrections</b>: the robot's Correction (inv(FiducialToScanner)·TargetToScanner) "
            "follows only poses that passed the gates, within step limits, and is sent over OpenIGTLink;</li>"
            "<li>a <b>BRP robot's procedure paced by the operator</b>: each motion phase waits for its "
            "button, and each press is audited;</li>"
            "<li>the <b>session</b> as a table, a plot and CSV.</li></ul>"
            "Outside Slicer, <code>chic-track serve --web</code> shows the tracking on a live "
            f'<a href="{USER_GUIDE_URL}#live-supervision-page">supervision page</a> in a browser. '
            f'See the <a href="{USER_GUIDE_URL}">user guide</a> for installation, a tutorial with the sample '
            f'data and each panel, and <a href="{DESIGN_URL}">the design</a> for the frames, names and messages.')
        self.parent.acknowledgementText = (
            "The CHIC fiducial design and its single-slice registration are from Yunzhao Ma, "
            "“Passive Resonant Coil Based Fast Registration and Tracking System for Real-Time MRI-Guided "
            "Minimally Invasive Surgery”, M.S. thesis, Worcester Polytechnic Institute, 2013. "
            "The Z-frame sample images and their baseline pose come from the test data of the ZFrameRegistration "
            "module for 3D Slicer (3D Slicer License). Reslice modes follow SlicerIGT's Volume Reslice Driver; "
            "connections use OpenIGTLinkIF when installed. CHICTracking is BSD-3-Clause licensed.")
        slicer.app.connect("startupCompleted()", registerSampleData)


@parameterNodeWrapper
class CHICTrackingParameterNode:
    """The module's GUI state, saved with the scene. Ports are TCP ports; `*Listen` makes that
    connection a server on the port (else a client of host:port); sliceIndex is 0-based;
    scanPlaneFollow sends the scan plane in scanPlaneMode to the scanner during live tracking;
    planTarget and planEntry are the Plan panel's point lists (their first points)."""
    inputVolume: slicer.vtkMRMLScalarVolumeNode
    sliceIndex: Annotated[int, Minimum(0)] = 0
    method: Annotated[str, Choice(["model", "thesis"])] = "model"
    roi: slicer.vtkMRMLMarkupsROINode
    outputTransform: slicer.vtkMRMLLinearTransformNode
    showSpots: bool = True
    showModel: bool = True
    resliceView: Annotated[str, Choice(["Red", "Yellow", "Green"])] = "Red"
    resliceMode: Annotated[str, Choice(["off", "transverse", "inplane", "inplane90"])] = "off"
    targetTransform: slicer.vtkMRMLLinearTransformNode
    correctionTransform: slicer.vtkMRMLLinearTransformNode
    planTarget: slicer.vtkMRMLMarkupsFiducialNode
    planEntry: slicer.vtkMRMLMarkupsFiducialNode
    scannerHost: str = "localhost"
    scannerPort: Annotated[int, Minimum(1)] = 18944
    scannerListen: bool = True
    robotHost: str = "localhost"
    robotPort: Annotated[int, Minimum(1)] = 18945
    robotListen: bool = False
    robotProtocol: Annotated[str, Choice(["plain", "brp"])] = "plain"
    scanPlaneFollow: bool = False
    scanPlaneMode: Annotated[str, Choice(["transverse", "best"])] = "transverse"


# The Python packages the logic needs beyond what Slicer bundles (numpy, vtk, pydicom, and slicer, qt,
# ctk): (import name, pip requirement), the one list the dependency check and its test read. They are
# pyproject.toml's dependencies less numpy and pydicom (bundled) and matplotlib (benchmarks only).
# Nothing that module discovery or the widget's set-up imports may need one of them: the scene logic
# is imported on first use, by logicClass(), after ensurePythonDependencies() has offered to install them.
PYTHON_REQUIREMENTS = (
    ("numba", "numba"),
    ("scipy", "scipy"),
    ("skimage", "scikit-image"),
    ("nrrd", "pynrrd"),
    ("pyigtl", "pyigtl==0.3.4"),
    ("pynetdicom", "pynetdicom"),
)


def _importable(name):
    """Whether the top-level package ``name`` can be imported, without importing it."""
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):  # an import hook that refuses it, or a half-initialised module
        return False


def missingPythonRequirements():
    """The pip requirements of PYTHON_REQUIREMENTS whose package cannot be imported here, in list order."""
    return [requirement for name, requirement in PYTHON_REQUIREMENTS if not _importable(name)]


def ensurePythonDependencies(interactive=True):
    """Install the missing PYTHON_REQUIREMENTS with pip (asking first unless testing).

    Raises RuntimeError, naming the packages, when the user declines, when pip fails, or when they
    still cannot be imported after the install: the logic cannot run without them."""
    missing = missingPythonRequirements()
    if not missing:
        return
    if interactive and not slicer.app.testingEnabled() and not slicer.util.confirmOkCancelDisplay(
            "CHIC Tracking needs these Python packages, which will be downloaded and installed now:\n"
            + "\n".join(missing), "CHIC Tracking: install Python packages"):
        raise RuntimeError("CHIC Tracking cannot run without: " + ", ".join(missing))
    try:
        with slicer.util.WaitCursor():
            slicer.util.pip_install(missing)
    except (OSError, subprocess.CalledProcessError) as exc:  # pip failed: the widget shows a RuntimeError
        raise RuntimeError(f"CHIC Tracking could not install {', '.join(missing)}: {exc}") from exc
    importlib.invalidate_caches()  # the path finders' directory caches predate the install
    still_missing = missingPythonRequirements()
    if still_missing:
        raise RuntimeError("CHIC Tracking could not install: " + ", ".join(still_missing))


_logic_class = None


def logicClass():
    """CHICTrackingLogic, defined on first use: importing the scene logic needs scipy and
    scikit-image, which may have to be installed first, and module discovery at Slicer startup
    must not wait for that."""
    global _logic_class
    if _logic_class is None:
        ensurePythonDependencies()
        from CHICTracking.Logic.mrml.logic import CHICTrackingLogic as SceneLogic

        class CHICTrackingLogic(ScriptedLoadableModuleLogic, SceneLogic):
            """The scene logic (CHICTracking.Logic.mrml.logic) on Slicer's scene, with the parameter node."""

            def __init__(self, scene=None):
                ScriptedLoadableModuleLogic.__init__(self)
                SceneLogic.__init__(self, scene if scene is not None else slicer.mrmlScene)

            def getParameterNode(self):
                return CHICTrackingParameterNode(super().getParameterNode())

        _logic_class = CHICTrackingLogic
    return _logic_class


def __getattr__(name):
    # `from CHICTracking import CHICTrackingLogic` works as for any scripted module (PEP 562).
    if name == "CHICTrackingLogic":
        return logicClass()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# ---------------------------------------------------------------------------------- sample data
SAMPLE_CATEGORY = "CHICTracking"
SIMULATED_SERIES_NAME = "CHICSimulatedSeries"
ZFRAME_SAMPLE_NAME = "ZFrameCoverTemplate"


def _load_simulated_series(source=None):
    """SampleData downloader: renders the simulated series (``sim.sample_data``) into Slicer's cache, loads it."""
    ensurePythonDependencies()
    from CHICTracking.Logic.sim.sample_data import write_simulated_series

    path = os.path.join(slicer.app.cachePath, f"{SIMULATED_SERIES_NAME}.nrrd")
    if not os.path.exists(path):
        write_simulated_series(path)
    return slicer.util.loadVolume(path, {"name": SIMULATED_SERIES_NAME})


def _load_zframe(source=None):
    """SampleData loader for the Z-frame MR volume shipped in Resources/SampleData."""
    path = os.path.join(MODULE_DIR, "Resources", "SampleData", "CoverTemplateMasked.nrrd")
    return slicer.util.loadVolume(path, {"name": ZFRAME_SAMPLE_NAME})


def registerSampleData():
    """Add the simulated CHIC series and the Z-frame volume to the Sample Data module."""
    import SampleData

    icons = os.path.join(MODULE_DIR, "Resources", "Icons")
    SampleData.SampleDataLogic.registerCustomSampleDataSource(
        category=SAMPLE_CATEGORY, sampleName=SIMULATED_SERIES_NAME,
        thumbnailFileName=os.path.join(icons, "CHICSimulatedSeries.png"),
        fileNames=f"{SIMULATED_SERIES_NAME}.nrrd", nodeNames=SIMULATED_SERIES_NAME,
        customDownloader=_load_simulated_series)
    SampleData.SampleDataLogic.registerCustomSampleDataSource(
        category=SAMPLE_CATEGORY, sampleName=ZFRAME_SAMPLE_NAME,
        thumbnailFileName=os.path.join(icons, "ZFrameCoverTemplate.png"),
        fileNames="CoverTemplateMasked.nrrd", nodeNames=ZFRAME_SAMPLE_NAME,
        customDownloader=_load_zframe)


# ---------------------------------------------------------------------------------- self-test
class CHICTrackingTest(ScriptedLoadableModuleTest):
    """Inside Slicer: a simulated slice -> pose -> FiducialToScanner, and a refusal keeps the pose."""

    def setUp(self):
        slicer.mrmlScene.Clear()

    def runTest(self):
        self.setUp()
        self.test_simulated_slice_to_transform()

    def test_simulated_slice_to_transform(self):
        import numpy as np

        logicClass()  # installs the missing Python packages before the logic below is imported
        from CHICTracking.Logic.mrml.volume import update_volume_from_slice, world_matrix
        from CHICTracking.Logic.sim.sample_data import simulated_slice

        self.delayDisplay("Registering a simulated CHIC slice")
        sample = simulated_slice(seed=3)
        image, truth = sample.image, sample.fiducial_to_scanner
        volume = slicer.mrmlScene.AddNewNodeByClass("vtkMRMLScalarVolumeNode", "CHICSelfTest")
        update_volume_from_slice(volume, image)
        logic = logicClass()()
        output = logic.outputTransformNode()
        result = logic.register(volume, output)
        self.assertTrue(result.ok, result.reason)
        pose = world_matrix(output)
        # sigma=50 at 0.5 mm pixels gives errors of hundredths of a mm (see Testing/test_slicer_register.py)
        self.assertLess(np.linalg.norm(pose[:3, 3] - truth[:3, 3]), 0.2)
        angle = np.degrees(np.arccos(np.clip((np.trace(pose[:3, :3].T @ truth[:3, :3]) - 1) / 2, -1, 1)))
        self.assertLess(angle, 0.5)

        self.delayDisplay("A slice without the fiducial is refused and leaves the pose")
        update_volume_from_slice(volume, type(image)(np.full_like(image.pixels, 40.0), image.ijk_to_ras))
        refused = logic.register(volume, output)
        self.assertFalse(refused.ok)
        self.assertTrue(np.array_equal(world_matrix(output), pose))
        logic.cleanup()
        self.delayDisplay("CHICTracking self-test passed")
