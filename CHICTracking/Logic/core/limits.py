"""The declared limits on one image input (docs/design.md §9, "Input limits") and their checks.

Past them an input is refused before its data is read or decoded, so that reading any input
allocates at most a few times its bytes (inflated, if deflated) plus a few times 8 bytes per
declared pixel (the float64 frames): a small file claiming a huge image costs nothing. The readers
(``dicom_io``, ``nrrd_io``) read the limits through this module when they check, so that lowering
one here (a test) lowers it for all of them.
"""
from __future__ import annotations

import bz2
import zlib

from .errors import ImageError

MAX_IMAGE_FILE_BYTES = 256 << 20   # a DICOM or NRRD file, an NRRD's data file, a data set once inflated
# rows x columns x frames x samples: 256 frames of 512 x 512, a whole MR volume; 512 MiB as float64
MAX_IMAGE_PIXELS = 1 << 26


def check_file_size(size: int, source: str, part: str = "") -> None:
    """Refuse an image input of ``size`` bytes over MAX_IMAGE_FILE_BYTES (ImageError); ``part``
    names the part of ``source`` that is that large (an NRRD's data file), "" for all of it."""
    if size > MAX_IMAGE_FILE_BYTES:
        raise ImageError(f"{part + ': ' if part else ''}{size} bytes, over the {MAX_IMAGE_FILE_BYTES} bytes an image "
                         "file may have", source, MAX_IMAGE_FILE_BYTES)


def check_declared_pixels(count: int, source: str) -> None:
    """Refuse an image whose header declares ``count`` pixels, over MAX_IMAGE_PIXELS (ImageError)."""
    if count > MAX_IMAGE_PIXELS:
        raise ImageError(f"{count} pixels declared, over the {MAX_IMAGE_PIXELS} an image may have", source,
                         MAX_IMAGE_PIXELS)


def inflated_size(data: bytes | memoryview, decompressor, limit: int) -> int:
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

