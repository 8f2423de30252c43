"""What the user sees of a registration: the detected spots and the fiducial's tubes.

- Spots: one markups point list per tube role (a point list has a single colour), each point
  labelled with its tube name, positions in world RAS. Roles and their colours follow the thesis:
  cruciate red, helix blue, twist green; Z-frame rods yellow; spots without a label grey.
- Tube model: the fiducial's tube centrelines swept to the tube diameter (vtkTubeFilter), in
  fiducial coordinates, coloured per role, placed under the output transform node so it moves
  with `FiducialToScanner` and lies on the spots in every view (slice intersections on).
"""
from __future__ import annotations

import numpy as np
import vtk
from vtk.util import numpy_support

ROLE_COLOURS = {
    "cruciate": (0.90, 0.15, 0.15),
    "helix": (0.20, 0.40, 1.00),
    "twist": (0.15, 0.80, 0.25),
    "rod": (1.00, 0.85, 0.10),
    "unlabelled": (0.60, 0.60, 0.60),
}
SPOTS_NODE_PREFIX = "CHIC spots"
MODEL_NODE_SUFFIX = "tubes"


def _role_of(model, tube_name):
    for tube in model.tubes:
        if tube.name == tube_name:
            return tube.role
    return "unlabelled"


def _spots_node(scene, role):
    name = f"{SPOTS_NODE_PREFIX} ({role})"
    node = scene.GetFirstNodeByName(name)
    if node is None or not node.IsA("vtkMRMLMarkupsFiducialNode"):
        node = scene.AddNewNodeByClass("vtkMRMLMarkupsFiducialNode", name)
        node.CreateDefaultDisplayNodes()
        display = node.GetDisplayNode()
        display.SetSelectedColor(ROLE_COLOURS[role])
        display.SetColor(ROLE_COLOURS[role])
        display.SetGlyphScale(1.5)
        display.SetTextScale(2.0)
        # Measured spots are results, not handles: dragging one would only mislead.
        node.SetLocked(True)
    return node


def update_spot_markups(scene, model, positions_ras, tube_names) -> dict:
    """Show the spots of one registration; returns {role: point list node}.

    `positions_ras` (n, 3) in world RAS mm; `tube_names` n labels ('' or None when unlabelled).
    Lists of roles without spots this time are emptied, not removed, so views keep their nodes."""
    positions = np.asarray(positions_ras, dtype=float).reshape(-1, 3)
    names = list(tube_names) if tube_names is not None else []
    names += [""] * (len(positions) - len(names))
    by_role: dict[str, list] = {}
    for position, name in zip(positions, names, strict=True):
        role = _role_of(model, name) if name else "unlabelled"
        by_role.setdefault(role, []).append((position, name or "?"))
    nodes = {}
    for role in ROLE_COLOURS:
        existing = scene.GetFirstNodeByName(f"{SPOTS_NODE_PREFIX} ({role})")
        if role not in by_role and existing is None:
            continue
        node = _spots_node(scene, role)
        was_modifying = node.StartModify()
        node.RemoveAllControlPoints()
        for position, label in by_role.get(role, []):
            index = node.AddControlPoint(vtk.vtkVector3d(*position), label)
            node.SetNthControlPointLocked(index, True)
        node.EndModify(was_modifying)
        nodes[role] = node
    return nodes


def tube_polydata(model, samples_per_tube: int = 60) -> vtk.vtkPolyData:
    """Tubes of `model` as surfaces in fiducial coordinates (mm) with an RGB point array 'Color'."""
    points = vtk.vtkPoints()
    lines = vtk.vtkCellArray()
    colours = []
    for tube, centreline in zip(model.tubes, model.centreline_points(samples_per_tube), strict=True):
        centreline = np.asarray(centreline, dtype=float)
        first = points.GetNumberOfPoints()
        for p in centreline:
            points.InsertNextPoint(*p)
        lines.InsertNextCell(len(centreline))
        for i in range(len(centreline)):
            lines.InsertCellPoint(first + i)
        rgb = np.round(255 * np.array(ROLE_COLOURS.get(tube.role, ROLE_COLOURS["unlabelled"])))
        colours.extend([rgb] * len(centreline))
    lines_polydata = vtk.vtkPolyData()
    lines_polydata.SetPoints(points)
    lines_polydata.SetLines(lines)
    colour_array = numpy_support.numpy_to_vtk(np.asarray(colours, dtype=np.uint8), deep=True)
    colour_array.SetName("Color")
    lines_polydata.GetPointData().SetScalars(colour_array)
    tubes = vtk.vtkTubeFilter()
    tubes.SetInputData(lines_polydata)
    tubes.SetRadius(model.tube_diameter_mm / 2.0)
    tubes.SetNumberOfSides(16)
    tubes.CappingOn()
    tubes.Update()
    out = vtk.vtkPolyData()
    out.DeepCopy(tubes.GetOutput())
    return out


def update_tube_model(scene, model, transform_node):
    """Create or refresh the model node of `model`'s tubes, placed under `transform_node`."""
    name = f"{model.name} {MODEL_NODE_SUFFIX}"
    node = scene.GetFirstNodeByName(name)
    if node is None or not node.IsA("vtkMRMLModelNode"):
        node = scene.AddNewNodeByClass("vtkMRMLModelNode", name)
        node.CreateDefaultDisplayNodes()
    node.SetAndObservePolyData(tube_polydata(model))
    display = node.GetDisplayNode()
    display.SetActiveScalarName("Color")
    display.SetScalarVisibility(True)
    display.SetScalarRangeFlag(display.UseDirectMapping)
    display.SetVisibility2D(True)
    display.SetOpacity(0.6)
    node.SetAndObserveTransformNodeID(transform_node.GetID() if transform_node is not None else None)
    return node


def set_display_visibility(scene, show_spots: bool, show_model: bool) -> None:
    """Show or hide every spot point list and tube model this module made."""
    for cls, prefix_or_suffix, show in (("vtkMRMLMarkupsFiducialNode", SPOTS_NODE_PREFIX, show_spots),
                                        ("vtkMRMLModelNode", MODEL_NODE_SUFFIX, show_model)):
        for index in range(scene.GetNumberOfNodesByClass(cls)):
            node = scene.GetNthNodeByClass(index, cls)
            name = node.GetName() or ""
            ours = (name.startswith(prefix_or_suffix) if cls.endswith("FiducialNode")
                    else name.endswith(" " + prefix_or_suffix))
            if ours and node.GetDisplayNode() is not None:
                node.GetDisplayNode().SetVisibility(bool(show))
