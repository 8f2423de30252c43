"""The supervision page's ASGI application (Starlette): read-only, pushed by server-sent events.

Routes (every one behind the access token when there is one, else behind the Host check):
- ``GET /``                 the page (``static/index.html``; its script and style are under /static);
- ``GET /static/…``         the page's script and style, shipped in the package (no CDN);
- ``GET /events``           ``text/event-stream``: one JSON message at once (the current state, the
                            whole history kept: a page opened late is up to date at once), then one
                            after every tracked frame and a heartbeat every `heartbeat_s` (counters,
                            robot link). Each page's queue is a flag: latest wins (``feed``);
- ``GET /state``            the same message once, as JSON (scripts, curl);
- ``GET /slice/{frame}``    that frame's pixels as little-endian float32, row after row, with
                            ``X-Rows`` and ``X-Cols``; 404 once the frame is no longer kept.
Nothing changes the session: no route takes a command.

The token (`token_gate`): given as ``?token=`` (the URL printed at start), then carried by an
HttpOnly cookie set on that answer, or as ``Authorization: Bearer``. Missing: 401; wrong: 403;
compared in constant time.

Without a token (`host_gate`): the page answers only requests whose ``Host`` is one of its own
names with its port (the bound address, ``localhost``, ``127.0.0.1``, ``[::1]``), else 421: a web
page elsewhere whose name an attacker points at 127.0.0.1 (DNS rebinding) reads nothing. A request
that could change something (any method but GET, HEAD, OPTIONS) with an ``Origin`` that is not one
of those names is refused 403 before any route sees it.
"""
from __future__ import annotations

import asyncio
import json
import secrets
from pathlib import Path

from starlette.applications import Starlette
from starlette.requests import HTTPConnection
from starlette.responses import FileResponse, JSONResponse, PlainTextResponse, Response, StreamingResponse
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from .feed import PageCursor, SupervisionFeed

STATIC_DIR = Path(__file__).resolve().parent / "static"
COOKIE = "chic_supervision_token"


def _json(message: dict) -> str:
    return json.dumps(message, separators=(",", ":"), allow_nan=False)


class PageChannels:
    """The open event streams of one app: each page's wake-up flag, all set at once on close."""

    def __init__(self):
        self.flags: set = set()
        self.closing = False

    def close(self) -> None:
        """Ends every stream (call on the app's event loop)."""
        self.closing = True
        for flag in self.flags:
            flag.set()


def create_app(feed: SupervisionFeed, channels: PageChannels, token: str | None = None, heartbeat_s: float = 0.5,
               hosts: frozenset[str] = frozenset()):
    """The ASGI app serving `feed`; with `token`, every request must carry it, without one its
    ``Host`` must be one of `hosts` (``name:port`` as a browser sends it; see `page_hosts`).
    `channels.close()` (on the app's loop) ends its event streams."""

    async def index(request):
        return FileResponse(STATIC_DIR / "index.html", headers={"Cache-Control": "no-store"})

    async def state(request):
        return JSONResponse(feed.message(PageCursor()), headers={"Cache-Control": "no-store"})

    async def pixels(request):
        found = feed.pixels(request.path_params["frame"])
        if found is None:
            return PlainTextResponse("frame no longer kept", status_code=404)
        (rows, cols), data = found
        return Response(data, media_type="application/octet-stream",
                        headers={"X-Rows": str(rows), "X-Cols": str(cols), "Cache-Control": "no-store"})

    async def events(request):
        loop = asyncio.get_running_loop()
        flag = asyncio.Event()

        def wake():   # on the tracker thread: only schedule, never wait
            try:
                loop.call_soon_threadsafe(flag.set)
            except RuntimeError:   # the loop has closed: the server is stopping
                pass

        async def stream():
            cursor = PageCursor()
            channels.flags.add(flag)
            feed.add_listener(wake)
            try:
                while not channels.closing:
                    flag.clear()
                    yield f"data: {_json(feed.message(cursor))}\n\n"
                    try:
                        await asyncio.wait_for(flag.wait(), heartbeat_s)
                    except TimeoutError:
                        pass
            finally:
                feed.remove_listener(wake)
                channels.flags.discard(flag)

        return StreamingResponse(stream(), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"})

    app = Starlette(routes=[
        Route("/", index),
        Route("/favicon.ico", lambda request: Response(status_code=204)),
        Route("/state", state),
        Route("/events", events),
        Route("/slice/{frame:int}", pixels),
        Mount("/static", app=StaticFiles(directory=STATIC_DIR), name="static"),
    ])
    return token_gate(app, token) if token else host_gate(app, hosts)


SAFE_METHODS = ("GET", "HEAD", "OPTIONS")


def page_hosts(bound: str, port: int) -> frozenset[str]:
    """The ``Host`` values the page answers without a token: its bound address, ``localhost``,
    ``127.0.0.1`` and ``[::1]``, each with `port` (and without it when the port is 80), lower case."""
    names = {"localhost", "127.0.0.1", "[::1]", f"[{bound}]" if ":" in bound else bound}
    hosts = {f"{name.lower()}:{port}" for name in names}
    return frozenset(hosts | ({name.lower() for name in names} if port == 80 else set()))


def host_gate(app, hosts: frozenset[str]):
    """`app` answering only requests for one of `hosts` (see the module docstring); lifespan
    messages pass through."""
    async def gated(scope, receive, send):
        if scope["type"] not in ("http", "websocket"):
            return await app(scope, receive, send)
        headers = HTTPConnection(scope).headers
        host = headers.get("host", "").lower()
        if host not in hosts:
            return await PlainTextResponse(f"421 Misdirected Request: Host {host!r} is not a name of this page "
                                           "(open it as http://127.0.0.1:PORT/ or http://localhost:PORT/)",
                                           status_code=421)(scope, receive, send)
        origin = headers.get("origin")
        if scope.get("method", "GET") not in SAFE_METHODS and origin is not None:
            scheme, _, origin_host = origin.lower().partition("://")
            if scheme != "http" or origin_host not in hosts:
                return await PlainTextResponse(f"403 Forbidden: a request from {origin!r} may not change anything "
                                               "here", status_code=403)(scope, receive, send)
        return await app(scope, receive, send)

    return gated


def token_gate(app, token: str):
    """`app` behind `token` (see the module docstring); lifespan messages pass through."""
    expected = token.encode()

    async def gated(scope, receive, send):
        if scope["type"] not in ("http", "websocket"):
            return await app(scope, receive, send)
        connection = HTTPConnection(scope)
        from_query = connection.query_params.get("token")
        bearer = connection.headers.get("authorization", "")
        given = from_query or connection.cookies.get(COOKIE) or (bearer[7:] if bearer.startswith("Bearer ") else "")
        if not given:
            response = PlainTextResponse("401 Unauthorized: open the page with the ?token=... URL printed at start",
                                         status_code=401, headers={"WWW-Authenticate": "Bearer"})
            return await response(scope, receive, send)
        if not secrets.compare_digest(given.encode(), expected):
            return await PlainTextResponse("403 Forbidden: wrong access token", status_code=403)(scope, receive, send)
        if not from_query:
            return await app(scope, receive, send)

        async def send_with_cookie(message):
            # the page's own requests (script, events, pixels) then carry the token without it in every URL
            if message["type"] == "http.response.start":
                cookie = f"{COOKIE}={token}; Path=/; HttpOnly; SameSite=Strict"
                message = {**message, "headers": list(message.get("headers", [])) + [(b"set-cookie", cookie.encode())]}
            await send(message)

        return await app(scope, receive, send_with_cookie)

    return gated
