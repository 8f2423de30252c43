"""DICOM in: MR and Enhanced MR data sets (single- and multi-frame) as slices with exact geometry.

DICOM is LPS; the slices are RAS (docs/design.md §1). Every frame's geometry comes from its
ImageOrientation/Position and PixelSpacing (per frame, shared, or at the top) and its slab from
SliceThickness. Before any pixel is decoded, the header's declared pixels and a deflated data set's
inflated size are checked against the input limits (``limits``). Anything unusable raises
:class:`ImageError` with a one-line reason. Shared by ``register`` (``image_scan``) and the
C-STORE intake (``dicom.intake``).
"""
from __future__ import annotations

import io
import re
import zlib
from pathlib import Path

import numpy as np

from . import limits
from .errors import CHICTrackingError, ImageError, one_line
from .images import SeriesInfo, SliceImage, checked_geometry, checked_pixels, slice_geometry
from .transforms import LPS_TO_RAS


def _lps_vec(v):
    return (LPS_TO_RAS[:3, :3] @ np.asarray(v, float))


def _frame_geometry(iop, ipp, spacing, thickness, what) -> np.ndarray:
    try:
        iop = [float(x) for x in iop]
        ipp = [float(x) for x in ipp]
        spacing = [float(x) for x in spacing]
    except (TypeError, ValueError):
        raise ImageError("malformed ImageOrientation/Position or PixelSpacing", what) from None
    if len(iop) != 6 or len(ipp) != 3 or len(spacing) != 2:
        raise ImageError("malformed ImageOrientation/Position or PixelSpacing", what)
    # PixelSpacing is (row spacing, column spacing): the step along i is PixelSpacing[1].
    m = slice_geometry(_lps_vec(iop[:3]), _lps_vec(iop[3:]), spacing[1], spacing[0], thickness, _lps_vec(ipp))
    return checked_geometry(m, what)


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
        raise ImageError(f"{keyword} {str(value)[:40]!r} is not a number", what) from None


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
    text = one_line(exc)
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
    from pydicom.filereader import read_preamble
    fh = io.BytesIO(part10)
    try:
        read_preamble(fh, False)
        syntax = read_transfer_syntax(fh)
    except Exception:  # pydicom raises many types for a broken file meta; dcmread will say why
        return 0
    if syntax != DEFLATED_TRANSFER_SYNTAX:
        return 0
    size = limits.inflated_size(memoryview(part10)[fh.tell():], zlib.decompressobj(-zlib.MAX_WBITS),
                                limits.MAX_IMAGE_FILE_BYTES)
    if size > limits.MAX_IMAGE_FILE_BYTES:
        raise ImageError(f"the deflated data set inflates past the {limits.MAX_IMAGE_FILE_BYTES} bytes "
                         "an image file may have", what, limits.MAX_IMAGE_FILE_BYTES)
    return size


def read_transfer_syntax(fh) -> str:
    """The TransferSyntaxUID of the file meta group that starts at ``fh`` (just past the DICM
    marker), leaving ``fh`` where the data set starts. Read as ``dcmread`` reads it, with pydicom's
    public ``read_dataset``: in explicit VR little endian as the standard says, and again in
    implicit VR when the first element's VR is unknown (a meta pydicom accepts too)."""
    from pydicom.filereader import read_dataset
    start = fh.tell()
    meta = read_dataset(fh, is_implicit_VR=False, is_little_endian=True, stop_when=_past_file_meta)
    if len(meta):
        try:   # a value is converted on its first access: an unknown VR raises only then
            meta[next(iter(meta.keys()))]
        except NotImplementedError:
            fh.seek(start)
            meta = read_dataset(fh, is_implicit_VR=True, is_little_endian=True, stop_when=_past_file_meta)
    return str(meta.get("TransferSyntaxUID", ""))


def _past_file_meta(tag, vr, length) -> bool:
    """``read_dataset``'s stop condition: the first element outside group 0002 (the file meta)."""
    return tag >> 16 != 2


def _decoded_pixels(ds, what) -> np.ndarray:
    if "PixelData" not in ds and "FloatPixelData" not in ds:
        sop = ds.get("SOPClassUID")
        if not sop:
            raise ImageError("no pixel data and no SOP class: not an image, or truncated", what)
        name = getattr(sop, "name", str(sop))
        if "Image" in name:
            raise ImageError(f"no pixel data in this {name} object: the file is probably truncated", what)
        raise ImageError(f"no pixel data: {name} is not an image", what)
    if _number(ds, "SamplesPerPixel", 1, what, int) != 1:
        raise ImageError(f"colour image (SamplesPerPixel {ds.SamplesPerPixel}); a grey MR image is needed", what)
    limits.check_declared_pixels(declared_dicom_pixels(ds, what), what)
    try:
        return np.asarray(ds.pixel_array)
    except Exception as exc:  # pydicom raises many types for truncated or undecodable data
        raise ImageError(pixel_decode_failure(ds, exc), what) from None


def _thickness(ds_or_item, what) -> float:
    for name in ("SliceThickness", "SpacingBetweenSlices"):
        v = _number(ds_or_item, name, None, what)
        if v is not None and v > 0:
            return v
    raise ImageError("no SliceThickness, so the slab is unknown", what)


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
        raise ImageError(f"unreadable DICOM element ({msg})", what) from None
    syntax = meta.get("TransferSyntaxUID") if meta is not None else None
    if syntax is not None and not isinstance(syntax, str):
        raise ImageError(f"the transfer syntax {str(syntax)[:40]!r} is not a UID", what)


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
        raise ImageError(f"pixel data of shape {pixels.shape} does not match {nframes} frame(s)", what)
    out = []
    for f in range(nframes):
        if per_frame is not None or shared is not None:
            own = per_frame[f] if per_frame is not None and f < len(per_frame) else None
            groups = [g for g in (own, shared) if g is not None]

            def find(seq_name, attr, groups=groups):
                for g in groups:
                    item = _first(g, seq_name)
                    if item is not None and attr in item:
                        return item
                return None
            ori, pos, meas = (find("PlaneOrientationSequence", "ImageOrientationPatient"),
                              find("PlanePositionSequence", "ImagePositionPatient"),
                              find("PixelMeasuresSequence", "PixelSpacing"))
            if ori is None or pos is None or meas is None:
                raise ImageError(f"frame {f} has no plane orientation, position or pixel spacing", what)
            rescale = find("PixelValueTransformationSequence", "RescaleSlope")
            s = _number(rescale, "RescaleSlope", slope, what) if rescale is not None else slope
            b = _number(rescale, "RescaleIntercept", 0.0, what) if rescale is not None else intercept
            geom = _frame_geometry(ori.ImageOrientationPatient, pos.ImagePositionPatient, meas.PixelSpacing,
                                   _thickness(meas, what) if "SliceThickness" in meas else _thickness(ds, what), what)
        else:
            for name in ("ImageOrientationPatient", "ImagePositionPatient", "PixelSpacing"):
                if name not in ds:
                    raise ImageError(f"no {name}, so the image has no geometry", what)
            s, b = slope, intercept
            geom = _frame_geometry(ds.ImageOrientationPatient, ds.ImagePositionPatient, ds.PixelSpacing,
                                   _thickness(ds, what), what)
        out.append(SliceImage(checked_pixels(_rescaled(pixels[f], s, b, dtype), what, dtype), geom, what, None))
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

DICOM_SUFFIXES = (".dcm", ".dicom", ".ima")

class NotDicom(CHICTrackingError):
    """A file in a folder that is not DICOM and does not claim to be."""


def _text_or_none(value) -> str | None:
    text = str(value).strip() if value is not None else ""
    return text or None


def _int_or_none(value) -> int | None:
    try:
        return int(value) if value not in (None, "") else None
    except (TypeError, ValueError):
        return None


def read_dicom_file(p: Path, named: bool) -> tuple:
    """(slices, SeriesInfo) of one DICOM file. ``named``: the user named the file (or its suffix
    says DICOM), so a file that is not DICOM is an error rather than skipped."""
    import pydicom
    from pydicom.errors import InvalidDicomError
    size = p.stat().st_size
    if size == 0:
        raise ImageError("empty file (0 bytes)", str(p))
    if size > limits.MAX_IMAGE_FILE_BYTES and not named:
        with open(p, "rb") as fh:
            if fh.read(132)[128:132] != b"DICM":
                raise NotDicom   # some other large file in the folder, not a DICOM file too large
    limits.check_file_size(size, str(p))
    data = p.read_bytes()
    check_dicom_inflation(data, str(p))
    try:
        ds = pydicom.dcmread(io.BytesIO(data))
    except InvalidDicomError:
        if not named:
            raise NotDicom from None
        if size < 132:
            raise ImageError(f"truncated or not DICOM: {size} bytes, less than a DICOM file header", str(p)) from None
        raise ImageError("not a DICOM file (no DICM marker at byte 128)", str(p)) from None
    except Exception as exc:   # pydicom raises many types for a file cut short inside its header
        raise ImageError(f"truncated or corrupt DICOM ({one_line(exc)})", str(p)) from None
    parse_elements(ds, str(p))
    return slices_from_dataset(ds, str(p)), series_info(ds)


def series_info(ds) -> SeriesInfo:
    """The series a DICOM data set belongs to (each field None where it has none, or one that is
    not a number)."""
    return SeriesInfo(_text_or_none(ds.get("SeriesInstanceUID")), _int_or_none(ds.get("SeriesNumber")),
                      _text_or_none(ds.get("SeriesDescription")))

