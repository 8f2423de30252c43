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
then the rest are held while the still frame's slices are fused (FusedToScanner).
"""
import re
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import slicer
from support import chic_track

from CHICTracking.Logic.mrml.logic import CHICTrackingLogic

ROOT = Path(__file__).resolve().parents[1]
SCANNER_SECONDS = 3.0


def _cli(*args):
    return subprocess.Popen(chic_track(*args), cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


@pytest.fixture(scope="module")
def loop():
    scene = slicer.vtkMRMLScene()
    logic = CHICTrackingLogic(scene)
    # The robot runs until the fixture ends it: a duration would race a slow start of scanner-sim.
    robot = _cli("robot-sim", "--listen", "127.0.0.1:0")
    banner = robot.stdout.readline()
    match = re.search(r":(\d+)\s*$", banner)
    assert match, f"robot-sim did not say where it listens: {banner!r}"
    scanner_link = logic.connect("scanner", "127.0.0.1", 0, server=True)
    logic.connect("robot", "127.0.0.1", int(match.group(1)))
    scanner = _cli("scanner-sim", "--connect", f"127.0.0.1:{scanner_link.port}",
                   "--follow-robot", f"127.0.0.1:{match.group(1)}", "--target", "--rate", "4",
                   "--duration", str(SCANNER_SECONDS))
    # The loop ends when scanner-sim does; the deadline only guards against a hung simulator, so it
    # allows for a loaded machine where starting a Python process with numba takes tens of seconds.
    deadline = time.monotonic() + SCANNER_SECONDS + 120
    while scanner.poll() is None and time.monotonic() < deadline:
        logic.processEvents()
        if not logic.isTracking and scene.GetFirstNodeByName("ScannerSlice") is not None:
            logic.startTracking(scene.GetFirstNodeByName("ScannerSlice"))
        target = scene.GetFirstNodeByName("TargetToScanner")
        if target is not None and logic.correctionStatus.reason == "no correction nodes set":
            logic.setCorrectionNodes(logic.outputTransformNode(), target, logic.outputTransformNode("Correction"))
        time.sleep(0.02)
    logic.waitForTracking()
    logic.processEvents()
    yield logic
    logic.cleanup()
    scanner.kill()
    robot.kill()
    scanner.wait()
    robot.wait()
    scene.Clear(1)


def _column(table, name):
    index = table.GetColumnIndex(name)
    return [table.GetCellText(row, index) for row in range(table.GetNumberOfRows())]


def test_every_image_was_tracked(loop):
    table = loop.session.tableNode
    assert table.GetNumberOfRows() >= SCANNER_SECONDS * 4 - 3
    assert set(_column(table, "ok")) == {"1"}, _column(table, "reason")


def test_the_loop_converges_after_the_first_move_then_holds(loop):
    table = loop.session.tableNode
    sent = [i for i, v in enumerate(_column(table, "correction_sent")) if v == "1"]
    assert 1 <= len(sent) <= 6, sent
    distance = np.array(_column(table, "correction_distance_mm"), float)[sent]
    angle = np.array(_column(table, "correction_angle_deg"), float)[sent]
    axis_se = loop.lastResult.standard_errors["axis_deg"]
    angle_bound = 4 * np.sqrt(2) * axis_se + 3 * 0.05 * np.sqrt(3)
    assert distance[0] > 4 * 0.5, "the simulators start at the target: nothing to correct, the test proves nothing"
    assert distance[1:].max(initial=0.0) < 0.5, distance
    assert angle[1:].max(initial=0.0) < angle_bound, (angle, angle_bound)
    # the last slices: the correction held (nothing to correct), the still frame fused
    assert loop.lastResult.status_name == "HELD", loop.lastResult.status_text
    assert "held" in loop.correctionStatus.reason and not loop.correctionStatus.ok
    fused = loop.scene.GetFirstNodeByName("FusedToScanner")
    assert fused is not None and loop.lastResult.output.fused.slices >= 2
