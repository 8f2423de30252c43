"""Image input and output: DICOM (file, folder, multi-frame), NRRD (2-D/3-D, any orientation, gzip)
and numpy arrays with their IJKToRAS, all turned into slices with exact geometry (docs/design.md §1).

Pixels are indexed ``[j, i]`` (row, column). ``ijk_to_ras @ (i, j, k, 1)`` is the scanner RAS
position (mm) of a voxel centre; for a :class:`SliceImage` column 2 of ``ijk_to_ras`` is the unit
normal (i × j) times the slab thickness. DICOM is LPS and is converted on the way in and out.
Anything unusable raises :class:`ImageError` with a one-line reason; :func:`scan_images` reads
what it can of a folder or file list and gives each file it cannot read its own reason.
"""
from __future__ import annotations

import bz2
import datetime
import io
import logging
import re
import warnings
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import CHICTrackingError, ImageError
from .transforms import LPS_TO_RAS

log = logging.getLogger(__name__)

DEFAULT_2D_THICKNESS_MM = 2.0     # used only for a 2-D NRRD that carries no "thicknesses" field
# Bounds on any image geometry, far beyond every scanner (pixel and slab of 1 m, origin 1 km away):
# past them a file is corrupt, and the slice positions would lose their precision to rounding.
MAX_SPACING_MM = 1000.0
MAX_COORDINATE_MM = 1.0e6
# Declared limits on one image input (docs/design.md §9, "Input limits"). Past them an input is
# refused before its data is read or decoded, so that reading any input allocates at most a few
# times its bytes (inflated, if deflated) plus a few times 8 bytes per declared pixel (the float64
# frames): a small file claiming a huge image costs nothing.
MAX_IMAGE_FILE_BYTES = 256 << 20   # a DICOM or NRRD file, an NRRD's data file, a data set once inflated
# rows x columns x frames x samples: 256 frames of 512 x 512, a whole MR volume; 512 MiB as float64
MAX_IMAGE_PIXELS = 1 << 26
MR_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.4"
ENHANCED_MR_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.4.1"


@dataclass(frozen=True, kw_only=True)
class PixelBox:
    """A half-open box of pixels: columns ``i0``..``i1``-1 and rows ``j0``..``j1``-1 of a slice.
    Built by keyword only: the command line gives boxes as (i0, j0, i1, j1), the database as
    (i0, i1, j0, j1)."""
    i0: int
    j0: int
    i1: int
    j1: int

    @property
    def size(self) -> int:
        return (self.i1 - self.i0) * (self.j1 - self.j0)

    def as_bounds(self) -> list:
        """[i0, i1, j0, j1]: the order the tracking database and `history` give a crop in."""
        return [self.i0, self.i1, self.j0, self.j1]


@dataclass(frozen=True, eq=False)
class SliceImage:
    """One 2-D slice: ``pixels`` [j, i] (float) and its ``ijk_to_ras`` (4x4, mm)."""
    pixels: np.ndarray
    ijk_to_ras: np.ndarray
    source: str = ""
    slice_index: int | None = None

    @property
    def spacing_mm(self) -> tuple:
        """(column spacing along i, row spacing along j), mm."""
        return (float(np.linalg.norm(self.ijk_to_ras[:3, 0])), float(np.linalg.norm(self.ijk_to_ras[:3, 1])))

    @property
    def thickness_mm(self) -> float:
        return float(np.linalg.norm(self.ijk_to_ras[:3, 2]))

    @property
    def shape(self) -> tuple:
        return self.pixels.shape

    def cropped(self, box: PixelBox) -> "SliceImage":
        """The sub-image inside ``box``, with its geometry moved to match."""
        m = self.ijk_to_ras.copy()
        m[:3, 3] = self.ijk_to_ras[:3, :3] @ [box.i0, box.j0, 0] + self.ijk_to_ras[:3, 3]
        return SliceImage(self.pixels[box.j0:box.j1, box.i0:box.i1], m, self.source, self.slice_index)


@dataclass(frozen=True)
class SeriesInfo:
    """The DICOM series a volume came from: ``uid`` (SeriesInstanceUID), ``number``
    (SeriesNumber), ``description`` (SeriesDescription); each None when the data set has none."""
    uid: str | None = None
    number: int | None = None
    description: str | None = None

    def label(self) -> str:
        """How a user tells it from the other series of a folder: ``series 2 "localizer"``."""
        parts = ["series" + (f" {self.number}" if self.number is not None else "")]
        if self.description:
            parts.append(f'"{self.description}"')
        if self.number is None and not self.description:
            parts.append(self.uid or "without a SeriesInstanceUID")
        return " ".join(parts)


@dataclass(frozen=True, eq=False)
class ImageVolume:
    """A stack of slices ``voxels`` (k, j, i) with per-slice geometry ``slice_to_ras`` (K,4,4).

    ``is_2d`` marks a single 2-D image (its slice index is reported as None); ``series`` is the
    DICOM series it came from (None for NRRD and arrays).
    """
    voxels: np.ndarray
    slice_to_ras: np.ndarray
    source: str = ""
    is_2d: bool = False
    series: SeriesInfo | None = None

    @property
    def num_slices(self) -> int:
        return self.voxels.shape[0]

    @property
    def ijk_to_ras(self) -> np.ndarray:
        """Volume IJKToRAS: column 2 is the step between slices (the slab normal for one slice)."""
        m = self.slice_to_ras[0].copy()
        if self.num_slices > 1:
            m[:3, 2] = (self.slice_to_ras[-1][:3, 3] - self.slice_to_ras[0][:3, 3]) / (self.num_slices - 1)
        return m

    def slice(self, k: int) -> SliceImage:
        if not -self.num_slices <= k < self.num_slices:
            raise ImageError(f"slice index {k} out of range (0..{self.num_slices - 1})")
        k %= self.num_slices
        return SliceImage(self.voxels[k], self.slice_to_ras[k], self.source, None if self.is_2d else k)

    def slices(self) -> list:
        return [self.slice(k) for k in range(self.num_slices)]


# ----------------------------------------------------------------------------- validation
def _check_geometry(m, what: str) -> np.ndarray:
    m = np.asarray(m, float)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise ImageError(f"{what}: geometry is not a finite 4x4 IJKToRAS matrix")
    si, sj = np.linalg.norm(m[:3, 0]), np.linalg.norm(m[:3, 1])
    if si <= 0 or sj <= 0 or np.linalg.norm(m[:3, 2]) <= 0:
        raise ImageError(f"{what}: geometry has a zero pixel spacing or slice thickness")
    if max(si, sj, np.linalg.norm(m[:3, 2])) > MAX_SPACING_MM or np.max(np.abs(m[:3, 3])) > MAX_COORDINATE_MM:
        raise ImageError(f"{what}: geometry out of any scanner's range (spacing over {MAX_SPACING_MM:g} mm "
                         f"or origin over {MAX_COORDINATE_MM:g} mm)")
    if abs(m[:3, 0] @ m[:3, 1]) > 1e-4 * si * sj:
        raise ImageError(f"{what}: image rows and columns are not perpendicular")
    return m


def _check_pixels(a, what: str, dtype=float) -> np.ndarray:
    a = np.asarray(a)
    if a.dtype.kind not in "biuf":
        raise ImageError(f"{what}: pixel type {a.dtype} is not numeric")
    a = a.astype(dtype, copy=False)
    if a.size == 0 or min(a.shape[-2:]) < 4:
        raise ImageError(f"{what}: image of shape {a.shape} is too small to hold a fiducial")
    # A slice with NaN or infinite pixels is refused by the registration, that slice only; an
    # image with no finite pixel at all is no image.
    if not np.isfinite(a).any():
        raise ImageError(f"{what}: every pixel is NaN or infinite")
    return a


def check_file_size(size: int, what: str) -> None:
    """Refuse an image input of ``size`` bytes over MAX_IMAGE_FILE_BYTES (ImageError)."""
    if size > MAX_IMAGE_FILE_BYTES:
        raise ImageError(f"{what}: {size} bytes, over the {MAX_IMAGE_FILE_BYTES} bytes an image file may have")


def check_declared_pixels(count: int, what: str) -> None:
    """Refuse an image whose header declares ``count`` pixels, over MAX_IMAGE_PIXELS (ImageError)."""
    if count > MAX_IMAGE_PIXELS:
        raise ImageError(f"{what}: {count} pixels declared, over the {MAX_IMAGE_PIXELS} an image may have")


def inflated_size(data: bytes, decompressor, limit: int) -> int:
    """How many bytes ``data`` inflates to through ``decompressor`` (a fresh ``zlib.decompressobj``
    or ``bz2.BZ2Decompressor``), counted 64 KiB at a time and kept nowhere: ``limit`` + 1 as soon as
    it is past ``limit``. Corrupt data count up to where they fail (the reader then refuses them)."""
    total, chunk = 0, 1 << 16
    try:
        if isinstance(decompressor, bz2.BZ2Decompressor):
            out = decompressor.decompress(data, chunk)
            while True:
                total += len(out)
                if total > limit or decompressor.eof or decompressor.needs_input:
                    break
                out = decompressor.decompress(b"", chunk)
        else:
            # past the end of the stream (a data set's padding byte) the tail is not consumed: stop
            while data and total <= limit and not decompressor.eof:
                total += len(decompressor.decompress(data, chunk))
                data = decompressor.unconsumed_tail
            total += len(decompressor.flush()) if total <= limit else 0
    except (zlib.error, OSError, EOFError, ValueError):
        pass
    return min(total, limit + 1)


def _slice_geometry(ei, ej, spacing_i, spacing_j, thickness, origin) -> np.ndarray:
    ei = np.asarray(ei, float) / np.linalg.norm(ei)
    ej = np.asarray(ej, float) / np.linalg.norm(ej)
    n = np.cross(ei, ej)
    return np.column_stack([np.r_[ei * spacing_i, 0], np.r_[ej * spacing_j, 0],
                            np.r_[n / np.linalg.norm(n) * thickness, 0], np.r_[origin, 1.0]])


def _volume_from_stack(voxels, ijk_to_ras, thickness, source, is_2d) -> ImageVolume:
    m = _check_geometry(ijk_to_ras, source)
    if not 0 < thickness <= MAX_SPACING_MM:
        raise ImageError(f"{source}: slice thickness {thickness} mm is not a thickness")
    ei, ej = m[:3, 0], m[:3, 1]
    geoms = [_slice_geometry(ei, ej, np.linalg.norm(ei), np.linalg.norm(ej), thickness,
                             m[:3, :3] @ [0, 0, k] + m[:3, 3]) for k in range(voxels.shape[0])]
    return ImageVolume(voxels, np.array(geoms), source, is_2d)


def image_from_array(array, ijk_to_ras, source: str = "array", thickness_mm: float | None = None) -> ImageVolume:
    """A volume from a numpy array (j, i) or (k, j, i) and its IJKToRAS (4x4, RAS, mm).

    The slab thickness is ``thickness_mm`` or, if None, the length of IJKToRAS's third column.
    """
    a = np.asarray(array)
    if a.ndim not in (2, 3):
        raise ImageError(f"{source}: {a.ndim}-D array of shape {a.shape}; give one 2-D slice or a 3-D stack (k, j, i)")
    a = _check_pixels(a, source)
    m = _check_geometry(ijk_to_ras, source)
    thickness = float(thickness_mm) if thickness_mm else float(np.linalg.norm(m[:3, 2]))
    return _volume_from_stack(a if a.ndim == 3 else a[None], m, thickness, source, a.ndim == 2)


# ----------------------------------------------------------------------------- DICOM
def _lps_vec(v):
    return (LPS_TO_RAS[:3, :3] @ np.asarray(v, float))


def _frame_geometry(iop, ipp, spacing, thickness, what) -> np.ndarray:
    try:
        iop = [float(x) for x in iop]
        ipp = [float(x) for x in ipp]
        spacing = [float(x) for x in spacing]
    except (TypeError, ValueError):
        raise ImageError(f"{what}: malformed ImageOrientation/Position or PixelSpacing") from None
    if len(iop) != 6 or len(ipp) != 3 or len(spacing) != 2:
        raise ImageError(f"{what}: malformed ImageOrientation/Position or PixelSpacing")
    # PixelSpacing is (row spacing, column spacing): the step along i is PixelSpacing[1].
    m = _slice_geometry(_lps_vec(iop[:3]), _lps_vec(iop[3:]), spacing[1], spacing[0], thickness, _lps_vec(ipp))
    return _check_geometry(m, what)


def _items(holder, name) -> list | None:
    """The items of the sequence ``name`` in the data set ``holder``; None when it has none, or
    when the element is not a sequence (a wrong VR)."""
    element = holder.data_element(name) if name in holder else None
    return list(element.value) if element is not None and element.VR == "SQ" else None


def _first(seq_item, name):
    items = _items(seq_item, name)
    return items[0] if items else None


def _number(holder, keyword, default, what, kind=float):
    """``keyword`` of the data set ``holder`` as one ``kind`` (float or int); ``default`` when it is
    absent or empty. Any other value (text, several values, a sequence) is an ImageError."""
    value = holder.get(keyword)
    if value is None or (isinstance(value, (str, bytes)) and not value.strip()):
        return default
    try:
        return kind(value)
    except (TypeError, ValueError, OverflowError):
        raise ImageError(f"{what}: {keyword} {str(value)[:40]!r} is not a number") from None


def _one_line(exc: BaseException) -> str:
    # pydicom's messages span lines and quote object reprs ("<_io.BytesIO object at 0x...>")
    text = re.sub(r"\s*<[^<>]* at 0x[0-9a-f]+>", "", " ".join(str(exc).split()))
    return text or type(exc).__name__


def _requirements(missing: str) -> list:
    # pydicom lists a missing plugin as "pylibjpeg - requires pylibjpeg>=2.0 and pylibjpeg-libjpeg>=2.1"
    wanted = missing.partition(" - requires ")[2] or missing
    return [re.split(r"[<>=!~ ]", r.strip())[0] for r in wanted.split(" and ") if r.strip() != "numpy"]


def pixel_decode_failure(ds, exc: BaseException) -> str:
    """Why the pixel data of the pydicom data set ``ds`` could not be decoded (``exc``: what
    ``pixel_array`` raised), in one line that says what to do: for a compressed transfer syntax
    without a decoder installed, the packages that would decode it, as pydicom lists them."""
    from pydicom.pixels import get_decoder
    from pydicom.uid import UID
    ts = getattr(getattr(ds, "file_meta", None), "TransferSyntaxUID", None)
    if not ts:
        return "cannot decode the pixel data: the file meta names no transfer syntax"
    ts = UID(ts)
    try:
        decoder = get_decoder(ts)
    except NotImplementedError:
        return f"cannot decode the pixel data: no decoder exists for transfer syntax {ts.name}"
    text = _one_line(exc)
    if not decoder.is_available:
        options = [" ".join(_requirements(m)) for m in decoder.missing_dependencies]
        options.sort(key=lambda o: not o.startswith("pylibjpeg"))   # pip wheels for every platform
        if not options:
            return f"no decoder for {ts.name} is installed"
        others = ", or ".join(options[1:])
        return (f"no decoder for {ts.name} is installed: pip install {options[0]}"
                + (f" (or {others})" if others else ""))
    short = re.search(r"less than expected \((\d+) vs (\d+) bytes\)", text)
    if short:
        return f"cannot decode pixel data: {short[1]} of its {short[2]} bytes are there (the file is truncated)"
    text = text.replace("Unable to decode as exceptions were raised by all available plugins: ", "")
    return (f"cannot decode the {ts.name} pixel data ({text}): the data are corrupt or in a variant "
            "the decoder cannot read")


def declared_dicom_pixels(ds, what: str) -> int:
    """Rows x Columns x NumberOfFrames x SamplesPerPixel of the pydicom data set ``ds``, as its
    header declares them (what decoding its pixel data allocates, times the bytes per sample)."""
    rows, columns = _number(ds, "Rows", 0, what, int), _number(ds, "Columns", 0, what, int)
    frames, samples = _number(ds, "NumberOfFrames", 1, what, int), _number(ds, "SamplesPerPixel", 1, what, int)
    return max(rows, 0) * max(columns, 0) * max(frames, 1) * max(samples, 1)


DEFLATED_TRANSFER_SYNTAX = "1.2.840.10008.1.2.1.99"


def check_dicom_inflation(part10: bytes, what: str) -> int:
    """Refuse (ImageError) a Deflated Explicit VR Little Endian file whose data set inflates past
    MAX_IMAGE_FILE_BYTES, before pydicom inflates it whole; else the inflated data set's bytes (0
    for a file that is not deflated, or whose file meta does not parse: pydicom then refuses it)."""
    from pydicom.filereader import _read_file_meta_info, read_preamble
    fh = io.BytesIO(part10)
    try:   # the meta's values are converted on first access, the transfer syntax's too
        read_preamble(fh, False)
        syntax = str(_read_file_meta_info(fh).get("TransferSyntaxUID", ""))
    except Exception:  # pydicom raises many types for a broken file meta; dcmread will say why
        return 0
    if syntax != DEFLATED_TRANSFER_SYNTAX:
        return 0
    size = inflated_size(memoryview(part10)[fh.tell():], zlib.decompressobj(-zlib.MAX_WBITS), MAX_IMAGE_FILE_BYTES)
    if size > MAX_IMAGE_FILE_BYTES:
        raise ImageError(f"{what}: the deflated data set inflates past the {MAX_IMAGE_FILE_BYTES} bytes "
                         "an image file may have")
    return size


def _decoded_pixels(ds, what) -> np.ndarray:
    if "PixelData" not in ds and "FloatPixelData" not in ds:
        sop = ds.get("SOPClassUID")
        if not sop:
            raise ImageError(f"{what}: no pixel data and no SOP class: not an image, or truncated")
        name = getattr(sop, "name", str(sop))
        if "Image" in name:
            raise ImageError(f"{what}: no pixel data in this {name} object: the file is probably truncated")
        raise ImageError(f"{what}: no pixel data: {name} is not an image")
    if _number(ds, "SamplesPerPixel", 1, what, int) != 1:
        raise ImageError(f"{what}: colour image (SamplesPerPixel {ds.SamplesPerPixel}); a grey MR image is needed")
    check_declared_pixels(declared_dicom_pixels(ds, what), what)
    try:
        return np.asarray(ds.pixel_array)
    except Exception as exc:  # pydicom raises many types for truncated or undecodable data
        raise ImageError(f"{what}: {pixel_decode_failure(ds, exc)}") from None


def _thickness(ds_or_item, what) -> float:
    for name in ("SliceThickness", "SpacingBetweenSlices"):
        v = _number(ds_or_item, name, None, what)
        if v is not None and v > 0:
            return v
    raise ImageError(f"{what}: no SliceThickness, so the slab is unknown")


def parse_elements(ds, what: str) -> None:
    """Convert every element of ``ds``, sequences included. pydicom converts a value on its first
    access, so an element it cannot convert (an unknown VR, a length its VR cannot have) would
    otherwise raise wherever it is first read; here it is an ImageError. So is a transfer syntax
    that is not a UID string (every decoder looks it up by that string)."""
    meta = getattr(ds, "file_meta", None)
    try:
        for _ in ds.iterall():
            pass
        if meta is not None:
            for _ in meta.iterall():
                pass
    except Exception as exc:  # pydicom raises NotImplementedError, ValueError, struct.error ... here
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ImageError(f"{what}: unreadable DICOM element ({msg})") from None
    syntax = meta.get("TransferSyntaxUID") if meta is not None else None
    if syntax is not None and not isinstance(syntax, str):
        raise ImageError(f"{what}: the transfer syntax {str(syntax)[:40]!r} is not a UID")


def slices_from_dataset(ds, source: str | None = None) -> list:
    """Every frame of a pydicom dataset as a :class:`SliceImage` (single- or multi-frame MR)."""
    what = source or str(getattr(ds, "filename", "") or "DICOM dataset")
    pixels = _decoded_pixels(ds, what)
    slope = _number(ds, "RescaleSlope", 1.0, what) or 1.0
    intercept = _number(ds, "RescaleIntercept", 0.0, what)
    shared = _first(ds, "SharedFunctionalGroupsSequence")
    per_frame = _items(ds, "PerFrameFunctionalGroupsSequence")
    nframes = _number(ds, "NumberOfFrames", 1, what, int) or 1
    dtype = frame_dtype(ds, what)
    if pixels.ndim == 2:
        pixels = pixels[None]
    if pixels.ndim != 3 or pixels.shape[0] != nframes:
        raise ImageError(f"{what}: pixel data of shape {pixels.shape} does not match {nframes} frame(s)")
    out = []
    for f in range(nframes):
        if per_frame is not None or shared is not None:
            groups = [g for g in ((per_frame[f] if per_frame is not None and f < len(per_frame) else None), shared) if g is not None]

            def find(seq_name, attr):
                for g in groups:
                    item = _first(g, seq_name)
                    if item is not None and attr in item:
                        return item
                return None
            ori, pos, meas = (find("PlaneOrientationSequence", "ImageOrientationPatient"),
                              find("PlanePositionSequence", "ImagePositionPatient"),
                              find("PixelMeasuresSequence", "PixelSpacing"))
            if ori is None or pos is None or meas is None:
                raise ImageError(f"{what}: frame {f} has no plane orientation, position or pixel spacing")
            rescale = find("PixelValueTransformationSequence", "RescaleSlope")
            s = _number(rescale, "RescaleSlope", slope, what) if rescale is not None else slope
            b = _number(rescale, "RescaleIntercept", 0.0, what) if rescale is not None else intercept
            geom = _frame_geometry(ori.ImageOrientationPatient, pos.ImagePositionPatient, meas.PixelSpacing,
                                   _thickness(meas, what) if "SliceThickness" in meas else _thickness(ds, what), what)
        else:
            for name in ("ImageOrientationPatient", "ImagePositionPatient", "PixelSpacing"):
                if name not in ds:
                    raise ImageError(f"{what}: no {name}, so the image has no geometry")
            s, b = slope, intercept
            geom = _frame_geometry(ds.ImageOrientationPatient, ds.ImagePositionPatient, ds.PixelSpacing,
                                   _thickness(ds, what), what)
        out.append(SliceImage(_check_pixels(_rescaled(pixels[f], s, b, dtype), what, dtype), geom, what, None))
    return out


# float32 carries 24 bits: every stored integer of up to 16 bits exactly, and its rescale to within
# 2^-24 of the value (MR noise is thousands of times larger), as long as slope and intercept stay
# far inside float32's range (1e-38 .. 3e38)
_FLOAT32_RESCALE = (1e-30, 1e30)


def frame_dtype(ds, what: str = "DICOM dataset") -> np.dtype:
    """The type of the decoded frames of the pydicom data set ``ds``: float32 where that is exact
    enough -- stored samples of up to 16 bits (BitsAllocated) and every RescaleSlope and
    RescaleIntercept it carries (at the top, in the shared and in each frame's functional groups)
    within ``_FLOAT32_RESCALE`` -- float64 otherwise (32-bit samples, extreme rescales). Read from
    the header only: it is what decoding will allocate (4 or 8 bytes per pixel)."""
    if _number(ds, "BitsAllocated", 16, what, int) > 16:
        return np.dtype(np.float64)
    groups = [ds]
    for name in ("SharedFunctionalGroupsSequence", "PerFrameFunctionalGroupsSequence"):
        for item in _items(ds, name) or ():
            groups += _items(item, "PixelValueTransformationSequence") or []
    low, high = _FLOAT32_RESCALE
    for group in groups:
        slope = _number(group, "RescaleSlope", 1.0, what) or 1.0
        if not (low <= abs(slope) <= high and abs(_number(group, "RescaleIntercept", 0.0, what)) <= high):
            return np.dtype(np.float64)
    return np.dtype(np.float32)


def _rescaled(stored: np.ndarray, slope: float, intercept: float, dtype) -> np.ndarray:
    """``stored * slope + intercept`` as a new array of ``dtype``, in place (no temporary)."""
    out = stored.astype(dtype)
    if slope != 1:
        out *= slope
    if intercept != 0:
        out += intercept
    return out


_DICOM_SUFFIXES = (".dcm", ".dicom", ".ima")


@dataclass(frozen=True)
class UnreadableInput:
    """A file or folder :func:`scan_images` could not read: its ``source`` path and a one-line
    ``reason`` (without the path)."""
    source: str
    reason: str


@dataclass(frozen=True)
class ImageScan:
    """What :func:`scan_images` found: the ``volumes`` it could read, the ``unreadable`` files (each
    with its reason), ``warnings`` ("path: text", one line each) about files it read nonetheless,
    and how many files of a folder it ``skipped`` as some other kind of file (no DICOM marker and
    no DICOM suffix, such as a ``truth.json`` beside a simulated series)."""
    volumes: list = field(default_factory=list)
    unreadable: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    skipped: int = 0


class _NotDicom(CHICTrackingError):
    """A file in a folder that is not DICOM and does not claim to be."""


def _text_or_none(value) -> str | None:
    text = str(value).strip() if value is not None else ""
    return text or None


def _int_or_none(value) -> int | None:
    try:
        return int(value) if value not in (None, "") else None
    except (TypeError, ValueError):
        return None


def _dicom_file(p: Path, named: bool) -> tuple:
    """(slices, SeriesInfo) of one DICOM file. ``named``: the user named the file (or its suffix
    says DICOM), so a file that is not DICOM is an error rather than skipped."""
    import pydicom
    from pydicom.errors import InvalidDicomError
    size = p.stat().st_size
    if size == 0:
        raise ImageError(f"{p}: empty file (0 bytes)")
    if size > MAX_IMAGE_FILE_BYTES and not named:
        with open(p, "rb") as fh:
            if fh.read(132)[128:132] != b"DICM":
                raise _NotDicom   # some other large file in the folder, not a DICOM file too large
    check_file_size(size, str(p))
    data = p.read_bytes()
    check_dicom_inflation(data, str(p))
    try:
        ds = pydicom.dcmread(io.BytesIO(data))
    except InvalidDicomError:
        if not named:
            raise _NotDicom from None
        if size < 132:
            raise ImageError(f"{p}: truncated or not DICOM: {size} bytes, less than a DICOM file header") from None
        raise ImageError(f"{p}: not a DICOM file (no DICM marker at byte 128)") from None
    except Exception as exc:   # pydicom raises many types for a file cut short inside its header
        raise ImageError(f"{p}: truncated or corrupt DICOM ({_one_line(exc)})") from None
    parse_elements(ds, str(p))
    return slices_from_dataset(ds, str(p)), series_info(ds)


def series_info(ds) -> SeriesInfo:
    """The series a DICOM data set belongs to (each field None where it has none, or one that is
    not a number)."""
    return SeriesInfo(_text_or_none(ds.get("SeriesInstanceUID")), _int_or_none(ds.get("SeriesNumber")),
                      _text_or_none(ds.get("SeriesDescription")))


def _read_file(p: Path, read, unreadable: list, notes: list):
    """``read()``'s value, or None after adding ``p`` and the reason to ``unreadable``; pydicom's
    and numpy's warnings while reading become one line each in ``notes``, or are dropped with a file
    that is unreadable anyway."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            value = read()
        except ImageError as exc:
            text, prefix = str(exc), f"{p}: "
            unreadable.append(UnreadableInput(str(p), text[len(prefix):] if text.startswith(prefix) else text))
            return None
        except OSError as exc:
            unreadable.append(UnreadableInput(str(p), f"cannot read: {exc.strerror or exc}"))
            return None
    for text in dict.fromkeys(" ".join(str(w.message).split()) for w in caught):
        # pydicom ends a value warning with a link to the standard's VR table: a second line's worth
        notes.append(f"{p}: " + re.sub(r"\s*Please see <[^>]+>[^.]*\.", "", text))
    return value


def _scan_dicom_files(paths, source: str, named: bool) -> ImageScan:
    groups, unreadable, notes, skipped = {}, [], [], 0
    for p in paths:
        try:
            read = _read_file(p, lambda: _dicom_file(p, named or p.suffix.lower() in _DICOM_SUFFIXES),
                              unreadable, notes)
        except _NotDicom:
            skipped += 1
            continue
        if read is not None:
            slices, series = read
            groups.setdefault(series.uid or "", (series, []))[1].extend(slices)
    volumes = []
    for series, slices in sorted(groups.values(), key=lambda g: (g[0].number is None, g[0].number or 0)):
        # One volume per series and orientation; within it, slices ordered along the normal.
        by_orient = {}
        for s in slices:
            n = s.ijk_to_ras[:3, 2] / s.thickness_mm
            okey = tuple(np.round(np.r_[s.ijk_to_ras[:3, 0] / s.spacing_mm[0], n], 4))
            by_orient.setdefault((okey, s.pixels.shape), []).append(s)
        for (okey, _), group in by_orient.items():
            n = np.array(okey[3:])
            group.sort(key=lambda s: float(n @ s.ijk_to_ras[:3, 3]))
            name = group[0].source if len(group) == 1 else source
            volumes.append(ImageVolume(np.stack([s.pixels for s in group]),
                                       np.stack([s.ijk_to_ras for s in group]), name, len(slices) == 1, series))
    if not volumes and not unreadable:
        unreadable.append(UnreadableInput(source, "no DICOM image files"
                                          + (f" ({skipped} files of other kinds)" if skipped else "")))
    return ImageScan(volumes, unreadable, notes, skipped)


# ----------------------------------------------------------------------------- NRRD
_NRRD_SPACES = {"right-anterior-superior": np.eye(3), "ras": np.eye(3),
                "left-posterior-superior": LPS_TO_RAS[:3, :3], "lps": LPS_TO_RAS[:3, :3],
                "left-anterior-superior": np.diag([-1.0, 1, 1]), "las": np.diag([-1.0, 1, 1])}


def _nrrd_limits(hdr, fh, path) -> None:
    """Refuse an NRRD whose header declares more than MAX_IMAGE_PIXELS, whose data file is not a
    regular file within MAX_IMAGE_FILE_BYTES, whose line skip passes more lines than its data have
    bytes, or whose gzip or bzip2 data inflate to more than 8 bytes per declared pixel plus the byte
    skip (at most MAX_IMAGE_FILE_BYTES): checked on the header and by counting, before pynrrd reads
    (and inflates) the data whole. ``fh``: the file, just past the header."""
    sizes = [int(n) for n in np.atleast_1d(hdr.get("sizes", []))]
    pixels = int(np.prod([max(n, 0) for n in sizes], dtype=object)) if sizes else 0
    check_declared_pixels(pixels, str(path))
    data_file = hdr.get("datafile", hdr.get("data file"))
    if data_file is not None:
        data_path = Path(path).parent / str(data_file)
        if not data_path.is_file():
            raise ImageError(f"{path}: the data file {str(data_file)[:80]!r} is not a regular file")
        check_file_size(data_path.stat().st_size, f"{path}: data file {data_path.name}")
    available = data_path.stat().st_size if data_file is not None else Path(path).stat().st_size - fh.tell()
    line_skip = int(hdr.get("lineskip", hdr.get("line skip", 0)))
    if line_skip > available:   # pynrrd would read that many lines, one call each, past the end
        raise ImageError(f"{path}: line skip {line_skip} passes more lines than the {available} bytes of data hold")
    encoding = str(hdr.get("encoding", "")).lower()
    if encoding not in ("gzip", "gz", "bzip2", "bz2"):
        return
    skip = hdr.get("byteskip", hdr.get("byte skip", 0))
    # 8 bytes: the widest NRRD type (double, int64); a byte skip of -1 (data at the end) skips nothing
    limit = min(pixels * 8 + max(int(skip), 0), MAX_IMAGE_FILE_BYTES)
    compressed = data_path.read_bytes() if data_file is not None else fh.read()
    decompressor = zlib.decompressobj(zlib.MAX_WBITS | 16) if encoding.startswith("g") else bz2.BZ2Decompressor()
    if inflated_size(compressed, decompressor, limit) > limit:
        raise ImageError(f"{path}: the {encoding} data inflate past the {limit} bytes the header declares")


def _read_nrrd(path) -> ImageVolume:
    import nrrd
    check_file_size(Path(path).stat().st_size, str(path))
    try:
        with open(path, "rb") as fh:
            hdr = nrrd.read_header(fh)
            start = fh.tell()
            _nrrd_limits(hdr, fh, path)
            fh.seek(start)
            data = nrrd.read_data(hdr, fh, str(path), index_order="C")
    except ImageError:
        raise
    except Exception as exc:
        raise ImageError(f"{path}: unreadable NRRD ({_one_line(exc)})") from None
    if data.ndim not in (2, 3):
        raise ImageError(f"{path}: {data.ndim}-D NRRD of shape {data.shape}; give one 2-D slice or a 3-D stack")
    space = str(hdr.get("space", "right-anterior-superior")).lower()
    if space not in _NRRD_SPACES:
        raise ImageError(f"{path}: NRRD space {space!r} is not a patient space (RAS/LPS/LAS)")
    to_ras = _NRRD_SPACES[space]
    dirs = hdr.get("space directions")
    if dirs is None:
        spacings = hdr.get("spacings")
        if spacings is None:
            raise ImageError(f"{path}: NRRD has neither 'space directions' nor 'spacings', so no geometry")
        spacings = np.atleast_1d(np.asarray(spacings, float))
        if len(spacings) != data.ndim:
            raise ImageError(f"{path}: NRRD has {len(spacings)} spacings for {data.ndim} axes")
        dirs = np.diag(np.r_[spacings, np.ones(3 - len(spacings))])[:data.ndim]
    dirs = np.array([d for d in dirs if d is not None and not np.all(np.isnan(np.asarray(d, float)))], float)
    if dirs.ndim != 2 or dirs.shape[0] != data.ndim or dirs.shape[1] not in (2, 3):
        raise ImageError(f"{path}: NRRD has space directions of shape {dirs.shape} for {data.ndim} axes in 2-D or 3-D space")
    origin = np.atleast_1d(np.asarray(hdr.get("space origin", np.zeros(dirs.shape[1])), float))
    if origin.shape != (dirs.shape[1],):
        raise ImageError(f"{path}: NRRD space origin has {origin.size} coordinates in {dirs.shape[1]}-D space")
    if dirs.shape[1] == 2:
        dirs = np.c_[dirs, np.zeros(len(dirs))]
    origin = np.r_[origin, np.zeros(3 - len(origin))]
    m = np.eye(4)
    m[:3, 0] = to_ras @ dirs[0]
    m[:3, 1] = to_ras @ dirs[1]
    m[:3, 3] = to_ras @ origin
    th = hdr.get("thicknesses")
    th = [float(t) for t in np.atleast_1d(th) if t is not None and np.isfinite(float(t))] if th is not None else []
    if data.ndim == 3:
        m[:3, 2] = to_ras @ dirs[2]
        thickness = th[-1] if th else float(np.linalg.norm(dirs[2]))
    else:
        n = np.cross(m[:3, 0], m[:3, 1])
        thickness = th[-1] if th else DEFAULT_2D_THICKNESS_MM
        m[:3, 2] = n / np.linalg.norm(n) * thickness
    return _volume_from_stack(_check_pixels(data if data.ndim == 3 else data[None], str(path)), m,
                              thickness, str(path), data.ndim == 2)


# ----------------------------------------------------------------------------- public readers
def scan_images(path) -> ImageScan:
    """Every volume that can be read from ``path`` — a DICOM file, a folder of DICOM files (one
    volume per series and orientation), a list of DICOM files, or an NRRD file (.nrrd/.nhdr, gzip
    or raw) — and, for each file that cannot be read, its reason: one corrupt file never hides the
    others. In a folder, files that neither carry the DICOM marker nor a DICOM suffix are skipped.
    Not thread-safe (it records warnings through the ``warnings`` module's global state)."""
    if isinstance(path, (list, tuple)):
        return _scan_dicom_files([Path(p) for p in path], "file list", named=True)
    p = Path(path)
    if not p.exists():
        return ImageScan(unreadable=[UnreadableInput(str(p), "no such file or folder")])
    if p.is_dir():
        files = sorted(f for f in p.iterdir() if f.is_file() and not f.name.startswith("."))
        if not files:
            return ImageScan(unreadable=[UnreadableInput(str(p), "empty folder")])
        return _scan_dicom_files(files, str(p), named=False)
    unreadable, notes = [], []
    try:
        with open(p, "rb") as fh:
            head = fh.read(132)
    except OSError as exc:
        return ImageScan(unreadable=[UnreadableInput(str(p), f"cannot read: {exc.strerror or exc}")])
    if not head:
        return ImageScan(unreadable=[UnreadableInput(str(p), "empty file (0 bytes)")])
    if head.startswith(b"NRRD") or p.suffix.lower() in (".nrrd", ".nhdr"):
        volume = _read_file(p, lambda: _read_nrrd(p), unreadable, notes)
        return ImageScan([volume] if volume is not None else [], unreadable, notes)
    if head[128:132] == b"DICM" or p.suffix.lower() in _DICOM_SUFFIXES + ("",):
        return _scan_dicom_files([p], str(p), named=True)
    return ImageScan(unreadable=[UnreadableInput(str(p), "not a DICOM or NRRD file")])


def read_images(path) -> list:
    """Every volume in ``path`` (see :func:`scan_images`); a file that cannot be read is an
    :class:`ImageError` naming it. Warnings about files read nonetheless are logged."""
    scan = scan_images(path)
    if scan.unreadable:
        first, more = scan.unreadable[0], len(scan.unreadable) - 1
        raise ImageError(f"{first.source}: {first.reason}" + (f" (and {more} more unreadable files)" if more else ""))
    for line in scan.warnings:
        log.warning("%s", line)
    return scan.volumes


def read_image(path) -> ImageVolume:
    """The single volume in ``path`` (see :func:`read_images`); several series are an error."""
    vols = read_images(path)
    if len(vols) != 1:
        raise ImageError(f"{path}: holds {len(vols)} series/orientations; name one")
    return vols[0]


# ----------------------------------------------------------------------------- writers
def write_nrrd(volume: ImageVolume, path, compress: bool = True) -> Path:
    """Write a volume as NRRD in LPS (Slicer's default), with the slab thickness recorded."""
    import nrrd
    m = volume.ijk_to_ras
    to_lps = LPS_TO_RAS[:3, :3]
    th = float(np.linalg.norm(volume.slice_to_ras[0][:3, 2]))
    if volume.num_slices == 1 and volume.is_2d:
        data = volume.voxels[0].T
        dirs = [to_lps @ m[:3, 0], to_lps @ m[:3, 1]]
        kinds = ["domain", "domain"]
        thick = [np.nan, th]
    else:
        data = np.transpose(volume.voxels, (2, 1, 0))
        dirs = [to_lps @ m[:3, 0], to_lps @ m[:3, 1], to_lps @ m[:3, 2]]
        kinds = ["domain"] * 3
        thick = [np.nan, np.nan, th]
    hdr = {"space": "left-posterior-superior", "space directions": np.array(dirs),
           "space origin": to_lps @ m[:3, 3], "kinds": kinds, "thicknesses": thick,
           "encoding": "gzip" if compress else "raw"}
    nrrd.write(str(path), data.astype(np.float32), hdr)
    return Path(path)


def _dicom_base(sop_class, study_uid, series_uid, for_uid, number, description):
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = sop_class
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = Dataset()
    ds.file_meta = meta
    now = datetime.datetime.now()
    ds.SOPClassUID, ds.SOPInstanceUID = sop_class, meta.MediaStorageSOPInstanceUID
    ds.StudyInstanceUID, ds.SeriesInstanceUID, ds.FrameOfReferenceUID = study_uid, series_uid, for_uid
    ds.Modality, ds.PatientName, ds.PatientID = "MR", "CHIC^Phantom", "CHIC0001"
    ds.StudyDate = ds.SeriesDate = ds.ContentDate = ds.AcquisitionDate = now.strftime("%Y%m%d")
    ds.StudyTime = ds.SeriesTime = ds.ContentTime = now.strftime("%H%M%S.%f")
    ds.SeriesNumber, ds.InstanceNumber = 1, number
    ds.SeriesDescription = description
    ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 0
    return ds


def _to_uint16(pixels, slope):
    return np.clip(np.round(pixels / slope), 0, 65535).astype(np.uint16)


def _iop_ipp(geom):
    to_lps = LPS_TO_RAS[:3, :3]
    ei = to_lps @ (geom[:3, 0] / np.linalg.norm(geom[:3, 0]))
    ej = to_lps @ (geom[:3, 1] / np.linalg.norm(geom[:3, 1]))
    return [float(x) for x in np.r_[ei, ej]], [float(x) for x in to_lps @ geom[:3, 3]]


def write_dicom_series(slices, folder, series_uid=None, multiframe: bool = False, study_uid=None,
                       description: str = "CHICTracking simulated slices") -> list:
    """Write slices as MR Image Storage files (or one Enhanced MR multi-frame file), their series
    described as `description` (SeriesDescription; `simulate` names it after its options).

    Intensities are stored as uint16 with a RescaleSlope chosen so the largest value keeps 16 bits.
    Returns the written paths.
    """
    from pydicom.uid import generate_uid
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    series_uid = series_uid or generate_uid()
    study_uid = study_uid or generate_uid()
    for_uid = generate_uid()
    peak = max(float(np.max(s.pixels)) for s in slices)
    slope = max(peak / 60000.0, 1e-6)
    paths = []
    if not multiframe:
        for n, s in enumerate(slices, 1):
            ds = _dicom_base(MR_IMAGE_STORAGE, study_uid, series_uid, for_uid, n, description)
            iop, ipp = _iop_ipp(s.ijk_to_ras)
            ds.ImageOrientationPatient, ds.ImagePositionPatient = iop, ipp
            si, sj = s.spacing_mm
            ds.PixelSpacing = [sj, si]
            ds.SliceThickness = s.thickness_mm
            ds.SliceLocation = float(ipp[2])
            ds.Rows, ds.Columns = s.pixels.shape
            ds.RescaleSlope, ds.RescaleIntercept = f"{slope:.10g}", 0
            ds.PixelData = _to_uint16(s.pixels, float(f"{slope:.10g}")).tobytes()
            path = folder / f"slice_{n:04d}.dcm"
            ds.save_as(str(path), enforce_file_format=True)
            paths.append(path)
        return paths
    from pydicom.dataset import Dataset
    from pydicom.sequence import Sequence
    ds = _dicom_base(ENHANCED_MR_IMAGE_STORAGE, study_uid, series_uid, for_uid, 1, description)
    ds.ImageType = ["ORIGINAL", "PRIMARY", "M", "NONE"]
    ds.NumberOfFrames = len(slices)
    ds.Rows, ds.Columns = slices[0].pixels.shape
    shared = Dataset()
    meas = Dataset()
    si, sj = slices[0].spacing_mm
    meas.PixelSpacing, meas.SliceThickness = [sj, si], slices[0].thickness_mm
    pvt = Dataset()
    pvt.RescaleSlope, pvt.RescaleIntercept, pvt.RescaleType = f"{slope:.10g}", 0, "US"
    shared.PixelMeasuresSequence = Sequence([meas])
    shared.PixelValueTransformationSequence = Sequence([pvt])
    ds.SharedFunctionalGroupsSequence = Sequence([shared])
    frames = []
    for n, s in enumerate(slices, 1):
        g = Dataset()
        iop, ipp = _iop_ipp(s.ijk_to_ras)
        o, p, c = Dataset(), Dataset(), Dataset()
        o.ImageOrientationPatient = iop
        p.ImagePositionPatient = ipp
        c.InStackPositionNumber = n
        g.PlaneOrientationSequence, g.PlanePositionSequence = Sequence([o]), Sequence([p])
        g.FrameContentSequence = Sequence([c])
        frames.append(g)
    ds.PerFrameFunctionalGroupsSequence = Sequence(frames)
    ds.PixelData = np.stack([_to_uint16(s.pixels, float(f"{slope:.10g}")) for s in slices]).tobytes()
    path = folder / "multiframe.dcm"
    ds.save_as(str(path), enforce_file_format=True)
    return [path]
