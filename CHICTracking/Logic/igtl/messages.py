"""OpenIGTLink messages: pyigtl's classes where they are right, ours where they are not.

Kept from pyigtl 0.3.4: `TransformMessage`, `PointMessage` and the header v2 packing (extended
header, metadata, with pyigtl's crcmod CRC). Header v1 — what we send — is packed here, and its
CRC-64, like every CRC checked on receive, is computed by `crc` (compiled, GIL released).
Ours:
- `StringMessage`  -- UTF-8 (IANA 106) when the text is not ASCII (pyigtl raises on it); the
  character set received is kept (`encoding`), and one we do not decode exactly (anything but
  US-ASCII, ISO-8859-1 and UTF-8) is a `ProtocolError`, as in metadata values;
- `ImageMessage`   -- a 2-D array (j, i) is sent as size (i, j, 1) (pyigtl sends (1, j, i)); the
  matrix carries direction x spacing and the **image centre** ((size-1)/2 along each axis, as
  OpenIGTLinkIO does) and we convert to/from the corner-pixel `ijk_to_ras` of `SliceImage`;
  LPS is turned into RAS on receive; sub-volumes and unknown scalar types are refused;
- `StatusMessage`  -- STATUS (code, sub-code, error name <= 20 bytes, status text);
- `RawMessage`     -- any other type, body kept as bytes.

`parse_header(58 bytes)` and `decode(header, body)` check everything that comes off the wire and
raise `ProtocolError` for malformed input: an unknown header version, bad names, a CRC mismatch,
header v2 framing that does not add up (`split_body`, before any section is read; the unpacking
of v2 is ours, pyigtl's trusts the sizes), a body that does not match its type. `encode(message)`
refuses device names over 20 bytes and sends header version 1 unless the message says otherwise.
Timestamps are float seconds since the epoch, carried with the OpenIGTLink 32.32 fixed-point
resolution.
"""
from __future__ import annotations

import logging
import struct
from dataclasses import dataclass

import numpy as np
import pyigtl
from pyigtl.messages import MessageBase, _igtl_frac_to_nanosec, _igtl_nanosec_to_frac

from ..core.errors import CHICTrackingError
from .crc import crc64
from .device_name import MAX_NAME_BYTES, DeviceName

log = logging.getLogger(__name__)

HEADER_SIZE = 58
MAX_DEVICE_NAME_BYTES = MAX_NAME_BYTES
MAX_TYPE_BYTES = 12
_HEADER = struct.Struct(">H12s20sIIQQ")

IANA_ASCII = 3
IANA_LATIN1 = 4
IANA_UTF8 = 106
# The IANA character sets (MIBenum) decoded exactly; text in any other would be read as the wrong
# characters (a UTF-16 or Shift_JIS command is not the command it looks like in Latin-1).
_CODECS = {IANA_ASCII: "utf-8", IANA_LATIN1: "latin-1", IANA_UTF8: "utf-8"}

COORD_RAS = 1
COORD_LPS = 2

_SCALAR_TYPES = {2: np.int8, 3: np.uint8, 4: np.int16, 5: np.uint16, 6: np.int32, 7: np.uint32,
                 10: np.float32, 11: np.float64}
_IMAGE_HEADER = struct.Struct(">HBBBBHHH12fHHHHHH")

# Header v2 body: extended header (its own size, metadata header size, metadata size, message
# id; a newer protocol may append fields, so only its size says where the content starts), the
# content, then the metadata header (entry count, then key size, value encoding, value size per
# entry) and the keys and values.
_EXT_HEADER = struct.Struct(">HHII")
_META_COUNT = struct.Struct(">H")
_META_ENTRY = struct.Struct(">HHI")


class ProtocolError(CHICTrackingError, ValueError):
    """Bytes that are not a valid OpenIGTLink message; the connection that sent them is closed."""


@dataclass(frozen=True)
class Header:
    version: int
    type: str
    device_name: str
    timestamp: float
    body_size: int
    crc: int


def _text_field(raw: bytes, what: str) -> str:
    text = raw.split(b"\0", 1)[0]
    try:
        return text.decode("utf-8")
    except UnicodeDecodeError:
        raise ProtocolError(f"{what} is not UTF-8: {text!r}") from None


def _decode_text(data: bytes, encoding: int, what: str) -> str:
    codec = _CODECS.get(encoding)
    if codec is None:
        raise ProtocolError(f"{what} is in IANA character set {encoding}; only US-ASCII (3), ISO-8859-1 (4) "
                            "and UTF-8 (106) are read")
    try:
        return data.decode(codec)
    except UnicodeDecodeError:
        raise ProtocolError(f"{what} is not valid in its declared encoding") from None


def parse_header(data: bytes) -> Header:
    """Decode a 58-byte header. Raises ProtocolError if it cannot be one."""
    if len(data) != HEADER_SIZE:
        raise ProtocolError(f"header is {len(data)} bytes, not {HEADER_SIZE}")
    version, mtype, name, sec, frac, size, crc = _HEADER.unpack(data)
    if version not in (1, 2):
        raise ProtocolError(f"unknown header version {version}")
    type_text = mtype.split(b"\0", 1)[0]
    if not type_text or not all(0x20 < b < 0x7f for b in type_text):
        raise ProtocolError(f"invalid message type {mtype!r}")
    timestamp = sec + _igtl_frac_to_nanosec(frac) * 1e-9
    return Header(version, type_text.decode("ascii"), _text_field(name, "device name"),
                  timestamp, size, crc)


# ----------------------------------------------------------------------------------------------
class StringMessage(pyigtl.StringMessage):
    """STRING: ASCII when possible, else UTF-8; at most 65535 encoded bytes. `encoding` is the IANA
    character set (MIBenum) it arrived in or was last sent in, None before either."""

    encoding = None

    def _pack_content(self):
        try:
            data, encoding = self.string.encode("ascii"), IANA_ASCII
        except UnicodeEncodeError:
            data, encoding = self.string.encode("utf-8"), IANA_UTF8
        if len(data) > 0xFFFF:
            raise ValueError(f"STRING of {len(data)} bytes exceeds 65535")
        self.encoding = encoding
        return struct.pack(">HH", encoding, len(data)) + data

    def _unpack_content(self, content):
        if len(content) < 4:
            raise ProtocolError("STRING body shorter than 4 bytes")
        encoding, length = struct.unpack(">HH", content[:4])
        data = content[4:4 + length]
        if len(data) != length:
            raise ProtocolError(f"STRING says {length} bytes, has {len(data)}")
        self.string = _decode_text(data, encoding, "STRING")
        self.encoding = encoding


class StatusMessage(MessageBase):
    """STATUS: `code` (igtl_status.h; 1 = OK), `subcode` (int64), `error_name` (<= 20 bytes),
    `status_string` (UTF-8 text)."""

    def __init__(self, code=1, subcode=0, error_name="", status_string="", timestamp=None, device_name=None):
        super().__init__(timestamp=timestamp, device_name=device_name)
        self._message_type = "STATUS"
        self.code = int(code)
        self.subcode = int(subcode)
        self.error_name = error_name
        self.status_string = status_string
        self._valid_message = True

    def content_asstring(self):
        return f"Code: {self.code} ({self.error_name}) {self.status_string}"

    def _pack_content(self):
        name = self.error_name.encode("utf-8")
        if len(name) > MAX_NAME_BYTES:
            raise ValueError(f"STATUS error name longer than {MAX_NAME_BYTES} bytes")
        return (struct.pack(">Hq20s", self.code, self.subcode, name)
                + self.status_string.encode("utf-8") + b"\0")

    def _unpack_content(self, content):
        if len(content) < 30:
            raise ProtocolError("STATUS body shorter than 30 bytes")
        self.code, self.subcode, name = struct.unpack(">Hq20s", content[:30])
        self.error_name = name.split(b"\0", 1)[0].decode("utf-8", errors="replace")
        self.status_string = content[30:].split(b"\0", 1)[0].decode("utf-8", errors="replace")


class ImageMessage(pyigtl.ImageMessage):
    """IMAGE with correct 2-D axes and centre-origin geometry.

    `image` is indexed (k, j, i) or (j, i) for one slice; `ijk_to_world_matrix` maps voxel (i, j, k)
    centres to world mm (columns = axis direction x spacing, column 3 = voxel (0,0,0) centre).
    `world_coordinate_system` is "ras" (default here) or "lps"; received LPS is converted to RAS.
    """
    ijk_to_world_matrix: np.ndarray   # pyigtl's attribute, always a float array here

    def __init__(self, image=None, ijk_to_world_matrix=None, world_coordinate_system="ras",
                 timestamp=None, device_name=None):
        super().__init__(image=image, ijk_to_world_matrix=ijk_to_world_matrix,
                         world_coordinate_system=world_coordinate_system,
                         timestamp=timestamp, device_name=device_name)
        self.ijk_to_world_matrix = np.asarray(self.ijk_to_world_matrix, dtype=np.float64)

    def _size_ijk(self):
        shape = self.image.shape
        if self.image.ndim == 2:
            return shape[1], shape[0], 1, 1
        if self.image.ndim == 3:
            return shape[2], shape[1], shape[0], 1
        if self.image.ndim == 4:
            return shape[2], shape[1], shape[0], shape[3]
        raise ValueError("IMAGE must be 2-D (j, i), 3-D (k, j, i) or 4-D (k, j, i, c)")

    def _pack_content(self):
        ni, nj, nk, comps = self._size_ijk()
        if max(ni, nj, nk) > 0xFFFF:
            raise ValueError("IMAGE dimension over 65535")
        scalar = next((code for code, t in _SCALAR_TYPES.items()
                       if self.image.dtype.newbyteorder("=") == np.dtype(t)), None)
        if scalar is None:
            raise ValueError(f"IMAGE scalar type {self.image.dtype} not in OpenIGTLink")
        m = self.ijk_to_world_matrix
        centre = m @ np.array([(ni - 1) / 2.0, (nj - 1) / 2.0, (nk - 1) / 2.0, 1.0])
        coord = COORD_RAS if self.world_coordinate_system == "ras" else COORD_LPS
        endian = 1 if self.image.dtype.byteorder == ">" else 2
        head = _IMAGE_HEADER.pack(1, comps, scalar, endian, coord, ni, nj, nk,
                                  *m[0:3, 0], *m[0:3, 1], *m[0:3, 2], *centre[0:3],
                                  0, 0, 0, ni, nj, nk)
        return head + np.ascontiguousarray(self.image).tobytes()

    def _unpack_content(self, content):
        if len(content) < _IMAGE_HEADER.size:
            raise ProtocolError("IMAGE body shorter than its 72-byte header")
        v = _IMAGE_HEADER.unpack(content[:_IMAGE_HEADER.size])
        comps, scalar, endian, coord = v[1:5]
        ni, nj, nk = v[5:8]
        if scalar not in _SCALAR_TYPES:
            raise ProtocolError(f"IMAGE scalar type {scalar} unknown")
        if comps < 1 or min(ni, nj, nk) < 1:
            raise ProtocolError("IMAGE has an empty dimension")
        if tuple(v[20:23]) != (0, 0, 0) or tuple(v[23:26]) != (ni, nj, nk):
            raise ProtocolError("IMAGE sub-volumes are not supported")
        m = np.eye(4)
        m[0:3, 0], m[0:3, 1], m[0:3, 2] = v[8:11], v[11:14], v[14:17]
        if not np.all(np.isfinite(m)) or abs(np.linalg.det(m[:3, :3])) < 1e-12:
            raise ProtocolError("IMAGE matrix is singular or not finite")
        centre = np.array(v[17:20], dtype=float)
        with np.errstate(over="ignore", invalid="ignore"):
            m[0:3, 3] = centre - m[0:3, :3] @ np.array([(ni - 1) / 2.0, (nj - 1) / 2.0, (nk - 1) / 2.0])
        if not np.all(np.isfinite(m[0:3, 3])):
            # a NaN centre, or one so far out that the corner pixel overflows: no slice has it
            raise ProtocolError("IMAGE origin is not finite")
        if coord == COORD_LPS:
            m[0:2, :] *= -1.0
        elif coord != COORD_RAS:
            raise ProtocolError(f"IMAGE coordinate system {coord} unknown")
        self.world_coordinate_system = "ras"
        self.ijk_to_world_matrix = m
        dtype = np.dtype(_SCALAR_TYPES[scalar]).newbyteorder("<" if endian == 2 else ">")
        expected = ni * nj * nk * comps * dtype.itemsize
        data = content[_IMAGE_HEADER.size:]
        if len(data) != expected:
            raise ProtocolError(f"IMAGE pixel data is {len(data)} bytes, expected {expected}")
        pixels = np.frombuffer(data, dtype=dtype)
        shape = (nk, nj, ni) if comps == 1 else (nk, nj, ni, comps)
        self.image = pixels.reshape(shape)


class RawMessage(MessageBase):
    """A message of a type we do not decode; `body` holds its content bytes."""

    def __init__(self, message_type="", body=b"", timestamp=None, device_name=None):
        super().__init__(timestamp=timestamp, device_name=device_name)
        self._message_type = message_type
        self.body = body
        self._valid_message = True

    def _pack_content(self):
        return self.body

    def _unpack_content(self, content):
        self.body = bytes(content)


class TransformMessage(pyigtl.TransformMessage):
    """TRANSFORM (12 float32: rotation columns, then translation in mm).

    The 12 numbers are taken as sent, NaN included: whether they are a pose is for the receiver
    to check (`core.transforms.require_rigid`), so that the sender of a bad TargetToScanner gets
    a BAD_TARGET answer and a robot's bad report is counted, rather than the link being closed."""

    def _unpack_content(self, content):
        if len(content) != 48:
            raise ProtocolError(f"TRANSFORM body is {len(content)} bytes, not 48")
        super()._unpack_content(content)


_DECODERS = {"IMAGE": ImageMessage, "TRANSFORM": TransformMessage, "STRING": StringMessage,
             "STATUS": StatusMessage, "POINT": pyigtl.PointMessage}


@dataclass(frozen=True)
class BodySections:
    """A body split by its framing: the type's `content`, header v2's `metadata` and `message_id`."""
    content: bytes
    metadata: dict
    message_id: int


def split_body(header: Header, body: bytes) -> BodySections:
    """The sections of `body`. Version 1 is all content. Version 2 must add up before any of it is
    read: extended header of at least 12 bytes inside the body, metadata header of 2 + 8 x count
    bytes and every key and value inside the metadata, and the content (body minus extended
    header, metadata header and metadata) not negative; else ProtocolError. A metadata header size
    and metadata size both 0 mean no metadata section at all."""
    if header.version == 1:
        return BodySections(body, {}, 0)
    where = f"{header.type} '{header.device_name}' (header v2)"
    if len(body) < _EXT_HEADER.size:
        raise ProtocolError(f"{where}: body of {len(body)} bytes is shorter than the {_EXT_HEADER.size}-byte "
                            "extended header")
    ext_size, meta_header_size, meta_size, message_id = _EXT_HEADER.unpack_from(body)
    if ext_size < _EXT_HEADER.size:
        raise ProtocolError(f"{where}: extended header size {ext_size} is below {_EXT_HEADER.size}")
    content_size = len(body) - ext_size - meta_header_size - meta_size
    if content_size < 0:
        raise ProtocolError(f"{where}: extended header {ext_size} + metadata header {meta_header_size} + "
                            f"metadata {meta_size} bytes exceed the {len(body)}-byte body")
    metadata_start = ext_size + content_size
    metadata = _metadata(body[metadata_start:], meta_header_size, where)
    return BodySections(body[ext_size:metadata_start], metadata, message_id)


def _metadata(section: bytes, header_size: int, where: str) -> dict:
    """Keys and values of a v2 metadata section (its header first; sizes already inside the body)."""
    if header_size == 0 and not section:
        return {}
    if header_size < _META_COUNT.size:
        raise ProtocolError(f"{where}: metadata header size {header_size} cannot hold its entry count")
    (count,) = _META_COUNT.unpack_from(section)
    if header_size != _META_COUNT.size + _META_ENTRY.size * count:
        raise ProtocolError(f"{where}: metadata header size {header_size} is not 2 + 8 x {count} entries")
    values = section[header_size:]
    metadata, offset = {}, 0
    for index in range(count):
        key_size, encoding, value_size = _META_ENTRY.unpack_from(section, _META_COUNT.size + _META_ENTRY.size * index)
        end = offset + key_size + value_size
        if end > len(values):
            raise ProtocolError(f"{where}: metadata entry {index} (key {key_size}, value {value_size} bytes) "
                                f"runs {end - len(values)} bytes past the {len(values)}-byte metadata")
        key = _decode_text(values[offset:offset + key_size], IANA_UTF8, f"metadata key {index}")
        metadata[key] = _decode_text(values[offset + key_size:end], encoding, f"metadata value '{key}'")
        offset = end
    if offset != len(values):
        raise ProtocolError(f"{where}: metadata entries hold {offset} bytes, the metadata size says {len(values)}")
    return metadata


def decode(header: Header, body: bytes, check_crc: bool = True) -> MessageBase:
    """Build the message for `header` and its `body`. Raises ProtocolError on CRC, framing
    (`split_body`) or content errors."""
    if len(body) != header.body_size:
        raise ProtocolError(f"body is {len(body)} bytes, header says {header.body_size}")
    if check_crc and crc64(body) != header.crc:
        raise ProtocolError(f"CRC mismatch in {header.type} '{header.device_name}'")
    sections = split_body(header, body)
    cls = _DECODERS.get(header.type)
    message = cls() if cls is not None else RawMessage(header.type)
    # pyigtl's own `unpack` would parse the v2 framing again, unchecked: only the content goes to it
    message.header_version = header.version
    message.device_name = header.device_name
    message.timestamp = header.timestamp
    message.message_id = sections.message_id
    message.metadata = sections.metadata
    try:
        message._unpack_content(sections.content)
    except ProtocolError:
        raise
    except Exception as exc:  # pyigtl raises struct.error, IndexError, ... on short bodies
        raise ProtocolError(f"malformed {header.type} body: {exc}") from None
    return message


def wire_device_name(name: str) -> DeviceName:
    """The device name a transform or node called `name` goes out as (``DeviceName.cut``: its
    first 20 bytes of UTF-8, never half a character)."""
    return DeviceName.cut(name)


def encode(message: MessageBase) -> bytes:
    """Header + body bytes. Raises ValueError for a device name over 20 bytes or a bad type name."""
    name = message.device_name.encode("utf-8")
    if len(name) > MAX_DEVICE_NAME_BYTES:
        raise ValueError(f"device name '{message.device_name}' is over {MAX_DEVICE_NAME_BYTES} bytes")
    if not message.message_type or len(message.message_type) > MAX_TYPE_BYTES:
        raise ValueError(f"bad message type '{message.message_type}'")
    if message.header_version != 1:
        return message.pack()
    if message.metadata:
        log.warning("'%s': metadata is not sent with header version 1", message.device_name)
    body = message._pack_content()
    head = _HEADER.pack(1, message.message_type.encode("ascii"), name, 0, 0, len(body), crc64(body))
    return restamp(head, message.timestamp) + body


def restamp(data: bytes, timestamp: float) -> bytes:
    """An encoded message with its header timestamp replaced (the CRC covers the body only)."""
    # clamped to the header's two 32-bit fields: a decoded stamp near 2**32 s can round up to it in a
    # float, and a message that was read must encode again (the fuzzer's find)
    sec = min(max(int(timestamp), 0), 0xFFFFFFFF)
    frac = min(max(_igtl_nanosec_to_frac(int((timestamp - sec) * 1e9)), 0), 0xFFFFFFFF)
    return data[:34] + struct.pack(">II", sec, frac) + data[42:]


def image_message_from_slice(image, device_name="Image", timestamp=None, dtype=np.float32) -> ImageMessage:
    """IMAGE for a `SliceImage` (pixels [j, i], ijk_to_ras with the corner-pixel origin), in RAS."""
    pixels = np.asarray(image.pixels)
    if dtype is not None:
        pixels = pixels.astype(dtype, copy=False)
    return ImageMessage(pixels, ijk_to_world_matrix=np.asarray(image.ijk_to_ras, dtype=float),
                        world_coordinate_system="ras", timestamp=timestamp, device_name=device_name)


def slice_from_image_message(message: ImageMessage):
    """The `SliceImage` of a one-slice IMAGE (first component). Raises ProtocolError for a volume."""
    from ..core.image_io import SliceImage

    nk, nj, ni = message.image.shape[:3]
    if nk != 1 and ni == 1:
        raise ProtocolError(f"IMAGE '{message.device_name}' is 1 x {nj} x {nk} (i, j, k): pyigtl 0.3.4 sends a "
                            "2-D array that way; send a (1, rows, columns) array or our ImageMessage")
    if nk != 1:
        raise ProtocolError(f"IMAGE '{message.device_name}' has {nk} slices; one expected")
    pixels = message.image[0]
    if pixels.ndim == 3:
        pixels = pixels[..., 0]
    return SliceImage(pixels=np.asarray(pixels, dtype=float), ijk_to_ras=message.ijk_to_world_matrix.copy(),
                      source=f"igtl:{message.device_name}")
