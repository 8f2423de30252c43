"""`chic-track bench-soak`: `serve` under load and faults for a long run (docs/benchmarks.md "Reliability").

`serve`'s TrackingServer runs in a child process (its memory and CPU are its own), with a plain
robot link. Around it, in this process:

- a scanner client streams simulated 256 x 256 slices at `rate_hz`, every `blank_every`-th one
  showing no fiducial (refused: nothing may reach the robot), and reads every answer;
- `readers` - 1 more clients read at full speed (the first also sends the TargetToScanner);
- `slow_readers` clients read `slow_read_bytes_per_s` (less than `serve` sends them), so their
  queues overflow: `serve` must drop the oldest and count every drop;
- `silent_clients` clients never read: `serve` must bound them and disconnect them (each is
  replaced by a new one that does not read either);
- the robot: a plain robot controller that records every Correction, dropped every
  `robot_period_s` and replaced for `robot_hang_s` by one that accepts the link but never reads,
  then back again (the link must reconnect each time).

Checked and reported: every image answered (one CHICStatus each, at the scanner); every message
`serve` counted as sent to a reading client arrived there (after the stream, the slow readers
catch up before `serve` stops: nothing may be missing) and every other one is counted as dropped;
no gate skipped (every Correction a robot got is for an image whose CHICStatus says all gates
passed and it went to the robot, no blank image's, none beyond the step limit); `serve`'s
resident memory (start after the first `warm_s`, maximum, end) within `memory_bound_mib` of the
start; no crash (the child ends cleanly and logs no traceback); image-to-answer latency p50/p99/max
beside the machine's own stalls measured in a third process, as `bench-net` does.
"""
from __future__ import annotations

import json
import os
import select
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from ..igtl.messages import HEADER_SIZE, ImageMessage, StatusMessage, TransformMessage, encode, parse_header, restamp
from ..igtl.transport import IGTLClient, IGTLServer, Limits
from ..sim.demo import demo_poses
from ..tracking.status import StatusCode
from .network import benchmark_child, free_port, latency_row, process_cpu_s, simulated_frames

# After the stream: the last answers, and what serve sent before its snapshot, reach this process
# within this (seconds; a loaded machine takes longer than an idle one, and what is still missing
# then is counted unanswered or lost)
LAST_ANSWERS_S = 30.0


@dataclass(frozen=True)
class SoakOptions:
    """Seconds, images per second, pixels, bytes per second, MiB."""
    duration_s: float = 600.0
    rate_hz: float = 30.0
    size: int = 256
    readers: int = 4
    slow_readers: int = 3
    silent_clients: int = 1
    slow_read_bytes_per_s: int = 4096
    robot_period_s: float = 60.0
    robot_hang_s: float = 15.0
    blank_every: int = 20
    warm_s: float = 10.0
    memory_bound_mib: float = 64.0
    max_step_mm: float = 5.0


@dataclass
class SoakReport:
    options: SoakOptions
    images_sent: int = 0
    answered: int = 0
    unanswered: int = 0
    answered_twice: int = 0
    statuses: dict = field(default_factory=dict)       # CHICStatus code -> count, at the scanner
    latency: dict = field(default_factory=dict)        # image -> CHICStatus at the scanner (ms)
    pose_latency: dict = field(default_factory=dict)   # image -> FiducialToScanner (ms)
    machine: dict = field(default_factory=dict)        # the machine's stalls per 5 ms (ms)
    server: dict = field(default_factory=dict)         # serve's own statistics
    clients: list = field(default_factory=list)        # per client: kind, received, sent and dropped by serve
    lost: int = 0                                      # sent by serve, never received by a reading client
    readers_disconnected: int = 0                      # reading clients serve dropped (must be none)
    dropped: int = 0                                   # counted by serve as dropped (all connections)
    silent_disconnects: int = 0
    robot: dict = field(default_factory=dict)
    gate_violations: list = field(default_factory=list)
    rss_mib: dict = field(default_factory=dict)        # start, max, end
    server_cpu_percent: float = 0.0
    crashes: list = field(default_factory=list)

    @property
    def ok(self) -> bool:
        rss = self.rss_mib
        return (not self.unanswered and not self.answered_twice and not self.lost and not self.gate_violations
                and not self.readers_disconnected and not self.crashes
                and rss.get("max", 0) - rss.get("start", 0) <= self.options.memory_bound_mib)

    def as_dict(self) -> dict:
        d = asdict(self)
        d["ok"] = self.ok
        return d


# ------------------------------------------------------------------------------ serve (child)
def _serve_child(port: int, robot_port: int, max_step_mm: float) -> None:
    """The benchmark's `serve`: default gates but the step limit, plain robot link. stdin: a line
    "snapshot" prints the live connections' statistics (JSON, keyed by the peer's port); end of
    input stops it in order and prints its statistics (JSON)."""
    import logging

    from ..igtl.plain_robot import PlainRobotLink
    from ..igtl.robot_link import RobotLinkSpec
    from ..igtl.robot_reports import RobotProtocol
    from ..igtl.tracking_server import TrackingServer
    from ..tracking.pipeline import PipelineConfig, TrackingPipeline

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    # every client of the soak comes from 127.0.0.1: the whole server is that host's
    server = TrackingServer(TrackingPipeline(PipelineConfig(max_translation_mm=max_step_mm)), "127.0.0.1", port,
                            robot=RobotLinkSpec(RobotProtocol.PLAIN, "127.0.0.1", robot_port),
                            limits=Limits(max_per_host=Limits.max_clients))
    robot = server.robot
    assert isinstance(robot, PlainRobotLink)   # its count of Corrections sent is the plain link's
    server.start()
    print("ready", flush=True)

    async def snapshot():
        return {str(c.peer[1]): asdict(c.stats) for c in server.server.connections.values()}

    for line in sys.stdin:
        if line.strip() == "snapshot":
            print(json.dumps(server.server.io.run(snapshot(), timeout=10)), flush=True)
    server.stop(flush_s=1.0)
    s = server.stats
    print(json.dumps({"images": s.images, "tracked": s.tracked, "skipped": s.skipped, "refused": s.refused,
                      "bad_images": s.bad_images, "poses_sent": s.poses_sent, "corrections_sent": s.corrections_sent,
                      "robot_sent": s.robot_sent, "robot_link_sent": robot.sent,
                      "accepted": server.server.accepted, "totals": asdict(server.server.totals())}), flush=True)


def memory_mib(pid: int, name: str = "VmRSS") -> float:
    """A memory figure of process `pid` from /proc (``VmRSS``: resident now; ``VmHWM``: its peak), MiB."""
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith(f"{name}:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


# ------------------------------------------------------------------------------ clients
def _message_count(buffer: bytearray) -> int:
    """Whole messages at the front of `buffer`, removed from it."""
    count, offset = 0, 0
    while len(buffer) - offset >= HEADER_SIZE:
        size = struct.unpack_from(">Q", buffer, offset + 42)[0]
        if len(buffer) - offset < HEADER_SIZE + size:
            break
        offset += HEADER_SIZE + size
        count += 1
    del buffer[:offset]
    return count


class _RawReader:
    """A client on a plain socket that reads at most `bytes_per_s` (None: as fast as it can),
    counting whole messages."""

    def __init__(self, port, bytes_per_s):
        self.sock = socket.socket()
        if bytes_per_s is not None:   # a small window: the backlog builds up in serve's queue, not in the kernel
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8192)
        self.sock.connect(("127.0.0.1", port))
        self.local_port = self.sock.getsockname()[1]
        self.bytes_per_s = bytes_per_s
        self.received = 0
        self._buffer = bytearray()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        tick = 0.1
        while not self._stop.is_set():
            budget = None if self.bytes_per_s is None else max(int(self.bytes_per_s * tick), 1)
            ready, _, _ = select.select([self.sock], [], [], tick)
            if ready:
                data = self.sock.recv(budget or 1 << 20)
                if not data:
                    return
                self._buffer += data
                self.received += _message_count(self._buffer)
            if budget is not None:
                self._stop.wait(tick)

    def catch_up(self, quiet_s=1.0, timeout_s=120.0):
        """Read at full speed until nothing has come for `quiet_s`."""
        self.bytes_per_s = None
        end = time.monotonic() + timeout_s
        last, seen = time.monotonic(), self.received
        while time.monotonic() < end and time.monotonic() - last < quiet_s:
            time.sleep(0.05)
            if self.received != seen:
                last, seen = time.monotonic(), self.received

    def close(self):
        self._stop.set()
        self._thread.join(timeout=5)
        self.sock.close()


class _Silent:
    """Clients that never read; one `serve` no longer lists (it closed the connection: a peer that
    does not read sees no FIN behind the data it left) is replaced by a new one."""

    def __init__(self, port, count):
        self.port = port
        self.socks = [self._open() for _ in range(count)]
        self.disconnects = 0

    def _open(self):
        sock = socket.socket()
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        sock.connect(("127.0.0.1", self.port))
        return sock

    def check(self, live: dict):
        """`live`: serve's connections, keyed by the peer's port."""
        for k, sock in enumerate(self.socks):
            if str(sock.getsockname()[1]) not in live:
                sock.close()
                self.disconnects += 1
                self.socks[k] = self._open()

    def ports(self):
        return {s.getsockname()[1] for s in self.socks}

    def close(self):
        for sock in self.socks:
            sock.close()


# ------------------------------------------------------------------------------ the robot
class _Robot:
    """A plain robot controller on `port` that records every Correction (acquisition timestamp,
    distance); every `period_s` it drops the link and a robot that accepts but never reads takes
    the port for `hang_s`; what reached that one's socket is counted when it goes."""

    def __init__(self, port, period_s, hang_s):
        self.port, self.period_s, self.hang_s = port, period_s, hang_s
        self.corrections = []          # (timestamp, distance mm)
        self.hung_messages = 0
        self.drops = self.hangs = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self):
        self._thread.start()

    def _received(self, conn, received):
        m = received.message
        if m.message_type == "TRANSFORM" and m.device_name == "Correction":
            with self._lock:
                self.corrections.append((m.timestamp, float(np.linalg.norm(m.matrix[:3, 3]))))

    def _run(self):
        while not self._stop.is_set():
            # B023: the greeting runs only while this period's server does (it stops before the next)
            server: IGTLServer = IGTLServer("127.0.0.1", self.port, on_message=self._received,
                                on_connect=lambda c: server.send(  # noqa: B023
                                    c, StatusMessage(1, 0, "OK", "", device_name="CURRENT_STATUS")))
            server.start()
            self._stop.wait(self.period_s)
            server.stop()
            if self._stop.is_set():
                return
            self.drops += 1
            self._hang()

    def _hang(self):
        listener = socket.create_server(("127.0.0.1", self.port))
        listener.settimeout(0.2)
        accepted = []
        end = time.monotonic() + self.hang_s
        while time.monotonic() < end and not self._stop.is_set():
            try:
                accepted.append(listener.accept()[0])
            except TimeoutError:
                pass
        self.hangs += 1
        for sock in accepted:          # what it was sent and never read
            buffer = bytearray()
            sock.setblocking(False)
            try:
                while chunk := sock.recv(1 << 20):
                    buffer += chunk
            except BlockingIOError:
                pass
            self.hung_messages += _message_count(buffer)
            sock.close()
        listener.close()

    def stop(self):
        self._stop.set()
        self._thread.join(timeout=30)


# ------------------------------------------------------------------------------ the run
def run_soak(options: SoakOptions, out=None) -> SoakReport:
    out = out or sys.stdout
    report = SoakReport(options)
    geometry, frames = simulated_frames(options.size)
    blank = np.random.default_rng(1).normal(40.0, 10.0, frames[0].shape).astype(np.float32)
    encoded = [encode(ImageMessage(f, geometry, device_name="Scanner")) for f in frames]
    encoded_blank = encode(ImageMessage(blank, geometry, device_name="Scanner"))
    port, robot_port = free_port(), free_port()
    robot = _Robot(robot_port, options.robot_period_s, options.robot_hang_s)
    robot.start()
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
    log_fd, log_path = tempfile.mkstemp(prefix="chic-bench-soak-", suffix=".log")
    os.close(log_fd)
    with open(log_path, "w") as log_file:
        child = subprocess.Popen([sys.executable, "-c", "from CHICTracking.Logic.bench.soak import _serve_child; "
                                  f"_serve_child({port}, {robot_port}, {options.max_step_mm})"],
                                 stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log_file, env=env, text=True)
    assert child.stdin is not None and child.stdout is not None   # both PIPE
    if child.stdout.readline().strip() != "ready":
        child.kill()
        raise RuntimeError("the soak's serve did not start")
    # by the image's header stamp (rounded to 1 µs): when it was sent, its CHICStatus answers
    # (received time, code, text), when its pose came, which images were blank
    sent_at: dict[float, float] = {}
    answers: dict[float, list[tuple[float, int, str]]] = {}
    poses: dict[float, float] = {}
    blanks: set[float] = set()
    lock = threading.Lock()

    def scanner_got(received):
        m = received.message
        with lock:
            key = round(m.timestamp, 6)
            if key not in sent_at:
                return
            if m.message_type == "STATUS" and m.device_name == "CHICStatus":
                answers.setdefault(key, []).append((received.received_time, m.code, m.status_string))
            elif m.message_type == "TRANSFORM" and m.device_name == "FiducialToScanner":
                poses[key] = received.received_time

    probe = None
    readers, slow, silent = [], [], None
    try:
        for k in range(options.readers):
            client = IGTLClient(on_message=scanner_got if k == 0 else None, queue_size=0)
            client.connect("127.0.0.1", port)
            readers.append(client)
        # the pose the frames were simulated about (bench.network.simulated_frames): corrections of 0-2 mm
        target = demo_poses(geometry, (options.size,) * 2).target
        readers[min(1, len(readers) - 1)].send(TransformMessage(target, device_name="TargetToScanner"))
        slow = [_RawReader(port, options.slow_read_bytes_per_s) for _ in range(options.slow_readers)]
        silent = _Silent(port, options.silent_clients)
        probe = benchmark_child(env, f"_wake_up_delays({options.duration_s})")
        assert probe.stdin is not None   # benchmark_child: a PIPE
        probe.stdin.write("start\n")
        probe.stdin.flush()
        rss, cpu0, t0 = [], process_cpu_s(child.pid), time.monotonic()
        period, k, next_tick, next_sample = 1.0 / options.rate_hz, 0, time.perf_counter(), time.monotonic()
        print(f"bench-soak: {options.duration_s:.0f} s at {options.rate_hz:g} images/s ({options.size}²), "
              f"{options.readers} readers, {options.slow_readers} slow, {options.silent_clients} silent, robot dropped "
              f"every {options.robot_period_s:g} s and hanging {options.robot_hang_s:g} s", file=out, flush=True)
        while (now := time.monotonic()) - t0 < options.duration_s:
            is_blank = options.blank_every and k % options.blank_every == options.blank_every - 1
            stamp = time.time()
            data = restamp(encoded_blank if is_blank else encoded[k % len(encoded)], stamp)
            key = round(parse_header(data[:HEADER_SIZE]).timestamp, 6)
            with lock:
                sent_at[key] = stamp
                if is_blank:
                    blanks.add(key)
            readers[0].send_encoded(data)
            k += 1
            if now >= next_sample:
                rss.append((now - t0, memory_mib(child.pid)))
                if len(rss) % 5 == 0:
                    child.stdin.write("snapshot\n")
                    child.stdin.flush()
                    silent.check(json.loads(child.stdout.readline()))
                next_sample += 1.0
                if len(rss) % 60 == 0:
                    print(f"  {now - t0:5.0f} s: {k} images, serve RSS {rss[-1][1]:.1f} MiB", file=out, flush=True)
            next_tick += period
            delay = next_tick - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        elapsed = time.monotonic() - t0
        report.server_cpu_percent = (process_cpu_s(child.pid) - cpu0) / elapsed * 100.0
        report.images_sent = k
        _wait_until(lambda: _all_answered(sent_at, answers, lock), LAST_ANSWERS_S)
        for reader in slow:
            reader.catch_up()
        time.sleep(0.5)
        child.stdin.write("snapshot\n")
        child.stdin.flush()
        live = json.loads(child.stdout.readline())
        # what serve had sent before the snapshot, each reader has read (a loaded machine takes longer)
        _wait_until(lambda: all(received >= live[str(port)].get("sent", 0)
                                for _, port, received in _reader_counts(readers, slow) if str(port) in live),
                    LAST_ANSWERS_S)
        _account_clients(report, readers, slow, silent, live)
        rss.append((time.monotonic() - t0, memory_mib(child.pid)))
        robot.stop()
        child.stdin.close()
        final = child.stdout.readline()
        code = child.wait(timeout=60)
        late = json.loads(probe.communicate(timeout=options.duration_s + 60)[0])
    finally:   # whatever failed, no process or thread of the run outlives it
        for proc in (child, probe):
            if proc is not None and proc.poll() is None:
                proc.kill()
        robot.stop()
        for c in readers:
            c.close()
        for reader in slow:
            reader.close()
        if silent is not None:
            silent.close()
    report.server = json.loads(final) if final else {}
    report.dropped = report.server.get("totals", {}).get("dropped_out", 0)
    report.silent_disconnects = silent.disconnects
    report.machine = latency_row("machine", options.rate_hz, len(late), late, options.duration_s)
    _account_answers(report, sent_at, answers, poses)
    _check_gates(report, robot, answers, blanks, options)
    warm = [m for t, m in rss if t >= options.warm_s] or [m for _, m in rss]
    report.rss_mib = {"start": warm[0], "max": max(warm), "end": warm[-1]}
    with open(log_path) as f:
        log_text = f.read()
    if code != 0:
        report.crashes.append(f"serve exited with {code}")
    report.crashes += [line for line in log_text.splitlines() if line.startswith("Traceback")]
    os.unlink(log_path)
    _print(report, out)
    return report


def _wait_until(condition, timeout_s: float) -> None:
    """Until `condition()` holds or `timeout_s` s pass; what still fails is counted by the caller."""
    end = time.monotonic() + timeout_s
    while not condition() and time.monotonic() < end:
        time.sleep(0.05)


def _all_answered(sent_at, answers, lock) -> bool:
    with lock:
        return all(key in answers for key in sent_at)


def _reader_counts(readers, slow) -> list:
    """(kind, local port, messages received) of every reading client."""
    rows = [("reader", c.connection.writer.get_extra_info("sockname")[1], c.connection.stats.received) for c in readers]
    return rows + [("slow reader", r.local_port, r.received) for r in slow]


def _account_clients(report, readers, slow, silent, live):
    """Per reading client: what serve counted as sent to it and what it received (after the
    catch-up, with serve still up: the two must be equal), and what serve counted as dropped."""
    for kind, local_port, received in _reader_counts(readers, slow):
        if str(local_port) not in live:   # serve dropped a client that reads: what it lost is unknown
            report.readers_disconnected += 1
            report.clients.append({"kind": kind, "received": received, "sent": None, "dropped": None})
            continue
        stats = live[str(local_port)]
        sent = stats.get("sent", 0)
        report.clients.append({"kind": kind, "received": received, "sent": sent,
                               "dropped": stats.get("dropped_out", 0)})
        report.lost += max(sent - received, 0)
    for port in silent.ports():
        stats = live.get(str(port), {})
        report.clients.append({"kind": "silent", "received": 0, "sent": stats.get("sent", 0),
                               "dropped": stats.get("dropped_out", 0)})


def _account_answers(report, sent_at, answers, poses):
    latency, pose_latency = [], []
    for key, stamp in sent_at.items():
        got = answers.get(key, [])
        report.unanswered += not got
        report.answered += bool(got)
        report.answered_twice += len(got) > 1
        for received_time, code, _ in got[:1]:
            latency.append((received_time - stamp) * 1e3)
            name = StatusCode(code).name if code in StatusCode._value2member_map_ else str(code)
            report.statuses[name] = report.statuses.get(name, 0) + 1
        if key in poses:
            pose_latency.append((poses[key] - stamp) * 1e3)
    report.latency = latency_row("answer", 0, len(sent_at), latency, 1.0)
    report.pose_latency = latency_row("pose", 0, len(sent_at), pose_latency, 1.0)


def _check_gates(report, robot, answers, blanks, options):
    """Every Correction a robot got: for an image whose CHICStatus said OK and 'robot: Correction
    sent', not a blank one, within the step limit."""
    passed = {key for key, got in answers.items()
              if got and got[0][1] == StatusCode.OK and "robot: Correction sent" in got[0][2]}
    for stamp, distance in robot.corrections:
        key = round(stamp, 6)
        if key in blanks:
            report.gate_violations.append(f"a blank image's correction reached the robot ({key})")
        elif key not in passed:
            report.gate_violations.append(f"a correction reached the robot without its gates passed ({key})")
        if distance > options.max_step_mm + 1e-3:
            report.gate_violations.append(f"a {distance:.2f} mm correction reached the robot")
    report.robot = {"received": len(robot.corrections), "received_by_hanging_robot": robot.hung_messages,
                    "drops": robot.drops, "hangs": robot.hangs, "gated_for_robot": len(passed)}


def _print(report, out):
    s, r = report.server, report.robot
    def f(v):
        return "-" if v is None else f"{v:.1f}"

    lat, pose, machine = report.latency, report.pose_latency, report.machine
    print(f"images {report.images_sent}, answered {report.answered}, unanswered {report.unanswered}, "
          f"answered twice {report.answered_twice}; CHICStatus "
          + ", ".join(f"{k} {v}" for k, v in sorted(report.statuses.items())),
          file=out)
    print(f"serve: tracked {s.get('tracked')}, skipped {s.get('skipped')}, refused {s.get('refused')}, "
          f"poses {s.get('poses_sent')}, corrections {s.get('corrections_sent')}, to robot {s.get('robot_sent')}; "
          f"connections {s.get('accepted')}; CPU {report.server_cpu_percent:.0f} %", file=out)
    print(f"latency ms (image -> CHICStatus): p50 {f(lat['p50_ms'])} p99 {f(lat['p99_ms'])} max {f(lat['max_ms'])}; "
          f"(-> FiducialToScanner): p50 {f(pose['p50_ms'])} p99 {f(pose['p99_ms'])}; "
          f"machine stalls per 5 ms: p50 {f(machine['p50_ms'])} p99 {f(machine['p99_ms'])} "
          f"max {f(machine['max_ms'])}", file=out)
    for c in report.clients:
        if c["sent"] is None:
            print(f"  {c['kind']:<11} received {c['received']:>7}, DISCONNECTED by serve", file=out)
        else:
            print(f"  {c['kind']:<11} received {c['received']:>7}, serve sent {c['sent']:>7}, "
                  f"dropped {c['dropped']:>6}",
                  file=out)
    print(f"messages lost {report.lost}; reading clients disconnected {report.readers_disconnected}; dropped and "
          f"counted by serve {report.dropped}; silent clients disconnected {report.silent_disconnects}", file=out)
    print(f"robot: {r['received']} corrections received, {r['received_by_hanging_robot']} sent into the hanging robot, "
          f"{r['gated_for_robot']} images gated for it; dropped {r['drops']}, hung {r['hangs']}; gate violations "
          f"{len(report.gate_violations)}", file=out)
    m = report.rss_mib
    print(f"serve RSS MiB: start {m['start']:.1f}, max {m['max']:.1f}, end {m['end']:.1f} "
          f"(bound: start + {report.options.memory_bound_mib:g}); crashes {len(report.crashes)}; "
          f"{'OK' if report.ok else 'FAILED'}", file=out, flush=True)


# ------------------------------------------------------------------------------ dicom-serve
@dataclass(frozen=True)
class DicomSoakOptions:
    """Images, sending clients at once, Success statuses between two SIGKILLs, pixels."""
    images: int = 2000
    senders: int = 4
    kill_every: int = 200
    size: int = 64


@dataclass
class DicomSoakReport:
    options: DicomSoakOptions
    acknowledged: int = 0          # distinct images answered Success
    kills: int = 0
    starts: int = 0
    resent: int = 0                # C-STOREs sent again after a kill (those in flight when it landed)
    stored: int = 0                # images in the database after the last restart
    missing: list = field(default_factory=list)        # acknowledged, but not in the store or the database
    tracked: int = 0
    untracked: int = 0
    tracked_twice: int = 0
    integrity: str = ""
    wall_s: float = 0.0

    @property
    def ok(self) -> bool:
        return (self.acknowledged == self.options.images and not self.missing and not self.untracked
                and not self.tracked_twice and self.integrity == "ok")

    def as_dict(self) -> dict:
        d = asdict(self)
        d["ok"] = self.ok
        return d


def start_dicom_serve(db, store, *options):
    """`dicom-serve` in a child process on a free loopback port, full images, with `options`;
    returns (process, port) once it listens."""
    proc = subprocess.Popen([sys.executable, "-m", "CHICTracking.Logic.cli", "dicom-serve", "--listen", "127.0.0.1:0",
                             "--db", str(db), "--store", str(store), "--no-crop", "--log-level", "ERROR", *options],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    assert proc.stdout is not None   # a PIPE
    line = proc.stdout.readline()
    if not line.startswith("dicom-serve listening on"):
        proc.kill()
        raise RuntimeError(f"dicom-serve did not start: {line!r}")
    return proc, int(line.split()[3].rsplit(":", 1)[1])


def _send(tool, port, files, sent, acknowledged, lock, on_ack):
    """One storescu association for `files`; every C-STORE begun counts in `sent` (path -> times),
    every Success goes into the set `acknowledged`."""
    proc = subprocess.Popen([tool, "-v", "-aec", "CHICTRACK", "127.0.0.1", str(port), *map(str, files)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, "TCP_NODELAY": "1"})
    assert proc.stdout is not None   # a PIPE
    current = None
    for line in proc.stdout:
        if "Sending file:" in line:
            current = line.split("Sending file:", 1)[1].strip()
            with lock:
                sent[current] = sent.get(current, 0) + 1
        elif "Received Store Response (Success)" in line and current is not None:
            with lock:
                acknowledged.add(current)
            on_ack()
    proc.wait()


def run_dicom_soak(options: DicomSoakOptions, folder, out=None) -> DicomSoakReport:
    """`dicom-serve` taking `images` noise-only MR slices from `senders` storescu clients at once,
    killed with SIGKILL after every `kill_every` Success statuses and started again, until every
    image got a Success; then every acknowledged image must be in the store and the database, and
    each tracked exactly once."""
    import signal
    import sqlite3
    from pathlib import Path

    import pydicom

    from .dicom_intake import dcmtk_tool, simulated_slices, write_series

    out = out or sys.stdout
    tool = dcmtk_tool("storescu")
    if tool is None:
        raise FileNotFoundError("dcmtk storescu not found (apt-get install dcmtk)")
    folder = Path(folder)
    report = DicomSoakReport(options)
    t0 = time.monotonic()
    files = write_series(simulated_slices(options.images, shape=(options.size,) * 2, fiducial=None), folder / "in")
    uid_of = {str(p): str(pydicom.dcmread(p, stop_before_pixels=True).SOPInstanceUID) for p in files}
    db, store = folder / "tracking.sqlite", folder / "store"
    sent: dict[str, int] = {}        # path -> C-STOREs begun
    acknowledged: set[str] = set()   # paths answered Success
    lock = threading.Lock()
    print(f"bench-soak dicom: {options.images} images from {options.senders} storescu at once, SIGKILL every "
          f"{options.kill_every} Success", file=out, flush=True)
    while len(acknowledged) < options.images:
        server, port = start_dicom_serve(db, store)
        report.starts += 1
        pending = [p for p in files if str(p) not in acknowledged]
        start_count = len(acknowledged)
        killed = threading.Event()

        def on_ack(start_count=start_count, killed=killed, server=server):   # this start's, bound now
            if len(acknowledged) - start_count >= options.kill_every and not killed.is_set():
                killed.set()
                os.kill(server.pid, signal.SIGKILL)

        senders = [threading.Thread(target=_send,
                                    args=(tool, port, pending[k::options.senders], sent, acknowledged, lock, on_ack))
                   for k in range(options.senders)]
        for s in senders:
            s.start()
        for s in senders:
            s.join()
        if killed.is_set():
            report.kills += 1
            server.wait(10)
            if len(acknowledged) == options.images:   # a last start, to track what the kill left untracked
                server, port = start_dicom_serve(db, store)
                report.starts += 1
                killed.clear()
        if not killed.is_set():   # this server tracks what is left, then stops in order
            wait_results(db, len(files), 300)
            server.send_signal(signal.SIGTERM)
            server.wait(60)
        print(f"  start {report.starts}: {len(acknowledged)} of {options.images} acknowledged", file=out, flush=True)
    report.acknowledged = len(acknowledged)
    report.resent = sum(n - 1 for n in sent.values())
    conn = sqlite3.connect(db)
    try:
        report.integrity = conn.execute("PRAGMA integrity_check").fetchone()[0]
        stored = dict(conn.execute("SELECT sop_instance_uid, file_path FROM images").fetchall())
        report.stored = len(stored)
        report.missing = [p for p in acknowledged if uid_of[p] not in stored or not Path(stored[uid_of[p]]).is_file()]
        report.tracked = conn.execute("SELECT COUNT(DISTINCT image_id) FROM results").fetchone()[0]
        report.untracked = conn.execute("SELECT COUNT(*) FROM images i LEFT JOIN results r ON r.image_id = i.id "
                                        "WHERE r.id IS NULL").fetchone()[0]
        report.tracked_twice = conn.execute("SELECT COUNT(*) FROM (SELECT image_id FROM results GROUP BY image_id "
                                            "HAVING COUNT(*) > 1)").fetchone()[0]
    finally:
        conn.close()
    report.wall_s = time.monotonic() - t0
    print(f"dicom-serve: {report.acknowledged} acknowledged, {report.kills} SIGKILLs, {report.starts} starts, "
          f"{report.resent} resent after a kill; stored {report.stored}, missing {len(report.missing)}; tracked "
          f"{report.tracked}, untracked {report.untracked}, tracked twice {report.tracked_twice}; integrity "
          f"{report.integrity}; {report.wall_s:.0f} s; {'OK' if report.ok else 'FAILED'}", file=out, flush=True)
    return report


def wait_results(db, count, timeout_s):
    """Wait (up to `timeout_s`) until `count` images of `db` have a result."""
    import sqlite3
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        conn = sqlite3.connect(db)
        try:
            done = conn.execute("SELECT COUNT(DISTINCT image_id) FROM results").fetchone()[0]
        finally:
            conn.close()
        if done >= count:
            return
        time.sleep(0.2)
