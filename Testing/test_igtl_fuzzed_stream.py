"""Fuzz target 2, end to end: `chic-track serve`'s TrackingServer takes a fuzzed byte stream on one
connection (reconnecting whenever the server closes it) while a good client streams images on
another. The good client's answers never stop: every image it sends gets its CHICStatus, with no
long gap, and its connection is never dropped; afterwards a new client is served as before."""
import random
import socket
import struct
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from support import WAIT_S, wait_for

from CHICTracking.Logic.core.simulate import SimulationOptions, simulate_slice, standard_geometry
from CHICTracking.Logic.igtl.crc import crc64
from CHICTracking.Logic.igtl.messages import HEADER_SIZE, encode, image_message_from_slice, parse_header, restamp
from CHICTracking.Logic.igtl.tracking_server import TrackingServer
from CHICTracking.Logic.igtl.transport import IGTLClient, Limits
from CHICTracking.Logic.sim.demo import demo_poses
from CHICTracking.Logic.tracking.pipeline import TrackingPipeline
from CHICTracking.Logic.tracking.status import StatusCode

SEEDS = sorted((Path(__file__).parent / "fuzz" / "corpus" / "igtl").iterdir())
CHUNKS = 200
GOOD_RATE_HZ = 10.0
# A fuzzed connection that held the server up would do it for a whole message timeout (a message
# begun and never finished); a loaded machine delays an answer by a fraction of that.
MAX_ANSWER_GAP_S = Limits().message_timeout_s / 2


def _with_crc(data: bytes) -> bytes:
    """`data` with its header's body size and CRC-64 made right for the body it carries."""
    body = data[HEADER_SIZE:]
    return data[:42] + struct.pack(">QQ", len(body), crc64(body)) + body


def fuzzed_chunks(rng: random.Random, count: int) -> list:
    """Random and mutated OpenIGTLink bytes: noise, bit flips, bodies rewritten with a correct CRC
    (so that they reach the decoders: IMAGE sizes and geometry, v2 framing, TRANSFORM numbers),
    huge claimed bodies, messages cut short, seeds glued together."""
    seeds = [p.read_bytes() for p in SEEDS]
    chunks = []
    for _ in range(count):
        seed = bytearray(rng.choice(seeds))
        kind = rng.randrange(6)
        if kind == 0:
            chunk = bytes(rng.getrandbits(8) for _ in range(rng.randrange(1, 300)))
        elif kind == 1:
            for _ in range(rng.randrange(1, 8)):
                i = rng.randrange(len(seed))
                seed[i] ^= 1 << rng.randrange(8)
            chunk = bytes(seed)
        elif kind == 2:
            for _ in range(rng.randrange(1, 12)):
                i = rng.randrange(HEADER_SIZE, len(seed))
                seed[i] = rng.choice([0, 1, 0x7F, 0x80, 0xFF, rng.getrandbits(8)])
            chunk = _with_crc(bytes(seed))
        elif kind == 3:
            chunk = bytes(seed[:42]) + struct.pack(">QQ", rng.choice([2 ** 24, 2 ** 40, 2 ** 64 - 1]), 0)
        elif kind == 4:
            chunk = bytes(seed[:rng.randrange(1, len(seed))])
        else:
            chunk = bytes(seed) + _with_crc(bytes(rng.choice(seeds)))
        chunks.append(chunk)
    return chunks


class FuzzPeer:
    """Writes chunks on one connection; when the server has closed it, opens another."""

    def __init__(self, port):
        self.port = port
        self.sock = None
        self.connections = 0

    def _open(self):
        self.sock = socket.create_connection(("127.0.0.1", self.port), timeout=WAIT_S)
        self.sock.setblocking(False)
        self.connections += 1

    def send(self, chunk):
        for _ in range(2):
            if self.sock is None:
                self._open()
            try:
                while True:   # what the server sends us is read and dropped, as a careless peer would
                    if not self.sock.recv(65536):
                        raise ConnectionResetError("closed by the server")
            except BlockingIOError:
                pass
            except OSError:
                self.close()
                continue
            try:
                self.sock.sendall(chunk)
                return
            except BlockingIOError:
                return     # the server is not reading this connection any more: it is closing it
            except OSError:
                self.close()

    def close(self):
        if self.sock is not None:
            self.sock.close()
            self.sock = None


@pytest.fixture(scope="module")
def good_frames():
    geometry = standard_geometry()
    pose = demo_poses(geometry).target
    rng = np.random.default_rng(7)
    return [encode(image_message_from_slice(simulate_slice("chic", pose, geometry, SimulationOptions(), rng),
                                            device_name="Scanner")) for _ in range(4)]


def test_fuzzed_connection_never_stops_the_good_clients_answers(good_frames):
    server = TrackingServer(TrackingPipeline(), port=0)
    server.start()
    answers, sent, poses = {}, {}, set()
    lock = threading.Lock()

    def received(r):
        m = r.message
        if m.message_type == "STATUS" and m.device_name == "CHICStatus":
            with lock:
                key = round(m.timestamp, 6)
                if key in sent:
                    answers.setdefault(key, []).append((r.received_time, m.code))
        elif m.message_type == "TRANSFORM" and m.device_name == "FiducialToScanner":
            with lock:
                poses.add(round(m.timestamp, 6))

    states = []
    good = IGTLClient(on_message=received, on_state=lambda state, detail: states.append(state), queue_size=0)
    good.connect("127.0.0.1", server.port)
    stop = threading.Event()

    def stream():
        k = 0
        while not stop.is_set():
            data = restamp(good_frames[k % len(good_frames)], time.time())
            with lock:
                sent[round(parse_header(data[:HEADER_SIZE]).timestamp, 6)] = time.time()
            good.send_encoded(data)
            k += 1
            stop.wait(1.0 / GOOD_RATE_HZ)

    streamer = threading.Thread(target=stream)
    streamer.start()
    peer = FuzzPeer(server.port)
    try:
        for chunk in fuzzed_chunks(random.Random(14), CHUNKS):
            peer.send(chunk)
            time.sleep(0.025)
    finally:
        peer.close()
        stop.set()
        streamer.join()
    try:
        assert wait_for(lambda: len(answers) == len(sent)), \
            f"{len(sent) - len(answers)} of {len(sent)} good images never answered"
        assert all(len(a) == 1 for a in answers.values()), "a good image answered twice"
        times = sorted(t for a in answers.values() for t, _ in a)
        assert max(np.diff(times)) < MAX_ANSWER_GAP_S
        # tracked, not merely answered: a newer image, good or fuzzed, may replace one in the mailbox
        # (BUSY: how many depends on the machine), and a fuzzed TargetToScanner may stand between
        # pose and robot (STEP_LIMIT), but every good image tracked has its pose sent
        tracked = {key for key, a in answers.items() if a[0][1] != StatusCode.BUSY}
        assert len(tracked) >= 5 and tracked <= poses, (len(tracked), len(tracked - poses), len(sent))
        assert "disconnected" not in states and good.state == "connected"
        # the fuzzed stream did get closed, more than once: its bytes were refused, not ignored
        assert peer.connections >= 10, peer.connections
        late = IGTLClient(queue_size=64)
        late.connect("127.0.0.1", server.port)
        late.send_encoded(restamp(good_frames[0], time.time()))
        names = []

        def pose_arrived():
            r = late.receive(0.05)
            names.append(r.message.device_name if r is not None else None)
            return "FiducialToScanner" in names

        assert wait_for(pose_arrived)
        late.close()
    finally:
        good.close()
        server.stop()


@pytest.mark.parametrize("size", [(65535, 65535, 65535), (4096, 4096, 1), (1, 1, 65535)])
def test_a_small_message_claiming_a_huge_image_allocates_nothing_big(size):
    """The pixel count is checked against the body before any buffer exists: decoding stays
    within a few times the body's size whatever the header claims (the fuzz target checks the
    same bound on every input)."""
    import tracemalloc

    from CHICTracking.Logic.igtl.messages import ImageMessage, ProtocolError, decode

    honest = encode(ImageMessage(np.zeros((4, 4), np.uint16), np.eye(4), device_name="Huge"))
    body = bytearray(honest[HEADER_SIZE:])
    struct.pack_into(">HHH", body, 6, *size)       # size (i, j, k)
    struct.pack_into(">HHH", body, 66, *size)      # and the sub-volume, so only the data is short
    data = _with_crc(honest[:HEADER_SIZE] + bytes(body))
    header = parse_header(data[:HEADER_SIZE])
    decode(parse_header(honest[:HEADER_SIZE]), honest[HEADER_SIZE:])   # kernels and imports loaded beforehand
    tracemalloc.start()
    try:
        with pytest.raises(ProtocolError, match="pixel data is 32 bytes"):
            decode(header, data[HEADER_SIZE:])
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 64 * 1024, peak
