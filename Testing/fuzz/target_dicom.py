"""Fuzz target 3: DICOM intake. The input is a DICOM Part 10 file as a C-STORE or the folder watcher
hands it over, and the same bytes as a file given to `chic-track register`.

It goes through `dicom.intake.Intake.accept_part10` (the validation C-STORE and the watcher use,
with a real database and store in a temporary folder, on tmpfs when there is one) and through
`core.image_io.read_images` (what `register` reads). Allowed outcomes:
- intake: a DICOM status; never the catch-all "cannot process data set" (an exception the
  validation did not foresee, logged as "intake failed"); a refused image leaves the store
  exactly as it was; a stored one is exactly one new file holding the bytes received;
- register: volumes or an `ImageError`; an image the intake stored must also read, to the same
  frames and geometry;
- memory (`memory.py`): the intake may allocate at most what it reserves in its memory budget
  for the input (`intake.intake_cost`, from the file's bytes, its data set's inflated size and the
  header's declared pixels); `register` at most `MEMORY.bytes_factor` x the file's bytes (its data
  set inflated, when deflated) + `MEMORY.pixel_factor` x 8 bytes per pixel the header declares
  (Rows x Columns x frames x samples). For both the declared pixels count for nothing past
  `image_io.MAX_IMAGE_PIXELS`: such an image is refused before its pixel data are decoded (0xA700
  at the intake).

`mutate` changes what the validation looks at, on a parsed data set: tags removed (at the top or
inside a functional group), wrong VRs (the two VR letters on the wire), absurd Rows / Columns /
NumberOfFrames / PixelSpacing / SliceThickness / rescale, orientation vectors zero, parallel or not
unit, pixel data of the wrong length, a transfer syntax that does not match the encoding, SOP class
and UIDs; every other turn it leaves the bytes to libFuzzer's own mutations.
"""
from __future__ import annotations

import atexit
import io
import os
import random
import shutil
import tempfile
import warnings
import zlib
from pathlib import Path

import numpy as np
import pydicom
from memory import MEMORY_SLACK_BYTES, Bound, bounded
from pydicom.filereader import read_preamble
from pydicom.uid import (
    CTImageStorage,
    DeflatedExplicitVRLittleEndian,
    ExplicitVRBigEndian,
    ExplicitVRLittleEndian,
    ImplicitVRLittleEndian,
    JPEGBaseline8Bit,
    RLELossless,
)

from CHICTracking.Logic.core.dicom_io import read_transfer_syntax
from CHICTracking.Logic.core.errors import ImageError
from CHICTracking.Logic.core.image_io import MAX_IMAGE_PIXELS, read_images, write_dicom_series
from CHICTracking.Logic.dicom.database import TrackingDB
from CHICTracking.Logic.dicom.intake import Intake, intake_cost

CATCH_ALL = "cannot process data set"
# register: the decoded frames (float32, float64 for wide samples or extreme rescales) and their
# stack; pydicom's pixel array and the data set's copies of the file's bytes
MEMORY = Bound(bytes_factor=6, pixel_factor=4)
_ROOT = Path(tempfile.mkdtemp(prefix="chic-fuzz-dicom-", dir="/dev/shm" if os.path.isdir("/dev/shm") else None))
atexit.register(shutil.rmtree, _ROOT, True)


class _Session:
    """A database and store; opened afresh after each stored image, so that the next mutant of the
    same SOP Instance UID is validated as new rather than refused as a duplicate."""

    def __init__(self):
        self.folder = Path(tempfile.mkdtemp(dir=_ROOT))
        self.db = TrackingDB(self.folder / "tracking.sqlite")
        self.intake = Intake(self.db, self.folder / "store", self.db.start_session("fuzz"))

    def files(self) -> set:
        return {p for p in (self.folder / "store").rglob("*") if p.is_file()}

    def close(self):
        self.db.close()
        shutil.rmtree(self.folder, ignore_errors=True)


_session = None
_register_file = _ROOT / "register.dcm"


def check(data: bytes) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")   # pydicom's complaints about malformed input are expected here
        _check(data)


def _check(data: bytes) -> None:
    global _session
    if _session is None:
        _session = _Session()
    before = _session.files()
    size, pixels = _declared(data)
    limit, what = MEMORY.bytes(size, pixels), f"{size} bytes declaring {pixels} pixels"
    outcome = bounded(lambda: _session.intake.accept_part10(data, sender="fuzz"), _intake_bound(data),
                      f"intake of {what}", again=lambda: _accepted_afresh(data))
    if outcome.reason.startswith(CATCH_ALL):
        raise AssertionError(f"intake did not foresee this data set: {outcome.reason}")
    added = _session.files() - before
    if outcome.ok and not outcome.duplicate:
        assert len(added) == 1, f"stored image wrote {len(added)} files"
        assert next(iter(added)).read_bytes() == data, "the stored file is not the bytes received"
    else:
        assert not added, f"refused or resent image (0x{outcome.status:04X} {outcome.reason}) wrote {added}"
    _register_file.write_bytes(data)
    volumes = bounded(_read_for_register, limit, f"register of {what}")
    if outcome.ok and not outcome.duplicate:
        assert volumes is not None, "an image the intake stored does not read for register"
        read = [volume.slice(k) for volume in volumes for k in range(volume.num_slices)]
        assert len(read) == len(outcome.slices), "register reads another number of frames"
        for a, b in zip(sorted(read, key=_order), sorted(outcome.slices, key=_order), strict=True):
            np.testing.assert_array_equal(a.ijk_to_ras, b.ijk_to_ras)
            np.testing.assert_array_equal(a.pixels, b.pixels)
        _session.close()
        _session = None


def _accepted_afresh(data: bytes):
    """The intake's outcome for `data` in a session of its own (the first one may have stored it)."""
    session = _Session()
    try:
        return session.intake.accept_part10(data, sender="fuzz")
    finally:
        session.close()


def _read_for_register():
    try:
        return read_images(_register_file)
    except ImageError:
        return None


def _intake_bound(data: bytes) -> int:
    """What the intake reserves for `data` (`intake_cost`; it counts the bytes handed over too,
    which were allocated before), with `MEMORY_SLACK_BYTES`; for a file whose header does not
    parse, what it would reserve for its bytes alone."""
    size, _ = _declared(data)
    inflated = size - len(data)
    try:
        header = pydicom.dcmread(io.BytesIO(data), stop_before_pixels=True)
    except Exception:  # the intake refuses it before it reserves: the bytes' copies bound it
        return intake_cost(len(data), inflated, pydicom.Dataset()) + MEMORY_SLACK_BYTES
    return intake_cost(len(data), inflated, header) + MEMORY_SLACK_BYTES


def _declared(data: bytes) -> tuple:
    """(bytes, pixels) the memory bound allows `data`: its length, plus its data set's inflated
    length when it is deflated; Rows x Columns x frames x samples as its header declares them (0 if
    it does not parse, or if they exceed MAX_IMAGE_PIXELS)."""
    size = len(data)
    fh = io.BytesIO(data)
    try:
        read_preamble(fh, False)
        if read_transfer_syntax(fh) == DeflatedExplicitVRLittleEndian:
            size += len(zlib.decompressobj(-zlib.MAX_WBITS).decompress(data[fh.tell():]))
    except Exception:  # no file meta, or data that do not inflate: nothing more is allowed
        pass
    try:
        ds = pydicom.dcmread(io.BytesIO(data), stop_before_pixels=True)
        pixels = 1
        for keyword in ("Rows", "Columns", "NumberOfFrames", "SamplesPerPixel"):
            value = ds.get(keyword)
            pixels *= max(int(value), 1) if value not in (None, "") else 1
    except Exception:  # what does not parse declares no pixels
        pixels = 0
    return size, pixels if pixels <= MAX_IMAGE_PIXELS else 0


def _order(image):
    return tuple(image.ijk_to_ras[:3, 3])


# ----------------------------------------------------------------------------------------- seeds
def _slices(count, size=32):
    from CHICTracking.Logic.core.simulate import SimulationOptions, simulate_slice, standard_geometry
    from CHICTracking.Logic.sim.demo import demo_poses

    geometry = standard_geometry(shape=(size, size), pixel_mm=2.5)
    pose = demo_poses(geometry, (size, size)).target
    out = []
    for k in range(count):
        g = geometry.copy()
        g[:3, 3] += g[:3, 2] * k
        out.append(simulate_slice("chic", pose, g, SimulationOptions(shape=(size, size), supersample=2),
                                  np.random.default_rng(k)))
    return out


def _saved(ds, transfer_syntax) -> bytes:
    buffer = io.BytesIO()
    ds.file_meta.TransferSyntaxUID = transfer_syntax
    if transfer_syntax == ExplicitVRBigEndian:   # pydicom writes big endian only when forced, pixels as given
        ds.PixelData = ds.pixel_array.astype(">u2").tobytes()
        pydicom.dcmwrite(buffer, ds, implicit_vr=False, little_endian=False, force_encoding=True)
    else:
        ds.save_as(buffer, implicit_vr=transfer_syntax == ImplicitVRLittleEndian, enforce_file_format=True)
    return buffer.getvalue()


def seeds() -> dict:
    """MR files written by `image_io.write_dicom_series` from simulated 32 x 32 slices, in the
    transfer syntaxes and SOP classes the intake sees."""
    folder = Path(tempfile.mkdtemp())
    try:
        single = write_dicom_series(_slices(1), folder / "single")[0].read_bytes()
        multi = write_dicom_series(_slices(2, 24), folder / "multi", multiframe=True)[0].read_bytes()
    finally:
        shutil.rmtree(folder)
    out = {"mr_explicit_le": single, "enhanced_mr_two_frames": multi}
    ds = pydicom.dcmread(io.BytesIO(single))
    out["mr_implicit_le"] = _saved(ds, ImplicitVRLittleEndian)
    ds = pydicom.dcmread(io.BytesIO(single))
    out["mr_explicit_be"] = _saved(ds, ExplicitVRBigEndian)
    ds = pydicom.dcmread(io.BytesIO(single))
    out["mr_deflated"] = _saved(ds, DeflatedExplicitVRLittleEndian)
    ds = pydicom.dcmread(io.BytesIO(single))
    ds.compress(RLELossless)
    out["mr_rle"] = _saved(ds, RLELossless)
    ds = pydicom.dcmread(io.BytesIO(single))
    ds.SOPClassUID = ds.file_meta.MediaStorageSOPClassUID = CTImageStorage
    ds.Modality = "CT"
    out["ct_refused"] = _saved(ds, ExplicitVRLittleEndian)
    return out


# --------------------------------------------------------------------------------------- mutator
_ABSURD = {
    "Rows": [0, 1, 3, 65535], "Columns": [0, 1, 3, 65535],
    "NumberOfFrames": ["0", "-1", "3", "2147483647", "abc", ""],
    "PixelSpacing": [[0, 0], [-1, 1], [1e308, 1e308], ["nan", 1], [1], [], [1, 2, 3], ["inf", "inf"]],
    "SliceThickness": [0, -2, "nan", "inf", "", 1e308],
    "SpacingBetweenSlices": [0, "nan", -1],
    "RescaleSlope": [0, "nan", "inf", "1e400", "", "x"], "RescaleIntercept": ["nan", "1e308", "x"],
    "ImageOrientationPatient": [[0] * 6, [1, 0, 0, 1, 0, 0], [1, 0, 0, -1, 0, 0], [2, 0, 0, 0, 3, 0],
                                [1, 0, 0, 0.5, 0.5, 0], ["nan", 0, 0, 0, 1, 0], [1, 0, 0, 0, 1], [1] * 7],
    "ImagePositionPatient": [["nan", 0, 0], [1e308, -1e308, 0], [0, 0], ["inf", 0, 0]],
    "BitsAllocated": [0, 1, 8, 12, 32, 64, 7], "BitsStored": [0, 17, 64], "HighBit": [0, 31, 99],
    "PixelRepresentation": [1, 2], "SamplesPerPixel": [0, 3, 4],
    "PhotometricInterpretation": ["RGB", "PALETTE COLOR", "YBR_FULL", ""],
    "SOPClassUID": [CTImageStorage, "1.2.840.10008.5.1.4.1.1.4.1", "1.2.840.10008.5.1.4.1.1.4.4", "", "x"],
    "SOPInstanceUID": ["", "1.02.3", "../../x", "1." + "2" * 70, "1.2.3"],
    "SeriesInstanceUID": ["", "a/b", "1.2.3.4"],
    "AcquisitionDateTime": ["2024", "x", "20240230250000", "99999999999999.999999+9999"],
    "TimezoneOffsetFromUTC": ["+9999", "x"],
}
_TRANSFER_SYNTAXES = [ImplicitVRLittleEndian, ExplicitVRLittleEndian, ExplicitVRBigEndian,
                      DeflatedExplicitVRLittleEndian, RLELossless, JPEGBaseline8Bit, "1.2.3.4", ""]
_VRS = [b"US", b"SS", b"UL", b"DS", b"IS", b"CS", b"UI", b"SQ", b"OB", b"OW", b"FD", b"FL", b"AT", b"UN", b"LO", b"XX"]


def _datasets(ds):
    """The data set and every item of its sequences, nested."""
    yield ds
    for element in ds:
        if element.VR == "SQ":
            for item in element.value:
                yield from _datasets(item)


def _semantic(ds, rng) -> None:
    kind = rng.randrange(6)
    places = list(_datasets(ds))
    if kind == 0:                                   # a tag removed
        place = rng.choice(places)
        if len(place):
            del place[rng.choice(list(place.keys()))]
    elif kind == 1:                                 # an absurd value where the validation looks
        keyword = rng.choice(list(_ABSURD))
        holders = [p for p in places if keyword in p] or [ds]
        setattr(rng.choice(holders), keyword, rng.choice(_ABSURD[keyword]))
    elif kind == 2:                                 # pixel data of the wrong length
        pixels = ds.get("PixelData")
        if pixels is not None:
            raw = pixels.value
            cut = rng.choice([0, 1, len(raw) // 2, len(raw) - 1, len(raw) + 1, 2 * len(raw)])
            ds.PixelData = (raw * 3)[:cut]
    elif kind == 3:                                 # transfer syntax claimed, data set not re-encoded
        ds.file_meta.TransferSyntaxUID = rng.choice(_TRANSFER_SYNTAXES)
    elif kind == 4:                                 # an empty or missing functional group
        for name in ("PerFrameFunctionalGroupsSequence", "SharedFunctionalGroupsSequence"):
            if name in ds and rng.random() < 0.5:
                items = ds[name].value
                if items and rng.random() < 0.5:
                    del items[rng.randrange(len(items))]
                else:
                    ds[name].value = []
    else:                                           # the frame count off by one or gone
        if "NumberOfFrames" in ds:
            del ds.NumberOfFrames
        else:
            ds.NumberOfFrames = str(rng.choice([2, 0]))


def _wrong_vr(data: bytes, rng) -> bytes:
    """Two VR letters of an explicit-VR element replaced by another VR's."""
    positions = [i for i in range(132, len(data) - 6) if data[i:i + 2].isalpha() and data[i:i + 2].isupper()]
    if not positions:
        return data
    i = rng.choice(positions)
    return data[:i] + rng.choice(_VRS) + data[i + 2:]


def mutate(data: bytes, max_size: int, seed: int) -> bytes:
    import atheris

    rng = random.Random(seed)
    if rng.random() < 0.5:
        return atheris.Mutate(data, max_size)
    if rng.random() < 0.2:
        return _wrong_vr(data, rng)[:max_size]
    try:
        ds = pydicom.dcmread(io.BytesIO(data))
        _semantic(ds, rng)
        buffer = io.BytesIO()
        ds.save_as(buffer, enforce_file_format=False)
        out = buffer.getvalue()
    except Exception:  # a data set pydicom cannot read or write back: byte mutations instead
        return atheris.Mutate(data, max_size)
    return out if len(out) <= max_size else atheris.Mutate(data, max_size)
