"""The valid tracking area (thesis §3.2): crop the next image to where the fiducial must appear.

After an accepted pose, the fiducial model's tube centrelines are intersected with the *next*
image's plane (``FiducialModel.intersect_plane`` in F, the plane moved there with the previous
``FiducialToScanner``).  The crop is the bounding box of the crossings that fall on the tubes,
in pixel indices of that image, grown by ``margin_mm`` on every side (room for the motion between
two images and for the spot's own extent: tube radius, slab thickness over a tilted tube).
No crop is made — the full image is tracked — when fewer than
``min_crossings`` tubes cross the plane, or when the crop would keep more than ``max_fraction`` of
the pixels (no gain).  Whether there is a previous pose to crop around at all (the same stream,
recent, its last slice accepted) is the pipeline's decision.

Units: mm for margins and positions, pixel indices (i = column, j = row, half-open bounds) for
crops.  ``TrackingPipeline`` uses it, retries a crop that fails at full size and re-expresses the
thesis parameters in the full image (``centre_mm`` is measured from pixel (0,0)).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.fiducial_model import FiducialModel
from ..core.images import PixelBox, SliceImage


@dataclass(frozen=True)
class Crop:
    """A cropped image and where it came from: ``bounds``, its box in the full image."""
    image: SliceImage
    bounds: PixelBox


@dataclass(frozen=True)
class SliceCrossings:
    """Where a pose puts the tubes that cross a slice's mid-plane inside their extent: ``tubes``
    (K,) model tube indices, ``points_ras`` (K, 3) in scanner RAS, mm."""
    tubes: np.ndarray
    points_ras: np.ndarray


def slice_crossings(model: FiducialModel, fiducial_to_scanner: np.ndarray, ijk_to_ras: np.ndarray) -> SliceCrossings:
    pose = np.asarray(fiducial_to_scanner, float)
    rot, trans = pose[:3, :3], pose[:3, 3]
    normal = np.asarray(ijk_to_ras[:3, 2], float)
    normal = normal / np.linalg.norm(normal)
    origin = np.asarray(ijk_to_ras[:3, 3], float)
    # Plane n·x = n·o in RAS is (Rᵀn)·p = n·(o − t) in F.
    crossing = model.intersect_plane(rot.T @ normal, float(normal @ (origin - trans)))
    inside = np.flatnonzero(crossing.inside)
    return SliceCrossings(inside, crossing.points[inside] @ rot.T + trans)


def ras_to_pixels(points_ras: np.ndarray, ijk_to_ras: np.ndarray) -> np.ndarray:
    """(N, 2) pixel coordinates (i, j) of (N, 3) RAS points (mm) in the slice of ``ijk_to_ras``."""
    points = np.asarray(points_ras, float).reshape(-1, 3)
    ijk = np.c_[points, np.ones(len(points))] @ np.linalg.inv(np.asarray(ijk_to_ras, float)).T
    return ijk[:, :2]


def footprint_bounds(model: FiducialModel, fiducial_to_scanner: np.ndarray, ijk_to_ras: np.ndarray,
                     shape: tuple[int, int], margin_mm: float, min_crossings: int) -> PixelBox | None:
    """The box around the predicted tube crossings in an image of ``shape`` (rows, cols), or None
    when fewer than ``min_crossings`` tubes cross its plane."""
    points_ras = slice_crossings(model, fiducial_to_scanner, ijk_to_ras).points_ras
    if len(points_ras) < min_crossings:
        return None
    ij = ras_to_pixels(points_ras, ijk_to_ras)
    spacing_i = np.linalg.norm(ijk_to_ras[:3, 0])
    spacing_j = np.linalg.norm(ijk_to_ras[:3, 1])
    rows, cols = shape
    i0 = int(np.floor(ij[:, 0].min() - margin_mm / spacing_i))
    i1 = int(np.ceil(ij[:, 0].max() + margin_mm / spacing_i)) + 1
    j0 = int(np.floor(ij[:, 1].min() - margin_mm / spacing_j))
    j1 = int(np.ceil(ij[:, 1].max() + margin_mm / spacing_j)) + 1
    i0, i1 = max(0, i0), min(cols, i1)
    j0, j1 = max(0, j0), min(rows, j1)
    if i1 <= i0 or j1 <= j0:
        return None
    return PixelBox(i0=i0, j0=j0, i1=i1, j1=j1)


class TrackingArea:
    """Decides where to crop an image given the previous pose.  Holds no state between images."""

    def __init__(self, fiducial: str | FiducialModel = "chic", margin_mm: float = 10.0,
                 min_crossings: int = 3, max_fraction: float = 0.8):
        self.model = FiducialModel.load(fiducial)
        self.margin_mm = margin_mm
        self.min_crossings = min_crossings
        self.max_fraction = max_fraction

    def crop_for(self, image: SliceImage, previous_pose: np.ndarray | None) -> Crop | None:
        """The crop to track ``image`` in, or None for the full image."""
        if previous_pose is None:
            return None
        bounds = footprint_bounds(self.model, previous_pose, image.ijk_to_ras, image.pixels.shape,
                                  self.margin_mm, self.min_crossings)
        if bounds is None:
            return None
        if bounds.size > self.max_fraction * image.pixels.size:
            return None
        return Crop(image.cropped(bounds), bounds)
