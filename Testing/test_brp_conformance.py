"""`robot-sim --protocol brp` against the sequences of the public reference navigation tests
(ProstateBRP/CommunicationTest `NavigationTestSimulator`, tests 1-9), over a real socket.

Like the reference, every reply is read strictly in sequence, and each one's type, device name,
content or code is checked before the next is read, with the reference's timeouts: Short 1 s (the
ACK of START_UP), Medium 10 s (other ACKs, transform ACKs, TRANSFORM TARGET), Long 5 s
(CURRENT_STATUS and the phase's STATUS). Unlike the reference, echoed matrices are compared with
what was sent. Then what the reference does not test: NPOS and its ACKs, the CURRENT_POSITION poll,
nothing unsolicited on connect, the robot's own halt, and the command-line options.
"""
import itertools
import subprocess
import time

import numpy as np
import pytest
from support import chic_listening, rigid_about, stop, wait_for

from CHICTracking.Logic.cli.main import main
from CHICTracking.Logic.core.simulate import standard_geometry
from CHICTracking.Logic.core.transforms import pose_difference
from CHICTracking.Logic.igtl.messages import StringMessage, TransformMessage
from CHICTracking.Logic.igtl.transport import IGTLClient, IGTLServer
from CHICTracking.Logic.sim.demo import demo_poses
from CHICTracking.Logic.sim.robot_sim import RobotSim, RobotSimConfig
from CHICTracking.Logic.sim.scanner_sim import ScannerSim

SHORT, MEDIUM, LONG = 1.0, 10.0, 5.0          # the reference navigation's timeouts, seconds
OK, CONFIG_ERROR, NOT_READY = 1, 10, 13
START = demo_poses(standard_geometry()).start
IDENTITY = np.eye(4)
# The target of reference tests 6 and 7 (mm, RAS); 5000 mm along S is test 5's unreachable one.
MOVE_TARGET = rigid_about([0, 0, 1], 0.0, [20.0, 40.0, 50.0])
OUT_OF_RANGE = rigid_about([0, 0, 1], 0.0, [0.0, 0.0, 5000.0])
# Small delays keep the tests fast; the reference timeouts above stay as they are.
FAST = {"ack_delay_s": 0.02, "completion_delay_s": 0.05, "move_s": 0.3, "report_period_s": 0.05, "travel_s": 0.0}
QUIET_S = 0.3                                  # "nothing more arrives": a wait this long, then none


class Navigation:
    """The navigation side as the reference plays it: send, then read each reply in turn."""

    def __init__(self, port):
        self.client = IGTLClient(queue_size=4096)
        self.client.connect("127.0.0.1", port)
        self._ids = itertools.count(1)

    def next_id(self) -> str:
        return f"{next(self._ids):04d}"

    def read(self, timeout):
        received = self.client.receive(timeout)
        assert received is not None, f"no message within {timeout} s"
        return received.message

    def string(self, name, text, timeout):
        m = self.read(timeout)
        assert (m.message_type, m.device_name) == ("STRING", name) and m.string == text

    def status(self, name, code, timeout, error_name=None):
        m = self.read(timeout)
        assert (m.message_type, m.device_name, m.code) == ("STATUS", name, code), (m.message_type, m.device_name,
                                                                                   getattr(m, "code", None))
        if error_name is not None:
            assert m.error_name == error_name and m.subcode == 0
        return m

    def transform(self, name, timeout, matrix=None):
        m = self.read(timeout)
        assert (m.message_type, m.device_name) == ("TRANSFORM", name)
        if matrix is not None:   # a TRANSFORM carries the upper 3 rows only
            assert np.allclose(np.asarray(m.matrix)[:3], np.asarray(matrix)[:3], atol=1e-4)
        return m

    def quiet(self):
        received = self.client.receive(QUIET_S)
        assert received is None, f"unexpected {received.message.message_type} {received.message.device_name}"

    def command(self, phase, ack_timeout=MEDIUM):
        """CMD -> ACK echoing the phase -> CURRENT_STATUS code 1 naming it (status string empty)."""
        ident = self.next_id()
        self.client.send(StringMessage(phase, device_name=f"CMD_{ident}"))
        self.string(f"ACK_{ident}", phase, ack_timeout)
        assert self.status("CURRENT_STATUS", OK, LONG, error_name=phase).status_string == ""

    def transfer(self, prefix, matrix):
        """CLB/TGT -> TRANSFORM ACK echoing the matrix."""
        ident = self.next_id()
        self.client.send(TransformMessage(matrix, device_name=f"{prefix}_{ident}"))
        self.transform(f"ACK_{ident}", MEDIUM, matrix)

    def start_up(self):
        self.command("START_UP", ack_timeout=SHORT)
        self.status("START_UP", OK, LONG)

    def calibrate(self, matrix=IDENTITY):
        self.command("PLANNING")
        self.command("CALIBRATION")
        self.transfer("CLB", matrix)
        self.status("CALIBRATION", OK, LONG)

    def target(self, matrix):
        self.command("TARGETING")
        self.status("TARGETING", OK, LONG)
        self.transfer("TGT", matrix)
        self.status("TARGET", OK, LONG)
        self.transform("TARGET", MEDIUM, matrix)

    def move(self):
        """MOVE_TO_TARGET to arrival; the CURRENT_POSITIONs received while it moved."""
        self.command("MOVE_TO_TARGET")
        positions = []
        while True:
            m = self.read(LONG)
            if m.message_type != "TRANSFORM":
                break
            assert m.device_name == "CURRENT_POSITION"
            positions.append(np.array(m.matrix))
        assert (m.message_type, m.device_name, m.code) == ("STATUS", "MOVE_TO_TARGET", OK)
        last = self.transform("CURRENT_POSITION", MEDIUM)
        return positions, np.array(last.matrix)

    def halt(self, phase):
        self.command(phase)
        self.status(phase, OK, LONG)

    def close(self):
        self.client.close()


@pytest.fixture
def brp():
    """brp(**config) -> (robot, navigation): a started BRP robot-sim (FAST delays unless told)
    and a connected navigation."""
    made = []

    def make(fast=True, **config):
        settings = {**FAST, **config} if fast else config
        robot = RobotSim(START, port=0, config=RobotSimConfig(protocol="brp", **settings))
        robot.start()
        navigation = Navigation(robot.port)
        made.append((robot, navigation))
        return robot, navigation

    yield make
    for robot, navigation in made:
        navigation.close()
        robot.stop()


def test_nothing_is_sent_on_connect(brp):
    robot, nav = brp()
    assert wait_for(lambda: robot.events_of("connect"))
    assert nav.client.receive(0.5) is None


def test_normal_operation(brp):
    """Reference test 1."""
    robot, nav = brp()
    nav.start_up()
    nav.calibrate()
    nav.target(IDENTITY)
    positions, last = nav.move()
    assert len(positions) >= 2 and not np.allclose(positions[0], START, atol=1e-3)
    assert np.allclose(last, robot.pose, atol=1e-4) and np.allclose(positions[-1], last, atol=1e-4)
    assert robot.moves == 1 and not robot.moving
    for phase in ("MANUAL", "STOP", "EMERGENCY"):
        nav.halt(phase)
    nav.quiet()


def test_default_delays_keep_the_order(brp):
    """Reference test 1 with the default delays (a few hundred ms): the same sequence, each ACK
    no sooner than its delay."""
    robot, nav = brp(fast=False, travel_s=0.0)
    config = robot.config
    sent = time.monotonic()
    nav.start_up()
    assert time.monotonic() - sent >= config.ack_delay_s + config.completion_delay_s - 0.01
    nav.calibrate()
    nav.target(IDENTITY)
    positions, _ = nav.move()
    assert len(positions) >= round(config.move_s / config.report_period_s) - 1
    sent = time.monotonic()
    nav.halt("STOP")
    assert time.monotonic() - sent >= config.ack_delay_s + config.completion_delay_s - 0.01
    nav.quiet()


def test_start_up_not_ready(brp):
    """Reference test 2."""
    _, nav = brp(start_up_not_ready=True)
    nav.command("START_UP", ack_timeout=SHORT)
    nav.status("START_UP", NOT_READY, LONG)
    nav.quiet()


def test_invalid_calibration_matrix_is_a_configuration_error(brp):
    """Reference test 3: a calibration of all 1.0 is echoed, then refused with 10."""
    robot, nav = brp()
    nav.start_up()
    nav.command("PLANNING", ack_timeout=SHORT)
    nav.command("CALIBRATION", ack_timeout=SHORT)
    nav.transfer("CLB", np.ones((4, 4)))
    assert "calibration" in nav.status("CALIBRATION", CONFIG_ERROR, LONG).status_string
    assert robot.calibration is None
    nav.command("TARGETING")                       # and the robot is still uncalibrated
    nav.status("TARGETING", NOT_READY, LONG)


def test_targeting_without_calibration_is_not_ready(brp):
    """Reference test 4: CALIBRATION entered, no CLB sent."""
    _, nav = brp()
    nav.start_up()
    nav.command("PLANNING", ack_timeout=SHORT)
    nav.command("CALIBRATION", ack_timeout=SHORT)
    nav.command("TARGETING", ack_timeout=SHORT)
    nav.status("TARGETING", NOT_READY, LONG)
    nav.quiet()


def test_target_out_of_range_is_a_configuration_error(brp):
    """Reference test 5 (z = 5000 mm): refused with 10, no reachable target, nothing to move to."""
    _, nav = brp()
    nav.start_up()
    nav.calibrate()
    nav.command("TARGETING")
    nav.status("TARGETING", OK, LONG)
    nav.transfer("TGT", OUT_OF_RANGE)
    nav.status("TARGET", CONFIG_ERROR, LONG)
    nav.quiet()
    nav.command("MOVE_TO_TARGET")
    nav.status("MOVE_TO_TARGET", NOT_READY, MEDIUM)


@pytest.mark.parametrize("phase", ["STOP", "EMERGENCY"])
def test_halt_during_move(brp, phase):
    """Reference tests 6 and 7: after the 6th CURRENT_POSITION of the move, STOP (EMERGENCY); its
    ACK comes before any STATUS, then CURRENT_STATUS naming it, then its STATUS 1 -- and the robot
    has stopped where it was. The move is long, so that it cannot end before the halt arrives."""
    robot, nav = brp(move_s=30.0)
    nav.start_up()
    nav.calibrate()
    nav.target(MOVE_TARGET)
    nav.command("MOVE_TO_TARGET")
    for _ in range(6):
        nav.transform("CURRENT_POSITION", LONG)
    ident = nav.next_id()
    nav.client.send(StringMessage(phase, device_name=f"CMD_{ident}"))
    while True:
        m = nav.read(MEDIUM)
        if m.message_type != "TRANSFORM":
            break
        assert m.device_name == "CURRENT_POSITION"   # reports already on their way
    assert (m.message_type, m.device_name) == ("STRING", f"ACK_{ident}") and m.string == phase
    nav.status("CURRENT_STATUS", OK, LONG, error_name=phase)
    nav.status(phase, OK, LONG)
    nav.quiet()
    assert not robot.moving and robot.moves == 0 and robot.events_of("stopped")
    assert robot.target is None and robot.phase == phase


def test_move_without_target_is_not_ready(brp):
    """Reference test 8: a calibrated robot without a target refuses with 13, then reports where it is."""
    robot, nav = brp()
    nav.start_up()
    nav.calibrate()
    nav.command("TARGETING")
    nav.status("TARGETING", OK, LONG)
    nav.command("MOVE_TO_TARGET")
    nav.status("MOVE_TO_TARGET", NOT_READY, MEDIUM)
    nav.transform("CURRENT_POSITION", MEDIUM, START)
    assert robot.moves == 0


def test_move_after_manual_needs_a_new_target(brp):
    """Reference test 9: after a move and MANUAL, an accidental MOVE_TO_TARGET is refused with 13
    and the robot stays where it is."""
    robot, nav = brp()
    nav.start_up()
    nav.calibrate()
    nav.target(IDENTITY)
    _, arrived = nav.move()
    nav.halt("MANUAL")
    nav.command("MOVE_TO_TARGET")
    nav.status("MOVE_TO_TARGET", NOT_READY, MEDIUM)
    nav.transform("CURRENT_POSITION", MEDIUM, arrived)
    nav.quiet()
    assert robot.moves == 1


def _at_target(nav, target=MOVE_TARGET):
    nav.start_up()
    nav.calibrate()
    nav.target(target)
    nav.move()


def test_npos_is_acknowledged_with_its_matrix_and_moves_the_robot(brp):
    robot, nav = brp()
    _at_target(nav)
    measured = MOVE_TARGET @ rigid_about([1, 0, 0], 0.5, [0.4, -0.3, 0.2])
    assert wait_for(lambda: time.time() > robot.last_move_time + robot.config.settle_s)
    before = robot.pose.copy()
    nav.client.send(TransformMessage(measured, device_name="NPOS_0100", timestamp=time.time()))
    nav.transform("ACK_0100", MEDIUM, measured)
    moved = nav.transform("CURRENT_POSITION", MEDIUM)
    assert robot.moves == 2 and np.allclose(moved.matrix, robot.pose, atol=1e-4)
    assert not np.allclose(before, robot.pose, atol=1e-3)
    # measured on an image older than that move: acknowledged, not used
    nav.client.send(TransformMessage(measured, device_name="NPOS_0101", timestamp=robot.last_move_time - 0.01))
    nav.transform("ACK_0101", MEDIUM, measured)
    nav.quiet()
    assert robot.moves == 2 and robot.events_of("stale")


def test_npos_outside_move_to_target_is_not_acknowledged(brp):
    robot, nav = brp()
    _at_target(nav)
    nav.halt("STOP")
    nav.client.send(TransformMessage(MOVE_TARGET, device_name="NPOS_0100", timestamp=time.time()))
    nav.quiet()
    assert robot.moves == 1


def test_npos_ack_loss_drops_about_its_share(brp):
    robot, nav = brp(npos_ack_loss=0.25, seed=3)
    _at_target(nav)
    n = 200
    for k in range(n):
        # measured before the last move ended: acknowledged, not moved on (no CURRENT_POSITION)
        nav.client.send(TransformMessage(MOVE_TARGET, device_name=f"NPOS_{1000 + k}", timestamp=robot.last_move_time))
    assert wait_for(lambda: len(robot.events_of("npos-ack")) + len(robot.events_of("npos-ack-lost")) == n)
    lost = len(robot.events_of("npos-ack-lost"))
    acks = [nav.read(MEDIUM).device_name for _ in range(n - lost)]   # each on its way, however slowly
    nav.quiet()                                                         # and no more
    assert all(name.startswith("ACK_") for name in acks)
    assert 0.15 * n <= lost <= 0.35 * n, lost     # the seeded draws: 25 % give or take


def test_robot_halts_on_its_own_during_a_move(brp):
    robot, nav = brp(move_s=30.0)
    nav.start_up()
    nav.calibrate()
    nav.target(MOVE_TARGET)
    nav.command("MOVE_TO_TARGET")
    nav.transform("CURRENT_POSITION", LONG)
    robot.halt("EMERGENCY")
    while (m := nav.read(MEDIUM)).message_type == "TRANSFORM":
        assert m.device_name == "CURRENT_POSITION"
    assert (m.message_type, m.device_name, m.code, m.error_name) == ("STATUS", "CURRENT_STATUS", OK, "EMERGENCY")
    nav.client.send(TransformMessage(MOVE_TARGET, device_name="NPOS_0100", timestamp=time.time()))
    nav.quiet()
    assert not robot.moving and robot.moves == 0


def test_unknown_phase_gets_no_reply(brp):
    robot, nav = brp()
    nav.client.send(StringMessage("DANCE", device_name="CMD_0001"))
    nav.quiet()
    assert robot.events_of("unknown")


def test_current_position_poll_and_reports_to_every_connection(brp):
    robot, nav = brp()
    watcher = IGTLClient()
    watcher.connect("127.0.0.1", robot.port)
    try:
        watcher.send(StringMessage("CURRENT_POSITION", device_name="CURRENT_POSITION"))
        polled = [watcher.receive(MEDIUM) for _ in range(3)]
        assert all(r is not None for r in polled)
        position, in_position, reached = (r.message for r in polled)
        assert (position.message_type, position.device_name) == ("TRANSFORM", "CURRENT_POSITION")
        assert np.allclose(position.matrix, START, atol=1e-4)
        # as the later robots: where it stands, then the two flags (no target yet: "0", "0")
        assert [(m.message_type, m.device_name, m.string) for m in (in_position, reached)] == [
            ("STRING", "IS_IN_TARGETING_POS", "0"), ("STRING", "HAS_REACHED_TARGET", "0")]
        nav.quiet()                                  # the poll's answer went to the poller alone
        _at_target(nav)
        reports = []
        # the last is where the move ended (the navigation has it): read until it, however late
        while not (reports and np.allclose(reports[-1].matrix, robot.pose, atol=1e-4)):
            received = watcher.receive(MEDIUM)
            assert received is not None, f"{len(reports)} reports, none where the robot ended"
            reports.append(received.message)
        assert len(reports) >= 3 and all(m.device_name == "CURRENT_POSITION" for m in reports)
    finally:
        watcher.close()


# -- a robot that takes its time (the later prostate robots, robot-sim --travel-s) ------------------

def poll(nav):
    """STRING CURRENT_POSITION (name and text, as the later robots read either): the position and
    the two flags, in that order. Reports of a travel still on their way come first (the same
    TRANSFORM CURRENT_POSITION): the last position before the flags is the poll's answer."""
    nav.client.send(StringMessage("CURRENT_POSITION", device_name="CURRENT_POSITION"))
    positions = [nav.transform("CURRENT_POSITION", MEDIUM)]
    while (m := nav.read(MEDIUM)).message_type == "TRANSFORM" and m.device_name == "CURRENT_POSITION":
        positions.append(m)
    flags = {}
    for name in ("IS_IN_TARGETING_POS", "HAS_REACHED_TARGET"):
        m = m if not flags else nav.read(MEDIUM)
        assert (m.message_type, m.device_name) == ("STRING", name) and m.string in ("0", "1")
        flags[name] = m.string == "1"
    return np.array(positions[-1].matrix), flags


def target_with_travel(nav, target=MOVE_TARGET):
    """TARGETING and TGT; after the reachable target the robot reports its travel as it goes."""
    nav.command("TARGETING")
    nav.status("TARGETING", OK, LONG)
    ident = nav.next_id()
    nav.client.send(TransformMessage(target, device_name=f"TGT_{ident}"))
    nav.transform(f"ACK_{ident}", MEDIUM, target)
    nav.status("TARGET", OK, LONG)
    nav.transform("TARGET", MEDIUM, target)


def drain_positions(nav):
    """Read CURRENT_POSITION reports until something else arrives; returns that message."""
    while (m := nav.read(LONG)).message_type == "TRANSFORM" and m.device_name == "CURRENT_POSITION":
        pass
    return m


def test_a_travelling_robot_is_not_ready_to_move_until_it_is_in_its_targeting_position(brp):
    """After TGT it travels (in TARGETING only); MOVE_TO_TARGET before it is there: 13 NOT_READY, the
    robot in MOVE_TO_TARGET all the same and standing still; TARGETING again resumes the travel;
    IS_IN_TARGETING_POS turns "1" on arrival, and MOVE_TO_TARGET (a new id) then inserts."""
    robot, nav = brp(travel_s=1.5, report_period_s=0.05)
    nav.start_up()
    nav.calibrate()
    target_with_travel(nav)
    nav.command("MOVE_TO_TARGET")        # early: ACK and CURRENT_STATUS naming it, then 13
    m = drain_positions(nav)
    assert (m.message_type, m.device_name, m.code) == ("STATUS", "MOVE_TO_TARGET", NOT_READY), m
    assert "targeting position" in m.status_string and robot.events_of("not-ready")
    assert robot.phase == "MOVE_TO_TARGET" and not robot.in_position
    while nav.client.receive(QUIET_S) is not None:   # reports already on their way
        pass
    still, flags = poll(nav)
    assert flags == {"IS_IN_TARGETING_POS": False, "HAS_REACHED_TARGET": False}
    nav.quiet()                                        # it stands: no report while in MOVE_TO_TARGET
    assert np.allclose(poll(nav)[0], still, atol=1e-9)
    nav.command("TARGETING")
    m = drain_positions(nav)                           # the travel goes on at once
    assert (m.message_type, m.device_name, m.code) == ("STATUS", "TARGETING", OK)
    assert wait_for(lambda: robot.in_position)
    arrived, flags = poll(nav)                         # after the travel's last report
    assert flags["IS_IN_TARGETING_POS"] and not np.allclose(arrived, still, atol=1e-3)
    assert pose_difference(arrived, MOVE_TARGET).distance_mm > 1.0   # the simulated calibration error
    nav.command("MOVE_TO_TARGET")
    m = drain_positions(nav)
    assert (m.message_type, m.device_name, m.code) == ("STATUS", "MOVE_TO_TARGET", OK)
    nav.transform("CURRENT_POSITION", MEDIUM, arrived)      # the insertion moved the needle, not the frame
    assert poll(nav)[1] == {"IS_IN_TARGETING_POS": True, "HAS_REACHED_TARGET": True}
    assert robot.moves == 1 and robot.start_ups == 1


def test_status_and_retract_queries(brp):
    """STRING CURRENT_STATUS: STATUS named after the phase, code 1 (IDLE before START_UP); STRING
    RETRACT_NEEDLE: 13 until the needle is in, then STATUS RETRACT_NEEDLE 1 and the needle is out."""
    robot, nav = brp(travel_s=0.2)

    def query(name):
        nav.client.send(StringMessage(name, device_name=name))
        return nav.read(MEDIUM)

    assert (query("CURRENT_STATUS").device_name, robot.phase) == ("IDLE", "IDLE")
    nav.start_up()
    m = query("CURRENT_STATUS")
    assert (m.message_type, m.device_name, m.code) == ("STATUS", "START_UP", OK)
    m = query("RETRACT_NEEDLE")
    assert (m.device_name, m.code) == ("RETRACT_NEEDLE", NOT_READY)
    nav.calibrate()
    target_with_travel(nav)
    assert wait_for(lambda: robot.in_position)
    assert poll(nav)[1]["IS_IN_TARGETING_POS"]         # the travel's reports read, up to the arrival
    nav.command("MOVE_TO_TARGET")
    assert drain_positions(nav).code == OK
    nav.transform("CURRENT_POSITION", MEDIUM)
    m = query("RETRACT_NEEDLE")
    assert (m.message_type, m.device_name, m.code) == ("STATUS", "RETRACT_NEEDLE", OK)
    assert not robot.reached_target and robot.events_of("retract")


def test_the_robot_keeps_its_phase_across_a_reconnect_of_the_navigation(brp):
    robot, nav = brp(travel_s=0.2)
    nav.start_up()
    nav.calibrate()
    target_with_travel(nav)
    assert wait_for(lambda: robot.in_position)         # its last report went out before: none to `again`
    nav.close()
    again = Navigation(robot.port)
    try:
        again.client.send(StringMessage("CURRENT_STATUS", device_name="CURRENT_STATUS"))
        m = again.read(MEDIUM)
        assert (m.device_name, m.code) == ("TARGETING", OK)
        assert robot.calibration is not None and robot.target is not None and robot.in_position
        assert robot.start_ups == 1
    finally:
        again.close()


def test_scanner_sim_follows_a_brp_robot():
    """The scanner simulator learns the pose by polling (a BRP robot sends nothing on connect)."""
    robot = RobotSim(START, port=0, config=RobotSimConfig(protocol="brp", **FAST))
    robot.start()
    tracker = IGTLServer("127.0.0.1", 0)
    tracker.start()
    scanner = ScannerSim("127.0.0.1", tracker.port, follow=("127.0.0.1", robot.port))
    try:
        scanner.connect(timeout=MEDIUM)
        assert np.allclose(scanner.true_pose(0.0), START, atol=1e-4) and robot.events_of("poll")
    finally:
        scanner.close()
        tracker.stop()
        robot.stop()


def test_command_line_options_reach_the_robot():
    """`chic-track robot-sim --protocol brp --not-ready` with 600 ms delays (the defaults are shorter);
    its statistics line counts the START_UPs it was sent."""
    proc, ports = chic_listening("robot-sim", "--protocol", "brp", "--listen", "127.0.0.1:0", "--not-ready",
                                 "--ack-delay-ms", "600", "--completion-delay-ms", "600", "--travel-s", "0.5",
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        nav = Navigation(ports["igtl"])
        try:
            sent = time.monotonic()
            nav.command("START_UP")
            assert time.monotonic() - sent >= 0.6 - 0.01
            nav.status("START_UP", NOT_READY, LONG)
            assert time.monotonic() - sent >= 1.2 - 0.01
        finally:
            nav.close()
    finally:
        out, err = stop(proc)
    lines = out.splitlines()
    assert lines[0] == f"robot-sim (brp) on 127.0.0.1:{ports['igtl']}", out     # the banner users read
    assert lines[1].startswith("robot-sim START_UP 1, moves 0; events:"), out
    assert main(["robot-sim", "--protocol", "brp", "--npos-ack-loss", "1.5", "--duration", "0"]) == 2
    assert main(["robot-sim", "--protocol", "brp", "--travel-s", "-1", "--duration", "0"]) == 2
