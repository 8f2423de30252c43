"""`chic-track simulate`: write simulated slices (DICOM or NRRD) and their truth JSON.

The fiducial pose is given by thesis parameters relative to the first slice; ``--slices N
--step MM`` stacks N parallel slices (a volume scan) along the slice normal; ``--plane`` and
``--plane-rotation`` set the scanner plane; ``--reslice VOLUME`` resamples an existing volume on
that plane instead of rendering (the thesis's reconstructed-image test).
A DICOM series is described after its options (``CHIC sim el 20 dir 30 tw 10``, see
``core.simulate.series_description``). The truth JSON goes beside the output, not into it
(``<folder>.truth.json`` for a DICOM folder, ``<name>.truth.json`` for NRRD), or to ``--truth PATH``:
a DICOM folder then holds DICOM files only, and a DICOM sender can be given the whole folder.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..core.errors import ImageError, ModelError
from ..core.fiducial_model import FiducialModel
from ..core.image_io import image_from_array, read_image, write_dicom_series, write_nrrd
from ..core.simulate import (
    SERIES_DESCRIPTION_CHARS,
    SimulationOptions,
    reslice,
    series_description,
    simulate_slice,
    standard_geometry,
    truth_record,
)
from ..core.thesis_parameters import pose_from_thesis_parameters

PLANES = {"axial": np.eye(3),
          "coronal": Rotation.from_euler("x", 90, degrees=True).as_matrix(),
          "sagittal": Rotation.from_euler("y", 90, degrees=True).as_matrix()
          @ Rotation.from_euler("x", 90, degrees=True).as_matrix()}


def add_subcommand(subparsers) -> None:
    p = subparsers.add_parser("simulate", help="render simulated slices with a truth JSON")
    p.add_argument("--out", required=True, help="output folder (DICOM) or .nrrd file")
    p.add_argument("--truth", metavar="PATH",
                   help="the truth JSON (default: beside --out, <folder>.truth.json or <name>.truth.json)")
    p.add_argument("--format", choices=("dicom", "nrrd"), default=None, help="default: from --out")
    p.add_argument("--fiducial", default="chic")
    p.add_argument("--depth", type=float, default=0.0, help="mm, first slice")
    p.add_argument("--elevation", type=float, default=0.0, help="degrees")
    p.add_argument("--direction", type=float, default=0.0, help="degrees")
    p.add_argument("--twist", type=float, default=0.0, help="degrees")
    p.add_argument("--centre", type=float, nargs=2, default=None, metavar=("X", "Y"),
                   help="mm from the image origin (default: image centre)")
    p.add_argument("--slices", type=int, default=1)
    p.add_argument("--step", type=float, default=2.0, help="mm between slices")
    p.add_argument("--shape", type=int, nargs=2, default=(160, 160), metavar=("ROWS", "COLS"))
    p.add_argument("--pixel", type=float, default=0.5, help="mm")
    p.add_argument("--slab", type=float, default=2.0, help="slice thickness, mm")
    p.add_argument("--sigma", type=float, default=SimulationOptions.sigma, help="Rician noise σ (signal 1000)")
    p.add_argument("--harder", action="store_true",
                   help="docs/design.md §4 harder conditions (σ 100, gains, bubbles, blobs)")
    p.add_argument("--bubbles", type=int, default=None)
    p.add_argument("--blobs", type=int, default=None)
    p.add_argument("--missing", nargs="*", default=(), help="tube names with no signal")
    p.add_argument("--plane", choices=sorted(PLANES), default="axial")
    p.add_argument("--plane-rotation", type=float, nargs=3, default=(0, 0, 0), metavar=("RX", "RY", "RZ"),
                   help="extra scanner-plane rotation, degrees (xyz Euler)")
    p.add_argument("--multiframe", action="store_true", help="one Enhanced MR file instead of one file per slice")
    p.add_argument("--reslice", help="resample this volume on the plane instead of rendering")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=run)


def run(args) -> int:
    out = Path(args.out)
    fmt = args.format or ("nrrd" if out.suffix in (".nrrd", ".nhdr") else "dicom")
    try:
        model = FiducialModel.load(args.fiducial)
    except ModelError as exc:
        print(f"chic-track simulate: {exc}", file=sys.stderr)
        return 2
    rng = np.random.default_rng(args.seed)
    rot = Rotation.from_euler("xyz", args.plane_rotation, degrees=True).as_matrix() @ PLANES[args.plane]
    shape = tuple(args.shape)
    geom0 = standard_geometry(shape, args.pixel, args.slab, rotation=rot)
    centre = args.centre or (args.pixel * (shape[1] - 1) / 2, args.pixel * (shape[0] - 1) / 2)
    pose = pose_from_thesis_parameters(args.depth, args.elevation, args.direction, args.twist, centre, geom0)
    opts = (SimulationOptions.harder(model, rng, shape=shape) if args.harder
            else SimulationOptions(shape=shape, sigma=args.sigma))
    if args.bubbles is not None:
        opts.bubbles = args.bubbles
    if args.blobs is not None:
        opts.blobs = args.blobs
    opts.missing = tuple(args.missing)
    normal = geom0[:3, 2] / np.linalg.norm(geom0[:3, 2])
    slices, truths = [], []
    source = None
    if args.reslice:
        try:
            source = read_image(args.reslice)
        except ImageError as exc:
            print(f"chic-track simulate: {exc}", file=sys.stderr)
            return 2
    for k in range(args.slices):
        g = geom0.copy()
        g[:3, 3] += normal * args.step * k
        if source is not None:
            slices.append(reslice(source, g, shape))
        else:
            slices.append(simulate_slice(model, pose, g, opts, rng))
            truths.append(dict(truth_record(model, pose, g, opts), slice=k))
    if fmt == "nrrd":
        vol_geom = geom0.copy()
        vol_geom[:3, 2] = normal * (args.step if args.slices > 1 else args.slab)
        vol = image_from_array(np.stack([s.pixels for s in slices]) if args.slices > 1 else slices[0].pixels,
                               vol_geom, str(out), thickness_mm=args.slab)
        out.parent.mkdir(parents=True, exist_ok=True)
        write_nrrd(vol, out)
        truth_path = out.with_suffix(".truth.json")
    else:
        write_dicom_series(slices, out, multiframe=args.multiframe, description=_description(args, model))
        truth_path = out.with_name(out.name + ".truth.json")
    if args.truth:
        truth_path = Path(args.truth)
    if truths:
        truth_path.parent.mkdir(parents=True, exist_ok=True)
        truth_path.write_text(json.dumps(truths, indent=1))
    print(f"wrote {len(slices)} slice(s) to {out}" + (f" and truth to {truth_path}" if truths else ""))
    return 0


def _description(args, model) -> str:
    """The series' SeriesDescription: the pose it was simulated at, then the plane, noise, defects
    and seed where they are not the standard slice's."""
    plane = [] if args.plane == "axial" else [args.plane]
    if any(args.plane_rotation):
        plane.append("rot " + " ".join(f"{v:g}" for v in args.plane_rotation))
    if args.reslice:
        return " ".join([Path(args.reslice).name, "resliced", *plane])[:SERIES_DESCRIPTION_CHARS]
    notes = list(plane)
    if args.harder:
        notes.append("harder")
    elif args.sigma != SimulationOptions.sigma:
        notes.append(f"sigma {args.sigma:g}")
    notes += [f"{name} {value}" for name, value in (("bubbles", args.bubbles), ("blobs", args.blobs))
              if value is not None]
    if args.missing:
        notes.append("no " + " ".join(args.missing))
    if args.seed:
        notes.append(f"seed {args.seed}")
    return series_description(model.name, args.elevation, args.direction, args.twist, args.depth, notes)
