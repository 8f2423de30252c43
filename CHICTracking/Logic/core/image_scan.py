"""What a path holds: every volume that can be read from a file, a folder or a list of files,
and for each file that cannot be read, its reason (one corrupt file never hides the others).

``scan_images`` tells DICOM (``dicom_io``) from NRRD (``nrrd_io``) by marker and suffix, groups a
folder's DICOM slices into one volume per series and orientation, and turns each reader's
``ImageError`` and the library warnings it raised into one line each; ``read_images`` and
``read_image`` are the strict forms (the first unreadable file is an error).
"""
from __future__ import annotations

import logging
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .dicom_io import DICOM_SUFFIXES, NotDicom, read_dicom_file
from .errors import ImageError
from .images import ImageVolume
from .nrrd_io import read_nrrd

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class UnreadableInput:
    """A file or folder :func:`scan_images` could not read: its ``source`` path, a one-line
    ``reason`` (without the path) and the input ``limit`` it is over (``ImageError.limit``; None
    for any other reason)."""
    source: str
    reason: str
    limit: int | None = None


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


def _read_file(p: Path, read, unreadable: list, notes: list):
    """``read()``'s value, or None after adding ``p`` and the reason to ``unreadable``; pydicom's
    and numpy's warnings while reading become one line each in ``notes``, or are dropped with a file
    that is unreadable anyway."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            value = read()
        except ImageError as exc:
            unreadable.append(UnreadableInput(str(p), exc.reason if exc.source == str(p) else str(exc), exc.limit))
            return None
        except OSError as exc:
            unreadable.append(UnreadableInput(str(p), f"cannot read: {exc.strerror or exc}"))
            return None
    for text in dict.fromkeys(" ".join(str(w.message).split()) for w in caught):
        # pydicom ends a value warning with a link to the standard's VR table: a second line's worth
        notes.append(f"{p}: " + re.sub(r"\s*Please see <[^>]+>[^.]*\.", "", text))
    return value


def _scan_dicom_files(paths, source: str, named: bool) -> ImageScan:
    groups: dict[str, tuple] = {}
    unreadable: list[UnreadableInput] = []
    notes: list[str] = []
    skipped = 0
    for p in paths:
        try:
            read = _read_file(p, lambda p=p: read_dicom_file(p, named or p.suffix.lower() in DICOM_SUFFIXES),
                              unreadable, notes)
        except NotDicom:
            skipped += 1
            continue
        if read is not None:
            slices, series = read
            groups.setdefault(series.uid or "", (series, []))[1].extend(slices)
    volumes = []
    for series, slices in sorted(groups.values(), key=lambda g: (g[0].number is None, g[0].number or 0)):
        # One volume per series and orientation; within it, slices ordered along the normal.
        by_orient: dict[tuple, list] = {}
        for s in slices:
            n = s.ijk_to_ras[:3, 2] / s.thickness_mm
            okey: tuple[float, ...] = tuple(np.r_[s.ijk_to_ras[:3, 0] / s.spacing_mm[0], n].round(4))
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
    unreadable: list[UnreadableInput] = []
    notes: list[str] = []
    try:
        with open(p, "rb") as fh:
            head = fh.read(132)
    except OSError as exc:
        return ImageScan(unreadable=[UnreadableInput(str(p), f"cannot read: {exc.strerror or exc}")])
    if not head:
        return ImageScan(unreadable=[UnreadableInput(str(p), "empty file (0 bytes)")])
    if head.startswith(b"NRRD") or p.suffix.lower() in (".nrrd", ".nhdr"):
        volume = _read_file(p, lambda: read_nrrd(p), unreadable, notes)
        return ImageScan([volume] if volume is not None else [], unreadable, notes)
    if head[128:132] == b"DICM" or p.suffix.lower() in DICOM_SUFFIXES + ("",):
        return _scan_dicom_files([p], str(p), named=True)
    return ImageScan(unreadable=[UnreadableInput(str(p), "not a DICOM or NRRD file")])


def read_images(path) -> list:
    """Every volume in ``path`` (see :func:`scan_images`); a file that cannot be read is an
    :class:`ImageError` naming it. Warnings about files read nonetheless are logged."""
    scan = scan_images(path)
    if scan.unreadable:
        first, more = scan.unreadable[0], len(scan.unreadable) - 1
        raise ImageError(first.reason + (f" (and {more} more unreadable files)" if more else ""), first.source,
                         first.limit)
    for line in scan.warnings:
        log.warning("%s", line)
    return scan.volumes


def read_image(path) -> ImageVolume:
    """The single volume in ``path`` (see :func:`read_images`); several series are an error."""
    vols = read_images(path)
    if len(vols) != 1:
        raise ImageError(f"holds {len(vols)} series/orientations; name one", str(path))
    return vols[0]

