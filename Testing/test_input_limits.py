"""The input limits (docs/design.md §9, "Input limits"): an image file, an NRRD's data file or a
deflated data set over MAX_IMAGE_FILE_BYTES, an image declaring more than MAX_IMAGE_PIXELS, compressed
NRRD data inflating past what the header declares, and a model file over MAX_MODEL_FILE_BYTES are
refused before their data are read, so refusing them allocates next to nothing (tracemalloc peak).
The fuzz targets (Testing/fuzz/) assert the same bound on every input they try."""
import gzip
import io
import json
import sys
import threading
import zlib
from pathlib import Path

import numpy as np
import pydicom
import pytest
from pydicom.uid import DeflatedExplicitVRLittleEndian, RLELossless

from CHICTracking.Logic.core import limits
from CHICTracking.Logic.core.dicom_io import check_dicom_inflation
from CHICTracking.Logic.core.errors import ImageError, ModelError
from CHICTracking.Logic.core.fiducial_model import MAX_MODEL_FILE_BYTES, FiducialModel
from CHICTracking.Logic.core.image_io import MAX_IMAGE_PIXELS, read_images
from CHICTracking.Logic.dicom.database import TrackingDB
from CHICTracking.Logic.dicom.intake import Intake, StoreStatus

FUZZ = Path(__file__).with_name("fuzz")
sys.path.insert(0, str(FUZZ))
from memory import Peak  # noqa: E402  (Testing/fuzz is not a package)

REFUSAL_PEAK_BYTES = 1 << 20     # a refusal's whole cost: messages, the header's parse


@pytest.fixture
def intake(tmp_path):
    db = TrackingDB(tmp_path / "tracking.sqlite")
    yield Intake(db, tmp_path / "store", db.start_session("limits"))
    db.close()


def _seed(name) -> pydicom.Dataset:
    return pydicom.dcmread(FUZZ / "corpus" / "dicom" / name)


def _part10(ds, transfer_syntax=None) -> bytes:
    buffer = io.BytesIO()
    if transfer_syntax is not None:
        ds.file_meta.TransferSyntaxUID = transfer_syntax
    ds.save_as(buffer, enforce_file_format=True)
    return buffer.getvalue()


def _refused_cheaply(intake, data, tmp_path, reason):
    with Peak() as peak:
        outcome = intake.accept_part10(data, sender="test")
    assert outcome.status == StoreStatus.OUT_OF_RESOURCES and reason in outcome.reason, outcome.reason
    assert peak.bytes < REFUSAL_PEAK_BYTES, peak.bytes
    assert not [p for p in (tmp_path / "store").rglob("*") if p.is_file()]
    path = tmp_path / "register.dcm"
    path.write_bytes(data)
    with Peak() as peak, pytest.raises(ImageError, match=reason) as refused:
        read_images(path)
    assert peak.bytes < REFUSAL_PEAK_BYTES, peak.bytes
    assert refused.value.limit is not None and refused.value.source == str(path)


def test_a_dicom_declaring_more_pixels_than_the_limit_is_refused_before_decoding(intake, tmp_path):
    """RLE pixel data of 32 x 32 under a header saying 9000 x 9000: decoding would allocate the
    declared 162 MB before finding the segments short."""
    ds = _seed("mr_rle")
    ds.Rows = ds.Columns = 9000
    assert 9000 * 9000 > MAX_IMAGE_PIXELS
    _refused_cheaply(intake, _part10(ds, RLELossless), tmp_path, "pixels declared")


def test_a_deflated_data_set_inflating_past_the_file_limit_is_refused_before_it_is_inflated(
        intake, tmp_path, monkeypatch):
    ds = _seed("mr_explicit_le")
    ds.Rows = ds.Columns = 1024
    ds.PixelData = bytes(2 * 1024 * 1024)                  # 2 MiB of zeros: deflated, a few KiB
    data = _part10(ds, DeflatedExplicitVRLittleEndian)
    monkeypatch.setattr(limits, "MAX_IMAGE_FILE_BYTES", 1 << 20)
    assert len(data) < 64 * 1024
    _refused_cheaply(intake, data, tmp_path, "inflates past the 1048576 bytes")


def test_the_inflation_check_finds_the_data_set_where_pydicom_does():
    """The file meta is read with pydicom's public API only: the deflated data set's inflated size
    is that of the data set after the meta group (its length as (0002,0000) says), and a file in
    another syntax is not counted."""
    ds = _seed("mr_explicit_le")
    data = _part10(ds, DeflatedExplicitVRLittleEndian)
    meta_end = 144 + int.from_bytes(data[140:144], "little")   # after (0002,0000), the meta's length
    assert check_dicom_inflation(data, "data set") == len(zlib.decompress(data[meta_end:], -zlib.MAX_WBITS)) > 0
    assert check_dicom_inflation(_part10(_seed("mr_explicit_le")), "data set") == 0


def test_a_deflated_data_set_padded_past_its_stream_is_counted_to_its_end(intake, tmp_path):
    """The pad byte after a deflate stream (pydicom writes one to make the data set's length even)
    stays unconsumed: the inflation count went round it for ever, at full CPU, once the stream
    took more than one 64 KiB step (fuzz regression `deflated_padded_past_its_stream`)."""
    data = (FUZZ / "regressions" / "dicom" / "deflated_padded_past_its_stream").read_bytes()
    outcome = []
    worker = threading.Thread(target=lambda: outcome.append(intake.accept_part10(data, sender="test")), daemon=True)
    worker.start()
    worker.join(60)
    assert outcome and outcome[0].ok, outcome and outcome[0].reason
    path = tmp_path / "register.dcm"
    path.write_bytes(data)
    assert read_images(path)[0].num_slices == 1


def test_a_dicom_file_over_the_file_limit_is_refused_on_its_size(intake, tmp_path, monkeypatch):
    data = _part10(_seed("mr_explicit_le"))
    monkeypatch.setattr(limits, "MAX_IMAGE_FILE_BYTES", len(data) - 1)
    _refused_cheaply(intake, data, tmp_path, f"{len(data)} bytes, over the {len(data) - 1} bytes")
    monkeypatch.setattr(limits, "MAX_IMAGE_FILE_BYTES", len(data))
    assert intake.accept_part10(data, sender="test").ok


NRRD_HEADER = (b"NRRD0004\ntype: float\ndimension: 2\nsizes: 16 16\nspace: left-posterior-superior\n"
               b"space directions: (1,0,0) (0,1,0)\nendian: little\nencoding: gzip\n\n")


@pytest.mark.parametrize("case, reason", [
    ("declared", "10000000000 pixels declared"),
    ("gzip bomb", "gzip data inflate past the 2048 bytes"),
    ("device", "data file '/dev/zero' is not a regular file"),
    ("large", "bytes, over the 4096 bytes an image file may have"),
    ("line skip", "line skip 100000 passes more lines than the"),
])
def test_an_nrrd_over_the_limits_is_refused_before_its_data_are_read(tmp_path, monkeypatch, case, reason):
    body = gzip.compress(np.ones((16, 16), np.float32).tobytes())
    data = NRRD_HEADER + body
    if case == "declared":
        data = NRRD_HEADER.replace(b"sizes: 16 16", b"sizes: 100000 100000") + body
    elif case == "gzip bomb":     # 16 x 16 floats declared, 64 MiB in the stream
        data = NRRD_HEADER + gzip.compress(bytes(64 << 20), compresslevel=1)
    elif case == "line skip":   # pynrrd would call readline 100 000 times past the end
        data = NRRD_HEADER.replace(b"encoding: gzip", b"encoding: gzip\nline skip: 100000") + body
    elif case == "device":
        data = NRRD_HEADER.replace(b"encoding: gzip", b"encoding: raw\ndata file: /dev/zero")
    else:
        data = NRRD_HEADER.replace(b"encoding: gzip", b"encoding: raw") + bytes(8192)
        monkeypatch.setattr(limits, "MAX_IMAGE_FILE_BYTES", 4096)
    path = tmp_path / "input.nrrd"
    path.write_bytes(data)
    with Peak() as peak, pytest.raises(ImageError, match=reason):
        read_images(path)
    assert peak.bytes < REFUSAL_PEAK_BYTES, peak.bytes
    path.write_bytes(NRRD_HEADER + body)          # the same file within the limits reads
    monkeypatch.undo()
    assert read_images(path)[0].slice(0).pixels.shape == (16, 16)


def test_a_model_file_over_the_limit_is_refused_unread(tmp_path):
    path = tmp_path / "model.json"
    path.write_bytes(b"[" + b"0," * (MAX_MODEL_FILE_BYTES // 2) + b"0]")
    with Peak() as peak, pytest.raises(ModelError, match=f"at most {MAX_MODEL_FILE_BYTES} bytes"):
        FiducialModel.load(path)
    assert peak.bytes < 64 * 1024, peak.bytes
    path.write_text(json.dumps(FiducialModel.load("chic").as_dict()))
    assert FiducialModel.load(path).name == "chic"
