"""The scan plane that follows the frame (`serve --scan-plane`): the plane geometry, its step limit and
hold rules, the best plane's predicted error, the scanner simulator taking PLANE_0 and the sequence
commands, and the trajectory that a fixed plane loses and a following one keeps (through the real
server)."""
import re
import subprocess
import time
from types import SimpleNamespace

import numpy as np
import pytest
from support import chic_listening, chic_track, rigid_about, stop, wait_for

from CHICTracking.Logic.core.crlb import pose_covariance
from CHICTracking.Logic.core.errors import ConfigurationError
from CHICTracking.Logic.core.fiducial_model import FiducialModel
from CHICTracking.Logic.core.image_io import SliceImage
from CHICTracking.Logic.core.simulate import SimulationOptions, add_rician_noise, simulate_slice, standard_geometry
from CHICTracking.Logic.core.transforms import pose_difference
from CHICTracking.Logic.igtl.messages import (
    StringMessage,
    TransformMessage,
    image_message_from_slice,
    slice_from_image_message,
)
from CHICTracking.Logic.igtl.tracking_server import TrackingServer
from CHICTracking.Logic.igtl.transport import IGTLClient, IGTLServer
from CHICTracking.Logic.sim.demo import demo_poses
from CHICTracking.Logic.sim.plane_following import point_error_sigma_mm, run_plane_following
from CHICTracking.Logic.sim.scanner_sim import ScannerSim, Trajectory
from CHICTracking.Logic.tracking.pipeline import TrackingPipeline
from CHICTracking.Logic.tracking.scan_plane import (
    PlaneCandidates,
    PlaneStep,
    ScanPlaneFollower,
    plane_geometry,
    step_towards,
    transverse_plane,
)

GEOMETRY = standard_geometry()
POSES = demo_poses(GEOMETRY)
MODEL = FiducialModel.load("chic")


def test_the_transverse_plane_is_across_the_axis_at_its_depth():
    pose = POSES.start @ rigid_about([1, 2, 0], 20, [3, -4, 5])
    plane = transverse_plane(pose, 7.0)
    np.testing.assert_allclose(plane[:3, :3].T @ plane[:3, :3], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(plane[:3, 2], pose[:3, 2], atol=1e-12)
    np.testing.assert_allclose(plane[:3, 3], (pose @ [0, 0, 7.0, 1])[:3], atol=1e-12)
    assert ScanPlaneFollower("transverse", MODEL).depth_mm == pytest.approx(0.0)   # the chic tubes' mid-range


def test_the_plane_moves_at_most_a_step():
    start = transverse_plane(POSES.start, 0.0)
    wanted = rigid_about([0, 1, 0], 30, [20, 0, 0]) @ start
    step = PlaneStep(max_mm=5.0, max_deg=5.0)
    plane, moves = start, 0
    while not np.allclose(plane, wanted):
        nxt = step_towards(plane, wanted, step)
        d = pose_difference(plane, nxt)
        assert d.distance_mm <= 5.0 + 1e-9 and d.angle_deg <= 5.0 + 1e-9
        plane, moves = nxt, moves + 1
        assert moves < 20
    assert moves == 6   # 30 degrees at 5 per update (the translation is limited with it)


def blank_slice() -> SliceImage:
    options = SimulationOptions()
    return SliceImage(add_rician_noise(np.full(options.shape, options.background), options.sigma,
                                       np.random.default_rng(1)), GEOMETRY)


def test_the_plane_comes_only_from_accepted_continuous_poses():
    pipeline = TrackingPipeline()
    follower = ScanPlaneFollower("transverse", MODEL)
    track = lambda pose, seed: pipeline.process(  # noqa: E731
        simulate_slice("chic", pose, GEOMETRY, SimulationOptions(), np.random.default_rng(seed)), stream="s")
    assert follower.update(pipeline.process(blank_slice(), stream="s")).reason.startswith("no scan plane yet")
    first = follower.update(track(POSES.start, 0))
    assert first.plane is not None and not first.held
    held = follower.update(pipeline.process(blank_slice(), stream="s"))
    assert held.plane is None and held.held and held.reason == "scan plane held: no accepted pose"
    near = follower.update(track(POSES.start @ rigid_about([0, 0, 1], 1, [0.5, 0, 0]), 1))
    assert near.plane is not None and near.reason == "scan plane transverse"
    # a pose 20 mm away (beyond the 10 mm continuity bound) is re-acquired: it may not move the plane
    jumped = track(rigid_about([0, 0, 1], 0, [20, 0, 0]) @ POSES.start, 2)
    assert jumped.pose is not None and jumped.result.reacquired
    decision = follower.update(jumped)
    assert decision.held and decision.reason == "scan plane held: pose not continuous with the stream's previous one"
    np.testing.assert_allclose(follower.plane, near.plane)


def test_the_best_plane_predicts_the_bound_and_tilts_for_a_distant_target():
    candidates = PlaneCandidates(MODEL, depths_mm=(0.0,), tilts_deg=(0.0, 30.0), directions=4)
    assert len(candidates.planes) == 5
    # the precomputed prediction is the bound of the slice actually imaged in that plane, anywhere
    pose = POSES.start
    target_f = np.array([5.0, -3.0, 40.0])
    errors = candidates.predicted_error_mm(target_f)
    for k in (0, 3):
        geometry = plane_geometry(pose @ candidates.planes[k], (96, 96), 0.5, 2.0)
        covariance = pose_covariance(MODEL, pose, geometry, SimulationOptions(shape=(96, 96)))
        assert errors[k] == pytest.approx(point_error_sigma_mm(covariance, pose, geometry,
                                                               (pose @ np.r_[target_f, 1])[:3]), rel=0.02)
    # across the axis the axis direction is least precise (thesis section 6: about 0.32 vs 0.07 degrees),
    # which a target 40 mm along the axis feels: a tilted plane predicts several times less error
    assert np.argmin(errors) != 0 and errors.min() < errors[0] / 3


def test_best_sizes_its_candidate_slice_to_the_model_or_refuses():
    # The Z-frame's rods cross 30-35 mm from its axis, past the standard 96x96 slice of 0.5 mm pixels:
    # there the spots are off the image, their amplitudes carry nothing and the bound was singular.
    zframe = FiducialModel.load("zframe")
    with pytest.raises(ConfigurationError, match="past the 96x96 slice of 0.5 mm pixels"):
        PlaneCandidates(zframe, depths_mm=(0.0,), tilts_deg=(0.0,), options=SimulationOptions(shape=(96, 96)))
    candidates = PlaneCandidates(zframe, depths_mm=(0.0,), tilts_deg=(0.0, 30.0), directions=4)
    assert candidates.slice_shape == (192, 192)   # profiles reach 45 mm from the axis at 30° of tilt
    assert len(candidates.planes) == 5 and np.all(np.isfinite(candidates.covariances))
    errors = candidates.predicted_error_mm(np.zeros(3))
    assert np.all((errors > 0) & (errors < 0.1)), errors
    follower = ScanPlaneFollower("best", zframe, candidates=candidates)
    decision = follower.update(SimpleNamespace(pose=POSES.start, acting_pose=POSES.start,
                                               result=SimpleNamespace(ok=True, hint=""), stream="z"))
    np.testing.assert_allclose(decision.plane, POSES.start @ candidates.planes[np.argmin(errors)], atol=1e-9)
    # the CHIC frame keeps the standard slice (its spots reach 17 mm)
    assert PlaneCandidates(MODEL, depths_mm=(0.0,), tilts_deg=(0.0,)).slice_shape == (96, 96)


def test_the_scanner_simulator_takes_the_plane_and_the_sequence_commands():
    images = []
    server = IGTLServer(port=0, on_message=lambda conn, r: images.append(r.message)
                        if r.message.message_type == "IMAGE" else None)
    server.start()
    sim = ScannerSim("127.0.0.1", server.port, rate_hz=50, trajectory=Trajectory(POSES.start, 0.0, 0.0))
    try:
        sim.connect()
        assert wait_for(lambda: server.client_count() == 1)
        conn = next(iter(server.connections.values()))
        plane = transverse_plane(POSES.start, 5.0)
        server.send(conn, TransformMessage(plane, device_name="PLANE_0"))
        assert wait_for(lambda: sim.planes_received == 1)
        sim.send_frame(0.0)
        assert wait_for(lambda: len(images) == 1)
        np.testing.assert_allclose(slice_from_image_message(images[0]).ijk_to_ras,
                                   plane_geometry(plane, (160, 160), 0.5, 2.0), atol=1e-4)
        server.send(conn, StringMessage("STOP_SEQUENCE", device_name="STOP_SEQUENCE"))
        assert wait_for(lambda: not sim.imaging)
        assert sim.run(duration_s=0.2) == 1 and len(images) == 1   # the ticks pass, no slice
        server.send(conn, StringMessage("START_SEQUENCE", device_name="START_SEQUENCE"))
        assert wait_for(lambda: sim.imaging)
        assert sim.run(frames=2) == 2 and wait_for(lambda: len(images) == 2)
    finally:
        sim.close()
        server.stop()


def test_a_plane_that_follows_keeps_a_travelling_frame_tracked():
    """40 mm along the frame's axis and 25 degrees of tilt over 20 slices, through the real server."""
    runs = {mode: run_plane_following(mode, slices=20) for mode in ("off", "transverse", "best")}
    assert runs["off"].fraction < 0.7                       # it left the measurement range
    assert runs["transverse"].fraction == 1.0 and runs["best"].fraction == 1.0
    for run in runs.values():
        assert run.rms_mm < 0.2 and run.rms_deg < 1.0
    # the target stays where it was while the frame travels: across the axis its error grows with
    # the lever arm, the best plane keeps it down (measured 0.15 vs 0.05 mm over 40 slices)
    assert runs["best"].target_rms_mm < 0.6 * runs["transverse"].target_rms_mm


def test_serve_sends_the_plane_to_the_image_sender():
    serve, ports = chic_listening("serve", "--listen", "127.0.0.1:0", "--scan-plane", "transverse",
                                  "--plane-depth", "4", stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        sim = ScannerSim("127.0.0.1", ports["igtl"], trajectory=Trajectory(POSES.start, 0.0, 0.0))
        sim.connect()
        try:
            sim.send_frame(0.0)
            assert wait_for(lambda: sim.planes_received == 1)
            # the plane is the geometry of the simulator's next slice
            centre = sim.geometry[:3, :3] @ [79.5, 79.5, 0] + sim.geometry[:3, 3]
            expected = transverse_plane(POSES.start, 4.0)
            assert np.linalg.norm(centre - expected[:3, 3]) < 0.3
            np.testing.assert_allclose(sim.geometry[:3, 2] / 2.0, expected[:3, 2], atol=0.01)
        finally:
            sim.close()
    finally:
        err = stop(serve)[1]
    assert serve.returncode == 0, err


def test_tracking_lost_holds_the_plane_and_the_status_says_so():
    """Through the server, as the image's sender sees it: PLANE_0 and CHICScanPlane FOLLOWED after a
    tracked slice; after slices with no pose no PLANE_0, CHICScanPlane 13 HELD and why, the last
    plane kept; tracked again, it follows again."""
    server = TrackingServer(TrackingPipeline(), port=0)
    server.scan_plane = ScanPlaneFollower("transverse", MODEL)
    server.start()
    received = []
    sender = IGTLClient(on_message=lambda r: received.append(r.message), queue_size=0)

    def send(image) -> dict:
        """One slice; the newest message of each device name the server sent back, once CHICScanPlane came."""
        start = len(received)
        sender.send(image_message_from_slice(image, device_name="ScannerSlice", timestamp=time.time()))
        assert wait_for(lambda: any(m.device_name == "CHICScanPlane" for m in received[start:]))
        return {m.device_name: m for m in received[start:]}

    try:
        sender.connect("127.0.0.1", server.port)
        tracked = lambda seed: simulate_slice("chic", POSES.start, GEOMETRY, SimulationOptions(),  # noqa: E731
                                              np.random.default_rng(seed))
        first = send(tracked(0))
        assert (first["CHICScanPlane"].code, first["CHICScanPlane"].error_name) == (1, "FOLLOWED")
        plane = first["PLANE_0"].matrix
        for _ in range(2):
            held = send(blank_slice())
            assert "PLANE_0" not in held and held["CHICStatus"].error_name != "OK"
            status = held["CHICScanPlane"]
            assert (status.code, status.error_name) == (13, "HELD")
            assert status.status_string == "scan plane held: no accepted pose"
            np.testing.assert_allclose(server.scan_plane.plane, plane, atol=1e-5)   # PLANE_0 is float32
        again = send(tracked(1))
        assert again["CHICScanPlane"].error_name == "FOLLOWED" and "PLANE_0" in again
        assert server.stats.planes_sent == 2
    finally:
        sender.close()
        server.stop()


def summary_lines(stdout: str) -> dict:
    """`chic-track demo --travel`'s summary: mode -> (tracked, slices, pose mm, CRLB mm, pose deg,
    CRLB deg, target mm, CRLB mm), the numbers None when nothing was tracked."""
    found = {}
    summary = stdout.split("\nsummary:\n")[1]
    for m in re.finditer(r"^  (off|transverse|best) +tracked (\d+)/(\d+) \(\d+%\)(.*)$", summary, re.M):
        numbers = [float(v) for v in re.findall(r"\d+\.\d+", m.group(4))]
        found[m.group(1)] = (int(m.group(2)), int(m.group(3)), *(numbers or [None] * 6))
    return found


def test_the_travel_demo_loses_a_fixed_plane_and_keeps_a_following_one():
    """`chic-track demo --travel` through the console script, short: the frame travels 40 mm and tilts
    25 degrees in 16 slices (2.7 mm per slice, within best's 3 mm motion margin)."""
    slices = 16
    done = subprocess.run(chic_track("demo", "--travel", "--slices", str(slices)), capture_output=True, text=True,
                          timeout=900)
    assert done.returncode == 0, done.stdout + done.stderr
    rows = re.findall(r"^ +\d+ +\d+\.\d +\d+\.\d (\S+)", done.stdout, re.M)
    assert len(rows) == 3 * slices
    runs = summary_lines(done.stdout)
    assert set(runs) == {"off", "transverse", "best"}
    off = runs["off"]
    assert off[0] < slices and off[1] == slices                  # it left the measurement range
    assert re.search(r"^  off .*; lost from slice \d+$", done.stdout, re.M)
    for mode in ("transverse", "best"):
        tracked, total, pose_mm, crlb_mm, pose_deg, crlb_deg, target_mm, crlb_target = runs[mode]
        assert tracked == total == slices, mode
        # the estimator's RMS is 0.7-1.05x the bound here, and an RMS of 16 3-D errors stays within
        # 1.5x of its expectation but for a chance far below 1e-6: 2.5x the bound, from the injected noise
        assert pose_mm <= 2.5 * crlb_mm and pose_deg <= 2.5 * crlb_deg and target_mm <= 2.5 * crlb_target, runs[mode]
