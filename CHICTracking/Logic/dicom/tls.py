"""TLS for the Storage SCP, and the association server it runs on.

``server_context(cert, key, ca)``: TLS 1.2 or newer with our certificate; with ``ca`` the client
must present a certificate that CA signed (``ssl.CERT_REQUIRED``), else the handshake fails.

``start_scp``: the SCP's association server. Each socket is first admitted or closed on the accept
thread (``admission.HostAdmission``: its host, its host's share of connections), before a thread or
a byte is spent on it. pynetdicom's own ``start_server`` wraps each accepted socket on the thread
that accepts, with no time limit, so one peer that opens a TCP connection and sends nothing holds
every other association off (and ``shutdown`` waits for it). The server here accepts plain sockets
and shakes hands on the association's own thread within ``handshake_timeout_s``; a handshake that
fails (a plaintext client, a certificate the CA did not sign, a stalled peer) closes that socket
only and is reported to ``on_refused(address, reason)`` -- the DICOM server logs, counts and audits it.
"""
from __future__ import annotations

import collections
import logging
import socket
import socketserver
import ssl
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pynetdicom import evt
from pynetdicom.transport import ThreadedAssociationServer

from ..core.errors import ConfigurationError
from .admission import HostAdmission

log = logging.getLogger(__name__)


def server_context(cert: str | Path, key: str | Path | None = None, ca: str | Path | None = None) -> ssl.SSLContext:
    """The SCP's TLS context: `cert` (PEM, with the key unless `key` is given); with `ca` (PEM) a
    client certificate signed by it is required. ConfigurationError when a file cannot be used."""
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    context.minimum_version = ssl.TLSVersion.TLSv1_2
    try:
        context.load_cert_chain(str(cert), str(key) if key else None)
        if ca:
            context.load_verify_locations(cafile=str(ca))
    except (OSError, ssl.SSLError) as exc:
        raise ConfigurationError(f"TLS: cannot use {cert}{f', {key}' if key else ''}{f', {ca}' if ca else ''}: "
                                 f"{exc}") from exc
    context.verify_mode = ssl.CERT_REQUIRED if ca else ssl.CERT_NONE
    return context


class _AssociationServer(ThreadedAssociationServer):
    """``ThreadedAssociationServer`` that admits each socket on accept (``admission``) and whose
    TLS handshake runs on the association's thread."""

    handshake_timeout_s = 10.0
    on_refused: Callable[[Any, str], None] | None = None   # start_scp sets it and admission
    admission: HostAdmission | None = None
    # the listen backlog (socketserver's default: 5): a burst of connections to be refused must
    # not leave the scanner's in the kernel, waiting for a SYN retry
    request_queue_size = 128

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._handshaking: set = set()
        self._lock = threading.Lock()
        # what each host holds: connections admitted whose association does not exist yet (a
        # handshake, the moment before it is made), then the associations until their thread ends
        self._pending: collections.Counter = collections.Counter()
        self._associations: dict[str, set] = {}
        self._request = threading.local()
        self.bind(evt.EVT_CONN_OPEN, self._on_conn_open)

    def get_request(self):
        assert self.socket is not None   # accepting: the server is bound
        return self.socket.accept()

    def verify_request(self, request, client_address) -> bool:
        # on the accept thread: False closes the socket (socketserver's shutdown_request)
        host = client_address[0]
        admission = self.admission
        assert admission is not None   # set by start_scp before the server serves
        with self._lock:
            reason = admission.refusal(host, lambda: self._held(host))
            if reason is None:
                self._pending[host] += 1
        if reason is not None:
            admission.refused_connection(host, reason)
        return reason is None

    def _held(self, host: str) -> int:
        """Connections ``host`` holds (the lock held)."""
        live = {assoc for assoc in self._associations.get(host, ()) if assoc.ident is None or assoc.is_alive()}
        if live:
            self._associations[host] = live
        else:
            self._associations.pop(host, None)
        return self._pending[host] + len(live)

    def _on_conn_open(self, event) -> None:
        # on the request thread, as the association is made and before its thread starts: from
        # here on it counts for its host (`_held`) as the association itself, until that thread ends
        host = event.assoc.requestor.address
        with self._lock:
            self._pending[host] -= 1
            self._associations.setdefault(host, set()).add(event.assoc)
        self._request.opened = True

    def process_request_thread(self, request, client_address):
        self._request.opened = False
        try:
            if self.ssl_context is not None:
                request = self._handshake(request, client_address)
                if request is None:
                    return
            super().process_request_thread(request, client_address)   # makes the association, starts its thread
        finally:
            host = client_address[0]
            with self._lock:
                if not self._request.opened:   # no association was made: the connection is gone
                    self._pending[host] -= 1
                if self._pending[host] <= 0:
                    del self._pending[host]

    def _handshake(self, request, client_address):
        """The TLS socket once its handshake is done, or None (closed, reported) if it failed."""
        request.settimeout(self.handshake_timeout_s)
        assert self.ssl_context is not None   # a handshake only on a TLS server
        request = self.ssl_context.wrap_socket(request, server_side=True, do_handshake_on_connect=False)
        with self._lock:
            self._handshaking.add(request)
        try:
            request.do_handshake()
            request.settimeout(None)
            return request
        except OSError as exc:   # ssl.SSLError too
            request.close()
            try:
                assert self.on_refused is not None   # set by start_scp
                self.on_refused(client_address, f"TLS handshake failed: {exc}")
            except Exception:
                log.exception("%s: refusal handler failed", client_address)
            return None
        finally:
            with self._lock:
                self._handshaking.discard(request)

    def shutdown(self):
        # not started by AE.start_server, so not in the AE's list of servers that its shutdown removes
        socketserver.BaseServer.shutdown(self)
        # a handshake still waiting for its peer ends now, not at its time limit: closing the server
        # joins every request thread
        with self._lock:
            for sock in self._handshaking:
                try:
                    # the TCP socket's shutdown: SSLSocket's own would drop the TLS state under the
                    # thread that is using it
                    socket.socket.shutdown(sock, socket.SHUT_RDWR)
                except OSError:
                    pass
        self.server_close()


def start_scp(ae, address, evt_handlers, ssl_context: ssl.SSLContext | None, on_refused,
              admission: HostAdmission, handshake_timeout_s: float = 10.0) -> _AssociationServer:
    """Start `ae` as an SCP on `address` in a background thread, as ``AE.start_server(block=False)``
    does, with `admission` on accept and the handshake above when `ssl_context` is given. Returns
    the server (``shutdown()`` stops it; ``server_address`` is where it listens)."""
    server = ae.make_server(address, evt_handlers=evt_handlers, ssl_context=ssl_context,
                            server_class=_AssociationServer)
    server.handshake_timeout_s = handshake_timeout_s
    server.on_refused = on_refused
    server.admission = admission
    threading.Thread(target=server.serve_forever, name=f"dicom-scp:{server.server_address[1]}", daemon=True).start()
    return server

