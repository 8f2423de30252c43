"""Interop with the OpenIGTLink C++ reference (Debian libopenigtlink-dev + openigtlink-examples).

The session fixture builds Debian's example programs, Testing/cpp/igtl_checker.cxx and our BRP robot
controller Testing/cpp/brp_robot.cxx with CMake into a temporary folder. A missing compiler or library
fails these tests: CI installs them (Testing/install-test-deps.sh).
"""
import json
import os
import re
import socket
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from support import WAIT_S, chic_listening, chic_track, stop, wait_for
from support.peers import Peer

from CHICTracking.Logic.igtl.messages import ImageMessage, StatusMessage, StringMessage, TransformMessage
from CHICTracking.Logic.igtl.transport import IGTLClient, IGTLServer

CPP_DIR = Path(__file__).parent / "cpp"
EXAMPLES = Path("/usr/share/doc/openigtlink-examples/examples")


@pytest.fixture(scope="session")
def cpp_bin(tmp_path_factory):
    build = tmp_path_factory.mktemp("igtl_cpp")
    subprocess.run(["cmake", "-S", str(CPP_DIR), "-B", str(build), "-DCMAKE_BUILD_TYPE=Release",
                    f"-DEXAMPLES_DIR={EXAMPLES}"], check=True, capture_output=True)
    proc = subprocess.run(["make", "-j2"], cwd=build, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return build


def listening_ports(pid) -> set:
    """The TCP ports process `pid` listens on (its own sockets, from /proc: Linux); none once it
    has exited, which it may do between any two of these reads (its /proc entries go with it)."""
    try:
        inodes = set()
        for fd in Path(f"/proc/{pid}/fd").iterdir():
            try:
                target = os.readlink(fd)
            except OSError:   # closed meanwhile
                continue
            if target.startswith("socket:["):
                inodes.add(target[8:-1])
        ports = set()
        for table in ("tcp", "tcp6"):
            for line in Path(f"/proc/{pid}/net/{table}").read_text().splitlines()[1:]:
                fields = line.split()
                if fields[3] == "0A" and fields[9] in inodes:   # LISTEN
                    ports.add(int(fields[1].rsplit(":", 1)[1], 16))
        return ports
    except OSError:   # FileNotFoundError, ProcessLookupError, PermissionError of an exiting process
        return set()


def start_listening(command, attempts=5, timeout=60.0, **popen):
    """Start the reference server `command(port)` on a port of its own. A port the kernel hands out
    (bind to port 0) can be taken again before the server binds it, so a server that could not bind
    (it exits) is started again on another; it is ready once its own socket listens there -- seen
    in /proc, not by a probe connection, which these one-client-at-a-time servers would take as
    their client. Returns (process, port)."""
    for _ in range(attempts):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        proc = subprocess.Popen(command(port), **popen)
        end = time.monotonic() + timeout
        while proc.poll() is None and time.monotonic() < end:
            if port in listening_ports(proc.pid):
                return proc, port
            time.sleep(0.01)
        if proc.poll() is None:
            proc.kill()
            proc.wait()
            raise AssertionError(f"{command(port)[0]} not listening on {port} after {timeout:.0f} s")
        proc.communicate()   # it could not bind: another port
    raise AssertionError(f"{command(0)[0]} could not listen on any of {attempts} ports")


@pytest.fixture
def server():
    got = []
    srv = IGTLServer("127.0.0.1", 0, on_message=lambda conn, received: got.append(received))
    srv.start()
    srv.got = got
    yield srv
    srv.stop()




def expected_checker_ijk_to_ras():
    """The geometry igtl_checker sends: 5x3 pixels, spacing 0.5/0.75/2 mm, i/j turned 30 degrees
    about z, image centre at (10, -20, 30)."""
    a = np.radians(30.0)
    m = np.eye(4)
    m[:3, 0] = np.array([np.cos(a), np.sin(a), 0]) * 0.5
    m[:3, 1] = np.array([-np.sin(a), np.cos(a), 0]) * 0.75
    m[:3, 2] = np.array([0, 0, 1.0]) * 2.0
    m[:3, 3] = np.array([10.0, -20.0, 30.0]) - m[:3, 0] * 2.0 - m[:3, 1] * 1.0
    return m


# -- C++ sends, we decode --------------------------------------------------------------------

def test_checker_messages_decode_with_geometry(cpp_bin, server):
    subprocess.run([str(cpp_bin / "igtl_checker"), "send", "127.0.0.1", str(server.port)],
                   check=True, timeout=20)
    assert wait_for(lambda: len(server.got) == 5)
    by_name = {r.message.device_name: r.message for r in server.got}

    expected = expected_checker_ijk_to_ras()
    pixels = 100.0 * np.arange(3)[:, None] + np.arange(5)[None, :]
    for name in ("CheckerImage", "CheckerImageLPS"):
        img = by_name[name]
        assert img.image.shape == (1, 3, 5)
        np.testing.assert_array_equal(img.image[0], pixels)
        assert img.world_coordinate_system == "ras"
    np.testing.assert_allclose(by_name["CheckerImage"].ijk_to_world_matrix, expected, atol=1e-5)
    lps_as_ras = expected.copy()
    lps_as_ras[0:2, :] *= -1
    np.testing.assert_allclose(by_name["CheckerImageLPS"].ijk_to_world_matrix, lps_as_ras, atol=1e-5)

    np.testing.assert_allclose(by_name["CheckerTransform"].matrix,
                               [[0, -1, 0, 1.5], [1, 0, 0, -2.5], [0, 0, 1, 3.25], [0, 0, 0, 1]])
    status = by_name["CheckerStatus"]
    assert (status.code, status.subcode, status.error_name, status.status_string) == (
        13, -5, "WARMUP", "robot warming up")
    assert by_name["CheckerString"].string == "Grüße ✓"
    for message in by_name.values():
        assert message.timestamp == pytest.approx(1234567890.5, abs=1e-6)


def test_imager_client_images(cpp_bin, server):
    proc = subprocess.run([str(cpp_bin / "ImagerClient"), "127.0.0.1", str(server.port), "1000",
                           str(EXAMPLES / "Imager" / "img")], capture_output=True, timeout=30)
    assert proc.returncode == 0
    assert wait_for(lambda: len(server.got) == 100)
    raws = [np.fromfile(EXAMPLES / "Imager" / "img" / f"igtlTestImage{i + 1}.raw", dtype=np.uint8)
            for i in range(5)]
    expected = np.eye(4)
    expected[:3, 1] = [0, -1, 0]   # its matrix flips j
    expected[:3, 2] = [0, 0, 5]    # 5 mm slice
    expected[:3, 3] = [-127.5, 127.5, 0]   # the centre (origin field) is at RAS 0
    for i, received in enumerate(server.got):
        img = received.message
        assert img.device_name == "ImagerClient"
        assert img.image.shape == (1, 256, 256)
        np.testing.assert_array_equal(img.image.ravel(), raws[i % 5])
        np.testing.assert_allclose(img.ijk_to_world_matrix, expected, atol=1e-6)


def parse_printed_matrices(text):
    blocks = [b for b in text.split("=============") if b.strip()]
    return [np.array([[float(x) for x in row.split(",")] for row in b.strip().splitlines()]) for b in blocks]


def test_tracker_client_transforms(cpp_bin, server):
    proc = subprocess.Popen([str(cpp_bin / "TrackerClient"), "127.0.0.1", str(server.port), "200"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert wait_for(lambda: len(server.got) >= 10)
    finally:
        proc.kill()
    printed = parse_printed_matrices(proc.communicate()[0])
    for received, matrix in zip(server.got[:10], printed, strict=False):
        assert received.message.device_name == "Tracker"
        np.testing.assert_allclose(received.message.matrix, matrix, atol=1e-4, rtol=1e-5)
        assert abs(received.message.timestamp - received.received_time) < 5.0


def test_status_client(cpp_bin, server):
    proc = subprocess.Popen([str(cpp_bin / "StatusClient"), "127.0.0.1", str(server.port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        assert wait_for(lambda: len(server.got) >= 1)
    finally:
        proc.kill()
        proc.wait()
    status = server.got[0].message
    assert (status.device_name, status.code, status.subcode, status.error_name) == ("Device", 1, 128, "OK!")
    assert status.status_string == "This is a test to send status message."


def test_reference_client_slice_tracked_by_serve(cpp_bin, tmp_path):
    """A C++ client sends an oblique 256x256 CHIC slice (geometry as the library takes it: unit
    directions, spacing, centre); serve must track it to the simulator's truth -- a wrong origin
    convention would be off by half the field of view -- and the C++ side decodes the answers."""
    from CHICTracking.Logic.core.simulate import SimulationOptions, simulate_slice, standard_geometry
    from CHICTracking.Logic.core.transforms import exp_so3, pose_difference
    from CHICTracking.Logic.igtl.tracking_server import TrackingServer
    from CHICTracking.Logic.sim.demo import demo_poses
    from CHICTracking.Logic.tracking.pipeline import TrackingPipeline

    shape = (256, 256)
    geometry = standard_geometry(shape=shape, centre_ras=(12.0, -7.0, 30.0),
                                 rotation=exp_so3(np.radians([20.0, -10.0, 35.0])))
    truth = demo_poses(geometry, shape).target
    image = simulate_slice("chic", truth, geometry, SimulationOptions(shape=shape), np.random.default_rng(3))
    raw = tmp_path / "slice.raw"
    image.pixels.astype("<f4").tofile(raw)
    spacing = np.linalg.norm(geometry[:3, :3], axis=0)
    directions = (geometry[:3, :3] / spacing).T.ravel()    # t, s, n
    centre = geometry[:3, :3] @ [(shape[1] - 1) / 2, (shape[0] - 1) / 2, 0.0] + geometry[:3, 3]

    server = TrackingServer(TrackingPipeline(), port=0)
    server.start()
    try:
        proc = subprocess.run([str(cpp_bin / "igtl_checker"), "track", "127.0.0.1", str(server.port), str(raw),
                               str(shape[1]), str(shape[0]),
                               *(f"{x:.9g}" for x in (*spacing, *directions, *centre))],
                              capture_output=True, text=True, timeout=30)
    finally:
        server.stop()
    assert proc.returncode == 0, proc.stderr
    answers = {m["name"]: m for m in map(json.loads, proc.stdout.splitlines())}
    assert answers["CHICStatus"]["code"] == 1 and answers["CHICStatus"]["crc_ok"]
    pose = np.array(answers["FiducialToScanner"]["matrix"]).reshape(4, 4)
    error = pose_difference(pose, truth)
    err_mm, err_deg = error.distance_mm, error.angle_deg
    assert err_mm < 0.3 and err_deg < 0.5


# -- we send, C++ decodes ----------------------------------------------------------------------

def run_checker_receiver(cpp_bin, count, messages):
    proc, port = start_listening(lambda port: [str(cpp_bin / "igtl_checker"), "receive", str(port), str(count)],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert json.loads(proc.stdout.readline()) == {"listening": port}
        client = IGTLClient()
        client.connect("127.0.0.1", port)
        for message in messages:
            assert client.send(message)
        out, err = proc.communicate(timeout=60)
        client.close()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    return [json.loads(line) for line in out.splitlines()]


def test_our_messages_decoded_by_reference(cpp_bin):
    ijk_to_ras = expected_checker_ijk_to_ras()
    pixels = np.arange(15, dtype=np.float32).reshape(3, 5) * 1.5
    matrix = np.array([[0, 0, 1, 5.5], [0, 1, 0, -6.0], [-1, 0, 0, 7.25], [0, 0, 0, 1]])
    messages = [
        ImageMessage(pixels, ijk_to_world_matrix=ijk_to_ras, device_name="Slice", timestamp=1700000000.25),
        TransformMessage(matrix, device_name="FiducialToScanner", timestamp=1700000001.5),
        StatusMessage(5, 42, "QUALITY", "pose refused: rms 0.9 mm", device_name="CHICStatus"),
        StringMessage("Grüße ✓", device_name="CMD_0001"),
    ]
    image, transform, status, string = run_checker_receiver(cpp_bin, 4, messages)
    assert all(m["crc_ok"] and m["version"] == 1 for m in (image, transform, status, string))

    assert image["name"] == "Slice" and image["size"] == [5, 3, 1]
    assert image["timestamp"] == pytest.approx(1700000000.25, abs=1e-5)
    np.testing.assert_allclose(image["spacing"], [0.5, 0.75, 2.0], rtol=1e-6)
    np.testing.assert_allclose(image["origin"], [10.0, -20.0, 30.0], atol=1e-5)   # the centre
    normals = np.array(image["normals"]).reshape(3, 3)   # rows i, columns t, s, n
    np.testing.assert_allclose(normals, ijk_to_ras[:3, :3] / [0.5, 0.75, 2.0], atol=1e-6)
    assert image["scalar_type"] == 10 and image["coordinate"] == 1
    assert image["pixel_sum"] == pytest.approx(pixels.sum())
    assert image["pixel_weighted_sum"] == pytest.approx((pixels.ravel() * np.arange(1, 16)).sum())

    np.testing.assert_allclose(np.array(transform["matrix"]).reshape(4, 4), matrix, atol=1e-6)
    assert transform["name"] == "FiducialToScanner"
    assert (status["code"], status["subcode"], status["error_name"], status["status"]) == (
        5, 42, "QUALITY", "pose refused: rms 0.9 mm")
    assert string["encoding"] == 106 and string["string"] == "Grüße ✓"


def test_reference_receive_server_prints_our_messages(cpp_bin):
    proc, port = start_listening(lambda port: [str(cpp_bin / "ReceiveServer"), str(port)],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    printed = {"out": [], "err": []}
    readers = [threading.Thread(target=lambda name, stream: printed[name].extend(stream), args=(name, stream),
                                daemon=True) for name, stream in (("out", proc.stdout), ("err", proc.stderr))]
    for reader in readers:
        reader.start()
    try:
        client = IGTLClient()
        client.connect("127.0.0.1", port)
        m = np.eye(4)
        m[:3, 3] = [1.25, -2.5, 4.0]
        client.send(TransformMessage(m, device_name="Correction"))
        client.send(ImageMessage(np.zeros((4, 6), np.float32), np.diag([0.5, 0.5, 2.0, 1.0]),
                                 device_name="Slice"))
        client.send(StatusMessage(1, 0, "OK", "tracked", device_name="CHICStatus"))
        # the last message sent is the last printed (one connection, in order)
        assert wait_for(lambda: " Status    : tracked" in "".join(printed["out"] + printed["err"])), printed
        client.close()
    finally:
        proc.kill()
        proc.wait()
        for reader in readers:
            reader.join(timeout=5)
    out, err = "".join(printed["out"]), "".join(printed["err"])
    text = out + err
    assert "Receiving TRANSFORM data type." in text
    (printed,) = parse_printed_matrices(out)
    np.testing.assert_allclose(printed, m, atol=1e-6)
    assert "Dimensions            : (6, 4, 1)" in text
    assert "Spacing               : (0.5, 0.5, 2)" in text
    assert " Code      : 1" in text and " Status    : tracked" in text


def test_reference_string_echo_server(cpp_bin):
    proc, port = start_listening(lambda port: [str(cpp_bin / "StringEchoServer"), str(port)],
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        client = IGTLClient()
        client.connect("127.0.0.1", port)
        client.send(StringMessage("START_UP ✓", device_name="CMD_0001"))
        echo = client.receive(timeout=WAIT_S)
        client.close()
    finally:
        proc.kill()
        proc.wait()
    assert echo is not None
    assert echo.message.device_name == "StringEchoServer"
    assert echo.message.string == "START_UP ✓"


# -- a BRP robot controller of our own on the C++ library (Testing/cpp/brp_robot.cxx) ------------

class CppRobot:
    """brp_robot as a process, on a port it chose: every line it prints (the messages it received
    and sent, its own events), each with the time the test read it."""

    def __init__(self, cpp_bin, *options):
        self.proc = subprocess.Popen([str(cpp_bin / "brp_robot"), "0", *options],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        banner = self.proc.stdout.readline().split()
        if banner[:1] != ["listening"]:
            self.proc.kill()
            raise AssertionError(f"brp_robot: {banner} {self.proc.communicate()[1]}")
        self.port = int(banner[1])
        self.timed = []
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self):
        for line in self.proc.stdout:
            self.timed.append((time.monotonic(), line.rstrip("\n")))

    @property
    def lines(self) -> list:
        return [line for _, line in list(self.timed)]

    def matching(self, pattern) -> list:
        return [m for m in (re.fullmatch(pattern, s) for s in self.lines) if m]

    def first_read(self, pattern) -> float:
        """When the test read the first line matching `pattern`."""
        return next(t for t, line in list(self.timed) if re.fullmatch(pattern, line))

    def commands(self) -> list:
        return [m.group(1) for m in self.matching(r"recv STRING CMD_\d+ (\S+)")]

    def start_ups(self) -> list:
        """Its "start-up <n>" lines: one per START_UP it took."""
        return [m.group(0) for m in self.matching(r"start-up \d+")]

    def acked_npos(self) -> list:
        acks = {m.group(1) for m in self.matching(r"send TRANSFORM ACK_(\d+) .*")}
        return [m.group(1) for m in self.matching(r"recv TRANSFORM NPOS_(\d+) .*") if m.group(1) in acks]

    def tail(self, n=40) -> str:
        return "\n".join(self.lines[-n:])

    def stop(self) -> None:
        """Wait for it to exit -- it does when the navigation closes the link -- or kill it after a minute."""
        try:
            self.proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self.reader.join(timeout=5)

    def assert_exited_cleanly(self) -> None:
        assert self.proc.returncode == 0, self.proc.stderr.read()
        assert self.lines[0] == "connected" and self.lines[-1] == "closed", self.tail()


def first_index(log, pattern, start=0) -> int:
    for i in range(start, len(log)):
        if re.fullmatch(pattern, log[i]):
            return i
    raise AssertionError(f"no line matching {pattern!r} after line {start}:\n" + "\n".join(log[start:start + 40]))


def assert_nothing_ignored(log):
    """Nothing the navigation sent was out of place for the robot (see brp_robot.cxx)."""
    assert not [s for s in log if s.startswith(("ignored", "send-failed")) or s.endswith("crc-error")], \
        "\n".join(log)


def test_serve_brp_session_with_cpp_brp_robot(cpp_bin):
    """serve's BRP session against brp_robot, a robot controller written on the C++ library that
    acknowledges late (300 ms) and completes later still (500 ms), in place at once (no travel):
    the whole workflow in the robot's order, each command only after the previous phase's
    completion, the position polls answered, then NPOS answered by ACKs. The slices show the
    fiducial standing still (the C++ robot has no motion model)."""
    from CHICTracking.Logic.core.simulate import standard_geometry
    from CHICTracking.Logic.igtl.brp_procedure import Pace
    from CHICTracking.Logic.igtl.brp_session import BRPSettings
    from CHICTracking.Logic.igtl.robot_link import RobotLinkSpec
    from CHICTracking.Logic.igtl.tracking_server import TrackingServer
    from CHICTracking.Logic.sim.demo import demo_poses
    from CHICTracking.Logic.sim.scanner_sim import ScannerSim, Trajectory
    from CHICTracking.Logic.tracking.pipeline import TrackingPipeline

    geometry = standard_geometry()
    poses = demo_poses(geometry)
    robot = CppRobot(cpp_bin, "--ack-delay-ms", "300", "--completion-delay-ms", "500")
    server = operator = scanner = feeder = None
    try:
        server = TrackingServer(TrackingPipeline(), port=0,
                                robot=RobotLinkSpec("brp", "127.0.0.1", robot.port, BRPSettings(pace=Pace.AUTO)))
        link = server.robot
        server.start()
        operator = IGTLClient(queue_size=4096)
        operator.connect("127.0.0.1", server.port)
        assert operator.send(TransformMessage(poses.target, device_name="TargetToScanner"))
        scanner = ScannerSim("127.0.0.1", server.port, rate_hz=20.0, geometry=geometry,
                             trajectory=Trajectory(poses.start, 0.0, 0.0))
        scanner.connect()
        feeder = threading.Thread(target=scanner.run, kwargs={"duration_s": 60.0}, daemon=True)
        feeder.start()
        assert wait_for(lambda: len(robot.acked_npos()) >= 3, 60.0), robot.tail() + f"\nfaults: {link.faults}"
        assert link.phase == "MOVE_TO_TARGET"
        assert link.faults == []
        assert wait_for(lambda: link.stats.npos_acked >= 3)   # the robot prints an ACK as it sends it
        np.testing.assert_allclose(link.reachable_target, poses.target, atol=1e-3)
    finally:
        if scanner is not None:
            scanner.stop()
            if feeder is not None:
                feeder.join(timeout=10)
            scanner.close()
        if operator is not None:
            operator.close()
        if server is not None:
            server.stop()
        robot.stop()
    robot.assert_exited_cleanly()
    log = robot.lines

    assert robot.commands() == ["START_UP", "CALIBRATION", "PLANNING", "TARGETING", "MOVE_TO_TARGET"]
    done = -1
    # (what serve sends, what completes it on the robot's side), in order; a command's first
    # appearance must come after the previous step's completion
    steps = [(r"recv STRING CMD_(\d+) START_UP", r"send STATUS START_UP 1"),
             (r"recv STRING CMD_(\d+) CALIBRATION", r"send STATUS CURRENT_STATUS 1 CALIBRATION"),
             (r"recv TRANSFORM CLB_(\d+) rigid .*", r"send STATUS CALIBRATION 1"),
             (r"recv STRING CMD_(\d+) PLANNING", r"send STATUS CURRENT_STATUS 1 PLANNING"),
             (r"recv STRING CMD_(\d+) TARGETING", r"send STATUS TARGETING 1"),
             (r"recv TRANSFORM TGT_(\d+) rigid .*", r"send STATUS TARGET 1"),
             (r"recv STRING CMD_(\d+) MOVE_TO_TARGET", r"send STATUS MOVE_TO_TARGET 1")]
    for sent, completion in steps:
        at = first_index(log, sent)
        assert at > done, f"{log[at]!r} (line {at}) before the previous step completed (line {done})"
        ident = re.fullmatch(sent, log[at]).group(1)
        acked = first_index(log, rf"send (STRING|TRANSFORM) ACK_{ident} .*", at)
        done = first_index(log, completion, acked)
    assert first_index(log, r"send TRANSFORM REACHABLE_TARGET rigid .*", first_index(log, r"send STATUS TARGET 1")) < \
        first_index(log, r"recv STRING CMD_\d+ MOVE_TO_TARGET")
    npos = [i for i, s in enumerate(log) if s.startswith("recv TRANSFORM NPOS_")]
    assert len(npos) >= 3 and npos[0] > done
    for i in npos[:3]:
        ident = re.fullmatch(r"recv TRANSFORM NPOS_(\d+) .*", log[i]).group(1)
        first_index(log, rf"send TRANSFORM ACK_{ident} rigid .*", i)
    # polled while it could be travelling, answered with where it is and whether it is in place
    polled = first_index(log, r"recv STRING CURRENT_POSITION CURRENT_POSITION")
    assert first_index(log, r"send STRING IS_IN_TARGETING_POS 1", polled) > polled
    assert robot.start_ups() == ["start-up 1"]
    assert_nothing_ignored(log)


# scanner-sim images the fiducial standing still at the target it sends, and the C++ robot has no
# motion model: every correction is within the deadband (tracking.deadband), so without it every pose
# goes out as NPOS (these tests are about the phases and the NPOS exchange, not the loop)
NO_DEADBAND = ("--deadband-sigma", "0", "--min-step-mm", "0", "--min-step-deg", "0")


def start_serve(tmp_path, *options):
    """`chic-track serve` on a port it chose, without the deadband (`NO_DEADBAND`), logging at info to
    a file; (process, port, log path)."""
    log = tmp_path / "serve.log"
    with open(log, "w") as err:
        proc, ports = chic_listening("serve", "--listen", "127.0.0.1:0", "--log-level", "info", *NO_DEADBAND,
                                     *options, log=log,
                                     stdout=subprocess.PIPE, stderr=err, text=True)
    return proc, ports["igtl"], log


def start_scanner(port, tmp_path):
    """`chic-track scanner-sim` sending its base pose as the target, then slices of the fiducial
    standing still there (5 a second, until it is ended)."""
    with open(tmp_path / "scanner.log", "w") as err:
        return subprocess.Popen(chic_track("scanner-sim", "--connect", f"127.0.0.1:{port}", "--target",
                                           "--amplitude-mm", "0", "--amplitude-deg", "0", "--duration", "600"),
                                stdout=subprocess.DEVNULL, stderr=err)


def end(proc):
    """SIGTERM, then what it printed on stdout."""
    return stop(proc)[0]


def link_reports(peer, code=None) -> list:
    return [m for m in peer.named("CHICRobotLink") if code is None or m.code == code]


def awaiting(peer, phase, timeout=60.0):
    """Wait for CHICRobotLink to say the procedure awaits the operator's `phase`."""
    def said():
        return any(m.error_name == "AWAITING_OPERATOR" and m.status_string.startswith(f"awaiting operator: {phase} ")
                   for m in link_reports(peer))
    assert wait_for(said, timeout), [(m.code, m.error_name, m.status_string) for m in link_reports(peer)]


def test_cli_serve_auto_pace_waits_for_a_travelling_cpp_robot(cpp_bin, tmp_path):
    """`chic-track serve --protocol brp --brp-pace auto` against brp_robot --travel-ms 3000: the
    MOVE_TO_TARGET sent as soon as the target is taken finds the robot travelling (13 NOT_READY,
    the robot stands still); serve goes back to TARGETING (the travel resumes), asks
    MOVE_TO_TARGET again once the robot says it is in place, and NPOS flow and are acknowledged
    -- one START_UP in all, no fault."""
    from CHICTracking.Logic.core.simulate import standard_geometry
    from CHICTracking.Logic.sim.demo import demo_poses

    shape = (160, 160)   # scanner-sim's default slice, whose base pose it sends as the target
    target = demo_poses(standard_geometry(shape=shape), shape).target
    robot = CppRobot(cpp_bin, "--ack-delay-ms", "300", "--completion-delay-ms", "500", "--travel-ms", "3000")
    serve = scanner = watcher = None
    try:
        serve, port, serve_log = start_serve(tmp_path, "--robot", f"127.0.0.1:{robot.port}", "--protocol", "brp",
                                             "--brp-pace", "auto")
        watcher = Peer(port)
        scanner = start_scanner(port, tmp_path)
        assert wait_for(lambda: len(robot.acked_npos()) >= 3, 120.0), robot.tail()
        end(scanner)
        out = end(serve)
    finally:
        for proc in (scanner, serve):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait()
        if watcher is not None:
            watcher.close()
        robot.stop()
    assert serve.returncode == 0, out
    robot.assert_exited_cleanly()
    log = robot.lines

    moves = [m.group(1) for m in robot.matching(r"recv STRING CMD_(\d+) MOVE_TO_TARGET")]
    assert len(moves) >= 2, log
    early = first_index(log, rf"send STRING ACK_{moves[0]} MOVE_TO_TARGET")
    refused = first_index(log, r"send STATUS MOVE_TO_TARGET 13 NOT_IN_POSITION .*", early)
    stopped = first_index(log, r"travel stopped in MOVE_TO_TARGET .*")
    again = first_index(log, r"recv STRING CMD_\d+ TARGETING", refused)
    resumed = first_index(log, r"travel resumed .*", again)
    arrived = first_index(log, r"travel arrived .*", resumed)
    taken = first_index(log, rf"send STRING ACK_{moves[-1]} MOVE_TO_TARGET", arrived)
    inserted = first_index(log, r"send STATUS MOVE_TO_TARGET 1", taken)
    assert stopped < refused
    # no MOVE_TO_TARGET while the robot was standing still in it, none before TARGETING again
    assert not [i for i in range(refused, again) if re.fullmatch(r"recv STRING CMD_\d+ MOVE_TO_TARGET", log[i])]
    npos = [i for i, s in enumerate(log) if s.startswith("recv TRANSFORM NPOS_")]
    assert npos and npos[0] > inserted

    assert robot.commands().count("START_UP") == 1 and robot.start_ups() == ["start-up 1"]
    assert "START_UP sent 1" in out
    acked = int(re.search(r"NPOS sent \d+, acked (\d+)", out).group(1))
    assert acked >= 3, out
    assert link_reports(watcher, 2) == [] and "BRP FAULT" not in serve_log.read_text()
    reachable = watcher.named("REACHABLE_TARGET")
    assert reachable, [m.device_name for m in watcher.messages]
    np.testing.assert_allclose(reachable[-1].matrix, target, atol=1e-3)
    assert_nothing_ignored(log)


def test_cli_serve_operator_pace_gates_every_motion_phase(cpp_bin, tmp_path):
    """`chic-track serve --protocol brp` in the default operator pace, with `--db`: nothing at all
    reaches the robot before an operator's START_UP, though poses and the target are there; a peer
    without the operator role is refused (STATUS CHIC_OPERATOR 5) and the robot hears nothing of
    it; START_UP, TARGETING and MOVE_TO_TARGET each reach the robot only after the operator
    approved them, when CHICRobotLink said it awaited them; NPOS follow. The operator's
    RETRACT_NEEDLE is passed on: refused by the robot before the insertion (reported, no fault),
    taken during it. `history --audit` lists the three approvals and the refusal."""
    db = tmp_path / "serve.sqlite"
    robot = CppRobot(cpp_bin, "--ack-delay-ms", "300", "--completion-delay-ms", "500")
    serve = scanner = operator = intruder = None
    approved_at = {}

    def approve(phase, robot_had):
        """Approve `phase` once serve awaits it; by then the robot had the commands `robot_had`."""
        awaiting(operator, phase)
        assert wait_for(lambda: robot.commands() == robot_had, 30.0), robot.tail()
        assert not robot.matching(r"recv TRANSFORM NPOS_.*"), robot.tail()
        before = len(operator.named("CHIC_OPERATOR"))
        approved_at[phase] = time.monotonic()
        operator.send(StringMessage(phase, device_name="CHIC_OPERATOR"))
        answer = operator.wait("CHIC_OPERATOR", count=before + 1)
        assert (answer.code, answer.error_name) == (1, phase), answer.status_string

    def retract(robot_code):
        """RETRACT_NEEDLE from the operator: passed on; the robot answers `robot_code`, reported."""
        before = len(operator.named("CHIC_OPERATOR"))
        operator.send(StringMessage("RETRACT_NEEDLE", device_name="CHIC_OPERATOR"))
        answer = operator.wait("CHIC_OPERATOR", count=before + 1)
        assert (answer.code, answer.error_name) == (1, "RETRACT_NEEDLE"), answer.status_string
        assert wait_for(lambda: any(m.error_name == "RETRACT_NEEDLE" and m.code == robot_code
                                    for m in link_reports(operator)), 30.0), \
            [(m.code, m.error_name, m.status_string) for m in link_reports(operator)]
        assert wait_for(lambda: robot.matching(rf"send STATUS RETRACT_NEEDLE {robot_code}( .*)?")), robot.tail()

    try:
        serve, port, _ = start_serve(tmp_path, "--robot", f"127.0.0.1:{robot.port}", "--protocol", "brp",
                                     "--db", str(db), "--operator-from", "127.0.0.1/32", "--client", "127.0.0.0/8")
        operator, intruder = Peer(port, "127.0.0.1"), Peer(port, "127.0.0.2")
        scanner = start_scanner(port, tmp_path)
        awaiting(operator, "START_UP")
        # everything CALIBRATION and TARGETING need is there: tracked poses and the target
        operator.wait("FiducialToScanner", count=3, timeout=60.0)
        assert wait_for(lambda: any(m.status_string.startswith("target owned by")
                                    for m in operator.named("CHICTarget")), 30.0)
        intruder.send(StringMessage("START_UP", device_name="CHIC_OPERATOR"))
        refusal = intruder.wait("CHIC_OPERATOR")
        assert (refusal.code, refusal.error_name) == (5, "NOT_PERMITTED"), refusal.status_string
        assert wait_for(lambda: robot.lines[:1] == ["connected"], 30.0)
        assert robot.lines == ["connected"]

        approve("START_UP", [])
        # PLANNING and CALIBRATION (no motion) follow on their own
        awaiting(operator, "TARGETING")
        retract(13)   # nothing inserted yet
        approve("TARGETING", ["START_UP", "CALIBRATION", "PLANNING"])
        approve("MOVE_TO_TARGET", ["START_UP", "CALIBRATION", "PLANNING", "TARGETING"])
        assert wait_for(lambda: len(robot.acked_npos()) >= 3, 60.0), robot.tail()
        retract(1)
        end(scanner)
        out = end(serve)
    finally:
        for proc in (scanner, serve):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait()
        for peer in (operator, intruder):
            if peer is not None:
                peer.close()
        robot.stop()
    assert serve.returncode == 0, out
    robot.assert_exited_cleanly()
    log = robot.lines
    assert robot.commands() == ["START_UP", "CALIBRATION", "PLANNING", "TARGETING", "MOVE_TO_TARGET"]
    for phase, at in approved_at.items():
        assert robot.first_read(rf"recv STRING CMD_\d+ {phase}") > at, phase
    assert robot.first_read(r"recv TRANSFORM TGT_\d+ .*") > approved_at["TARGETING"]
    assert first_index(log, r"recv TRANSFORM NPOS_\d+ .*") > first_index(log, r"send STATUS MOVE_TO_TARGET 1")
    assert robot.start_ups() == ["start-up 1"]
    assert_nothing_ignored(log)
    assert link_reports(operator, 2) == []

    history = subprocess.run(chic_track("history", "--db", str(db), "--audit", "--json"),
                             capture_output=True, text=True, timeout=60)
    assert history.returncode == 0, history.stderr
    rows = [row for row in map(json.loads, history.stdout.splitlines()) if row["action"] == "operator"]
    approvals = [row for row in rows if row["outcome"] == "approved" and row["identity"] != "RETRACT_NEEDLE"]
    assert [row["identity"] for row in approvals] == ["START_UP", "TARGETING", "MOVE_TO_TARGET"], rows
    for row in approvals:
        assert f"approved {row['identity']}" in row["reason"] and row["peer"].startswith("127.0.0.1:"), row
    (refused,) = [row for row in rows if row["outcome"] == "refused"]
    assert refused["identity"] == "START_UP" and refused["peer"] == intruder.address, refused
    assert "NOT_PERMITTED" in refused["reason"] and "operator role" in refused["reason"], refused
