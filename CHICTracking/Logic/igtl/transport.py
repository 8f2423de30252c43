"""OpenIGTLink over TCP: a many-client server and a reconnecting client, both on one asyncio loop
running in a background thread, so that plain threaded code (the CLI, Slicer) can use them.

Client API (also the Slicer module's fallback when OpenIGTLinkIF is absent)::

    from CHICTracking.Logic.igtl.transport import IGTLClient
    from CHICTracking.Logic.igtl.messages import TransformMessage
    client = IGTLClient(on_message=None, on_state=None)   # callbacks run on the I/O thread
    client.connect("127.0.0.1", 18944, timeout=5.0)       # ConnectionError if it cannot
    client.send(TransformMessage(matrix, device_name="TargetToScanner"))   # -> bool (queued)
    item = client.receive(timeout=1.0)   # Received(message, received_time) or None
    client.state                         # a ClientState: disconnected, connecting, connected, closed
    client.close(flush_s=1.0)            # nothing new is queued; what is gets up to 1 s

`on_message(received)` and `on_state(state, detail)` are called on the I/O thread: keep them short
and hand work to your own thread (a Qt GUI polls `receive(0)` from a timer instead).

Server::

    server = IGTLServer("127.0.0.1", 18944, on_message=cb)   # cb(connection, received)
    port = server.start()              # port 0 picks a free one
    server.broadcast(message)          # encoded once, queued to every client
    server.broadcast(message, to=lambda conn: ...)   # ... to the clients `to` accepts
    server.stop(flush_s=1.0)           # what is queued gets up to 1 s to go out, then all close

Rules on every connection:
- the 58-byte header is checked (version 1 or 2, printable type, UTF-8 name), the body size must be
  <= `Limits.max_body_bytes` (else the connection is closed before reading it), the CRC-64 is
  checked, a header v2 body's framing (extended header, metadata) is checked before any of it is
  read (`messages.split_body`), and the body is decoded; any failure is logged with the peer
  address and closes that connection only -- the server keeps serving everyone else;
- messages we send use header version 1 (`Limits.header_version`) -- docs/design.md §5;
- TCP_NODELAY is set: a 100-byte TRANSFORM must not wait for Nagle's algorithm;
- a peer that vanished without closing is noticed within about 10 s: TCP keep-alive on an idle
  link (probes 1 s apart after 5 s idle), TCP_USER_TIMEOUT (10 s) for data it never acknowledges
  (Linux; the user timeout also decides when unanswered probes give up, so the probe count does not);
- received messages keep the sender's timestamp (`message.timestamp`) and get `received_time`
  (time.time() when the last body byte arrived).

Overflow policy (never silent):
- outgoing, per connection: at most `Limits.send_queue_messages` messages and
  `Limits.send_queue_bytes` bytes wait; a new message that does not fit pushes out the OLDEST
  queued ones (the newest pose matters, a stale one does not), each drop counted in
  `stats.dropped_out` and logged (once a minute per peer host, `throttle.LogThrottle`). A peer
  that has not taken a byte for `Limits.stall_timeout_s` while bytes wait is disconnected (it is
  not reading, or it vanished; on Linux a byte is taken when the peer acknowledged it, elsewhere
  when it left the transport's buffer); what
  waits in a queue when its connection closes is counted in `stats.dropped_out` too.
  `IGTLServer.totals()` sums these over every connection the server has had.
- incoming on the client: `receive()` reads a queue of `queue_size` messages; when full the oldest
  is dropped, counted in `dropped_in` and logged the same way (`queue_size=0`: no queue, messages
  go to `on_message` only). The server has no incoming queue:
  its `on_message` decides (the tracking server keeps only the latest image).
- admission (slots by host and role): peers not in `allow` (when given: IP strings, or anything a
  peer IP can be tested `in`, such as `access.PeerRoles`) are refused (closed at once); so is a
  connection beyond `Limits.max_per_host` from one host, or beyond `Limits.max_clients` in all, and
  a *receive-only* peer (`PeerRoles.receive_only`: the client role only) may not take the last
  `Limits.reserved_slots` slots, which stay for the peers that send images, targets and operator
  commands. Where a connection would be refused, the oldest connection of the same host that has
  sent nothing since it connected is closed instead, and the new one admitted (a host can crowd out
  only itself; a watcher that reconnects is not locked out by its own dead links). Each refusal and
  eviction is logged (once a minute per host, with the count) and told to `on_refused(peer, reason)` /
  `on_evicted(peer, reason)`. A connection that never sends is not timed out: a receive-only client
  legitimately only reads (keep-alive below finds one that vanished). A message begun must be
  complete within `Limits.message_timeout_s` or the connection is closed (a stalled sender cannot
  hold a slot). Worst-case memory: max_clients x (send queue bytes + one body) = 32 x 16 MiB.
"""
from __future__ import annotations

import asyncio
import collections
import itertools
import logging
import queue
import socket
import struct
import sys
import threading
import time
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

from ..core.errors import ConfigurationError
from .access import PeerRoles, PeerSet, peer_ip
from .messages import HEADER_SIZE, ProtocolError, decode, encode, parse_header
from .throttle import LogThrottle

log = logging.getLogger(__name__)

# the send queue of a socket (bytes unsent or unacknowledged): Linux's SIOCOUTQ, = TIOCOUTQ; elsewhere
# (Slicer on Windows, macOS) only what leaves the transport's own buffer is seen as progress
_SIOCOUTQ = None
if sys.platform.startswith("linux"):
    import fcntl
    import termios
    _SIOCOUTQ = termios.TIOCOUTQ

# asyncio's reader pauses the socket at twice this: at its 64 KiB default a 256 KiB IMAGE costs
# several pause/resume turns of the loop.
_READ_BUFFER = 1 << 20


@dataclass(frozen=True)
class Limits:
    """Per-connection bounds: bytes, message counts, seconds."""
    max_body_bytes: int = 8 * 1024 * 1024
    send_queue_messages: int = 256
    send_queue_bytes: int = 8 * 1024 * 1024
    stall_timeout_s: float = 5.0
    message_timeout_s: float = 10.0
    max_clients: int = 32
    max_per_host: int = 8      # connections from one peer address at once
    reserved_slots: int = 4    # of max_clients, never given to a receive-only peer
    header_version: int = 1
    # A peer that vanished (power off, cable) without closing: on an idle link TCP keep-alive
    # probes it after `keepalive_idle_s`; data we sent, or probes, left unacknowledged for
    # `unacknowledged_timeout_s` close the link (TCP_USER_TIMEOUT: with it set, Linux ignores
    # `keepalive_probes`, so an idle link too is given up after about 10 s). Both Linux only; other
    # systems keep their own keep-alive timing. (Plain OpenIGTLink has no per-message reply, so an
    # application-level answer timeout would drop robots that just listen.)
    keepalive_idle_s: int = 5
    keepalive_interval_s: int = 1
    keepalive_probes: int = 3
    unacknowledged_timeout_s: float = 10.0

    def __post_init__(self):
        if self.max_clients < 1 or self.max_per_host < 1:
            raise ConfigurationError(f"max clients ({self.max_clients}) and max per host ({self.max_per_host}) "
                                     "must be at least 1")
        if not 0 <= self.reserved_slots < self.max_clients:
            raise ConfigurationError(f"reserved slots ({self.reserved_slots}) must be 0 or more and fewer than "
                                     f"max clients ({self.max_clients})")


@dataclass
class Received:
    message: Any   # a decoded message (messages.decode): pyigtl's classes carry no type information
    received_time: float


@dataclass
class ConnectionStats:
    received: int = 0
    sent: int = 0
    dropped_out: int = 0
    bytes_in: int = 0
    bytes_out: int = 0


class IOLoop:
    """An asyncio loop in a daemon thread. `run(coro, timeout)` waits for a coroutine's result."""

    def __init__(self, name="igtl-io"):
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._main, name=name, daemon=True)
        self._thread.start()

    def _main(self):
        asyncio.set_event_loop(self.loop)
        self.loop.run_forever()

    def run(self, coro, timeout=None):
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    def call(self, fn, *args):
        self.loop.call_soon_threadsafe(fn, *args)

    def stop(self):
        async def cancel_rest():
            rest = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
            for task in rest:
                task.cancel()
            await asyncio.gather(*rest, return_exceptions=True)

        if self.loop.is_running():
            try:
                self.run(cancel_rest(), timeout=5)
            except Exception:  # shutting down regardless
                log.exception("I/O loop shutdown")
            self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(timeout=5.0)
        if not self._thread.is_alive():
            self.loop.close()


def _set_keepalive(sock, limits: Limits) -> None:
    options = [(socket.SOL_SOCKET, "SO_KEEPALIVE", 1), (socket.IPPROTO_TCP, "TCP_KEEPIDLE", limits.keepalive_idle_s),
               (socket.IPPROTO_TCP, "TCP_KEEPINTVL", limits.keepalive_interval_s),
               (socket.IPPROTO_TCP, "TCP_KEEPCNT", limits.keepalive_probes),
               (socket.IPPROTO_TCP, "TCP_USER_TIMEOUT", int(limits.unacknowledged_timeout_s * 1000))]
    for level, name, value in options:
        if hasattr(socket, name):
            try:
                sock.setsockopt(level, getattr(socket, name), int(value))
            except OSError as exc:   # not supported here: the system's defaults apply
                log.debug("%s not set: %s", name, exc)


# drops happen per message: one line a minute per peer host and kind, for every connection of a process
_DROPS = LogThrottle()


def host_of(peer) -> str:
    """The peer address of a socket peer ``(host, port, ...)`` (IPv4-mapped IPv6 as IPv4): the key
    of the per-host limits, whatever port each connection comes from."""
    host = str(peer[0]) if isinstance(peer, tuple) and peer else str(peer)
    address = peer_ip(host)
    return str(address) if address is not None else host


def _warn_counted(count: int, what: str, peer) -> None:
    if _DROPS.should_log((what, host_of(peer))):
        log.warning("%s: %d message(s) dropped so far on this connection (%s)", peer, count, what)


class Connection:
    """One peer. Lives on the I/O loop; `enqueue` must be called there (use the owner's send())."""

    _ids = itertools.count(1)

    def __init__(self, reader, writer, limits: Limits, on_message, on_closed):
        self.id = next(self._ids)
        self.reader, self.writer = reader, writer
        self.limits = limits
        self.peer = writer.get_extra_info("peername")
        self.host = host_of(self.peer)
        self.stats = ConnectionStats()
        self.close_reason = ""
        self._on_message, self._on_closed = on_message, on_closed
        self._queue: collections.deque[bytes] = collections.deque()
        self._queued_bytes = 0
        self._wakeup = asyncio.Event()
        self._last_progress = time.monotonic()
        self._closed = False
        self.heard = False        # a byte came from the peer (it is not receive-only)
        self._in_flight = False   # a message taken from the queue whose write has not drained
        self._written = 0         # bytes handed to the transport so far
        self._taken_seen = 0      # of those, the bytes the peer had taken at the last enqueue
        sock = writer.get_extra_info("socket")
        self._fileno = sock.fileno() if sock is not None else None
        if sock is not None:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            _set_keepalive(sock, limits)
        self._tasks = [asyncio.ensure_future(self._read_loop()), asyncio.ensure_future(self._write_loop())]

    @property
    def closed(self) -> bool:
        return self._closed

    async def flush(self, timeout_s: float) -> None:
        """Wait up to `timeout_s` s until every queued message is in the kernel's send buffer (the
        kernel still sends it after the close); what is left then is logged and lost."""
        deadline = time.monotonic() + timeout_s
        # polled: only a stop waits here, and the write loop signals nothing per message
        while not self._closed and (self._queue or self.writer.transport.get_write_buffer_size()):
            if time.monotonic() >= deadline:
                log.warning("%s: %d queued message(s) not sent within %.1f s, closing anyway",
                            self.peer, len(self._queue), timeout_s)
                return
            await asyncio.sleep(0.005)

    def _unsent_bytes(self) -> int:
        """Bytes written that the peer has not taken: the transport's buffer and, on Linux, the
        socket's send queue (SIOCOUTQ: not yet sent or not yet acknowledged)."""
        unsent = self.writer.transport.get_write_buffer_size()
        if _SIOCOUTQ is not None and self._fileno is not None:
            try:
                unsent += struct.unpack("i", fcntl.ioctl(self._fileno, _SIOCOUTQ, b"\0\0\0\0"))[0]
            except OSError:   # closed meanwhile
                pass
        return unsent

    def enqueue(self, data: bytes) -> bool:
        if self._closed:
            return False
        if len(data) > self.limits.send_queue_bytes:
            log.warning("%s: %d-byte message exceeds the send queue, dropped", self.peer, len(data))
            self.stats.dropped_out += 1
            return False
        now = time.monotonic()
        # Progress is bytes the peer took (acknowledged, on Linux), not messages completed: behind
        # full kernel buffers a slow reader takes bytes for seconds before a write completes, and
        # small messages written into the transport's 64 KiB buffer complete at once even when the
        # peer vanished or stopped reading.
        unsent = self._unsent_bytes()
        taken = self._written - unsent
        if taken > self._taken_seen or (not unsent and not self._queue):
            self._last_progress = now
        self._taken_seen = taken
        if now - self._last_progress > self.limits.stall_timeout_s:
            self.stats.dropped_out += 1   # this one, and (in close) every one still queued
            self.close(f"peer not reading for {now - self._last_progress:.1f} s")
            return False
        while self._queue and (len(self._queue) >= self.limits.send_queue_messages
                               or self._queued_bytes + len(data) > self.limits.send_queue_bytes):
            self._queued_bytes -= len(self._queue.popleft())
            self.stats.dropped_out += 1
            _warn_counted(self.stats.dropped_out, "send queue full, oldest dropped", self.peer)
        self._queue.append(data)
        self._queued_bytes += len(data)
        self._wakeup.set()
        return True

    async def _write_loop(self):
        try:
            while not self._closed:
                if not self._queue:
                    self._wakeup.clear()
                    await self._wakeup.wait()
                    continue
                data = self._queue.popleft()
                self._queued_bytes -= len(data)
                self._in_flight = True
                self.writer.write(data)
                self._written += len(data)
                await self.writer.drain()
                self._in_flight = False
                self.stats.sent += 1
                self.stats.bytes_out += len(data)
        except (ConnectionError, OSError) as exc:
            self.close(f"write failed: {exc}")
        except asyncio.CancelledError:
            pass

    async def _read_loop(self):
        try:
            while not self._closed:
                # a peer may stay idle between messages, but not in the middle of one
                first = await self.reader.readexactly(1)
                self.heard = True
                head = first + await asyncio.wait_for(self.reader.readexactly(HEADER_SIZE - 1),
                                                      self.limits.message_timeout_s)
                header = parse_header(head)
                if header.body_size > self.limits.max_body_bytes:
                    raise ProtocolError(f"body size {header.body_size} exceeds limit {self.limits.max_body_bytes}")
                body = await asyncio.wait_for(self.reader.readexactly(header.body_size),
                                              self.limits.message_timeout_s)
                received_time = time.time()
                message = decode(header, body)
                self.stats.received += 1
                self.stats.bytes_in += HEADER_SIZE + len(body)
                try:
                    self._on_message(self, Received(message, received_time))
                except Exception:
                    log.exception("%s: message handler failed on %s '%s'", self.peer,
                                  header.type, header.device_name)
        except asyncio.IncompleteReadError as exc:
            self.close("peer closed" if not exc.partial else f"peer closed mid-message ({len(exc.partial)} bytes)")
        except ProtocolError as exc:
            log.warning("%s: malformed message, closing: %s", self.peer, exc)
            self.close(f"protocol error: {exc}")
        except TimeoutError as exc:
            if exc.errno is not None:
                # the socket's own ETIMEDOUT (TimeoutError is an OSError): the kernel gave up on data
                # the peer left unacknowledged (TCP_USER_TIMEOUT), e.g. a peer that stopped reading
                self.close(f"read failed: {exc}")
            else:
                log.warning("%s: message incomplete after %.0f s, closing", self.peer, self.limits.message_timeout_s)
                self.close("message incomplete: timed out")
        except (ConnectionError, OSError) as exc:
            self.close(f"read failed: {exc}")
        except asyncio.CancelledError:
            pass

    def close(self, reason: str = "closed") -> None:
        if self._closed:
            return
        self._closed = True
        self.close_reason = reason
        log.info("%s: connection closed: %s", self.peer, reason)
        for task in self._tasks:
            if task is not asyncio.current_task():
                task.cancel()
        try:
            self.writer.close()
        except Exception:  # the transport may already be gone
            pass
        lost = len(self._queue) + self._in_flight
        if lost:
            # what was still waiting (or being written) is dropped with the connection: counted
            self.stats.dropped_out += lost
            log.info("%s: %d queued message(s) dropped with the connection", self.peer, lost)
        self._queue.clear()
        self._queued_bytes = 0
        self._on_closed(self)


class IGTLServer:
    """Many clients at once. Callbacks run on the I/O thread:
    `on_message(connection, received)`, `on_connect(connection)`, `on_disconnect(connection)`,
    `on_refused(peer, reason)`, `on_evicted(peer, reason)`. `allow`: the peers accepted, tested
    `peer_ip in allow` (IP strings, `access.PeerSet`, `access.PeerRoles`; None: any); only
    `PeerRoles` makes a peer receive-only. Binds 127.0.0.1 unless told otherwise."""

    def __init__(self, host="127.0.0.1", port=18944, on_message=None, on_connect=None,
                 on_disconnect=None, allow=None, limits: Limits | None = None, io: IOLoop | None = None,
                 on_refused=None, on_evicted=None):
        self.host, self.port = host, port
        self.limits = limits or Limits()
        self.allow = None if allow is None else (allow if isinstance(allow, PeerRoles) else PeerSet.parse(allow))
        self._on_refused = on_refused or (lambda peer, reason: None)
        self._on_evicted = on_evicted or (lambda peer, reason: None)
        self._admission_log = LogThrottle()
        self._on_message = on_message or (lambda c, r: None)
        self._on_connect = on_connect or (lambda c: None)
        self._on_disconnect = on_disconnect or (lambda c: None)
        self._own_io = io is None
        self.io = io or IOLoop("igtl-server")
        self._listener: socket.socket | None = None   # from start() until stop()
        self._accept_task: asyncio.Task | None = None
        self._pending: set[socket.socket] = set()
        self.connections: dict[int, Connection] = {}
        self.accepted = 0
        self.refused = 0
        self.evicted = 0
        self.closed_totals = ConnectionStats()   # summed over every connection that has closed
        self._stopping = False

    def start(self) -> int:
        """Bind and listen (OSError if the address cannot be used); returns the port."""
        listener = socket.create_server((self.host, self.port), backlog=128)
        listener.setblocking(False)
        self._listener = listener
        self.port = listener.getsockname()[1]
        self._accept_task = self.io.run(self._start_accepting(), timeout=10)
        log.debug("OpenIGTLink server listening on %s:%d", self.host, self.port)   # the command prints its banner
        return self.port

    async def _start_accepting(self) -> asyncio.Task:
        return asyncio.ensure_future(self._accept_loop())

    async def _accept_loop(self):
        # our own accept loop, not asyncio.start_server: a socket accepted here is always either
        # wrapped in a Connection or closed, also when the server stops in between
        loop = asyncio.get_running_loop()
        listener = self._listener
        assert listener is not None   # started by start(), after the listener is set
        while not self._stopping:
            try:
                sock, peer = await loop.sock_accept(listener)
            except asyncio.CancelledError:
                return
            except OSError as exc:
                log.warning("accept failed: %s", exc)
                await asyncio.sleep(0.01)
                continue
            self._pending.add(sock)
            try:
                await self._admit(sock, peer)
            except asyncio.CancelledError:
                sock.close()
                return
            except OSError as exc:
                log.warning("%s: could not set up the connection: %s", peer, exc)
                sock.close()
            finally:
                self._pending.discard(sock)

    async def _admit(self, sock, peer):
        if self._stopping:
            sock.close()
            return
        if self.allow is not None and peer[0] not in self.allow:
            self._refuse(sock, peer, "not in the allow-list")
            return
        host = host_of(peer)
        full = self._no_room(host)
        if full:
            victim = self._oldest_silent(host)
            if victim is None or self._no_room(host, freed=1):
                self._refuse(sock, peer, full)
                return
            self._evict(victim, full)
        reader, writer = await asyncio.open_connection(sock=sock, limit=_READ_BUFFER)
        conn = Connection(reader, writer, self.limits, self._on_message, self._closed)
        self.accepted += 1
        self.connections[conn.id] = conn
        log.info("client %s connected (%d now)", peer, len(self.connections))
        self._on_connect(conn)

    def _no_room(self, host: str, freed: int = 0) -> str:
        """Why a new connection from `host` cannot be served ("" when it can), with `freed` of that
        host's connections closed first."""
        limits = self.limits
        same = sum(conn.host == host for conn in self.connections.values()) - freed
        if same >= limits.max_per_host:
            return f"{same} connections from {host} already (at most {limits.max_per_host} per host)"
        total = len(self.connections) - freed
        receive_only = isinstance(self.allow, PeerRoles) and self.allow.receive_only(host)
        if receive_only and total >= limits.max_clients - limits.reserved_slots:
            return (f"{total} clients already; the last {limits.reserved_slots} of {limits.max_clients} slots are "
                    "kept for peers that send images, targets or operator commands")
        if total >= limits.max_clients:
            return f"{total} clients already (at most {limits.max_clients})"
        return ""

    def _oldest_silent(self, host: str) -> Connection | None:
        """The oldest connection from `host` that has sent nothing since it connected."""
        silent = [conn for conn in self.connections.values() if conn.host == host and not conn.heard]
        return min(silent, key=lambda conn: conn.id, default=None)

    def _evict(self, conn: Connection, full: str) -> None:
        self.evicted += 1
        reason = f"replaced by a newer connection from the same host: {full}"
        key = ("evicted", conn.host)
        if self._admission_log.should_log(key):
            log.warning("closed %s, silent since it connected: %s (%d evicted from this host so far)", conn.peer,
                        reason, self._admission_log.count(key))
        conn.close(reason)
        try:
            self._on_evicted(conn.peer, reason)
        except Exception:
            log.exception("%s: eviction handler failed", conn.peer)

    def _refuse(self, sock, peer, reason):
        self.refused += 1
        key = ("refused", host_of(peer))
        if self._admission_log.should_log(key):
            log.warning("refused %s: %s (%d refused from this host so far)", peer, reason,
                        self._admission_log.count(key))
        sock.close()
        try:
            self._on_refused(peer, reason)
        except Exception:
            log.exception("%s: refusal handler failed", peer)

    def _closed(self, conn):
        if self.connections.pop(conn.id, None) is not None:
            for name in vars(self.closed_totals):
                setattr(self.closed_totals, name, getattr(self.closed_totals, name) + getattr(conn.stats, name))
            self._on_disconnect(conn)

    def totals(self) -> ConnectionStats:
        """Messages and bytes in and out, sent and dropped, over every connection so far (call on
        the I/O thread or after `stop`; from elsewhere the live ones may be mid-update)."""
        out = ConnectionStats(**vars(self.closed_totals))
        for conn in list(self.connections.values()):
            for name in vars(out):
                setattr(out, name, getattr(out, name) + getattr(conn.stats, name))
        return out

    def broadcast(self, message, to=None) -> None:
        """Queue `message` to every client, or to each one `to(connection)` is true for (thread-safe;
        `to` is called on the I/O thread)."""
        message.header_version = self.limits.header_version
        data = encode(message)
        self.io.call(self._broadcast, data, to)

    def _broadcast(self, data, to=None):
        for conn in list(self.connections.values()):
            if to is None or to(conn):
                conn.enqueue(data)

    def send(self, conn: Connection, message) -> None:
        """Queue `message` to one client (thread-safe)."""
        message.header_version = self.limits.header_version
        data = encode(message)
        self.io.call(conn.enqueue, data)

    def client_count(self) -> int:
        return len(self.connections)

    def stop(self, flush_s: float = 0.0) -> None:
        """Stop accepting, give every client's queue up to `flush_s` s to go out, close them all."""
        async def shutdown():
            self._stopping = True
            assert self._accept_task is not None and self._listener is not None   # run only when started
            self._accept_task.cancel()
            await asyncio.gather(self._accept_task, return_exceptions=True)
            self._listener.close()
            for sock in list(self._pending):
                sock.close()
            await asyncio.gather(*(conn.flush(flush_s) for conn in list(self.connections.values())))
            for conn in list(self.connections.values()):
                conn.close("server stopping")

        if self._listener is not None:
            self.io.run(shutdown(), timeout=10 + flush_s)
            self._listener = None
        if self._own_io:
            self.io.stop()


class ClientState(StrEnum):
    """Where an `IGTLClient` is (``client.state``, and what ``on_state`` is told)."""
    DISCONNECTED = "disconnected"   # not connected: before `connect`, after a lost link (retrying or not)
    CONNECTING = "connecting"       # a connection attempt under way
    CONNECTED = "connected"
    CLOSED = "closed"               # the client's own `close`: it stays closed


class IGTLClient:
    """A connection to an OpenIGTLink server, optionally reconnecting with back-off.

    `reconnect=True`: after a lost connection it retries after 0.1, 0.2, 0.4 ... up to
    `max_backoff_s` seconds; `on_state(state, detail)` reports every change.
    """

    def __init__(self, on_message=None, on_state=None, queue_size=256, limits: Limits | None = None,
                 reconnect=False, max_backoff_s=2.0, io: IOLoop | None = None):
        self.limits = limits or Limits()
        self._on_message = on_message
        self._on_state = on_state
        self._queue_size = queue_size
        self._queue: queue.Queue[Received] = queue.Queue(maxsize=max(queue_size, 1))
        self.dropped_in = 0
        self.reconnect = reconnect
        self.max_backoff_s = max_backoff_s
        self._own_io = io is None
        self.io = io or IOLoop("igtl-client")
        self._conn: Connection | None = None
        self._target: tuple[str, int] | None = None   # set by connect()
        self._state = ClientState.DISCONNECTED
        self._closing = False
        self._connected = threading.Event()
        self._retry_task: asyncio.Future | None = None

    @property
    def state(self) -> ClientState:
        return self._state

    @property
    def connection(self) -> Connection | None:
        return self._conn

    def _set_state(self, state: ClientState, detail: str = "") -> None:
        if state == self._state:
            return
        self._state = state
        if state is ClientState.CONNECTED:
            self._connected.set()
        else:
            self._connected.clear()
        if self._on_state is not None:
            try:
                self._on_state(state, detail)
            except Exception:
                log.exception("state callback failed")

    def connect(self, host: str, port: int, timeout: float = 5.0) -> None:
        """Connect (blocking up to `timeout` s). Raises ConnectionError when it cannot; with
        `reconnect=True` it keeps trying in the background after that."""
        self._target = (host, int(port))
        self._closing = False
        try:
            self.io.run(self._open(timeout), timeout=timeout + 1.0)
        except (OSError, TimeoutError) as exc:
            self._set_state(ClientState.DISCONNECTED, str(exc))
            if self.reconnect:
                self.io.call(self._schedule_retry)
            raise ConnectionError(f"cannot connect to {host}:{port}: {exc}") from None

    def wait_connected(self, timeout: float) -> bool:
        return self._connected.wait(timeout)

    async def _open(self, timeout):
        assert self._target is not None   # opened only after connect() named the peer
        self._set_state(ClientState.CONNECTING, f"{self._target[0]}:{self._target[1]}")
        reader, writer = await asyncio.wait_for(asyncio.open_connection(*self._target, limit=_READ_BUFFER), timeout)
        self._conn = Connection(reader, writer, self.limits, self._received, self._lost)
        self._set_state(ClientState.CONNECTED, f"{self._target[0]}:{self._target[1]}")

    def _received(self, conn, received):
        if self._on_message is not None:
            self._on_message(received)
        if self._queue_size == 0:
            return
        while True:
            try:
                self._queue.put_nowait(received)
                return
            except queue.Full:
                try:
                    self._queue.get_nowait()
                except queue.Empty:
                    continue
                self.dropped_in += 1
                _warn_counted(self.dropped_in, "receive queue full, oldest dropped", conn.peer)

    def _lost(self, conn: Connection):
        if conn is not self._conn:
            return
        self._conn = None
        if self._closing:
            self._set_state(ClientState.CLOSED, conn.close_reason)
            return
        self._set_state(ClientState.DISCONNECTED, conn.close_reason)
        if self.reconnect:
            self._schedule_retry()

    def _schedule_retry(self):
        if self._retry_task is None or self._retry_task.done():
            self._retry_task = asyncio.ensure_future(self._retry())

    async def _retry(self):
        delay = 0.1
        while not self._closing and self._conn is None:
            await asyncio.sleep(delay)
            if self._closing:
                return
            try:
                await self._open(timeout=2.0)
                return
            except (TimeoutError, OSError) as exc:
                self._set_state(ClientState.DISCONNECTED, f"retry in {min(delay * 2, self.max_backoff_s):.1f} s: {exc}")
                delay = min(delay * 2, self.max_backoff_s)

    def send(self, message) -> bool:
        """Queue `message` (thread-safe). False when not connected or closing."""
        conn = self._conn
        if self._closing or conn is None or conn.closed:
            return False
        message.header_version = self.limits.header_version
        return self.send_encoded(encode(message))

    def send_encoded(self, data: bytes) -> bool:
        """Queue an already encoded message (thread-safe): a bridge forwarding messages, or a
        sender that encodes a slice once and restamps it (`messages.restamp`)."""
        conn = self._conn
        if self._closing or conn is None or conn.closed:
            return False
        self.io.call(conn.enqueue, data)
        return True

    def receive(self, timeout: float | None = None) -> Received | None:
        """The oldest unread message, waiting up to `timeout` s (None: forever); None on timeout."""
        try:
            return self._queue.get(timeout=timeout) if timeout != 0 else self._queue.get_nowait()
        except queue.Empty:
            return None

    def close(self, flush_s: float = 0.0) -> None:
        """Close for good: nothing new is queued from now on, what is queued gets up to `flush_s` s
        to go out, then the connection closes (no reconnecting). Closing again does nothing."""
        if self._closing:
            return
        self._closing = True

        async def shut():
            if self._retry_task is not None:
                self._retry_task.cancel()
            conn = self._conn
            if conn is not None:
                await conn.flush(flush_s)
                conn.close("client closing")
            self._set_state(ClientState.CLOSED, "")

        try:
            self.io.run(shut(), timeout=5 + flush_s)
        except RuntimeError:  # loop already stopped
            pass
        if self._own_io:
            self.io.stop()
