"""NRRD in: 2-D and 3-D, any orientation, raw, gzip or bzip2, attached or detached data.

The header's space (RAS, LPS or LAS) and space directions give the geometry, turned into RAS
(docs/design.md §1); the slab is the last "thicknesses" value, else the slice step (3-D) or
DEFAULT_2D_THICKNESS_MM (2-D). The declared pixels, the data file and the inflated data are checked
against the input limits (``limits``) before pynrrd reads the data. Anything unusable raises
:class:`ImageError` with a one-line reason.
"""
from __future__ import annotations

import bz2
import zlib
from pathlib import Path

import numpy as np

from . import limits
from .errors import ImageError, one_line
from .images import ImageVolume, checked_pixels, volume_from_stack
from .transforms import LPS_TO_RAS

DEFAULT_2D_THICKNESS_MM = 2.0     # used only for a 2-D NRRD that carries no "thicknesses" field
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
    limits.check_declared_pixels(pixels, str(path))
    data_file = hdr.get("datafile", hdr.get("data file"))
    if data_file is not None:
        data_path = Path(path).parent / str(data_file)
        if not data_path.is_file():
            raise ImageError(f"the data file {str(data_file)[:80]!r} is not a regular file", str(path))
        limits.check_file_size(data_path.stat().st_size, str(path), f"data file {data_path.name}")
    available = data_path.stat().st_size if data_file is not None else Path(path).stat().st_size - fh.tell()
    line_skip = int(hdr.get("lineskip", hdr.get("line skip", 0)))
    if line_skip > available:   # pynrrd would read that many lines, one call each, past the end
        raise ImageError(f"line skip {line_skip} passes more lines than the {available} bytes of data hold", str(path))
    encoding = str(hdr.get("encoding", "")).lower()
    if encoding not in ("gzip", "gz", "bzip2", "bz2"):
        return
    skip = hdr.get("byteskip", hdr.get("byte skip", 0))
    # 8 bytes: the widest NRRD type (double, int64); a byte skip of -1 (data at the end) skips nothing
    limit = min(pixels * 8 + max(int(skip), 0), limits.MAX_IMAGE_FILE_BYTES)
    compressed = data_path.read_bytes() if data_file is not None else fh.read()
    decompressor = zlib.decompressobj(zlib.MAX_WBITS | 16) if encoding.startswith("g") else bz2.BZ2Decompressor()
    if limits.inflated_size(compressed, decompressor, limit) > limit:
        raise ImageError(f"the {encoding} data inflate past the {limit} bytes the header declares", str(path), limit)


def read_nrrd(path) -> ImageVolume:
    import nrrd
    limits.check_file_size(Path(path).stat().st_size, str(path))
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
        raise ImageError(f"unreadable NRRD ({one_line(exc)})", str(path)) from None
    if data.ndim not in (2, 3):
        raise ImageError(f"{data.ndim}-D NRRD of shape {data.shape}; give one 2-D slice or a 3-D stack", str(path))
    space = str(hdr.get("space", "right-anterior-superior")).lower()
    if space not in _NRRD_SPACES:
        raise ImageError(f"NRRD space {space!r} is not a patient space (RAS/LPS/LAS)", str(path))
    to_ras = _NRRD_SPACES[space]
    dirs = hdr.get("space directions")
    if dirs is None:
        spacings = hdr.get("spacings")
        if spacings is None:
            raise ImageError("NRRD has neither 'space directions' nor 'spacings', so no geometry", str(path))
        spacings = np.atleast_1d(np.asarray(spacings, float))
        if len(spacings) != data.ndim:
            raise ImageError(f"NRRD has {len(spacings)} spacings for {data.ndim} axes", str(path))
        dirs = np.diag(np.r_[spacings, np.ones(3 - len(spacings))])[:data.ndim]
    dirs = np.array([d for d in dirs if d is not None and not np.all(np.isnan(np.asarray(d, float)))], float)
    if dirs.ndim != 2 or dirs.shape[0] != data.ndim or dirs.shape[1] not in (2, 3):
        raise ImageError(f"NRRD has space directions of shape {dirs.shape} for {data.ndim} axes in 2-D or 3-D space",
                         str(path))
    origin = np.atleast_1d(np.asarray(hdr.get("space origin", np.zeros(dirs.shape[1])), float))
    if origin.shape != (dirs.shape[1],):
        raise ImageError(f"NRRD space origin has {origin.size} coordinates in {dirs.shape[1]}-D space", str(path))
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
    return volume_from_stack(checked_pixels(data if data.ndim == 3 else data[None], str(path)), m,
                              thickness, str(path), data.ndim == 2)

