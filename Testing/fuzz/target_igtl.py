"""Fuzz target 1: one connection's OpenIGTLink byte stream, framed and decoded as `IGTLServer` does.

The input is the bytes a peer sends. They are cut into messages as the transport cuts them: a
58-byte header (`messages.parse_header`), a body size checked against `transport.Limits` before a
byte of the body is read, the body, then `messages.decode` (CRC-64, header v2 framing by
`split_body`, the type's content) and, for an IMAGE, `slice_from_image_message`, as `serve` does.
The body is decoded twice: with its CRC checked, as it arrives, and without, so that mutated
bodies reach the decoders too.

Allowed outcomes for every message: a message, or `ProtocolError` (the transport then closes the
connection, so the rest of the stream is not read). Anything else is a crash, and so is:
- a decoded TRANSFORM that cannot be sent on as `serve` forwards the robot's (header v1), or
  whose matrix is not the 12 numbers of its body;
- a decoded STRING that is not text, or does not name the character set it came in (only
  US-ASCII, ISO-8859-1 and UTF-8 are read; any other is a `ProtocolError`);
- decoding that allocates more than `MEMORY_FACTOR` x the body plus `MEMORY_SLACK_BYTES`
  (tracemalloc peak): a small message claiming a huge image must be refused before any pixel
  buffer exists. The factor is 8 + 2: the float64 slice of uint8 pixels, and the copies of the
  body's sections.
"""
from __future__ import annotations

import struct
import tracemalloc

import numpy as np
import pyigtl

import CHICTracking.Logic.core.image_io  # noqa: F401  (imported by the first IMAGE otherwise: not the decoder's memory)
from CHICTracking.Logic.igtl.messages import (
    HEADER_SIZE,
    IANA_ASCII,
    IANA_LATIN1,
    IANA_UTF8,
    ImageMessage,
    ProtocolError,
    RawMessage,
    StatusMessage,
    StringMessage,
    TransformMessage,
    decode,
    encode,
    parse_header,
    slice_from_image_message,
    split_body,
)
from CHICTracking.Logic.igtl.transport import Limits

LIMITS = Limits()
MEMORY_FACTOR = 10
MEMORY_SLACK_BYTES = 256 * 1024


def check(data: bytes) -> None:
    """Frame and decode `data`; raise on anything but a message or a ProtocolError per message."""
    if not tracemalloc.is_tracing():
        tracemalloc.start()
    offset = 0
    while len(data) - offset >= HEADER_SIZE:
        try:
            header = parse_header(data[offset:offset + HEADER_SIZE])
        except ProtocolError:
            return
        if header.body_size > LIMITS.max_body_bytes:
            return                      # refused on the header: the body is never read
        body = data[offset + HEADER_SIZE:offset + HEADER_SIZE + header.body_size]
        if len(body) < header.body_size:
            return                      # incomplete: the transport waits, then times out
        offset += HEADER_SIZE + header.body_size
        as_sent = _decoded(header, body, check_crc=True)
        unchecked = _decoded(header, body, check_crc=False)
        if as_sent is None:
            continue                    # the connection would close here; the rest still teaches the fuzzer
        if unchecked is None:
            raise AssertionError("a body that decodes with its CRC checked fails without the check")


def _decoded(header, body, check_crc):
    tracemalloc.reset_peak()
    base = tracemalloc.get_traced_memory()[0]
    try:
        message = decode(header, body, check_crc=check_crc)
        image = slice_from_image_message(message) if message.message_type == "IMAGE" else None
    except ProtocolError:
        message = image = None
    peak = tracemalloc.get_traced_memory()[1] - base
    bound = MEMORY_FACTOR * len(body) + MEMORY_SLACK_BYTES
    if peak > bound:
        raise AssertionError(f"decoding a {len(body)}-byte {header.type} body allocated {peak} bytes (bound {bound})")
    if message is None:
        return None
    _check_message(header, body, message, image)
    return message


def _check_message(header, body, message, image):
    assert message.message_type == header.type and message.device_name == header.device_name
    if isinstance(message, TransformMessage):
        content = body if header.version == 1 else None
        if content is not None:
            numbers = np.frombuffer(content, ">f4").reshape(4, 3).T
            np.testing.assert_array_equal(message.matrix[:3, :], numbers)
        message.header_version = 1        # as IGTLServer.broadcast forwards it: we send header v1 only
        forwarded = encode(message)
        again = decode(parse_header(forwarded[:HEADER_SIZE]), forwarded[HEADER_SIZE:])
        np.testing.assert_array_equal(again.matrix, message.matrix)
    elif isinstance(message, ImageMessage):
        assert np.all(np.isfinite(message.ijk_to_world_matrix))
        assert image.pixels.ndim == 2 and image.pixels.dtype == float
        assert image.ijk_to_ras.shape == (4, 4)
    elif isinstance(message, StatusMessage):
        assert isinstance(message.code, int) and isinstance(message.status_string, str)
    elif isinstance(message, StringMessage):
        assert isinstance(message.string, str)
        assert message.encoding in (IANA_ASCII, IANA_LATIN1, IANA_UTF8)
        content = body if header.version == 1 else split_body(header, body).content
        assert message.encoding == struct.unpack(">H", content[:2])[0]
    elif isinstance(message, RawMessage):
        assert header.type not in ("TRANSFORM", "IMAGE", "STATUS", "STRING", "POINT")


def seeds() -> dict:
    """Seed streams from our encoders (header v1) and pyigtl's header v2 packing."""
    matrix = np.array([[0.0, -1.0, 0.0, 12.5], [1.0, 0.0, 0.0, -3.0], [0.0, 0.0, 1.0, 40.0], [0, 0, 0, 1]])
    geometry = np.array([[0.0, 0.0, 2.0, -20.0], [2.0, 0.0, 0.0, 10.0], [0.0, 2.0, 0.0, 5.0], [0, 0, 0, 1]])
    pixels = (np.arange(64, dtype=np.uint16).reshape(8, 8) * 97)
    lps = ImageMessage(pixels.astype(np.int16), geometry, world_coordinate_system="lps", device_name="LPS")
    big_endian = ImageMessage(pixels.astype(">f4"), geometry, device_name="Slice")
    messages = {
        "transform": TransformMessage(matrix, device_name="TargetToScanner", timestamp=1700000000.25),
        "image_uint16": ImageMessage(pixels, geometry, device_name="Slice", timestamp=1700000000.5),
        "image_lps_int16": lps,
        "image_float32_be": big_endian,
        "image_rgb": ImageMessage(np.zeros((1, 4, 4, 3), np.uint8), np.eye(4), device_name="RGB"),
        "status": StatusMessage(13, 2, "NOT_READY", "robot connecting", device_name="CURRENT_STATUS"),
        "string_ascii": StringMessage("START_UP", device_name="CMD_0001"),
        "string_utf8": StringMessage("½ mm Größe", device_name="Note"),
        "point": pyigtl.PointMessage(positions=[[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]], names=["a", "b"], device_name="Pts"),
        "raw_capability": RawMessage("CAPABILITY", struct.pack(">H", 1) + b"IMAGE".ljust(12, b"\0"), device_name="Cap"),
        "string_latin1": RawMessage("STRING", struct.pack(">HH", IANA_LATIN1, 5) + "Größe".encode("latin-1"),
                                    device_name="Note"),
        "string_utf16_refused": RawMessage("STRING", struct.pack(">HH", 1015, 16) + "START_UP".encode("utf-16-be"),
                                           device_name="CMD_0001"),
    }
    out = {f"v1_{name}": encode(m) for name, m in messages.items()}
    for name in ("transform", "status", "string_utf8", "image_uint16"):
        m = messages[name]
        m.header_version = 2
        m.metadata = {"Source": "scanner 3", "Units": "mm"}
        out[f"v2_{name}"] = m.pack()
    out["stream_image_then_target"] = out["v1_image_uint16"] + out["v1_transform"] + out["v2_status"]
    return out


# The first decode loads the compiled CRC kernel and numpy's linear algebra: done here, so that
# the memory bound measures decoding only.
for _seed in seeds().values():
    check(_seed)
