"""Every message the server does not deliver is counted: a peer that never reads is bounded, then
disconnected, and each message offered to it was either written to its socket or counted in
`dropped_out` -- those still queued when it was closed included; `IGTLServer.totals()` adds up
every connection the server has had."""
import socket
import time

import numpy as np
from support import WAIT_S, wait_for

from CHICTracking.Logic.igtl.messages import ImageMessage, encode
from CHICTracking.Logic.igtl.transport import IGTLClient, IGTLServer, Limits

OFFERED = 120


def test_every_message_offered_is_sent_or_counted_dropped():
    server = IGTLServer("127.0.0.1", 0, limits=Limits(send_queue_messages=32, stall_timeout_s=0.5))
    server.start()
    lazy = socket.socket()
    lazy.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    lazy.connect(("127.0.0.1", server.port))
    reader = IGTLClient(queue_size=1024)
    reader.connect("127.0.0.1", server.port)
    try:
        assert wait_for(lambda: server.client_count() == 2)
        lazy_conn = min(server.connections.values(), key=lambda c: c.id)
        data = encode(ImageMessage(np.zeros((128, 128), np.float32), np.eye(4), device_name="Slice"))

        async def offer():
            """Queue one message to every client (as `broadcast` does); True if the lazy peer was
            still connected, i.e. the message was offered to it."""
            was_open = not lazy_conn.closed
            for conn in list(server.connections.values()):
                conn.enqueue(data)
            return was_open

        offered = 0
        for _ in range(OFFERED):
            offered += server.io.run(offer(), timeout=WAIT_S)
            time.sleep(0.01)
        assert wait_for(lambda: lazy_conn.closed), "a peer that never reads stays connected"
        assert lazy_conn.stats.sent + lazy_conn.stats.dropped_out == offered, (
            f"offered {offered}: sent {lazy_conn.stats.sent}, dropped {lazy_conn.stats.dropped_out}")
        assert lazy_conn.stats.dropped_out > 0 and offered < OFFERED
        assert wait_for(lambda: reader.connection.stats.received == OFFERED)
        reading_conn = next(iter(server.connections.values()))
        assert wait_for(lambda: reading_conn.stats.sent == OFFERED)
        totals = server.totals()
        assert totals.dropped_out == lazy_conn.stats.dropped_out
        assert totals.sent == lazy_conn.stats.sent + reading_conn.stats.sent == lazy_conn.stats.sent + OFFERED
    finally:
        reader.close()
        lazy.close()
        server.stop()


def test_a_peer_that_stops_acknowledging_is_not_called_an_incomplete_message():
    # A peer that never reads leaves our data unacknowledged (a zero window); after
    # `unacknowledged_timeout_s` the kernel aborts the link and the socket read raises its own
    # TimeoutError (ETIMEDOUT), which is not the timeout of a message begun and not finished.
    server = IGTLServer("127.0.0.1", 0, limits=Limits(stall_timeout_s=60.0, unacknowledged_timeout_s=1.0))
    server.start()
    lazy = socket.socket()
    lazy.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    lazy.connect(("127.0.0.1", server.port))
    try:
        assert wait_for(lambda: server.client_count() == 1)
        conn = next(iter(server.connections.values()))
        data = encode(ImageMessage(np.zeros((64, 64), np.float32), np.eye(4), device_name="Slice"))
        end = time.monotonic() + 10.0
        while not conn.closed and time.monotonic() < end:
            server.io.call(conn.enqueue, data)
            time.sleep(0.05)
        assert conn.closed, "the kernel never gave up on the unacknowledged data"
        assert "incomplete" not in conn.close_reason, conn.close_reason
    finally:
        lazy.close()
        server.stop()


def test_a_slow_reader_is_not_taken_for_one_that_does_not_read():
    # Once the kernel's buffers are full, a write waits until the transport's buffer is down to
    # 16 KiB: a peer taking 10 KB/s completes no 64 KiB message for seconds, yet it reads. It
    # loses the oldest messages (counted), not its connection.
    server = IGTLServer("127.0.0.1", 0, limits=Limits(stall_timeout_s=1.0, send_queue_messages=16))
    server.start()
    slow = socket.socket()
    slow.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    slow.connect(("127.0.0.1", server.port))
    slow.setblocking(False)
    try:
        assert wait_for(lambda: server.client_count() == 1)
        conn = next(iter(server.connections.values()))
        data = encode(ImageMessage(np.zeros((64, 256), np.float32), np.eye(4), device_name="Slice"))   # 64 KiB
        end = time.monotonic() + 6.0
        while time.monotonic() < end and not conn.closed:
            server.io.call(conn.enqueue, data)
            try:
                slow.recv(512)
            except BlockingIOError:
                pass
            time.sleep(0.05)
        assert not conn.closed, conn.close_reason
        assert conn.stats.dropped_out > 0      # it could not keep up: the oldest went, counted
    finally:
        slow.close()
        server.stop()
