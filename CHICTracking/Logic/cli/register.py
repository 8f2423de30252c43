"""`chic-track register PATH… [--fiducial chic|zframe|FILE] [--method model|thesis]
[--target-fiducial X Y Z | --target-ras R A S] [--max-target-error-mm MM] [--json]`
(docs/design.md §6): every slice of every input registered on its own; a file that cannot be read
is reported on its own line and the rest is registered."""
from __future__ import annotations

import json
import sys
import warnings

from ..core.errors import ModelError
from ..core.fiducial_model import FiducialModel
from ..core.image_io import PixelBox, scan_images
from ..core.kernel_cache import notify_first_compile
from ..core.registration import Registrar, RegistrationResult
from .arguments import add_target_point_arguments, target_point_from_arguments
from .progress import Progress, say_compiling

DESCRIPTION = ("Register every slice of every input on its own. Exit 0 when every slice registered; 1 when "
               "a slice was refused or a file could not be read (the rest is registered); 2 for a usage "
               "error or when nothing at all could be read.")


def add_subcommand(subparsers) -> None:
    p = subparsers.add_parser("register", help="register every slice of DICOM/NRRD inputs", description=DESCRIPTION)
    p.add_argument("paths", nargs="+", metavar="PATH", help="DICOM file, DICOM folder or NRRD volume")
    p.add_argument("--fiducial", default="chic", metavar="chic|zframe|FILE",
                   help="fiducial model: a built-in or a model JSON file")
    p.add_argument("--method", choices=("model", "thesis"), default="model")
    p.add_argument("--roi", type=int, nargs=4, metavar=("I0", "J0", "I1", "J1"),
                   help="pixel box to search: columns I0..I1-1, rows J0..J1-1 (default: the whole slice)")
    p.add_argument("--hint-ras", type=float, nargs=3, metavar=("R", "A", "S"),
                   help="the symmetry hint of a lone slice: a RAS direction the frame's axis hint points along "
                        "(default: the image normal)")
    add_target_point_arguments(p, "none: the axis and spin standard errors decide")
    p.add_argument("--json", action="store_true", help="one JSON line per slice and per unreadable file")
    p.set_defaults(func=run)


def say(text: str) -> None:
    """A one-line note on stderr (the results go to stdout)."""
    print(f"chic-track register: {text}", file=sys.stderr, flush=True)


def run(args) -> int:
    roi = None
    if args.roi:
        i0, j0, i1, j1 = args.roi
        if min(args.roi) < 0 or i1 <= i0 or j1 <= j0:
            say(f"--roi {i0} {j0} {i1} {j1} holds no pixel: give I0 J0 I1 J1 with 0 <= I0 < I1 and 0 <= J0 < J1")
            return 2
        roi = PixelBox(i0=i0, j0=j0, i1=i1, j1=j1)
    if not args.max_target_error_mm > 0:
        say(f"--max-target-error-mm {args.max_target_error_mm:g}: give a positive length (mm)")
        return 2
    target = target_point_from_arguments(args)
    try:
        FiducialModel.load(args.fiducial)
    except ModelError as exc:
        say(str(exc))
        return 2
    inputs = []     # (path's volumes, their labels)
    unreadable = 0
    for path in args.paths:
        scan = scan_images(path)
        for bad in scan.unreadable:
            unreadable += 1
            if args.json:
                print(json.dumps({"source": bad.source, "slice": None, "ok": False,
                                  "error": f"cannot read: {bad.reason}"}), flush=True)
            else:
                print(f"{bad.source}: cannot read: {bad.reason}", flush=True)
        for note in scan.warnings:
            say(f"warning: {note}")
        inputs.append((scan.volumes, volume_labels(scan.volumes)))
    total = sum(v.num_slices for volumes, _ in inputs for v in volumes)
    if not total:
        return 2
    with notify_first_compile(lambda: say_compiling("register")):
        # warmed up without --roi: a box that misses the spots would leave the pose kernels cold
        Registrar(args.fiducial, args.method).warm_up()
        registrar = Registrar(args.fiducial, args.method, roi=roi, hint_ras=args.hint_ras,
                              max_target_error_mm=args.max_target_error_mm)
    bar = Progress("register", total)
    refused = 0
    for volumes, labels in inputs:
        for vol, label in zip(volumes, labels, strict=True):
            for image in vol.slices():
                with warnings.catch_warnings(record=True) as caught:
                    warnings.simplefilter("always")
                    try:
                        result = registrar.register(image, target=target)
                    except Exception as exc:   # a slice it cannot handle ends no run (as in `serve`)
                        result = RegistrationResult(False, f"registration error: {exc}", method=args.method,
                                                    fiducial=registrar.model.name)
                where = label + ("" if image.slice_index is None else f" slice {image.slice_index}")
                if result.ok:
                    # what went wrong on the way to a refusal needs no warning: the reason says it
                    for text in dict.fromkeys(" ".join(str(w.message).split()) for w in caught):
                        bar.line(f"chic-track register: warning: {where}: {text}", file=sys.stderr)
                refused += not result.ok
                bar.line(json.dumps(result_line(result, vol, image.slice_index)) if args.json
                         else f"{where}: {describe(result)}")
                bar.step()
    bar.close()
    return 1 if refused or unreadable else 0


def volume_labels(volumes) -> list:
    """How each volume of one input is named in text output: its source, and its series when the
    input holds more than one volume (a folder with two series: only DICOM folders hold several);
    a series split by orientation or size gets a stack number."""
    if len(volumes) < 2:
        return [v.source for v in volumes]
    labels = []
    for v in volumes:
        same = [w for w in volumes if w.series.uid == v.series.uid]
        stack = f" stack {same.index(v) + 1}" if len(same) > 1 else ""
        labels.append(f"{v.source} [{v.series.label()}{stack}]")
    return labels


def result_line(result, volume, slice_index) -> dict:
    """The `--json` line of one slice: the result's fields, after its source the DICOM series
    (null for NRRD)."""
    line = result.as_dict(volume.source, slice_index)
    series = volume.series
    head = {"source": line.pop("source"),
            "series_instance_uid": series.uid if series else None,
            "series_number": series.number if series else None,
            "series_description": series.description if series else None}
    return {**head, **line}


def describe(result) -> str:
    if not result.ok:
        return f"refused: {result.reason}"
    t = result.thesis
    text = (f"ok, {result.spots} spots, rms {result.rms_residual_mm:.3f} mm, depth {t.depth_mm:.2f} mm, "
            f"elevation {t.elevation_deg:.2f}°, direction {t.direction_deg:.2f}°, twist {t.twist_deg:.2f}°")
    if result.target_error is not None:
        text += f", predicted error at the target {result.target_error.rms_mm:.2f} mm"
    return text
