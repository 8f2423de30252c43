"""Status nodes of the module (CHICStatus, CHICRobotLink, CHICScanPlane): an OpenIGTLinkIF status
node when that extension is loaded (its connector sends it as STATUS), else a text node whose text
is the status string and whose attributes hold the code and its name."""
from __future__ import annotations

import slicer

from .connections import STATUS_CODE_ATTRIBUTE, STATUS_NAME_ATTRIBUTE
from .volume import node_named


def status_node(scene, name: str):
    """The status node `name`, created when missing."""
    class_name = "vtkMRMLIGTLStatusNode" if hasattr(slicer, "vtkMRMLIGTLStatusNode") else "vtkMRMLTextNode"
    return node_named(scene, name, class_name)


def write_status(scene, node_name: str, code: int, name: str, text: str):
    """Set status node `node_name` to (code, error name, text) in one modification; the node."""
    node = status_node(scene, node_name)
    if node.IsA("vtkMRMLIGTLStatusNode"):
        node.SetStatus(int(code), 0, str(name), text)
        return node
    was_modifying = node.StartModify()
    node.SetAttribute(STATUS_CODE_ATTRIBUTE, str(int(code)))
    node.SetAttribute(STATUS_NAME_ATTRIBUTE, str(name))
    node.SetText(text)
    node.EndModify(was_modifying)
    return node


def status_code(node) -> int | None:
    """The code a status node holds (None: none yet)."""
    if node.IsA("vtkMRMLIGTLStatusNode"):
        return int(node.GetCode())
    code = node.GetAttribute(STATUS_CODE_ATTRIBUTE)
    return int(code) if code else None
