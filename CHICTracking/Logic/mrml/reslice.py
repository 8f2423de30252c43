"""Slice views that follow the tracked fiducial, like SlicerIGT's Volume Reslice Driver.

The pose `FiducialToScanner` gives three directions in world RAS: x and y (through tubes R0 and
R1) and z (the cylinder axis), and the centre. As in the Reslice Driver's transform modes (which
use the driver's z as "N" and x as "T"), the slice plane is placed through the fiducial centre:

- ``transverse``: across the axis; slice x, y, normal = F's x, y, z (the thesis's view of the frame);
- ``inplane``:    containing the axis; normal = F's x, slice y = -z (axis pointing down the view);
- ``inplane90``:  containing the axis, turned 90 deg about it; normal = F's y, slice x = F's x, slice y = -z;
- ``off``:        the view is left where it is.

The matrices are written to the slice node's SliceToRAS followed by `UpdateMatrices()`, so the
view, its XYToRAS and anything linked to it update together. `ResliceDrivers` keeps views following
transform nodes as they change.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import slicer

from ..core.errors import ConfigurationError
from .volume import vtk_matrix_from_array, world_matrix

MODES = ("off", "transverse", "inplane", "inplane90")


def slice_to_ras_for_pose(fiducial_to_scanner, mode: str) -> np.ndarray | None:
    """SliceToRAS (4x4, world RAS, mm) that shows the fiducial in `mode`; None for ``off``.

    Rotation columns are orthonormalized so a pose carrying float noise gives a rigid view."""
    if mode not in MODES:
        raise ConfigurationError(f"unknown reslice mode {mode!r}; expected one of {MODES}")
    if mode == "off":
        return None
    pose = np.asarray(fiducial_to_scanner, dtype=float)
    n = pose[:3, 2] / np.linalg.norm(pose[:3, 2])
    t = pose[:3, 0] - np.dot(pose[:3, 0], n) * n
    t /= np.linalg.norm(t)
    c = np.cross(n, t)
    columns = {"transverse": (t, c, n), "inplane": (-c, -n, t), "inplane90": (t, -n, c)}[mode]
    out = np.eye(4)
    out[:3, 0], out[:3, 1], out[:3, 2] = columns
    out[:3, 3] = pose[:3, 3]
    return out


def apply_reslice(slice_node, fiducial_to_scanner, mode: str) -> bool:
    """Move `slice_node` to show the pose in `mode`. Returns False (view untouched) for ``off``."""
    slice_to_ras = slice_to_ras_for_pose(fiducial_to_scanner, mode)
    if slice_to_ras is None:
        return False
    slice_node.GetSliceToRAS().DeepCopy(vtk_matrix_from_array(slice_to_ras))
    slice_node.UpdateMatrices()
    return True


def show_volume_in_slice_view(scene, slice_node, volume_node) -> None:
    """Put `volume_node` as the background of the view that `slice_node` drives (its composite node)."""
    layout_name = slice_node.GetLayoutName()
    composites = scene.GetNodesByClass("vtkMRMLSliceCompositeNode")
    for index in range(composites.GetNumberOfItems()):
        composite = composites.GetItemAsObject(index)
        if composite.GetLayoutName() == layout_name:
            composite.SetBackgroundVolumeID(volume_node.GetID() if volume_node is not None else None)


@dataclass
class _Driver:
    transform_node: object
    observer_tag: int
    mode: str


class ResliceDrivers:
    """Slice views each following a transform node's world pose (one driver per slice node)."""

    def __init__(self, scene):
        self.scene = scene
        self._drivers: dict = {}   # slice node ID -> _Driver

    def drive(self, slice_node, transform_node, mode: str, volume_node=None) -> None:
        """Make `slice_node` follow `transform_node` in `mode`; ``off`` (or no transform) releases
        the view. `volume_node` is shown as the view's background so the live image appears in it."""
        if mode not in MODES:
            raise ConfigurationError(f"unknown reslice mode {mode!r}; expected one of {MODES}")
        self.release(slice_node.GetID())
        if mode == "off" or transform_node is None:
            return

        def follow(caller=None, event=None):
            apply_reslice(slice_node, world_matrix(transform_node), mode)

        tag = transform_node.AddObserver(slicer.vtkMRMLTransformableNode.TransformModifiedEvent, follow)
        self._drivers[slice_node.GetID()] = _Driver(transform_node, tag, mode)
        follow()
        if volume_node is not None:
            show_volume_in_slice_view(self.scene, slice_node, volume_node)

    def mode(self, slice_node) -> str:
        driver = self._drivers.get(slice_node.GetID())
        return "off" if driver is None else driver.mode

    def release(self, slice_id: str) -> None:
        driver = self._drivers.pop(slice_id, None)
        if driver is not None:
            driver.transform_node.RemoveObserver(driver.observer_tag)

    def clear(self) -> None:
        for slice_id in list(self._drivers):
            self.release(slice_id)
