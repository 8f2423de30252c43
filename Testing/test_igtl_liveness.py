"""Liveness (docs/user-guide.md, "Every link notices a peer that vanished"; docs/design.md §5 and §8): a peer
that vanishes without closing is noticed within the stated time, its connection is freed, and the
robot link reports it (CHICRobotLink) and reconnects with back-off (0.1 s doubling to 2 s); a robot
that accepts but never reads is noticed from the send side.

A SIGSTOPped process's kernel still acknowledges TCP, so a peer vanishes the way a pulled cable
does: it runs in a network namespace of its own behind a veth pair, and its end of the pair is set
down (every packet to and from it is lost). The namespaces are made and deleted per test (root
only; CI runs as root, and under CI a skip is a failure)."""
import inspect
import ipaddress
import itertools
import os
import random
import select
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import pytest
from support import WAIT_S, chic_track, wait_for

from CHICTracking.Logic.core.simulate import standard_geometry
from CHICTracking.Logic.igtl.access import PeerRoles, PeerSet
from CHICTracking.Logic.igtl.brp_procedure import Pace
from CHICTracking.Logic.igtl.brp_protocol import BRPTimeouts
from CHICTracking.Logic.igtl.brp_session import BRPSettings
from CHICTracking.Logic.igtl.plain_robot import PlainRobotLink
from CHICTracking.Logic.igtl.robot_link import RobotLinkSpec
from CHICTracking.Logic.igtl.robot_reports import RobotCallbacks
from CHICTracking.Logic.igtl.tracking_server import TrackingServer
from CHICTracking.Logic.igtl.transport import IGTLClient, Limits
from CHICTracking.Logic.sim.demo import demo_poses
from CHICTracking.Logic.tracking.pipeline import TrackingPipeline
from CHICTracking.Logic.tracking.status import StatusCode

LIMITS = Limits()
# A vanished peer: TCP_USER_TIMEOUT bounds both an idle link (Linux gives up on unanswered
# keep-alive probes once the user timeout has passed, checked once per probe interval) and data
# left unacknowledged. MARGIN: a loaded two-core machine's scheduling and the polling here.
MARGIN_S = 3.0
VANISHED_S = LIMITS.unacknowledged_timeout_s + LIMITS.keepalive_interval_s + MARGIN_S
CONNECT_TIMEOUT_S = 2.0     # each background reconnect attempt (transport.IGTLClient._retry)
MAX_BACKOFF_S = inspect.signature(IGTLClient).parameters["max_backoff_s"].default
SLACK_S = 0.5               # a thread may wake this much late on a loaded machine (a retry, a sample)
ROBOT_PORT = 18945          # inside the namespace: nothing else can hold it
_names = itertools.count()


@dataclass(frozen=True)
class Netns:
    """A network namespace reached over a veth pair: `host_ip` is this side, `peer_ip` inside."""
    name: str
    host_if: str
    peer_if: str
    host_ip: str
    peer_ip: str

    def cmd(self, *args) -> list:
        return ["ip", "netns", "exec", self.name, *args]

    def vanish(self) -> None:
        """The peer's cable is pulled: nothing reaches it or comes from it, and it sends no reset."""
        subprocess.run(self.cmd("ip", "link", "set", self.peer_if, "down"), check=True)

    def come_back(self) -> None:
        subprocess.run(self.cmd("ip", "link", "set", self.peer_if, "up"), check=True)


def _free_subnet() -> ipaddress.IPv4Network:
    used = subprocess.run(["ip", "-o", "-4", "addr"], capture_output=True, text=True, check=True).stdout
    taken = [ipaddress.ip_interface(word).network for line in used.splitlines()
             for word in line.split()[3:4]]
    for _ in range(100):
        net = ipaddress.ip_network(f"10.{random.randint(64, 250)}.{random.randint(0, 255)}.{4 * random.randint(0, 63)}/30")
        if not any(net.overlaps(t) for t in taken):
            return net
    raise AssertionError("no free /30 in 10.64.0.0/10")


@pytest.fixture
def netns():
    """A fresh namespace with a veth pair, and `spawn(*cmd)` to run a process inside it; the
    processes are stopped and the namespace (with the pair) deleted afterwards, whatever happens."""
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root (CI runs the tests as root)")
    name = f"chl{os.getpid() % 100000}x{next(_names)}"
    net = _free_subnet()
    host_ip, peer_ip = (str(a) for a in net.hosts())
    ns = Netns(name, f"h{name}", f"p{name}", host_ip, peer_ip)
    procs = []
    try:
        subprocess.run(["ip", "netns", "add", name], check=True)
        for args in (["ip", "link", "add", ns.host_if, "type", "veth", "peer", "name", ns.peer_if],
                     ["ip", "link", "set", ns.peer_if, "netns", name],
                     ["ip", "addr", "add", f"{host_ip}/30", "dev", ns.host_if],
                     ["ip", "link", "set", ns.host_if, "up"],
                     ns.cmd("ip", "addr", "add", f"{peer_ip}/30", "dev", ns.peer_if),
                     ns.cmd("ip", "link", "set", ns.peer_if, "up"),
                     ns.cmd("ip", "link", "set", "lo", "up")):
            subprocess.run(args, check=True, capture_output=True)

        def spawn(*args):
            proc = subprocess.Popen(ns.cmd(*args), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            procs.append(proc)
            return proc

        yield ns, spawn
    finally:
        for proc in procs:
            proc.terminate()
        for proc in procs:
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        subprocess.run(["ip", "netns", "del", name], capture_output=True)
        subprocess.run(["ip", "link", "del", ns.host_if], capture_output=True)   # gone with the namespace, normally


class LinkRecorder:
    """Every link state a robot link reports (monotonic time, code, name, text): a server's
    `on_link_state` observer, or a link's own callback."""

    def __init__(self):
        self.events = []

    def __call__(self, state):
        self.events.append((time.monotonic(), state.code, state.name, state.text))

    def after(self, t0):
        return [e for e in list(self.events) if e[0] >= t0]

    def first(self, t0, name):
        return next((e for e in self.after(t0) if e[2] == name), None)


@pytest.fixture
def served():
    """`serve(robot)`: a TrackingServer on loopback with `robot`, and an operator client that
    collects what it is told (CHICRobotLink, the robot's poses)."""
    made = []

    def serve(robot):
        server = TrackingServer(TrackingPipeline(), port=0, robot=robot)
        recorder = LinkRecorder()
        server.on_link_state = recorder
        server.start()
        seen = []
        operator = IGTLClient(queue_size=0, on_message=lambda r: seen.append((time.monotonic(), r.message)))
        operator.connect("127.0.0.1", server.port)
        made.append((server, operator))
        return server, recorder, operator, seen

    yield serve
    for server, operator in made:
        operator.close()
        server.stop()


def _told(seen, t0, device, name=None):
    return [m for t, m in list(seen) if t >= t0 and m.device_name == device
            and (name is None or getattr(m, "error_name", None) == name)]


def _check_backoff(events, attempts):
    """Between a failed attempt's report and the next CONNECTING the link waits 0.1 s, doubling to
    2 s, and says so ("retry in 0.2 s: ..."); each attempt ends within the connect timeout.
    `events`: the reports from the loss on."""
    gaps, tries, announced = [], [], []
    for previous, current in zip(events, events[1:]):
        if previous[2] == "DISCONNECTED" and current[2] == "CONNECTING":
            gaps.append(current[0] - previous[0])
            announced.append(previous[3])
        if previous[2] == "CONNECTING" and current[2] in ("DISCONNECTED", "CONNECTED"):
            tries.append(current[0] - previous[0])
    assert len(gaps) >= attempts, events
    expected = [min(0.1 * 2 ** k, MAX_BACKOFF_S) for k in range(attempts)]
    for k, (gap, delay) in enumerate(zip(gaps, expected)):
        assert delay * 0.95 <= gap <= delay + SLACK_S, (k, [f"{g:.2f}" for g in gaps])
    for text, delay in zip(announced[1:attempts], expected[1:]):
        assert text.startswith(f"retry in {delay:.1f} s"), announced
    assert all(t <= CONNECT_TIMEOUT_S + SLACK_S for t in tries), tries


# -- the server frees a vanished client's slot -----------------------------------------------------

def test_server_frees_the_connections_of_clients_that_vanished(netns):
    """A scanner streaming IMAGEs (answered every slice) and an idle client, both in the namespace,
    vanish at once: the server closes both (the idle one by keep-alive, the other by the data it
    left unacknowledged) within the stated time, and their slots are free."""
    ns, spawn = netns
    here = PeerSet.parse([ns.peer_ip])
    server = TrackingServer(TrackingPipeline(), host=ns.host_ip, port=0, roles=PeerRoles(clients=here, images=here))
    server.start()
    try:
        spawn(*chic_track("scanner-sim", "--connect", f"{ns.host_ip}:{server.port}", "--rate", "5",
                          "--duration", "600"))
        spawn(sys.executable, "-c", "import socket, sys, time; s = socket.create_connection((sys.argv[1], "
                                    "int(sys.argv[2]))); time.sleep(600)", ns.host_ip, str(server.port))
        assert wait_for(lambda: server.server.client_count() == 2, 30.0)
        assert wait_for(lambda: server.stats.tracked >= 3, 60.0), server.stats
        conns = list(server.server.connections.values())
        ns.vanish()
        t0 = time.monotonic()
        closed = {}
        while time.monotonic() - t0 < VANISHED_S + 5 and len(closed) < 2:
            closed.update({c.id: time.monotonic() - t0 for c in conns if c.closed and c.id not in closed})
            time.sleep(0.02)
        reasons = {c.id: c.close_reason for c in conns}
        assert len(closed) == 2, (closed, reasons)
        assert max(closed.values()) <= VANISHED_S, (closed, reasons)
        # noticed as vanished, not closed by anything else; with the link cut the kernel may give up
        # on the retransmissions with "no route to host" before our own timeout does
        for reason in reasons.values():
            assert any(why in reason for why in ("timed out", "not reading", "No route to host")), reasons
        assert server.server.client_count() == 0
    finally:
        server.stop()


# -- the robot link ------------------------------------------------------------------------------

def _correction():
    return SimpleNamespace(correction=SimpleNamespace(matrix=np.eye(4)), robot_ok=True, acquired_time=time.time(),
                           pose=None, acting_pose=np.eye(4), result=None)


def test_plain_robot_that_vanished_is_reported_and_reconnected_with_backoff(netns, served):
    """`serve --robot` (plain): the robot vanishes while the link is idle; the link notices within
    the stated time, tells every client (CHICRobotLink 7 DISCONNECTED), retries 0.1, 0.2, 0.4, 0.8,
    1.6, 2 s apart, and once the robot is back the session resumes: the robot's position reaches
    the clients again and a correction is executed."""
    ns, spawn = netns
    spawn(*chic_track("robot-sim", "--listen", f"{ns.peer_ip}:{ROBOT_PORT}"))
    server, recorder, operator, seen = served(RobotLinkSpec("plain", ns.peer_ip, ROBOT_PORT))
    link = server.robot
    assert wait_for(lambda: link.connected, 30.0), recorder.events
    assert link.offer(_correction()).ok
    assert wait_for(lambda: link.robot_status is not None and link.robot_status.error_name == "MOVED")

    ns.vanish()
    t0 = time.monotonic()
    assert wait_for(lambda: recorder.first(t0, "DISCONNECTED"), VANISHED_S + 5), recorder.after(t0)
    lost = recorder.first(t0, "DISCONNECTED")
    assert lost[0] - t0 <= VANISHED_S and lost[1] == StatusCode.TIME_OUT, lost
    assert "timed out" in lost[3], lost
    assert wait_for(lambda: _told(seen, t0, "CHICRobotLink", "DISCONNECTED"))
    assert not link.offer(_correction()).ok   # nothing goes to a robot that is not there

    attempts = 6   # the last at the 2 s cap
    deadline = sum(min(0.1 * 2 ** k, MAX_BACKOFF_S) + CONNECT_TIMEOUT_S + SLACK_S for k in range(attempts))
    failed = lambda: [e for e in recorder.after(lost[0]) if e[2] == "DISCONNECTED"]  # noqa: E731
    assert wait_for(lambda: len(failed()) > attempts, deadline + MARGIN_S), recorder.after(lost[0])
    _check_backoff(recorder.after(lost[0]), attempts)

    ns.come_back()
    t1 = time.monotonic()
    # the attempt under way, or the next one after at most the cap, gets through
    back_s = CONNECT_TIMEOUT_S + MAX_BACKOFF_S + CONNECT_TIMEOUT_S + MARGIN_S
    assert wait_for(lambda: recorder.first(t1, "CONNECTED"), back_s), recorder.after(t1)
    assert wait_for(lambda: _told(seen, t1, "CURRENT_POSITION"))   # the robot, heard again
    assert link.offer(_correction()).ok
    assert wait_for(lambda: link.robot_status is not None and link.robot_status.error_name == "MOVED")


def test_brp_robot_that_vanished_faults_reconnects_and_resumes_the_workflow(netns, served):
    """`serve --robot --protocol brp`: the robot vanishes in MOVE_TO_TARGET while NPOS go out; the
    missing ACKs are a FAULT, the link is dropped within the stated time, and once the robot is
    back the session resumes -- no second START_UP: the robot reports its phase -- and reaches
    MOVE_TO_TARGET anew, its NPOS acknowledged."""
    ns, spawn = netns
    spawn(*chic_track("robot-sim", "--listen", f"{ns.peer_ip}:{ROBOT_PORT}", "--protocol", "brp"))
    poses = demo_poses(standard_geometry())
    server, recorder, operator, seen = served(RobotLinkSpec("brp", ns.peer_ip, ROBOT_PORT, BRPSettings(pace=Pace.AUTO)))
    link = server.robot
    assert wait_for(lambda: "START_UP" in link.protocol_state.completed, 30.0), recorder.events
    stop = threading.Event()

    def scanner():   # a gated pose every 100 ms, as tracked slices would give
        while not stop.is_set():
            link.offer(SimpleNamespace(pose=poses.start, acting_pose=poses.start, robot_ok=True,
                                       acquired_time=time.time(), result=None))
            stop.wait(0.1)

    feeder = threading.Thread(target=scanner, daemon=True)
    feeder.start()
    try:
        link.on_target(poses.target)
        assert wait_for(lambda: link.stats.npos_acked >= 3, 60.0), (recorder.events[-10:], link.faults)
        assert link.faults == []

        ns.vanish()
        t0 = time.monotonic()
        assert wait_for(lambda: recorder.first(t0, "DISCONNECTED"), VANISHED_S + 5), recorder.after(t0)
        fault, lost = recorder.first(t0, "FAULT"), recorder.first(t0, "DISCONNECTED")
        assert lost[0] - t0 <= VANISHED_S, recorder.after(t0)
        # the protocol notices too: NPOS left without their ACK
        timeouts = BRPTimeouts()
        assert fault is not None, recorder.after(t0)
        assert fault[0] - t0 <= timeouts.npos_ack_s * -(-timeouts.missing_acks_fault // timeouts.npos_window) + MARGIN_S, fault
        assert wait_for(lambda: _told(seen, t0, "CHICRobotLink", "DISCONNECTED"))

        acked = link.stats.npos_acked
        ns.come_back()
        t1 = time.monotonic()
        back_s = CONNECT_TIMEOUT_S + MAX_BACKOFF_S + CONNECT_TIMEOUT_S + MARGIN_S
        assert wait_for(lambda: recorder.first(t1, "MOVE_TO_TARGET"), back_s + 30.0), recorder.after(t1)
        assert wait_for(lambda: link.stats.npos_acked >= acked + 3, 60.0), (recorder.after(t1)[-10:], link.faults)
        phases = [e[2] for e in recorder.after(t1)]
        # the robot reports its phase (MOVE_TO_TARGET), then CALIBRATION ... MOVE_TO_TARGET again
        assert "START_UP" not in phases and "MOVE_TO_TARGET" in phases[phases.index("CALIBRATION"):], phases
        assert link.procedure.start_ups_sent == 1
    finally:
        stop.set()
        feeder.join(timeout=WAIT_S)


def test_plain_robot_that_never_reads_is_dropped_from_the_send_side():
    """A robot that accepts and never reads: plain OpenIGTLink has no reply to wait for, so the
    link notices it when the robot's receive buffer is full and no byte has been taken for
    `Limits.stall_timeout_s` (5 s) while corrections wait -- not earlier, not only at the 10 s user
    timeout -- and reconnects. The robot's buffer is made small so it fills in seconds; with the
    kernel's defaults it holds minutes of 106-byte corrections (docs/user-guide.md)."""
    listener = socket.socket()
    listener.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)   # inherited by the accepted socket
    listener.bind(("127.0.0.1", 0))
    listener.listen(8)
    accepted = []
    acceptor = threading.Thread(target=lambda: [accepted.append(listener.accept()[0]) for _ in range(2)], daemon=True)
    acceptor.start()
    recorder = LinkRecorder()
    link = PlainRobotLink("127.0.0.1", listener.getsockname()[1], RobotCallbacks(recorder))
    link.start()
    try:
        assert wait_for(lambda: link.connected and accepted)
        robot = accepted[0]
        t0 = time.monotonic()
        buffered, filled_at = 0, t0
        limit_s = 60.0
        while time.monotonic() - t0 < limit_s and not recorder.first(t0, "DISCONNECTED"):
            link.offer(_correction())   # 30 corrections a second, as a fast scanner gives
            now_buffered = len(robot.recv(1 << 20, socket.MSG_PEEK | socket.MSG_DONTWAIT)) \
                if _readable(robot) else 0
            if now_buffered > buffered:
                buffered, filled_at = now_buffered, time.monotonic()
            time.sleep(1 / 30)
        lost = recorder.first(t0, "DISCONNECTED")
        assert lost is not None, f"a robot that never reads was not noticed in {limit_s:.0f} s"
        assert "peer not reading" in lost[3], lost
        stalled_s = lost[0] - filled_at   # filled_at: sampled by this thread, up to a scheduling delay late
        assert LIMITS.stall_timeout_s - SLACK_S <= stalled_s <= LIMITS.stall_timeout_s + MARGIN_S, \
            (stalled_s, buffered)
        assert wait_for(lambda: link.connected and len(accepted) == 2, MAX_BACKOFF_S + MARGIN_S), recorder.after(t0)
    finally:
        link.stop()
        for s in accepted:
            s.close()
        listener.close()


def _readable(sock) -> bool:
    return bool(select.select([sock], [], [], 0)[0])
