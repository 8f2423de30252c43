"""Fuzz target 4a: an NRRD file given to `chic-track register` (`core.image_io.read_images`).

Allowed outcomes: one volume, or an `ImageError`. A volume must be usable: finite geometry in every
slice, rows and columns perpendicular, and it must write back (`write_nrrd`) and read again to the
same geometry. Reading may allocate at most `MEMORY.bytes_factor` x the file's bytes (its data
inflated, when gzip or bzip2) + `MEMORY.pixel_factor` x 8 bytes per pixel the header's sizes declare
(`memory.py`), the declared pixels counting for nothing past `image_io.MAX_IMAGE_PIXELS`: such a
file, a gzip bomb, a data file that is not a regular file are refused before the data are read.

`mutate` rewrites the header a line at a time (a field's value replaced by an absurd one, a line
removed, a field added), the data being left to libFuzzer's byte mutations on the other turns.
"""
from __future__ import annotations

import atexit
import bz2
import io
import os
import random
import shutil
import tempfile
import warnings
import zlib
from pathlib import Path

import nrrd
import numpy as np
from memory import Bound, bounded

from CHICTracking.Logic.core.errors import ImageError
from CHICTracking.Logic.core.image_io import (
    MAX_IMAGE_FILE_BYTES,
    MAX_IMAGE_PIXELS,
    image_from_array,
    read_images,
    write_nrrd,
)

_ROOT = Path(tempfile.mkdtemp(prefix="chic-fuzz-nrrd-", dir="/dev/shm" if os.path.isdir("/dev/shm") else None))
atexit.register(shutil.rmtree, _ROOT, True)
_FILE, _AGAIN = _ROOT / "input.nrrd", _ROOT / "again.nrrd"
# the data as read and in float64, the stack of slices; for ASCII data, numpy's parse of the text
MEMORY = Bound(bytes_factor=6, pixel_factor=4)


def check(data: bytes) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")   # pynrrd's and numpy's complaints about malformed input
        _check(data)


def _check(data: bytes) -> None:
    _FILE.write_bytes(data)
    size, pixels = _declared(data)
    volumes = bounded(_read, MEMORY.bytes(size, pixels), f"reading {size} bytes declaring {pixels} pixels")
    if volumes is None:
        return
    assert len(volumes) == 1, f"an NRRD file read as {len(volumes)} volumes"
    volume = volumes[0]
    assert np.all(np.isfinite(volume.slice_to_ras)), "volume geometry is not finite"
    for k in range(volume.num_slices):
        image = volume.slice(k)
        si, sj = image.spacing_mm
        assert si > 0 and sj > 0 and image.thickness_mm > 0, "a zero spacing or thickness"
        assert abs(image.ijk_to_ras[:3, 0] @ image.ijk_to_ras[:3, 1]) <= 1e-4 * si * sj, \
            "rows and columns not perpendicular"
    write_nrrd(volume, _AGAIN, compress=False)
    again = read_images(_AGAIN)[0]
    np.testing.assert_allclose(again.slice_to_ras, volume.slice_to_ras, rtol=1e-6, atol=1e-6)


def _read():
    try:
        return read_images(_FILE)
    except ImageError:
        return None


def _declared(data: bytes) -> tuple:
    """(bytes, pixels) the memory bound allows `data`: its length, plus its data file's (a regular
    file within MAX_IMAGE_FILE_BYTES: another is refused unread), plus the data inflated for gzip or
    bzip2; the product of the header's sizes (0 if the header does not parse or it exceeds
    MAX_IMAGE_PIXELS)."""
    fh = io.BytesIO(data)
    try:
        header = nrrd.read_header(fh)
        pixels = int(np.prod([max(int(n), 0) for n in header["sizes"]], dtype=object))
    except Exception:  # what does not parse declares nothing
        return len(data), 0
    size, encoding = len(data), str(header.get("encoding", "")).lower()
    try:
        stored = fh.read()
        data_file = header.get("datafile", header.get("data file"))
        if data_file is not None:
            path = _FILE.parent / str(data_file)
            stored = path.read_bytes() if path.is_file() and path.stat().st_size <= MAX_IMAGE_FILE_BYTES else b""
            size += len(stored)
        if encoding in ("gzip", "gz"):
            size += len(zlib.decompressobj(zlib.MAX_WBITS | 16).decompress(stored))
        elif encoding in ("bzip2", "bz2"):
            size += len(bz2.BZ2Decompressor().decompress(stored))
    except Exception:  # unreadable or corrupt data: nothing more is allowed
        pass
    return size, pixels if pixels <= MAX_IMAGE_PIXELS else 0


# ----------------------------------------------------------------------------------------- seeds
def seeds() -> dict:
    """Volumes written by `image_io.write_nrrd` (LPS, gzip or raw, 2-D and 3-D, axial and oblique)."""
    rng = np.random.default_rng(0)
    axial = np.diag([0.5, 0.5, 2.0, 1.0])
    axial[:3, 3] = [-4.0, -4.0, 10.0]
    c, s = np.cos(0.4), np.sin(0.4)
    oblique = np.array([[0.5 * c, 0.0, 2.0 * s, 3.0], [0.0, 0.5, 0.0, -2.0], [-0.5 * s, 0.0, 2.0 * c, 7.0],
                        [0, 0, 0, 1]])
    volumes = {
        "slice_2d_gzip": (image_from_array(rng.uniform(0, 1000, (16, 16)), axial), True),
        "slice_2d_raw": (image_from_array(rng.uniform(0, 1000, (12, 16)), oblique), False),
        "stack_3d_gzip": (image_from_array(rng.uniform(0, 1000, (3, 16, 16)), oblique), True),
        "stack_3d_raw": (image_from_array(rng.uniform(0, 1000, (3, 12, 12)), axial), False),
    }
    folder = Path(tempfile.mkdtemp())
    try:
        return {name: write_nrrd(volume, folder / f"{name}.nrrd", compress=gzip).read_bytes()
                for name, (volume, gzip) in volumes.items()}
    finally:
        shutil.rmtree(folder)


# --------------------------------------------------------------------------------------- mutator
_VALUES = {
    "type": ["float", "double", "uint8", "int16", "short", "block", "int64", "ulonglong", "x"],
    "dimension": ["0", "1", "2", "3", "4", "-1", "x"],
    "sizes": ["16 16", "16 16 3", "0 16", "1 1", "100000 100000", "4294967296 1", "16 16 16 16", "-1 16", "x"],
    "encoding": ["raw", "gzip", "ascii", "bzip2", "hex", "x"],
    "endian": ["little", "big", "x"],
    "space": ["left-posterior-superior", "right-anterior-superior", "left-anterior-superior", "3D-right-handed",
              "scanner-xyz", "x"],
    "space dimension": ["2", "3", "4"],
    "space directions": ["(0.5,0,0) (0,0.5,0)", "(0,0,0) (0,0,0) (0,0,2)", "(1,0,0) (1,0,0) (0,0,1)",
                         "(nan,0,0) (0,1,0) (0,0,1)", "none (1,0,0) (0,1,0)", "(1e308,0,0) (0,1e308,0) (0,0,1e308)",
                         "(1,0) (0,1)", "(1,0,0,0) (0,1,0,0) (0,0,1,0)", "(inf,0,0) (0,1,0) (0,0,1)", "x"],
    "space origin": ["(0,0,0)", "(nan,0,0)", "(1e308,1e308,1e308)", "(0,0)", "(inf,0,0)", "none", "x"],
    "spacings": ["0.5 0.5", "nan nan nan", "0 0 0", "-1 1 1", "1e308 1e308 1e308", "inf 1 1", "x"],
    "thicknesses": ["nan nan 2", "nan 0", "nan -3", "1e308 1e308 1e308", "inf", "x"],
    "kinds": ["domain domain", "domain domain domain", "RGB-color domain domain", "list domain domain", "x"],
    "byte skip": ["0", "-1", "100000", "x"],
    "line skip": ["0", "1", "100000", "x"],
}


def mutate(data: bytes, max_size: int, seed: int) -> bytes:
    import atheris

    rng = random.Random(seed)
    head, sep, body = data.partition(b"\n\n")
    if rng.random() < 0.5 or not sep:
        return atheris.Mutate(data, max_size)
    lines = head.split(b"\n")
    fields = [i for i, line in enumerate(lines) if b": " in line]
    choice = rng.randrange(3)
    if choice == 0 and fields:                      # a field's value replaced
        i = rng.choice(fields)
        key = lines[i].split(b": ", 1)[0].decode("latin-1")
        value = rng.choice(_VALUES.get(key) or sum(_VALUES.values(), []))
        lines[i] = f"{key}: {value}".encode()
    elif choice == 1 and len(fields) > 1:          # a field removed
        del lines[rng.choice(fields)]
    else:                                           # a field added (or given twice)
        key = rng.choice(list(_VALUES))
        lines.insert(rng.randrange(1, len(lines) + 1), f"{key}: {rng.choice(_VALUES[key])}".encode())
    out = b"\n".join(lines) + sep + body
    return out[:max_size]
