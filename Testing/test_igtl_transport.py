"""Transport robustness: malformed input closes only the offending connection, the server keeps
serving with bounded memory, and queues overflow by dropping the oldest, counted."""
import logging
import os
import socket
import struct
import time

import numpy as np
import pytest
from support import WAIT_S, wait_for

from CHICTracking.Logic.igtl.messages import (
    HEADER_SIZE,
    ImageMessage,
    RawMessage,
    StatusMessage,
    TransformMessage,
    encode,
)
from CHICTracking.Logic.igtl.throttle import LogThrottle
from CHICTracking.Logic.igtl.transport import IGTLClient, IGTLServer, Limits


@pytest.fixture
def server():
    got = []
    srv = IGTLServer("127.0.0.1", 0, on_message=lambda conn, received: got.append(received),
                     limits=Limits(max_body_bytes=1 << 20, send_queue_messages=32,
                                   send_queue_bytes=4 << 20, stall_timeout_s=1.0, max_clients=16))
    srv.start()
    srv.got = got
    yield srv
    srv.stop()


def raw_connection(port, source="127.0.0.1"):
    """A plain TCP connection from loopback address `source` (the server sees that peer host)."""
    return socket.create_connection(("127.0.0.1", port), timeout=WAIT_S, source_address=(source, 0))


def closed_by_peer(sock, timeout=WAIT_S):
    sock.settimeout(timeout)
    try:
        while True:
            data = sock.recv(65536)
            if not data:
                return True
    except ConnectionResetError:
        return True
    except TimeoutError:
        return False


def still_serving(srv):
    """A well-behaved client still gets its message through."""
    before = len(srv.got)
    with raw_connection(srv.port) as s:
        s.sendall(encode(TransformMessage(np.eye(4), device_name="Probe")))
        return wait_for(lambda: any(r.message.device_name == "Probe" for r in srv.got[before:]))


def header_bytes(mtype=b"TRANSFORM", name=b"T", size=48, crc=0, version=1):
    return struct.pack(">H12s20sIIQQ", version, mtype, name, 0, 0, size, crc)


@pytest.mark.parametrize("payload", [
    os.urandom(4096),
    header_bytes(size=1 << 62),
    header_bytes(version=9) + b"\0" * 48,
    header_bytes(crc=12345) + b"\0" * 48,
    header_bytes(mtype=b"\x01\x02") + b"\0" * 48,
    encode(RawMessage("TRANSFORM", b"\0" * 7, device_name="Short")),
], ids=["random", "body-2^62", "version", "crc", "type-bytes", "short-body"])
def test_malformed_input_closes_that_connection_only(server, payload):
    with raw_connection(server.port) as bad, raw_connection(server.port) as good:
        assert wait_for(lambda: server.client_count() == 2)
        bad.sendall(payload)
        assert closed_by_peer(bad)
        assert wait_for(lambda: server.client_count() == 1)
        good.sendall(encode(TransformMessage(np.eye(4), device_name="Good")))
        assert wait_for(lambda: any(r.message.device_name == "Good" for r in server.got))
    assert still_serving(server)


def test_truncated_header_then_close(server):
    with raw_connection(server.port) as s:
        s.sendall(encode(TransformMessage(np.eye(4), device_name="T"))[:30])
    assert wait_for(lambda: server.client_count() == 0)
    assert server.got == []
    assert still_serving(server)


def test_stalled_message_times_out_idle_peer_stays():
    reasons = []
    srv = IGTLServer("127.0.0.1", 0, limits=Limits(message_timeout_s=0.3),
                     on_disconnect=lambda conn: reasons.append(conn.close_reason))
    srv.start()
    try:
        idle, stalled = raw_connection(srv.port), raw_connection(srv.port)
        assert wait_for(lambda: srv.client_count() == 2)
        stalled.sendall(encode(TransformMessage(np.eye(4), device_name="T"))[:70])
        assert closed_by_peer(stalled)
        assert wait_for(lambda: reasons) and reasons == ["message incomplete: timed out"]   # told after the close
        time.sleep(0.4)
        assert srv.client_count() == 1   # idle between messages is allowed
        idle.close()
        stalled.close()
    finally:
        srv.stop()


def test_unknown_type_is_delivered_not_fatal(server):
    with raw_connection(server.port) as s:
        s.sendall(encode(RawMessage("SENSOR", b"12345678", device_name="Thing")))
        s.sendall(encode(TransformMessage(np.eye(4), device_name="After")))
        assert wait_for(lambda: len(server.got) == 2)
    assert server.got[0].message.message_type == "SENSOR"
    assert server.got[1].message.device_name == "After"


def rss_mb():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def test_thousand_connect_disconnect_cycles(server):
    assert still_serving(server)   # warm up: the first connection allocates the loop's buffers
    before = rss_mb()
    seen = server.accepted + server.refused
    for i in range(1000):
        s = socket.create_connection(("127.0.0.1", server.port))
        if i % 2:
            s.sendall(encode(StatusMessage(1, 0, "OK", "hi", device_name="S")))
        s.close()
    # every connection was either served or, while the storm outran max_clients, refused
    assert wait_for(lambda: server.accepted + server.refused == seen + 1000, timeout=20)
    assert wait_for(lambda: server.client_count() == 0, timeout=10)
    assert still_serving(server)
    # a close may race ahead of the last message: never more than were sent
    assert len([r for r in server.got if r.message.device_name == "S"]) <= 500
    assert wait_for(lambda: server.client_count() == 0)
    # nothing left behind per connection: only the server's own tasks remain on the loop
    tasks = server.io.run(_task_count(), timeout=WAIT_S)
    assert tasks <= 3
    assert rss_mb() - before < 20


async def _task_count():
    import asyncio
    return len(asyncio.all_tasks())


def test_client_that_never_reads_is_bounded_then_dropped(server):
    lazy = raw_connection(server.port)
    lazy.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    reader = IGTLClient(queue_size=4096)
    reader.connect("127.0.0.1", server.port)
    assert wait_for(lambda: server.client_count() == 2)
    lazy_conn, reading_conn = sorted(server.connections.values(), key=lambda c: c.id)
    image = ImageMessage(np.zeros((256, 256), np.float32), np.eye(4), device_name="Slice")
    for k in range(1, 201):
        server.broadcast(image)
        # as fast as the reading client takes them, whatever a loaded machine does to its reader
        # thread: a few messages behind at most, far from its queue's limit (16 of these)
        assert wait_for(lambda k=k: reading_conn.stats.sent >= k - 4)
        assert lazy_conn._queued_bytes <= 4 << 20
    assert lazy_conn.stats.dropped_out > 0
    # past the stall timeout (counted from the last byte the peer's kernel took, whenever that
    # was), a message finds the peer not reading
    broadcasts, stalled_since = 200, time.monotonic()
    while not lazy_conn.closed and time.monotonic() - stalled_since < WAIT_S:
        time.sleep(0.1)
        server.broadcast(image)
        broadcasts += 1
    assert lazy_conn.closed and "not reading" in lazy_conn.close_reason
    received = [reader.receive(timeout=WAIT_S) for _ in range(broadcasts)]
    # the reading client lost nothing
    assert None not in received and reader.receive(timeout=0.2) is None and reading_conn.stats.dropped_out == 0, \
        (broadcasts, received.count(None), reading_conn.stats)
    reader.close()
    lazy.close()


def broadcast_numbered(server, count, name):
    """Broadcast ``count`` TRANSFORMs whose x translation is their sequence number."""
    for k in range(count):
        m = np.eye(4)
        m[0, 3] = k
        server.broadcast(TransformMessage(m, device_name=name))


def test_many_clients_each_get_every_broadcast(server):
    clients = [IGTLClient() for _ in range(8)]
    for c in clients:
        c.connect("127.0.0.1", server.port)
    assert wait_for(lambda: server.client_count() == 8)
    broadcast_numbered(server, 20, "FiducialToScanner")
    for c in clients:
        xs = [c.receive(timeout=WAIT_S).message.matrix[0, 3] for _ in range(20)]
        assert xs == list(range(20))
        c.close()


def test_max_clients_refused(server):
    # 8 a host: the default per-host cap
    socks = [raw_connection(server.port, f"127.0.0.{1 + k // 8}") for k in range(16)]
    assert wait_for(lambda: server.client_count() == 16)
    extra = raw_connection(server.port, "127.0.0.3")   # a host with no connection of its own to replace
    assert closed_by_peer(extra)
    assert server.refused == 1 and server.evicted == 0
    for s in socks + [extra]:
        s.close()


def test_slots_per_host_and_the_oldest_silent_connection_of_a_full_host_goes_first():
    srv = IGTLServer("127.0.0.1", 0, limits=Limits(max_clients=6, max_per_host=3, reserved_slots=0))
    srv.start()
    socks = []

    def connect(source="127.0.0.1"):
        socks.append(raw_connection(srv.port, source))
        return socks[-1]
    try:
        first, second, third = connect(), connect(), connect()
        assert wait_for(lambda: srv.client_count() == 3)
        first.sendall(encode(StatusMessage(1, 0, "OK", "here", device_name="S")))   # it is heard from
        assert wait_for(lambda: min(srv.connections.values(), key=lambda c: c.id).heard)
        fourth = connect()
        assert closed_by_peer(second)              # the oldest that has sent nothing, not the first
        fifth = connect()
        assert closed_by_peer(third)
        assert wait_for(lambda: srv.evicted == 2 and srv.client_count() == 3) and srv.refused == 0
        others = [connect("127.0.0.2") for _ in range(3)]   # the server is full now
        assert wait_for(lambda: srv.client_count() == 6)
        stranger = connect("127.0.0.3")   # nothing of its own to replace: refused
        assert closed_by_peer(stranger)
        assert srv.refused == 1 and srv.evicted == 2
        for s in (first, fourth, fifth, *others):
            assert not closed_by_peer(s, timeout=0.05)
    finally:
        srv.stop()
        for s in socks:
            s.close()


def test_log_throttle_one_line_per_key_a_window():
    now = [100.0]
    throttle = LogThrottle(window_s=60.0, max_keys=2, clock=lambda: now[0])
    flood = [throttle.should_log(("refused", "127.0.0.5")) for _ in range(500)]
    assert flood == [True] + [False] * 499 and throttle.count(("refused", "127.0.0.5")) == 500
    assert throttle.should_log(("refused", "127.0.0.2"))          # another peer's first is not hidden
    assert throttle.should_log(("dropped", "127.0.0.5"))          # nor another kind's (a third key:
    assert throttle.count(("refused", "127.0.0.5")) == 0          # the least recent is forgotten)
    now[0] += 59.9
    assert not throttle.should_log(("refused", "127.0.0.2"))
    now[0] += 0.1
    assert throttle.should_log(("refused", "127.0.0.2")) and throttle.count(("refused", "127.0.0.2")) == 3


def test_log_throttle_logs_info_once_a_window_and_debug_else(caplog):
    throttle = LogThrottle(window_s=60.0, clock=lambda: 0.0)
    logger = logging.getLogger("test.throttle")
    with caplog.at_level(logging.DEBUG, logger="test.throttle"):
        for _ in range(3):
            throttle.log(logger, "slice", "slice refused (%s)", "RMS")
    assert [(r.levelno, r.getMessage()) for r in caplog.records] == [
        (logging.INFO, "slice refused (RMS) (1 so far)"), (logging.DEBUG, "slice refused (RMS) (2 so far)"),
        (logging.DEBUG, "slice refused (RMS) (3 so far)")]


def test_allow_list():
    srv = IGTLServer("127.0.0.1", 0, allow=["10.1.2.3"])
    srv.start()
    try:
        s = raw_connection(srv.port)
        assert closed_by_peer(s)
        assert srv.refused == 1 and srv.client_count() == 0
    finally:
        srv.stop()


def test_client_receive_queue_drops_oldest_counted(server):
    client = IGTLClient(queue_size=5)
    client.connect("127.0.0.1", server.port)
    assert wait_for(lambda: server.client_count() == 1)
    broadcast_numbered(server, 12, "F")
    assert wait_for(lambda: client.dropped_in == 7)
    xs = [client.receive(timeout=WAIT_S).message.matrix[0, 3] for _ in range(5)]
    assert xs == [7, 8, 9, 10, 11]
    client.close()


def test_client_reconnects_with_backoff_and_reports_state():
    states = []
    srv = IGTLServer("127.0.0.1", 0)
    port = srv.start()
    client = IGTLClient(reconnect=True, on_state=lambda state, detail: states.append(state))
    client.connect("127.0.0.1", port)
    srv.stop()
    assert wait_for(lambda: client.state == "disconnected")
    srv2 = IGTLServer("127.0.0.1", port)
    srv2.start()
    try:
        assert client.wait_connected(WAIT_S)
        assert states[:3] == ["connecting", "connected", "disconnected"]
        assert client.send(TransformMessage(np.eye(4), device_name="Again"))
    finally:
        client.close()
        srv2.stop()
    assert client.state == "closed"


def test_received_time_and_sender_timestamp(server):
    client = IGTLClient()
    client.connect("127.0.0.1", server.port)
    client.send(TransformMessage(np.eye(4), device_name="T", timestamp=1600000000.5))
    assert wait_for(lambda: len(server.got) == 1)
    client.close()
    assert server.got[0].message.timestamp == pytest.approx(1600000000.5, abs=1e-6)
    assert abs(server.got[0].received_time - time.time()) < 5


def test_sends_header_version_1(server):
    client = IGTLClient()
    client.connect("127.0.0.1", server.port)
    assert wait_for(lambda: server.client_count() == 1)
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen()
    out = IGTLClient()
    out.connect("127.0.0.1", listener.getsockname()[1])
    peer, _ = listener.accept()
    message = TransformMessage(np.eye(4), device_name="T")
    message.header_version = 2
    out.send(message)
    head = peer.recv(HEADER_SIZE, socket.MSG_WAITALL)
    assert struct.unpack(">H", head[:2])[0] == 1
    for c in (client, out):
        c.close()
    peer.close()
    listener.close()


def test_links_notice_a_vanished_peer(server):
    """Keep-alive and the unacknowledged-data limit are set on both ends (a vanished host cannot be
    simulated on loopback without a firewall; the kernel does the rest)."""
    client = IGTLClient(limits=Limits(keepalive_idle_s=7, unacknowledged_timeout_s=4.0))
    try:
        client.connect("127.0.0.1", server.port)
        assert wait_for(lambda: server.client_count() == 1)
        ends = [(client.connection.writer.get_extra_info("socket"), 7, 4000),
                (next(iter(server.connections.values())).writer.get_extra_info("socket"), 5, 10000)]
        for sock, idle, user_timeout in ends:
            assert sock.getsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE) == 1
            if hasattr(socket, "TCP_KEEPIDLE"):
                assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_KEEPIDLE) == idle
                assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_USER_TIMEOUT) == user_timeout
    finally:
        client.close()


def test_default_send_queue_keeps_the_newest_256_then_drops_a_peer_stalled_5_s():
    """The default limits (256 messages / 8 MiB / 5 s): to a peer that never reads, a broadcast
    that does not fit pushes out the OLDEST queued message, so what waits is always the newest 256;
    once the queue has made no progress for 5 s, the next message closes that peer."""
    defaults = Limits()
    assert (defaults.send_queue_messages, defaults.send_queue_bytes, defaults.stall_timeout_s) == (256, 8 << 20, 5.0)
    srv = IGTLServer("127.0.0.1", 0)
    srv.start()
    lazy = socket.socket()
    lazy.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)   # before connect: the window it offers
    lazy.connect(("127.0.0.1", srv.port))
    try:
        assert wait_for(lambda: srv.client_count() == 1)
        (conn,) = srv.connections.values()
        # Small kernel buffers on both ends, so that a few thousand messages fill them and the
        # queue ends full with the peer stalled.
        srv.io.call(lambda: conn.writer.get_extra_info("socket").setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096))
        total = 3000
        for k in range(total):
            m = np.eye(4)
            m[0, 3] = k
            srv.broadcast(TransformMessage(m, device_name="Numbered"))
        queued = srv.io.run(_queued(conn), timeout=30)   # after every broadcast above was queued
        # every message is sent, queued, dropped, or the one the writer holds while the kernel is full
        assert conn.stats.dropped_out > 0
        assert total - 1 <= conn.stats.sent + len(queued) + conn.stats.dropped_out <= total
        numbers = [int(round(decode_transform_x(data))) for data in queued]
        assert len(numbers) == 256 and numbers == list(range(total - 256, total))
        stalled_since = time.monotonic()
        while not conn.closed and time.monotonic() - stalled_since < 15:
            srv.broadcast(TransformMessage(np.eye(4), device_name="Later"))
            time.sleep(0.1)
        assert conn.closed and "not reading" in conn.close_reason
        # 5 s without progress, counted from the last byte the kernel took (at or before the flood's end)
        assert time.monotonic() - stalled_since <= defaults.stall_timeout_s + 1.0
    finally:
        lazy.close()
        srv.stop()


async def _queued(conn):
    return list(conn._queue)


def decode_transform_x(data: bytes) -> float:
    from CHICTracking.Logic.igtl.messages import decode, parse_header
    header = parse_header(data[:58])
    return float(decode(header, data[58:]).matrix[0, 3])
