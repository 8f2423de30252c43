"""`chic-track fiducial check NAME|FILE [--json]`: the model report of ``core.fiducial_check``, as
text a user reads (each figure with what it means) or, with ``--json``, its machine form."""
from __future__ import annotations

import json
import math
import sys

from ..core.errors import ModelError
from ..core.fiducial_check import check_model
from ..core.fiducial_model import FiducialModel


def add_subcommand(subparsers) -> None:
    p = subparsers.add_parser("fiducial", help="fiducial model tools",
                              description="Fiducial model tools; `chic-track fiducial check chic` reports a model.")
    sub = p.add_subparsers(dest="action")
    c = sub.add_parser("check", help="measurement range, spot separation, symmetries",
                       description="What a fiducial model can measure: the plane tilts it covers, how close "
                                   "its spots come, and the motions that map it onto itself.")
    c.add_argument("model", metavar="chic|zframe|FILE", help="a built-in model or a model JSON file")
    c.add_argument("--json", action="store_true", help="the report as one JSON object (docs/design.md §6)")
    c.set_defaults(func=run_check)


def run_check(args) -> int:
    try:
        model = FiducialModel.load(args.model)
    except ModelError as exc:
        print(f"chic-track fiducial check: {exc}", file=sys.stderr)
        return 2
    report = check_model(model).as_dict(model.names)
    if args.json:
        print(json.dumps(report))
    else:
        print("\n".join(report_lines(report, model.tube_diameter_mm)))
    return 0


def report_lines(report: dict, tube_diameter_mm: float) -> list:
    """The text report of ``ModelReport.as_dict``: each figure with its meaning."""
    sep = report["min_spot_separation_mm"]
    lines = [f"{report['name']}: {report['tubes']} tubes, {tube_diameter_mm:g} mm across",
             "measurement range (the planes that cut every tube within its length, whichever way they tilt):",
             f"  up to {report['max_tilt_mid_deg']:.1f}° from the frame's axis for a plane through its middle",
             f"  up to {report['max_tilt_central_35mm_deg']:.1f}° for every plane crossing the axis "
             "within the central 35 mm",
             f"smallest spot separation over that range: {sep:.2f} mm between two spot centres",
             (f"  more than a tube diameter ({tube_diameter_mm:g} mm): the spots stay apart" if sep > tube_diameter_mm
              else f"  less than a tube diameter ({tube_diameter_mm:g} mm): in some of those planes two spots "
                   "can merge into one")]
    if not report["symmetries"]:
        lines.append("no self-symmetry: every image fits one pose")
    for s in report["symmetries"]:
        lines.append(f"self-symmetry: a {s['angle_deg']:.0f}° turn about {axis_words(s['axis'])} "
                     "maps the frame onto itself")
        lines.append(f"  tubes trade places: {tube_cycles(s['tube_map'])}")
        lines.append("  so one image fits two poses; the symmetry hint decides (the image normal, --hint-ras, "
                     "or the previous pose while tracking)")
    return lines


def axis_words(axis) -> str:
    """A rotation axis in the fiducial frame F, as words: a coordinate axis, a line in the x-y
    plane by its angle from x, or the unit vector."""
    for name, unit in (("x", (1, 0, 0)), ("y", (0, 1, 0)), ("z", (0, 0, 1))):
        if abs(abs(sum(a * u for a, u in zip(axis, unit, strict=True))) - 1) < 1e-6:
            return f"F's {name} axis"
    if abs(axis[2]) < 1e-6:
        angle = math.degrees(math.atan2(axis[1], axis[0])) % 180
        return f"the line at {angle:.0f}°/{angle + 180:.0f}° in F's x-y plane"
    return "the axis ({:.3f}, {:.3f}, {:.3f}) in F".format(*axis)


def tube_cycles(tube_map: dict) -> str:
    """``{"R0": "R3", "R3": "R0", "B2": "B2"}`` as ``R0 <-> R3; B2 stays``."""
    seen, cycles, fixed = set(), [], []
    for start in tube_map:
        if start in seen:
            continue
        cycle, name = [], start
        while name not in seen:
            seen.add(name)
            cycle.append(name)
            name = tube_map[name]
        if len(cycle) == 1:
            fixed.append(cycle[0])
        else:
            cycles.append(" <-> ".join(cycle) if len(cycle) == 2 else " -> ".join(cycle + cycle[:1]))
    return ", ".join(cycles) + (f"; {' '.join(fixed)} {'stays' if len(fixed) == 1 else 'stay'}" if fixed else "")
