"""The needle guide as data: its tip and axis in the fiducial frame, and their JSON file.

A tool is what the plan aims (``core.trajectory``): ``tip_mm``, the point of the fiducial frame F
(mm) that the planned pose puts at the target, and ``axis``, the unit F direction in which the
needle advances (from the entry towards the tip), which the planned pose lays along the
entry→target line. JSON format (one object per tool; the built-in ``chic_bore`` ships in ``tools/``,
beside the fiducial models of ``models/``)::

    {"name": "chic_bore", "description": "...", "tip_mm": [0, 0, 0], "axis": [0, 0, 1]}

``name`` and ``tip_mm`` (3 numbers) and ``axis`` (3 numbers, not all zero; normalised on load)
are required, ``description`` is optional, and no other field is taken (a misspelt field is an
error, not a default). The built-in assumes a needle through the CHIC frame's central bore: coaxial
with the frame (F's +z, docs/design.md §1) with its tip at F's origin, the frame's centre, so that
the planned TargetToScanner's origin is the target itself: the point the precision gate judges
while a target is set (docs/design.md §7). A guide whose needle tip sits elsewhere on (or off) the
axis gives its own file.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from .errors import ToolError

TOOLS_DIR = Path(__file__).with_name("tools")
DEFAULT_TOOL = "chic_bore"
MAX_TOOL_FILE_BYTES = 64 << 10   # a tool is four fields: anything larger is not one
# A tip farther than this from the frame's origin is a mistake (units, frame), not a needle guide.
MAX_TIP_DISTANCE_MM = 1000.0
_FIELDS = ("name", "description", "tip_mm", "axis")


@dataclass(frozen=True)
class NeedleTool:
    """A needle guide fixed to the fiducial: ``tip_mm`` (F, mm) and the unit ``axis`` (F) along
    which the needle advances to that tip."""
    name: str
    tip_mm: tuple
    axis: tuple
    description: str = ""

    @classmethod
    def load(cls, name_or_path=DEFAULT_TOOL) -> NeedleTool:
        """A built-in tool by name (``chic_bore``) or a JSON file path. ToolError says what is wrong."""
        if isinstance(name_or_path, NeedleTool):
            return name_or_path
        text = str(name_or_path)
        builtin = TOOLS_DIR / f"{text}.json"
        path = builtin if builtin.is_file() else Path(text)
        if not path.exists():
            raise ToolError(f"no built-in tool {text!r} and no such file (built-ins: {', '.join(builtin_tools())})")
        if not path.is_file() or path.stat().st_size > MAX_TOOL_FILE_BYTES:
            raise ToolError(f"{path} is not a tool file: a tool is a regular file of at most "
                            f"{MAX_TOOL_FILE_BYTES} bytes")
        try:
            data = json.loads(path.read_bytes())
        except (OSError, ValueError, RecursionError) as exc:   # ValueError: not JSON, or not UTF-8
            raise ToolError(f"cannot read tool {path}: {exc}") from None
        return cls.from_dict(data, str(path))

    @classmethod
    def from_dict(cls, data, where: str = "tool") -> NeedleTool:
        """The tool of a JSON object (the module docstring's format); ToolError naming ``where``."""
        if not isinstance(data, dict):
            raise ToolError(f"{where}: a tool is a JSON object, not {type(data).__name__}")
        unknown = sorted(set(data) - set(_FIELDS))
        if unknown:
            raise ToolError(f"{where}: unknown field {unknown[0]!r} (a tool has {', '.join(_FIELDS)})")
        for key in ("name", "tip_mm", "axis"):
            if key not in data:
                raise ToolError(f"{where}: field {key!r} is missing")
        name, description = data["name"], data.get("description", "")
        if not isinstance(name, str) or not name:
            raise ToolError(f"{where}: name is {str(name)[:40]!r}, not a non-empty string")
        if not isinstance(description, str):
            raise ToolError(f"{where}: description is {str(description)[:40]!r}, not a string")
        tip = _vector(data["tip_mm"], f"{where}: tip_mm")
        if math.hypot(*tip) > MAX_TIP_DISTANCE_MM:
            raise ToolError(f"{where}: tip_mm lies {math.hypot(*tip):.4g} mm from the fiducial's origin, "
                            f"beyond {MAX_TIP_DISTANCE_MM:g} mm")
        axis = _vector(data["axis"], f"{where}: axis")
        length = math.hypot(*axis)
        if length == 0.0:
            raise ToolError(f"{where}: axis is (0, 0, 0): it has no direction")
        return cls(name, tip, tuple(a / length for a in axis), description)

    def as_dict(self) -> dict:
        return {"name": self.name, "description": self.description, "tip_mm": list(self.tip_mm),
                "axis": list(self.axis)}


def _vector(value, what) -> tuple:
    # bool is an int to Python, not a coordinate to anyone
    if not isinstance(value, list) or len(value) != 3 or any(
            isinstance(v, bool) or not isinstance(v, (int, float)) for v in value):
        raise ToolError(f"{what} is {str(value)[:40]!r}, not 3 numbers")
    try:
        numbers = tuple(float(v) for v in value)
    except OverflowError:
        raise ToolError(f"{what} {str(value)[:40]} is out of range") from None
    if not all(math.isfinite(v) for v in numbers):
        raise ToolError(f"{what} is {list(numbers)}, not finite")
    return numbers


def builtin_tools() -> list:
    return sorted(p.stem for p in TOOLS_DIR.glob("*.json"))
