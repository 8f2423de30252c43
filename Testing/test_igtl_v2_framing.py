"""Header v2 framing (extended header, metadata) is checked before a body is decoded
(CHICTracking.Logic.igtl.messages.split_body), for every decoded type, and a `TrackingServer`
closes the connection that sends a malformed one while serving everyone else."""
import logging
import socket
import struct
import time

import numpy as np
import pytest
from support import WAIT_S, rigid_about, wait_for

from CHICTracking.Logic.core.simulate import SimulationOptions, simulate_slice, standard_geometry
from CHICTracking.Logic.igtl.crc import crc64
from CHICTracking.Logic.igtl.messages import (
    HEADER_SIZE,
    ImageMessage,
    ProtocolError,
    StatusMessage,
    StringMessage,
    TransformMessage,
    decode,
    image_message_from_slice,
    parse_header,
)
from CHICTracking.Logic.igtl.tracking_server import TrackingServer
from CHICTracking.Logic.igtl.transport import IGTLClient
from CHICTracking.Logic.sim.demo import demo_poses
from CHICTracking.Logic.tracking.pipeline import TrackingPipeline

ASCII, UTF8 = 3, 106
TARGET = rigid_about([1.0, 2.0, 3.0], 20.0, [4.0, -5.0, 60.0])


# -- a v2 message built by hand ----------------------------------------------------------------

def metadata_sections(entries):
    """Metadata header and body of ``entries`` [(key bytes, encoding, value bytes)], sizes as given."""
    header = struct.pack(">H", len(entries)) + b"".join(
        struct.pack(">HHI", len(key), encoding, len(value)) for key, encoding, value in entries)
    return header, b"".join(key + value for key, _, value in entries)


def v2_body(content, entries=(), ext_size=12, meta_header=None, meta_header_size=None, meta_size=None,
            message_id=77):
    """Extended header + content + metadata; any size field may be overridden to lie."""
    header, values = metadata_sections(list(entries))
    header = header if meta_header is None else meta_header
    mh = len(header) if meta_header_size is None else meta_header_size
    md = len(values) if meta_size is None else meta_size
    if ext_size == 8:   # the short extended header of the issue: no message id, its size field saying 8
        ext = struct.pack(">HHI", 8, mh, md)
    else:
        ext = struct.pack(">HHII", ext_size, mh, md, message_id)
    return ext + content + header + values


def frame(message_type, device_name, body):
    """Header version 2 with the body's true size and CRC-64: only the framing inside may be wrong."""
    head = struct.pack(">H12s20sIIQQ", 2, message_type.encode(), device_name.encode(), 1700000000, 0,
                       len(body), crc64(body))
    return head + body


def decoded(data):
    return decode(parse_header(data[:HEADER_SIZE]), data[HEADER_SIZE:])


CONTENTS = {
    "TRANSFORM": TransformMessage(TARGET, device_name="TargetToScanner")._pack_content(),
    "STATUS": StatusMessage(13, 2, "NOT_READY", "robot connecting")._pack_content(),
    "STRING": StringMessage("MOVE_TO_TARGET")._pack_content(),
    "IMAGE": ImageMessage(np.arange(12, dtype=np.uint16).reshape(3, 4), np.diag([0.5, 0.5, 3.0, 1.0]))._pack_content(),
}
TYPES = sorted(CONTENTS)
ENTRIES = [(b"Source", ASCII, b"scanner 3"), ("Größe".encode(), UTF8, "½ mm".encode())]


def check_content(message_type, message):
    if message_type == "TRANSFORM":
        np.testing.assert_allclose(message.matrix, TARGET, atol=1e-5)
    elif message_type == "STATUS":
        assert (message.code, message.subcode, message.error_name, message.status_string) == (
            13, 2, "NOT_READY", "robot connecting")
    elif message_type == "STRING":
        assert message.string == "MOVE_TO_TARGET"
    else:
        np.testing.assert_array_equal(message.image[0], np.arange(12, dtype=np.uint16).reshape(3, 4))


# -- well-formed v2 of each type ---------------------------------------------------------------

@pytest.mark.parametrize("message_type", TYPES)
def test_correct_v2_decodes_with_metadata(message_type):
    message = decoded(frame(message_type, "Dev", v2_body(CONTENTS[message_type], ENTRIES)))
    check_content(message_type, message)
    assert message.metadata == {"Source": "scanner 3", "Größe": "½ mm"}
    assert message.message_id == 77 and message.header_version == 2 and message.device_name == "Dev"


@pytest.mark.parametrize("message_type", TYPES)
def test_correct_v2_without_metadata_decodes(message_type):
    check_content(message_type, decoded(frame(message_type, "Dev", v2_body(CONTENTS[message_type]))))
    # no metadata section at all (both sizes 0) is the other way to say "none"
    message = decoded(frame(message_type, "Dev", v2_body(CONTENTS[message_type], meta_header=b"")))
    check_content(message_type, message)
    assert message.metadata == {}


@pytest.mark.parametrize("message_type", TYPES)
def test_longer_extended_header_skips_its_extra_fields(message_type):
    body = v2_body(CONTENTS[message_type], ENTRIES, ext_size=16)
    body = body[:12] + b"\xee" * 4 + body[12:]   # 4 bytes a newer protocol appended
    check_content(message_type, decoded(frame(message_type, "Dev", body)))


# -- malformed framing, refused before any decoding --------------------------------------------

def _ext_header_beyond_body(content, entries):
    """Extended header size one byte beyond the body."""
    body = v2_body(content, entries)
    return v2_body(content, entries, ext_size=len(body) + 1)


MALFORMED = {
    "ext header size 0": (lambda c: v2_body(c, ENTRIES, ext_size=0), "extended header size 0 is below 12"),
    "ext header size 8": (lambda c: v2_body(c, ENTRIES, ext_size=8), "extended header size 8 is below 12"),
    "ext header beyond the body": (lambda c: _ext_header_beyond_body(c, ENTRIES), "exceed the"),
    "body shorter than the ext header": (lambda c: struct.pack(">HHI", 12, 0, 0), "shorter than the 12-byte"),
    "metadata header beyond the body": (lambda c: v2_body(c, ENTRIES, meta_header_size=0xFFFF), "exceed the"),
    "metadata size beyond the body": (lambda c: v2_body(c, ENTRIES, meta_size=0xFFFFFFFF), "exceed the"),
    "metadata header size not 2 + 8 x count": (
        lambda c: v2_body(c, meta_header=struct.pack(">HHHI", 3, 1, ASCII, 1), meta_size=2) + b"kv",
        "not 2 \\+ 8 x 3 entries"),
    "metadata header too small for its count": (lambda c: v2_body(c, meta_header=b"\x00", meta_header_size=1),
                                                "cannot hold its entry count"),
    "value size 2^32 - 1": (
        lambda c: v2_body(c, meta_header=struct.pack(">HHHI", 1, 3, ASCII, 0xFFFFFFFF), meta_size=8) + b"keyvalue",
        "value 4294967295 bytes\\) runs"),
    "key size past the metadata": (
        lambda c: v2_body(c, meta_header=struct.pack(">HHHI", 1, 0xFFFF, ASCII, 1), meta_size=4) + b"keyv",
        "key 65535, value 1 bytes\\) runs"),
    "entries shorter than the metadata size": (
        lambda c: v2_body(c, ENTRIES, meta_size=len(metadata_sections(ENTRIES)[1]) + 3) + b"xyz",
        "metadata entries hold"),
    "metadata without a header": (lambda c: v2_body(c, meta_header=b"", meta_size=3) + b"abc",
                                  "cannot hold its entry count"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
@pytest.mark.parametrize("message_type", TYPES)
def test_malformed_v2_framing_refused(message_type, case):
    build, match = MALFORMED[case]
    with pytest.raises(ProtocolError, match=match):
        decoded(frame(message_type, "Dev", build(CONTENTS[message_type])))


def test_the_issues_short_extended_header_would_have_decoded_as_a_transform():
    """The body length of the 8-byte case is exactly what a TRANSFORM reader needs: only the
    framing check stands between it and a target (the case the issue saw taken)."""
    body = v2_body(CONTENTS["TRANSFORM"], ext_size=8)
    assert len(body) - 8 - 2 == 48
    with pytest.raises(ProtocolError, match="below 12"):
        decoded(frame("TRANSFORM", "TargetToScanner", body))


# -- a TrackingServer closes the sender's connection only --------------------------------------

@pytest.fixture
def server():
    server = TrackingServer(TrackingPipeline(), port=0)
    server.start()
    yield server
    server.stop()


def raw_connection(port):
    sock = socket.create_connection(("127.0.0.1", port), timeout=WAIT_S)
    sock.settimeout(WAIT_S)
    return sock


def test_malformed_v2_target_closes_its_connection_and_server_keeps_serving(server, caplog):
    caplog.set_level(logging.WARNING, logger="CHICTracking.Logic.igtl.transport")
    bad = raw_connection(server.port)
    assert wait_for(lambda: server.server.client_count() == 1)
    bad.sendall(frame("TRANSFORM", "TargetToScanner", v2_body(CONTENTS["TRANSFORM"], ext_size=8)))
    came = b""
    while chunk := bad.recv(65536):   # until the server closes it
        came += chunk
    # what every client is told on connect (CHICTarget), and no answer to the malformed message
    told = parse_header(came[:HEADER_SIZE])
    assert told.device_name == "CHICTarget" and len(came) == HEADER_SIZE + told.body_size
    bad.close()
    assert server.pipeline.target is None
    assert any("malformed message, closing" in r.getMessage() and "below 12" in r.getMessage()
               for r in caplog.records)

    client = IGTLClient(queue_size=64)
    client.connect("127.0.0.1", server.port)
    try:
        geometry = standard_geometry()
        start = demo_poses(geometry).start
        image = simulate_slice("chic", start, geometry, SimulationOptions(), np.random.default_rng(0))
        client.send(image_message_from_slice(image, device_name="Slice"))
        end, statuses = time.monotonic() + 30.0, []
        while time.monotonic() < end and not statuses:
            received = client.receive(timeout=0.2)
            if received is not None and received.message.device_name == "CHICStatus":
                statuses.append(received.message)
        assert statuses and statuses[0].code == 1
        assert server.pipeline.target is None   # no Correction could follow from the malformed one
    finally:
        client.close()

    good = raw_connection(server.port)
    try:
        good.sendall(frame("TRANSFORM", "TargetToScanner", v2_body(CONTENTS["TRANSFORM"], ENTRIES)))
        assert wait_for(lambda: server.pipeline.target is not None)
        np.testing.assert_allclose(server.pipeline.target, TARGET, atol=1e-5)
    finally:
        good.close()
