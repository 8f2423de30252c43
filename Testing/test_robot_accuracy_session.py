"""Requested against reached after a simulated session (issue 24, "Done when"): robot-sim, the
scanner simulator imaging the frame where the robot put it, `serve --db`'s server and record over
loopback sockets -- a plain robot and a BRP one -- then `chic-track history --accuracy`.

robot-sim (``sim.robot_sim.MotionModel``) executes a commanded motion C as C with its translation
scaled by (1 + gain_error), then a random error of `noise_mm` per axis and `noise_deg` per
rotation-vector component (1σ); a BRP move to the target goes through its calibration error too.
Its CURRENT_POSITION is the frame's true pose. So, for every move recorded:

* the robot's motion error (its report against start · C, both by its own account) is the gain's
  share, gain_error × the commanded step (in RAS, R_start · C_t), plus the noise: the rest is a
  3-D Gaussian of σ = noise_mm (translation) and noise_deg (rotation), so its squared length over
  σ² is χ²(3) -- bounded here at its 1 − 10⁻⁴ quantile;
* reported against requested is that motion error plus the error of the pose the correction was
  computed from carried by it: the report lands at start · C with the gain, the requested pose at
  acting · C;
* tracked against reported is the tracking's own error: within √(χ²₃ quantile) times the tracked
  pose's predicted RMS error (√trace bounds every axis' variance).

And `history --accuracy` prints, per session, the figures of those rows (``summarize``).
"""
import contextlib
import csv
import io
import json
import math
import threading

import numpy as np
import pytest
from support.waiting import wait_for

from CHICTracking.Logic.cli.main import main
from CHICTracking.Logic.core.simulate import SimulationOptions, standard_geometry
from CHICTracking.Logic.core.transforms import invert_rigid, log_so3
from CHICTracking.Logic.dicom.serve_record import ServeRecord
from CHICTracking.Logic.igtl.brp_procedure import Pace
from CHICTracking.Logic.igtl.brp_session import BRPSettings
from CHICTracking.Logic.igtl.messages import TransformMessage
from CHICTracking.Logic.igtl.robot_link import RobotLinkSpec
from CHICTracking.Logic.igtl.tracking_server import TrackingServer
from CHICTracking.Logic.igtl.transport import IGTLClient
from CHICTracking.Logic.sim.demo import demo_poses
from CHICTracking.Logic.sim.robot_sim import MotionModel, RobotSim, RobotSimConfig
from CHICTracking.Logic.sim.scanner_sim import ScannerSim
from CHICTracking.Logic.tracking.pipeline import PipelineConfig, TrackingPipeline
from CHICTracking.Logic.tracking.robot_accuracy import (
    ACCURACY_COLUMNS,
    MoveKind,
    sample_from_record,
    sample_record,
    summarize,
)

SEED = 3
# a large gain error, so that its share stands out of the noise by tens of sigma on the first step
MOTION = MotionModel(gain_error=0.2, noise_mm=0.05, noise_deg=0.05, calibration_error_mm=1.5,
                     calibration_error_deg=1.0)
CHI2_3 = 21.11   # the 1 - 1e-4 quantile of chi-squared with 3 degrees of freedom
BOUND = math.sqrt(CHI2_3)


def _gained(motion):
    """The commanded motion as robot-sim executes it before its noise: translation × (1 + gain)."""
    m = np.array(motion, float)
    m[:3, 3] *= 1.0 + MOTION.gain_error
    return m


def _run_session(db, protocol: str) -> tuple[list, RobotSim, np.ndarray]:
    """One `serve --db` session with robot-sim until the loop's moves were sampled; returns the
    samples the server saw, the robot and its start pose."""
    geometry = standard_geometry()
    poses = demo_poses(geometry)
    robot = RobotSim(poses.start, port=0, config=RobotSimConfig(
        protocol=protocol, motion=MOTION, seed=SEED, ack_delay_s=0.02, completion_delay_s=0.05, move_s=0.3,
        travel_s=0.0))
    robot.start()
    record = ServeRecord(db, f"serve accuracy test {protocol}", "chic", "model")
    server = TrackingServer(TrackingPipeline(PipelineConfig()), port=0, audit=record.trail,
                            robot=RobotLinkSpec(protocol, "127.0.0.1", robot.port, BRPSettings(pace=Pace.AUTO)))
    samples = []
    server.accuracy_observers.append(samples.append)
    record.follow(server)
    server.start()
    operator = IGTLClient(on_message=lambda received: None)
    scanner = ScannerSim("127.0.0.1", server.port, rate_hz=5.0, follow=("127.0.0.1", robot.port), geometry=geometry,
                         options=SimulationOptions(jitter=True), seed=SEED)
    imaging = threading.Thread(target=scanner.run, kwargs={"duration_s": 60.0}, daemon=True)
    try:
        operator.connect("127.0.0.1", server.port)
        operator.send(TransformMessage(poses.target, device_name="TargetToScanner"))
        scanner.connect()
        imaging.start()
        # the loop converges in two or three moves (a 20 % gain error leaves a fifth of each step);
        # every move the robot made is then sampled
        assert wait_for(lambda: len(samples) >= 2 and len(samples) == robot.moves and robot.moves >= 2), \
            (len(samples), robot.moves)
    finally:
        scanner.stop()
        if imaging.is_alive():
            imaging.join(timeout=10.0)
        scanner.close()
        operator.close()
        server.stop()
        robot.stop()
        record.close()
    return samples, robot, poses.start


def _check_physics(samples, start_pose, target):
    for s in samples:
        assert s.reported is not None and s.start is not None, s
        if s.move is MoveKind.MOVE_TO_TARGET:
            # the open-loop move through the calibration: from where the robot stood to the target
            assert s.commanded is None
            expected = s.start @ _gained(invert_rigid(s.start) @ target @ MOTION.calibration_error())
            np.testing.assert_allclose(s.start, start_pose, atol=1e-4)   # the first move of the session
        else:
            # the robot's execution of what it was sent: the gain's share plus the noise
            step = s.commanded[:3, 3]
            gain_share = MOTION.gain_error * (s.start[:3, :3] @ step)
            residual = s.motion_error.translation_mm - gain_share
            assert np.linalg.norm(residual) <= BOUND * MOTION.noise_mm, (residual, gain_share)
            assert s.motion_error.angle_deg <= BOUND * MOTION.noise_deg
            expected = s.start @ _gained(s.commanded)
            # reported against requested: the motion error plus the acting pose's own error carried
            # by the step (start · C against acting · C)
            acting = s.requested @ invert_rigid(s.commanded)
            carried = (s.start @ s.commanded - acting @ s.commanded)[:3, 3]
            np.testing.assert_allclose(s.reported_error.translation_mm,
                                       s.motion_error.translation_mm + carried, atol=1e-6)
            assert np.linalg.norm(carried) <= BOUND * s.predicted_mm   # the acting pose was tracked
        noise = s.reported[:3, 3] - expected[:3, 3]
        assert np.linalg.norm(noise) <= BOUND * MOTION.noise_mm, (s.move, noise)
        turn = np.degrees(np.linalg.norm(log_so3(s.reported[:3, :3] @ expected[:3, :3].T)))
        assert turn <= BOUND * MOTION.noise_deg, (s.move, turn)
        # the tracking's own error, within what it predicts
        assert s.tracking_error.distance_mm <= BOUND * s.predicted_mm, (s.tracking_error, s.predicted_mm)


def _history(db, *options) -> str:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["history", "--db", str(db), "--accuracy", *options]) == 0
    return out.getvalue()


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    db = tmp_path_factory.mktemp("accuracy") / "tracking.sqlite"
    plain = _run_session(db, "plain")
    brp = _run_session(db, "brp")
    return db, {"plain": plain, "brp": brp}


@pytest.mark.parametrize("protocol", ["plain", "brp"])
def test_each_move_agrees_with_robot_sims_gain_and_noise(sessions, protocol):
    _, runs = sessions
    samples, robot, start = runs[protocol]
    target = demo_poses(standard_geometry()).target
    kinds = [s.move for s in samples]
    if protocol == "plain":
        assert set(kinds) == {MoveKind.CORRECTION}
    else:   # the move to the target first, then the image feedback's
        assert kinds[0] is MoveKind.MOVE_TO_TARGET and set(kinds[1:]) == {MoveKind.NPOS}
    _check_physics(samples, start, target)
    # what the record is for stands far out of the noise: plain, the gain's 20 % of the first, ~3 mm
    # correction; BRP, the open-loop move's miss through the robot's calibration error (1.5 mm, 1 deg)
    first = samples[0]
    missed = first.motion_error if protocol == "plain" else first.reported_error
    assert missed.distance_mm >= 10 * MOTION.noise_mm, missed


def test_history_reports_the_figures_of_each_session(sessions):
    db, runs = sessions
    rows = [json.loads(line) for line in _history(db, "--all", "--json").splitlines()]
    assert [r["session_id"] for r in rows] == [1] * len(runs["plain"][0]) + [2] * len(runs["brp"][0])
    seen = runs["plain"][0] + runs["brp"][0]
    assert [{k: v for k, v in r.items() if k != "session_id"} for r in rows] == [
        json.loads(json.dumps(sample_record(s))) for s in seen]

    text = _history(db, "--all").splitlines()
    for session_id, protocol in ((1, "plain"), (2, "brp")):
        samples = [sample_from_record(r) for r in rows if r["session_id"] == session_id]
        summary = summarize(samples)
        head = text.index(next(line for line in text if line.startswith(f"session {session_id}:")))
        assert text[head].startswith(f"session {session_id}: {len(samples)} move(s) ({protocol} ")
        block = text[head + 1:head + 5]
        assert block == [f"  tracked vs requested: {summary.tracked.describe()}",
                         f"  reported vs requested: {summary.reported.describe()}",
                         f"  tracked vs reported: {summary.tracking.describe()}",
                         f"  robot motion error: {summary.motion.describe()}"]
        # the bias and worst figures say what robot-sim was told: the robot's own account misses
        # the target by its gain error's share of the steps and its noise
        worst_gain = max(MOTION.gain_error * np.linalg.norm(s.commanded[:3, 3]) for s in samples
                         if s.commanded is not None)
        assert summary.motion.worst_mm == pytest.approx(worst_gain, abs=BOUND * MOTION.noise_mm)

    table = list(csv.DictReader(io.StringIO(_history(db, "--all", "--csv"))))
    assert list(table[0]) == ["session_id", *ACCURACY_COLUMNS] and len(table) == len(rows)
    assert json.loads(table[0]["requested"]) == rows[0]["requested"]
