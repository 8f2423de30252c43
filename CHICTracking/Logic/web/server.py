"""The supervision page's web server: uvicorn on its own thread and event loop, beside the tracker.

`SupervisionServer(feed, host, port, token)`: `start()` binds the address at once (an address in
use raises OSError there, not later on the thread), starts uvicorn on a background thread and
returns the port (port 0: one the system picked); `stop()` ends the event streams and the server.

Access: it binds 127.0.0.1 unless told otherwise. A bind to any other address (another interface,
0.0.0.0, even another loopback address) requires the access token: `token` when given, else one
generated here (`secrets.token_urlsafe`, 128 bits); `url` is the page's address with it. A token
given for a local bind is required too. Without a token the page answers only requests addressed to
it by name and port (``Host``: the bound address, localhost, 127.0.0.1, [::1]; else 421), so DNS
rebinding cannot read it (``app.host_gate``).
"""
from __future__ import annotations

import asyncio
import logging
import secrets
import socket
import threading
import time

import uvicorn

from .app import PageChannels, create_app, page_hosts
from .feed import SupervisionFeed

log = logging.getLogger(__name__)

LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")


def needs_token(host: str) -> bool:
    """Whether a bind to `host` is one that requires the access token (anything but the local host)."""
    return host not in LOCAL_HOSTS


class SupervisionServer:
    """The page for `feed` at http://host:port/ (see the module docstring)."""

    def __init__(self, feed: SupervisionFeed, host: str = "127.0.0.1", port: int = 8080, token: str | None = None,
                 heartbeat_s: float = 0.5):
        self.feed = feed
        self.host = host
        self.port = port
        self.token = token or (secrets.token_urlsafe(16) if needs_token(host) else None)
        self.heartbeat_s = heartbeat_s
        self._channels = PageChannels()
        self._server: uvicorn.Server | None = None   # from start() until stop()
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/" + (f"?token={self.token}" if self.token else "")

    def start(self, timeout_s: float = 10.0) -> int:
        family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((self.host, self.port))
        except OSError:
            sock.close()
            raise
        self.port = sock.getsockname()[1]
        app = create_app(self.feed, self._channels, self.token, self.heartbeat_s, page_hosts(self.host, self.port))
        config = uvicorn.Config(app, log_level="warning", access_log=False, lifespan="off", ws="none",
                                timeout_graceful_shutdown=1)
        server = self._server = uvicorn.Server(config)
        thread = self._thread = threading.Thread(target=self._run, args=(server, sock), name="supervision-web",
                                                 daemon=True)
        thread.start()
        deadline = time.monotonic() + timeout_s
        while not server.started:
            if not thread.is_alive() or time.monotonic() > deadline:
                raise OSError(f"the supervision page did not start on {self.host}:{self.port}")
            time.sleep(0.01)
        log.debug("supervision page on %s", self.url)   # the command prints it once, on stdout
        return self.port

    def _run(self, server: uvicorn.Server, sock) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(server.serve(sockets=[sock]))
        finally:
            loop.close()
            sock.close()

    def stop(self) -> None:
        """End every event stream, then the server (its thread is joined, at most a few seconds)."""
        if self._server is None or self._thread is None:
            return
        loop = self._loop
        if loop is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(self._channels.close)
            except RuntimeError:   # closed meanwhile
                pass
        self._server.should_exit = True
        self._thread.join(timeout=5)
        self._server = None
