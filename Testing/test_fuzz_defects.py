"""Defects the fuzzing campaign (Testing/fuzz/) found, each fixed, each kept fixed here:
- the thesis method raised scipy's ValueError ("array must not contain infs or NaNs") on a slice
  of huge finite intensities: its centroid sums and Gaussian fit overflowed;
- a STRING was read as Latin-1 whatever character set it declared, and the set was dropped: a
  CMD_ in UTF-16 arrived as another text than the one sent."""
import struct

import numpy as np
import pytest

from CHICTracking.Logic.core.image_io import SliceImage
from CHICTracking.Logic.core.registration import Registrar
from CHICTracking.Logic.core.simulate import SimulationOptions, simulate_slice, standard_geometry
from CHICTracking.Logic.igtl.messages import (
    HEADER_SIZE,
    IANA_ASCII,
    IANA_LATIN1,
    IANA_UTF8,
    ProtocolError,
    RawMessage,
    StringMessage,
    decode,
    encode,
    parse_header,
)
from CHICTracking.Logic.sim.demo import demo_poses

GEOMETRY = standard_geometry()
POSES = demo_poses(GEOMETRY)


@pytest.fixture(scope="module")
def slice_and_pose():
    image = simulate_slice("chic", POSES.start, GEOMETRY, SimulationOptions(), np.random.default_rng(3))
    result = Registrar(method="thesis").register(image)
    assert result.ok, result.reason
    return image, result.fiducial_to_scanner


@pytest.mark.parametrize("top", [1e300, 1e154, 1e-300])
def test_thesis_method_is_blind_to_the_intensity_scale(slice_and_pose, top):
    """The thesis centroids do not depend on the intensity unit: the same slice scaled to any
    finite magnitude gives the same pose (to rounding), or a refusal where the scaled pixels
    underflow to nothing; never an exception."""
    image, pose = slice_and_pose
    scaled = SliceImage(image.pixels / image.pixels.max() * top, image.ijk_to_ras, "scaled", None)
    with np.errstate(all="ignore"):
        result = Registrar(method="thesis").register(scaled)
    if top >= 1e-200:
        assert result.ok, result.reason
        np.testing.assert_allclose(result.fiducial_to_scanner, pose, atol=1e-6)
    else:
        assert not result.ok and result.reason


def test_thesis_method_refuses_intensities_at_the_edge_of_float():
    """Pixels up to the largest finite double (whose smoothing overflows): a refusal, not a crash."""
    image = simulate_slice("chic", POSES.start, GEOMETRY, SimulationOptions(), np.random.default_rng(4))
    extreme = SliceImage(image.pixels / image.pixels.max() * np.finfo(float).max, image.ijk_to_ras, "edge", None)
    with np.errstate(all="ignore"):
        result = Registrar(method="thesis").register(extreme)
    assert not result.ok and result.reason


def _string_body(encoding, data):
    return encode(RawMessage("STRING", struct.pack(">HH", encoding, len(data)) + data, device_name="CMD_0001"))


def _decoded(wire):
    return decode(parse_header(wire[:HEADER_SIZE]), wire[HEADER_SIZE:])


@pytest.mark.parametrize("encoding, data, text", [(IANA_ASCII, b"START_UP", "START_UP"),
                                                  (IANA_UTF8, "Größe".encode(), "Größe"),
                                                  (IANA_LATIN1, "Größe".encode("latin-1"), "Größe")])
def test_a_string_keeps_the_character_set_it_came_in(encoding, data, text):
    message = _decoded(_string_body(encoding, data))
    assert isinstance(message, StringMessage)
    assert message.string == text and message.encoding == encoding


@pytest.mark.parametrize("encoding", [1015, 17, 0, 2025])   # UTF-16, Shift_JIS, none, GB18030
def test_a_string_in_a_character_set_we_do_not_read_is_a_protocol_error(encoding):
    with pytest.raises(ProtocolError, match=f"IANA character set {encoding}; only US-ASCII"):
        _decoded(_string_body(encoding, "START_UP".encode("utf-16-be")))


def test_a_string_sent_says_its_character_set():
    for text, encoding in (("START_UP", IANA_ASCII), ("½ mm", IANA_UTF8)):
        message = StringMessage(text, device_name="Note")
        again = _decoded(encode(message))
        assert message.encoding == again.encoding == encoding and again.string == text
