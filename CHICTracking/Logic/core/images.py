"""The image types every front end passes around, and the numpy way in.

Pixels are indexed ``[j, i]`` (row, column). ``ijk_to_ras @ (i, j, k, 1)`` is the scanner RAS
position (mm) of a voxel centre; for a :class:`SliceImage` column 2 of ``ijk_to_ras`` is the unit
normal (i × j) times the slab thickness (docs/design.md §1). The checks here (finite rigid-enough
geometry, numeric pixels) are shared by the DICOM and NRRD readers (``dicom_io``, ``nrrd_io``);
anything unusable raises :class:`ImageError` with a one-line reason.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import ImageError

# Bounds on any image geometry, far beyond every scanner (pixel and slab of 1 m, origin 1 km away):
MAX_SPACING_MM = 1000.0
MAX_COORDINATE_MM = 1.0e6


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

    def cropped(self, box: PixelBox) -> SliceImage:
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
def checked_geometry(m, what: str) -> np.ndarray:
    m = np.asarray(m, float)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise ImageError("geometry is not a finite 4x4 IJKToRAS matrix", what)
    si, sj = np.linalg.norm(m[:3, 0]), np.linalg.norm(m[:3, 1])
    if si <= 0 or sj <= 0 or np.linalg.norm(m[:3, 2]) <= 0:
        raise ImageError("geometry has a zero pixel spacing or slice thickness", what)
    if max(si, sj, np.linalg.norm(m[:3, 2])) > MAX_SPACING_MM or np.max(np.abs(m[:3, 3])) > MAX_COORDINATE_MM:
        raise ImageError(f"geometry out of any scanner's range (spacing over {MAX_SPACING_MM:g} mm "
                         f"or origin over {MAX_COORDINATE_MM:g} mm)", what)
    if abs(m[:3, 0] @ m[:3, 1]) > 1e-4 * si * sj:
        raise ImageError("image rows and columns are not perpendicular", what)
    return m


def checked_pixels(a, what: str, dtype=float) -> np.ndarray:
    a = np.asarray(a)
    if a.dtype.kind not in "biuf":
        raise ImageError(f"pixel type {a.dtype} is not numeric", what)
    a = a.astype(dtype, copy=False)
    if a.size == 0 or min(a.shape[-2:]) < 4:
        raise ImageError(f"image of shape {a.shape} is too small to hold a fiducial", what)
    # A slice with NaN or infinite pixels is refused by the registration, that slice only; an
    # image with no finite pixel at all is no image.
    if not np.isfinite(a).any():
        raise ImageError("every pixel is NaN or infinite", what)
    return a


def slice_geometry(ei, ej, spacing_i, spacing_j, thickness, origin) -> np.ndarray:
    ei = np.asarray(ei, float) / np.linalg.norm(ei)
    ej = np.asarray(ej, float) / np.linalg.norm(ej)
    n = np.cross(ei, ej)
    return np.column_stack([np.r_[ei * spacing_i, 0], np.r_[ej * spacing_j, 0],
                            np.r_[n / np.linalg.norm(n) * thickness, 0], np.r_[origin, 1.0]])


def volume_from_stack(voxels, ijk_to_ras, thickness, source, is_2d) -> ImageVolume:
    m = checked_geometry(ijk_to_ras, source)
    if not 0 < thickness <= MAX_SPACING_MM:
        raise ImageError(f"slice thickness {thickness} mm is not a thickness", source)
    ei, ej = m[:3, 0], m[:3, 1]
    geoms = [slice_geometry(ei, ej, np.linalg.norm(ei), np.linalg.norm(ej), thickness,
                             m[:3, :3] @ [0, 0, k] + m[:3, 3]) for k in range(voxels.shape[0])]
    return ImageVolume(voxels, np.array(geoms), source, is_2d)


def image_from_array(array, ijk_to_ras, source: str = "array", thickness_mm: float | None = None) -> ImageVolume:
    """A volume from a numpy array (j, i) or (k, j, i) and its IJKToRAS (4x4, RAS, mm).

    The slab thickness is ``thickness_mm`` or, if None, the length of IJKToRAS's third column.
    """
    a = np.asarray(array)
    if a.ndim not in (2, 3):
        raise ImageError(f"{a.ndim}-D array of shape {a.shape}; give one 2-D slice or a 3-D stack (k, j, i)", source)
    a = checked_pixels(a, source)
    m = checked_geometry(ijk_to_ras, source)
    thickness = float(thickness_mm) if thickness_mm else float(np.linalg.norm(m[:3, 2]))
    return volume_from_stack(a if a.ndim == 3 else a[None], m, thickness, source, a.ndim == 2)

