"""`chic-track bench-net`: IMAGE-in to FiducialToScanner-out latency of `chic-track serve` on
loopback, beside two round trips measured in the same run:

- `pyigtl`  stock pyigtl 0.3.4 client -> server -> client: the server answers each IMAGE with a
            TRANSFORM (no tracking) -- what the transport alone cost before; used as a pyigtl user
            would, so its times include building and packing each IMAGE (the others send slices
            encoded beforehand and only restamped);
- `echo`    the same round trip over our transport (IGTLServer / IGTLClient);
- `serve`   the real tracking server (registration + gates) in a child process, fed simulated
            256x256 slices; its CPU use is read from /proc (percent of one core); at the highest
            rate it is saturated, so its answers/s is the tracking throughput;
- `track`   the pipeline alone (registration + gates, no network; after the first pose in the
            valid tracking area, as `serve`) on the same slices, in this process, back to back:
            the floor under `serve`'s latency;
- `machine` measured in its own process while `serve` runs at each rate: a loop of 1 ms sleeps
            adds up how late its wake-ups are in every 5 ms of the run (about one slice's work). The
            row's p50/p99/max are over those 5 ms windows (sent = answered = their number): the
            time this machine was not running a ready process. A virtual machine's vCPU is
            sometimes not scheduled for tens of ms; no server on it can have a p99 below its work
            plus this row's p99, so read `serve`'s tail beside it.

Per rate: images sent, answers received, frames the server skipped (latest wins), latency p50 /
p99 / max in ms (answer arrival minus IMAGE send, one clock), answers per second. Images are
pre-rendered and pre-encoded except for their timestamp, so the client costs little.
"""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time

import numpy as np

from ..igtl.messages import HEADER_SIZE, ImageMessage, TransformMessage, encode, parse_header, restamp
from ..igtl.transport import IGTLClient, IGTLServer
from ..tracking.status import StatusCode


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def latency_row(name, rate, sent, latencies_ms, elapsed, extra=None) -> dict:
    lat = np.asarray(latencies_ms, dtype=float)
    row = {"mode": name, "rate_hz": rate, "sent": sent, "answered": int(lat.size),
           "p50_ms": float(np.percentile(lat, 50)) if lat.size else None,
           "p99_ms": float(np.percentile(lat, 99)) if lat.size else None,
           "max_ms": float(lat.max()) if lat.size else None,
           "answers_per_s": lat.size / elapsed if elapsed > 0 else 0.0}
    row.update(extra or {})
    return row


def _paced(rate, seconds, send):
    """Call send(k) at `rate` per second (inf: back to back) for `seconds`; returns (count, elapsed)."""
    period = 0.0 if not np.isfinite(rate) else 1.0 / rate
    t0 = time.perf_counter()
    next_tick, k = t0, 0
    while time.perf_counter() - t0 < seconds:
        send(k)
        k += 1
        next_tick += period
        delay = next_tick - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
    return k, time.perf_counter() - t0


def bench_pyigtl(rate, seconds, pixels) -> dict:
    import pyigtl

    port = free_port()
    server = pyigtl.OpenIGTLinkServer(port=port, local_server=True)
    client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=port)
    stop = threading.Event()

    def echo():
        while not stop.is_set():
            m = server.wait_for_message("Slice", timeout=0.2)
            if m is not None:
                server.send_message(pyigtl.TransformMessage(np.eye(4), device_name="Echo", timestamp=m.timestamp),
                                    wait=False)

    sent_at: dict[float, float] = {}   # header stamp -> send time (s)
    lat: list[float] = []

    def collect():
        while not stop.is_set():
            m = client.wait_for_message("Echo", timeout=0.2)
            if m is not None:
                t = sent_at.pop(round(m.timestamp, 6), None)
                if t is not None:
                    lat.append((time.time() - t) * 1e3)

    threads = [threading.Thread(target=f, daemon=True) for f in (echo, collect)]
    for t in threads:
        t.start()
    end = time.time() + 5
    while not (client.is_connected() and server.is_connected()) and time.time() < end:
        time.sleep(0.01)

    def send(k):
        stamp = time.time()
        sent_at[round(pyigtl.MessageBase.parse_header(_stamp_header(stamp))["timestamp"], 6)] = stamp
        client.send_message(pyigtl.ImageMessage(pixels, device_name="Slice", timestamp=stamp), wait=False)

    sent, elapsed = _paced(rate, seconds, send)
    time.sleep(0.5)
    stop.set()
    for t in threads:
        t.join()
    client.stop()
    server.stop()
    return latency_row("pyigtl", rate, sent, lat, elapsed)


def _stamp_header(stamp):
    """A header carrying `stamp`, to learn how the 32.32 timestamp field rounds it."""
    return TransformMessage(np.eye(4), device_name="x", timestamp=stamp).pack()[:58]


def bench_echo(rate, seconds, pixels) -> dict:
    server: IGTLServer = IGTLServer("127.0.0.1", 0, on_message=lambda conn, r: server.send(
        conn, TransformMessage(np.eye(4), device_name="Echo", timestamp=r.message.timestamp)))
    server.start()
    sent_at: dict[float, float] = {}
    lat: list[float] = []

    def got(received):
        t = sent_at.pop(round(received.message.timestamp, 6), None)
        if t is not None:
            lat.append((received.received_time - t) * 1e3)

    client = IGTLClient(on_message=got, queue_size=0)
    client.connect("127.0.0.1", server.port)
    encoded = [encode(ImageMessage(pixels, np.diag([0.5, 0.5, 2.0, 1.0]), device_name="Slice"))]

    def send(k):
        data, stamp = _stamped(encoded, k)
        sent_at[round(parse_header(data[:HEADER_SIZE]).timestamp, 6)] = stamp
        client.send_encoded(data)

    sent, elapsed = _paced(rate, seconds, send)
    time.sleep(0.3)
    client.close()
    server.stop()
    return latency_row("echo", rate, sent, lat, elapsed)


def _stamped(encoded, k):
    """Pre-encoded frame k (cyclic) stamped now: (bytes, the stamp)."""
    stamp = time.time()
    return restamp(encoded[k % len(encoded)], stamp), stamp


def process_cpu_s(pid) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _serve_child(port: int) -> None:
    """Entry point of the benchmark's server process (default gates, chic, model)."""
    from ..igtl.tracking_server import TrackingServer
    from ..tracking.pipeline import PipelineConfig, TrackingPipeline

    server = TrackingServer(TrackingPipeline(PipelineConfig()), "127.0.0.1", port)
    server.start()
    print("ready", flush=True)
    sys.stdin.read()
    server.stop()


def simulated_frames(size, count=8, seed=0):
    from ..core.simulate import SimulationOptions, simulate_slice, standard_geometry
    from ..sim.demo import demo_poses

    geometry = standard_geometry(shape=(size, size))
    base = demo_poses(geometry, (size, size)).target
    rng = np.random.default_rng(seed)
    frames = []
    for k in range(count):
        pose = base.copy()
        pose[0, 3] += 0.3 * k
        image = simulate_slice("chic", pose, geometry, SimulationOptions(shape=(size, size)), rng)
        frames.append(image.pixels.astype(np.float32))
    return geometry, frames


def _wake_up_delays(seconds: float, window_s: float = 0.005) -> None:
    """Entry point of the jitter probe: once told to start (a line on stdin, after its imports),
    sleep 1 ms over and over for `seconds`; print, as JSON, the summed lateness of the wake-ups
    (ms) in each `window_s` of the run."""
    print("ready", flush=True)
    sys.stdin.readline()
    t0 = time.perf_counter()
    woke, late = [], []
    while (now := time.perf_counter()) - t0 < seconds:
        time.sleep(0.001)
        woke.append(time.perf_counter() - t0)
        late.append((woke[-1] - (now - t0) - 0.001) * 1e3)
    per_window = np.bincount((np.asarray(woke) / window_s).astype(int), weights=np.maximum(late, 0.0))
    print(json.dumps(per_window.tolist()), flush=True)


def benchmark_child(env, call: str) -> subprocess.Popen:
    """A Python child running `call` from this module, returned once it has printed "ready"."""
    child = subprocess.Popen([sys.executable, "-c",
                              f"from CHICTracking.Logic.bench.network import {call.split('(')[0]}; {call}"],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env, text=True)
    assert child.stdin is not None and child.stdout is not None   # both PIPE
    if child.stdout.readline().strip() != "ready":
        child.kill()
        raise RuntimeError(f"benchmark child {call} did not start")
    return child


def bench_serve(rates, seconds, size) -> list[dict]:
    geometry, frames = simulated_frames(size)
    port = free_port()
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
    child = benchmark_child(env, f"_serve_child({port})")
    rows, probe = [], None
    try:
        sent_at: dict[float, float] = {}
        lat: list[float] = []
        skipped = [0]
        lock = threading.Lock()

        def got(received):
            m = received.message
            if m.message_type == "TRANSFORM" and m.device_name == "FiducialToScanner":
                with lock:
                    t = sent_at.pop(round(m.timestamp, 6), None)
                if t is not None:
                    lat.append((received.received_time - t) * 1e3)
            elif m.message_type == "STATUS" and m.device_name == "CHICStatus" and m.code == StatusCode.BUSY:
                skipped[0] += 1

        client = IGTLClient(on_message=got, queue_size=0)
        client.connect("127.0.0.1", port)
        encoded = [encode(ImageMessage(f, geometry, device_name="Slice")) for f in frames]
        for rate in rates:
            lat.clear()
            skipped[0] = 0
            with lock:
                sent_at.clear()
            probe = benchmark_child(env, f"_wake_up_delays({seconds})")
            assert probe.stdin is not None   # benchmark_child: a PIPE
            probe.stdin.write("start\n")
            probe.stdin.flush()
            cpu0 = process_cpu_s(child.pid)

            def send(k):
                data, stamp = _stamped(encoded, k)
                with lock:
                    sent_at[round(parse_header(data[:HEADER_SIZE]).timestamp, 6)] = stamp
                client.send_encoded(data)

            sent, elapsed = _paced(rate, seconds, send)
            time.sleep(0.5)
            cpu = (process_cpu_s(child.pid) - cpu0) / (elapsed + 0.5) * 100.0
            rows.append(latency_row("serve", rate, sent, list(lat), elapsed,
                               {"skipped": skipped[0], "server_cpu_percent": cpu}))
            late = json.loads(probe.communicate(timeout=seconds + 30)[0])
            rows.append(latency_row("machine", rate, len(late), late, seconds, {"answers_per_s": None}))
        client.close()
    finally:
        if probe is not None and probe.poll() is None:
            probe.kill()
        assert child.stdin is not None   # benchmark_child: a PIPE
        child.stdin.close()
        child.wait(timeout=15)
    return rows


def bench_track(seconds, size) -> dict:
    from ..core.image_io import SliceImage
    from ..tracking.pipeline import TrackingPipeline

    geometry, frames = simulated_frames(size)
    pipeline = TrackingPipeline()
    times: list[float] = []
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        image = SliceImage(frames[len(times) % len(frames)].astype(float), geometry)
        start = time.perf_counter()
        pipeline.process(image, stream="bench")   # one stream: the tracking path, as serve
        times.append((time.perf_counter() - start) * 1e3)
    return latency_row("track", float("nan"), len(times), times, time.perf_counter() - t0)


def bench_brp(seconds: float, ack_delay_s: float = 0.2, completion_delay_s: float = 0.3, travel_s: float = 3.0,
              reconnect: bool = True) -> dict:
    """A BRP session of `serve` (pace auto) with robot-sim (these delays, a travel of `travel_s` s
    to the targeting position), scanner-sim following it at 10 images/s: the handshake time of each
    phase and transfer (ms), ACK latency p50/p99 (ms) over commands, transfers and NPOS, the NPOS
    counts; the time from the robot's TGT to its first NPOS (s), how many MOVE_TO_TARGET it was asked
    and answered 13, the START_UPs it got. With `reconnect`, once NPOS flow the robot's link is cut
    (robot-sim drops its connections) and the same figures are taken after it (the session resumes)."""
    import threading

    from ..core.simulate import standard_geometry
    from ..igtl.brp_procedure import Pace
    from ..igtl.brp_session import BRPSession, BRPSettings
    from ..igtl.messages import TransformMessage
    from ..igtl.robot_link import RobotLinkSpec
    from ..igtl.robot_reports import RobotProtocol
    from ..igtl.tracking_server import TrackingServer
    from ..igtl.transport import IGTLClient
    from ..sim.demo import demo_poses
    from ..sim.robot_sim import RobotSim, RobotSimConfig
    from ..sim.scanner_sim import ScannerSim
    from ..tracking.pipeline import TrackingPipeline

    geometry = standard_geometry()
    poses = demo_poses(geometry)
    robot = RobotSim(poses.start, port=0, config=RobotSimConfig(protocol="brp", ack_delay_s=ack_delay_s,
                                                                completion_delay_s=completion_delay_s,
                                                                travel_s=travel_s))
    robot.start()
    # a benchmark: the phases are paced automatically (no operator)
    server = TrackingServer(TrackingPipeline(), port=0,
                            robot=RobotLinkSpec(RobotProtocol.BRP, "127.0.0.1", robot.port,
                                                BRPSettings(pace=Pace.AUTO)))
    link = server.robot
    assert isinstance(link, BRPSession)   # its statistics and faults are the BRP session's
    server.start()
    operator = IGTLClient()
    operator.connect("127.0.0.1", server.port)
    operator.send(TransformMessage(poses.target, device_name="TargetToScanner"))
    operator.close(flush_s=1.0)   # the target stays; nobody needs to read the broadcasts
    scanner = ScannerSim("127.0.0.1", server.port, rate_hz=10.0, follow=("127.0.0.1", robot.port), geometry=geometry)
    scanner.connect()
    feeder = threading.Thread(target=scanner.run, kwargs={"duration_s": seconds}, daemon=True)
    feeder.start()
    before = after = None
    try:
        if reconnect and _wait(lambda: link.stats.npos_acked >= 10, seconds / 2):
            before = _brp_figures(robot, 0, link)
            cut = len(robot.events)
            robot.server.io.call(robot._drop_all)
            _wait(lambda: link.stats.npos_acked >= before["npos_acked"] + 10, seconds / 2)
            after = _brp_figures(robot, cut, link)
        feeder.join()
        time.sleep(0.5)
    finally:
        scanner.stop()
        feeder.join(timeout=10)
        scanner.close()
        server.stop()
        robot.stop()
    st = link.stats
    whole = _brp_figures(robot, 0, link)
    return {"mode": "brp", "ack_delay_ms": ack_delay_s * 1e3, "completion_delay_ms": completion_delay_s * 1e3,
            "travel_s": travel_s, "handshake_ms": {k: round(v * 1e3, 1) for k, v in st.handshake_s.items()},
            "ack_p50_ms": st.ack_percentile_ms(50), "ack_p99_ms": st.ack_percentile_ms(99),
            "npos_sent": st.npos_sent, "npos_acked": st.npos_acked, "npos_skipped": st.npos_skipped,
            "npos_unacknowledged": st.npos_unacknowledged, "faults": list(link.faults), "summary": st.describe(),
            "start_ups": robot.start_ups, "first": before or whole, "after_reconnect": after}


def _wait(predicate, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.05)
    return predicate()


def _brp_figures(robot, since: int, link) -> dict:
    """From robot-sim's log from event `since` on: TGT to first NPOS (s), MOVE_TO_TARGET asked and
    answered 13, START_UPs; the link's NPOS counts now."""
    events = robot.events[since:]
    tgt = next((e.time for e in events if e.kind == "recv" and e.detail.startswith("TRANSFORM TGT_")), None)
    npos = next((e.time for e in events if e.kind == "recv" and e.detail.startswith("TRANSFORM NPOS_")), None)
    return {"tgt_to_first_npos_s": None if tgt is None or npos is None else round(npos - tgt, 2),
            "move_asked": len([e for e in events if e.kind == "phase" and e.detail == "MOVE_TO_TARGET"]),
            "not_ready": len([e for e in events if e.kind == "not-ready"]),
            "start_ups": len([e for e in events if e.kind == "phase" and e.detail == "START_UP"]),
            "npos_sent": link.stats.npos_sent, "npos_acked": link.stats.npos_acked}


def _describe_brp(figures: dict) -> str:
    lag = figures["tgt_to_first_npos_s"]
    return (f"TGT to first NPOS {'-' if lag is None else f'{lag:.2f} s'}, MOVE_TO_TARGET asked "
            f"{figures['move_asked']}x ({figures['not_ready']} not ready), START_UP {figures['start_ups']}, "
            f"NPOS sent {figures['npos_sent']}, acked {figures['npos_acked']}")


def run_bench(rates=(10.0, 30.0, 100.0), seconds=5.0, size=256, json_path=None, out=None) -> list[dict]:
    out = out or sys.stdout
    pixels = np.zeros((size, size), np.float32)
    rows = []
    for rate in rates:
        rows.append(bench_pyigtl(rate, seconds, pixels))
        rows.append(bench_echo(rate, seconds, pixels))
    rows.extend(bench_serve(list(rates), seconds, size))
    rows.append(bench_track(seconds, size))
    print(f"{'mode':<7} {'rate/s':>7} {'sent':>6} {'answered':>8} {'skipped':>7} {'p50 ms':>8} {'p99 ms':>8} "
          f"{'max ms':>8} {'answers/s':>9} {'cpu %':>6}", file=out)
    def f(v):
        return f"{v:8.2f}" if v is not None else f"{'-':>8}"

    for r in rows:
        print(f"{r['mode']:<7} {r['rate_hz']:>7.0f} {r['sent']:>6} {r['answered']:>8} {r.get('skipped', '-'):>7} "
              f"{f(r['p50_ms'])} {f(r['p99_ms'])} {f(r['max_ms'])} "
              f"{'-' if r['answers_per_s'] is None else format(r['answers_per_s'], '.1f'):>9} "
              f"{r.get('server_cpu_percent', float('nan')):>6.0f}", file=out)
    brp = bench_brp(max(seconds * 4, 30.0))
    print(f"brp (robot ACK after {brp['ack_delay_ms']:.0f} ms, completion {brp['completion_delay_ms']:.0f} ms later, "
          f"travel {brp['travel_s']:g} s): {brp['summary']}; faults {len(brp['faults'])}; START_UP {brp['start_ups']}",
          file=out)
    print(f"  first: {_describe_brp(brp['first'])}", file=out)
    if brp["after_reconnect"] is not None:
        print(f"  after the robot's link was cut and made again: {_describe_brp(brp['after_reconnect'])}", file=out)
    rows.append(brp)
    if json_path:
        with open(json_path, "w") as fh:
            json.dump(rows, fh, indent=1, default=lambda v: None if v != v else v)
    return rows
