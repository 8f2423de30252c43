"""An OpenIGTLink peer at a chosen loopback address, to a server under test."""
import socket
import threading

from CHICTracking.Logic.igtl.messages import HEADER_SIZE, decode, encode, parse_header

from .waiting import WAIT_S, wait_for


class Peer:
    """An OpenIGTLink client whose socket is bound to `source` before it connects, so the server
    sees a peer at that address (127.0.0.2, 127.0.0.3, ... are other hosts to it); a thread
    collects what the server sends, in order."""

    def __init__(self, port, source="127.0.0.1"):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=WAIT_S, source_address=(source, 0))
        self.sock.settimeout(None)
        host, port = self.sock.getsockname()
        self.address = f"{host}:{port}"
        self.messages, self.closed = [], threading.Event()
        threading.Thread(target=self._read, daemon=True).start()

    def _read_exactly(self, n):
        data = b""
        while len(data) < n:
            chunk = self.sock.recv(n - len(data))
            if not chunk:
                raise ConnectionError("closed")
            data += chunk
        return data

    def _read(self):
        try:
            while True:
                header = parse_header(self._read_exactly(HEADER_SIZE))
                self.messages.append(decode(header, self._read_exactly(header.body_size)))
        except OSError:
            self.closed.set()

    def send(self, message):
        self.sock.sendall(encode(message))

    def named(self, name, error_name=None):
        return [m for m in list(self.messages) if m.device_name == name
                and (error_name is None or getattr(m, "error_name", None) == error_name)]

    def wait(self, name, error_name=None, count=1, timeout=WAIT_S):
        """The `count`-th message `name` (STATUS: with `error_name`) once it has arrived."""
        assert wait_for(lambda: len(self.named(name, error_name)) >= count, timeout), \
            (name, error_name, [(m.device_name, getattr(m, "error_name", "")) for m in self.messages])
        return self.named(name, error_name)[count - 1]

    def close(self):
        # shutdown first: a plain close leaves the reader thread's recv holding the socket open
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self.sock.close()
