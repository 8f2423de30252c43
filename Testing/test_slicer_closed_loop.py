"""The module in the closed loop with the project's simulators, as in the tutorial:

    chic-track scanner-sim --follow-robot ... --target  -> IMAGE, TargetToScanner -> module (listening)
    module: live tracking -> FiducialToScanner, Correction -> chic-track robot-sim (module connects)
    robot-sim moves by each fresh Correction; scanner-sim images the fiducial where the robot is.

Once the robot has made the first move, each correction is only what the robot's execution error
and the tracking noise leave: robot-sim executes a step with a 5 % gain error plus 0.05 mm /
0.05 deg noise (1 sigma), and each correction is the difference of two noisy tracked poses (the
one it corrects and the one before, which moved the robot), so its rotation is bounded by
4 * sqrt(2) * the per-image axis standard error the core reports (plus the robot noise), its
translation by 0.5 mm (the core's depth/centre errors are hundredths; 5 % of a 3 mm step is 0.15).

Those are mostly within the deadband (tracking.deadband): the robot is sent a few corrections,
then the rest are held while the still frame's slices are fused (FiducialToScannerFused).

The robot's first move comes when it does: slices keep coming until enough were imaged after it
(seen in the tracked poses: the fiducial jumps by the first correction), however many came before
it on a loaded machine, and until the loop holds its correction on a fused still frame.
"""
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import slicer
from support import chic_listening, chic_track

from CHICTracking.Logic.core.transforms import pose_difference
from CHICTracking.Logic.mrml.logic import CHICTrackingLogic

ROOT = Path(__file__).resolve().parents[1]
RATE_HZ = 4
MIN_ROWS = 9           # slices tracked, as in 3 s of scanner-sim at 4 a second less the first
MIN_SETTLED = 3        # slices imaged after the robot's first move
MAX_MOVES_AFTER = 5    # corrections sent after the first move (the deadband holds the rest)
GUARD_S = 180.0        # only against a hung simulator: starting Python with numba under load takes long


def _column(table, name):
    index = table.GetColumnIndex(name)
    return [table.GetCellText(row, index) for row in range(table.GetNumberOfRows())]


def after_first_move(table) -> np.ndarray:
    """Per row: was its slice imaged after the robot's first move? The fiducial stands still until
    the robot moves it by the first correction (several mm): the tracked pose leaves the first
    row's by more than half that (the tracking noise is hundredths of a mm)."""
    poses = [np.array(text.split(), float).reshape(4, 4) if text else None for text in _column(table, "pose")]
    sent = [i for i, v in enumerate(_column(table, "correction_sent")) if v == "1"]
    if not poses or poses[0] is None or not sent:
        return np.zeros(len(poses), bool)
    first_step = float(_column(table, "correction_distance_mm")[sent[0]])
    return np.array([pose is not None and pose_difference(pose, poses[0]).distance_mm > first_step / 2
                     for pose in poses])


def _enough(logic) -> bool:
    """Enough slices after the first move, and the latest one's correction held on a fused frame."""
    table, last = logic.session.tableNode, logic.lastResult
    return (table.GetNumberOfRows() >= MIN_ROWS and int(after_first_move(table).sum()) >= MIN_SETTLED
            and last is not None and last.status_name == "HELD" and last.output is not None
            and last.output.fused is not None and last.output.fused.slices >= 2)


@pytest.fixture(scope="module")
def loop(tmp_path_factory):
    scene = slicer.vtkMRMLScene()
    logic = CHICTrackingLogic(scene)
    logs = tmp_path_factory.mktemp("closed_loop")
    # The robot runs until the fixture ends it: a duration would race a slow start of scanner-sim.
    with open(logs / "robot.log", "w") as err:
        robot, ports = chic_listening("robot-sim", "--listen", "127.0.0.1:0", log=logs / "robot.log", cwd=ROOT,
                                      stdout=subprocess.DEVNULL, stderr=err)
    robot_port = ports["igtl"]
    scanner_link = logic.connect("scanner", "127.0.0.1", 0, server=True)
    logic.connect("robot", "127.0.0.1", robot_port)
    # scanner-sim runs until the table has what the tests need (or the guard ends it)
    with open(logs / "scanner.log", "w") as out:
        scanner = subprocess.Popen(chic_track("scanner-sim", "--connect", f"127.0.0.1:{scanner_link.port}",
                                              "--follow-robot", f"127.0.0.1:{robot_port}", "--target",
                                              "--rate", str(RATE_HZ), "--duration", str(GUARD_S)),
                                   cwd=ROOT, stdout=out, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + GUARD_S
    while scanner.poll() is None and time.monotonic() < deadline and not _enough(logic):
        logic.processEvents()
        if not logic.isTracking and scene.GetFirstNodeByName("ScannerSlice") is not None:
            logic.startTracking(scene.GetFirstNodeByName("ScannerSlice"))
        target = scene.GetFirstNodeByName("TargetToScanner")
        if target is not None and logic.correctionStatus.reason == "no correction nodes set":
            logic.setCorrectionNodes(logic.outputTransformNode(), target, logic.outputTransformNode("Correction"))
        time.sleep(0.02)
    scanner.terminate()
    scanner.wait()
    logic.waitForTracking()
    logic.processEvents()
    yield logic
    logic.cleanup()
    robot.kill()
    robot.wait()
    scene.Clear(1)


def test_every_image_was_tracked(loop):
    table = loop.session.tableNode
    assert table.GetNumberOfRows() >= MIN_ROWS
    assert set(_column(table, "ok")) == {"1"}, _column(table, "reason")


def test_the_loop_converges_after_the_first_move_then_holds(loop):
    table = loop.session.tableNode
    sent = np.array([v == "1" for v in _column(table, "correction_sent")], bool)
    distance = np.array(_column(table, "correction_distance_mm"), float)
    angle = np.array(_column(table, "correction_angle_deg"), float)
    axis_se = loop.lastResult.standard_errors["axis_deg"]
    angle_bound = 4 * np.sqrt(2) * axis_se + 3 * 0.05 * np.sqrt(3)
    # the corrections measured before the robot's first move arrived all ask for the first one again
    settled = sent & after_first_move(table)
    assert sent.sum() >= 1 and distance[sent][0] > 4 * 0.5, \
        "the simulators start at the target: nothing to correct, the test proves nothing"
    assert after_first_move(table).sum() >= MIN_SETTLED and settled.sum() <= MAX_MOVES_AFTER, (distance, settled)
    assert distance[settled].max(initial=0.0) < 0.5, distance
    assert angle[settled].max(initial=0.0) < angle_bound, (angle, angle_bound)
    # the last slices: the correction held (nothing to correct), the still frame fused
    assert loop.lastResult.status_name == "HELD", loop.lastResult.status_text
    assert "held" in loop.correctionStatus.reason and not loop.correctionStatus.ok
    fused = loop.scene.GetFirstNodeByName("FiducialToScannerFused")
    assert fused is not None and loop.lastResult.output.fused.slices >= 2
