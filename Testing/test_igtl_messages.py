"""OpenIGTLink message encoding/decoding (CHICTracking.Logic.igtl.messages)."""
import struct

import numpy as np
import pyigtl
import pytest

from CHICTracking.Logic.igtl.device_name import DeviceName
from CHICTracking.Logic.igtl.messages import (
    HEADER_SIZE,
    ImageMessage,
    ProtocolError,
    RawMessage,
    StatusMessage,
    StringMessage,
    TransformMessage,
    decode,
    encode,
    parse_header,
    wire_device_name,
)


def roundtrip(message):
    data = encode(message)
    header = parse_header(data[:HEADER_SIZE])
    return header, decode(header, data[HEADER_SIZE:])


def oblique_ijk_to_ras():
    rot = np.linalg.qr(np.array([[0.9, -0.3, 0.2], [0.3, 0.8, -0.4], [0.1, 0.5, 0.9]]))[0]
    m = np.eye(4)
    m[:3, :3] = rot * [0.5, 0.7, 2.0]
    m[:3, 3] = [12.0, -30.5, 7.25]
    return m


def test_two_d_image_axes_and_centre_origin():
    pixels = np.arange(6 * 4, dtype=np.float32).reshape(4, 6)   # j = 4 rows, i = 6 columns
    m = oblique_ijk_to_ras()
    data = encode(ImageMessage(pixels, m, device_name="Slice"))
    body = data[HEADER_SIZE:]
    size = struct.unpack(">HHH", body[6:12])
    assert size == (6, 4, 1)   # i, j, k
    fields = struct.unpack(">12f", body[12:60])
    centre = np.array(fields[9:12])
    np.testing.assert_allclose(centre, m[:3, :3] @ [2.5, 1.5, 0.0] + m[:3, 3], atol=1e-5)
    np.testing.assert_allclose(np.array(fields[0:3]), m[:3, 0], atol=1e-6)

    _, back = roundtrip(ImageMessage(pixels, m, device_name="Slice"))
    assert back.image.shape == (1, 4, 6)
    np.testing.assert_array_equal(back.image[0], pixels)
    np.testing.assert_allclose(back.ijk_to_world_matrix, m, atol=1e-5)


def test_pyigtl_reads_our_image_geometry():
    pixels = np.ones((3, 5), np.float32)
    m = oblique_ijk_to_ras()
    data = encode(ImageMessage(pixels, m, device_name="Slice"))
    header = pyigtl.MessageBase.parse_header(data[:HEADER_SIZE])
    theirs = pyigtl.ImageMessage()
    theirs.unpack(header, data[HEADER_SIZE:])
    assert theirs.image.shape == (1, 3, 5)
    np.testing.assert_allclose(theirs.ijk_to_world_matrix, m, atol=1e-5)


def test_lps_image_becomes_ras():
    m = oblique_ijk_to_ras()
    _, back = roundtrip(ImageMessage(np.zeros((2, 3), np.uint16), m, world_coordinate_system="lps",
                                     device_name="Slice"))
    expected = m.copy()
    expected[:2, :] *= -1
    np.testing.assert_allclose(back.ijk_to_world_matrix, expected, atol=1e-5)
    assert back.world_coordinate_system == "ras"


def test_big_endian_pixels():
    pixels = np.arange(12, dtype=">i2").reshape(3, 4)
    _, back = roundtrip(ImageMessage(pixels, np.eye(4), device_name="Slice"))
    np.testing.assert_array_equal(back.image[0], pixels)


def test_utf8_string_roundtrip_and_ascii_encoding():
    _, back = roundtrip(StringMessage("Grüße ✓", device_name="CMD_1"))
    assert back.string == "Grüße ✓"
    data = encode(StringMessage("START_UP", device_name="CMD_1"))
    assert struct.unpack(">H", data[HEADER_SIZE:HEADER_SIZE + 2])[0] == 3   # US-ASCII
    data = encode(StringMessage("é", device_name="CMD_1"))
    assert struct.unpack(">H", data[HEADER_SIZE:HEADER_SIZE + 2])[0] == 106


def test_status_roundtrip():
    header, back = roundtrip(StatusMessage(8, -3, "STEP_LIMIT", "correction 12 mm > 10 mm",
                                           device_name="CHICStatus", timestamp=1700000000.125))
    assert (back.code, back.subcode, back.error_name, back.status_string) == (
        8, -3, "STEP_LIMIT", "correction 12 mm > 10 mm")
    assert header.type == "STATUS" and header.version == 1
    assert back.timestamp == pytest.approx(1700000000.125, abs=1e-6)


def test_transform_roundtrip():
    m = np.array([[0, -1, 0, 3.5], [1, 0, 0, -2], [0, 0, 1, 10], [0, 0, 0, 1.0]])
    _, back = roundtrip(TransformMessage(m, device_name="FiducialToScanner"))
    np.testing.assert_allclose(back.matrix, m)


def test_device_name_over_20_bytes_refused():
    with pytest.raises(ValueError, match="over 20 bytes"):
        encode(TransformMessage(np.eye(4), device_name="X" * 21))
    encode(TransformMessage(np.eye(4), device_name="X" * 20))


def test_a_longer_name_goes_out_as_its_first_20_bytes():
    """What the OpenIGTLink library's 20-byte header field keeps (FiducialToScannerFused, issue 25's
    name for the fused pose, is 22), never half a UTF-8 character."""
    assert wire_device_name("FiducialToScannerFused") == "FiducialToScannerFus"
    assert wire_device_name("FiducialToScanner") == "FiducialToScanner"
    assert wire_device_name("x" * 19 + "é") == "x" * 19   # é is 2 bytes: it would be cut in half
    _, back = roundtrip(TransformMessage(np.eye(4), device_name=wire_device_name("FiducialToScannerFused")))
    assert back.device_name == "FiducialToScannerFus"


def test_device_name_fits_or_is_cut():
    """One type for the 20-byte fields: a name that fits is itself, a longer one is refused unless cut."""
    assert DeviceName("CHICStatus") == "CHICStatus" and DeviceName("CHICStatus").wire == b"CHICStatus"
    with pytest.raises(ValueError):
        DeviceName("é" * 11)                                   # 22 bytes
    assert DeviceName.cut("é" * 11) == "é" * 10                # 20 bytes, whole characters
    assert DeviceName.cut("x" * 18 + "€") == "x" * 18          # € is 3 bytes: 21 would be too many
    # a STATUS error name cut to fit encodes (a plain [:20] of characters would be 40 bytes here)
    _, back = roundtrip(StatusMessage(1, 0, DeviceName.cut("é" * 20), "t", device_name="CHICStatus"))
    assert back.error_name == "é" * 10


def test_crc_mismatch_refused():
    data = bytearray(encode(TransformMessage(np.eye(4), device_name="T")))
    data[-1] ^= 0x01
    header = parse_header(bytes(data[:HEADER_SIZE]))
    with pytest.raises(ProtocolError, match="CRC"):
        decode(header, bytes(data[HEADER_SIZE:]))


@pytest.mark.parametrize("mutate, match", [
    (lambda h: b"\x00\x07" + h[2:], "header version"),
    (lambda h: h[:2] + b"\x01" * 12 + h[14:], "message type"),
    (lambda h: h[:14] + b"\xff\xfe" + h[16:], "not UTF-8"),
])
def test_bad_headers(mutate, match):
    data = encode(TransformMessage(np.eye(4), device_name="T"))
    with pytest.raises(ProtocolError, match=match):
        parse_header(mutate(data[:HEADER_SIZE]))


def test_short_transform_body_is_a_protocol_error():
    raw = RawMessage("TRANSFORM", b"\x00" * 20, device_name="T")
    data = encode(raw)
    with pytest.raises(ProtocolError, match="48"):
        decode(parse_header(data[:HEADER_SIZE]), data[HEADER_SIZE:])


def test_image_subvolume_and_size_mismatch_refused():
    data = bytearray(encode(ImageMessage(np.zeros((2, 3), np.uint8), np.eye(4), device_name="I")))
    body = bytearray(data[HEADER_SIZE:])
    body[-6 - 6:-6] = struct.pack(">HHH", 1, 2, 1)   # sub-volume size field
    raw = encode(RawMessage("IMAGE", bytes(body), device_name="I"))
    with pytest.raises(ProtocolError, match="sub-volume"):
        decode(parse_header(raw[:HEADER_SIZE]), raw[HEADER_SIZE:])
    short = encode(RawMessage("IMAGE", bytes(data[HEADER_SIZE:-1]), device_name="I"))
    with pytest.raises(ProtocolError, match="pixel data"):
        decode(parse_header(short[:HEADER_SIZE]), short[HEADER_SIZE:])


def test_unknown_type_kept_raw():
    data = encode(RawMessage("SENSOR", b"abc", device_name="S"))
    message = decode(parse_header(data[:HEADER_SIZE]), data[HEADER_SIZE:])
    assert isinstance(message, RawMessage) and message.body == b"abc" and message.message_type == "SENSOR"


def test_header_v2_message_from_pyigtl_decodes():
    theirs = pyigtl.TransformMessage(np.eye(4), device_name="T")
    theirs.header_version = 2
    theirs.metadata = {"key": "value"}
    data = theirs.pack()
    header, message = parse_header(data[:HEADER_SIZE]), None
    message = decode(header, data[HEADER_SIZE:])
    assert header.version == 2 and message.metadata == {"key": "value"}
    np.testing.assert_allclose(message.matrix, np.eye(4))
