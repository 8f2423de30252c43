"""`chic-track demo` (registration only): simulate a few standard slices at known poses, register
them with both methods and print truth beside the estimates."""
from __future__ import annotations

import numpy as np

from .registration import Registrar
from .simulate import SimulationOptions, simulate_slice, standard_geometry
from .thesis_parameters import pose_from_thesis_parameters, thesis_parameters
from .transforms import invert_rigid, rotation_angle_deg

DEMO_POSES = [(0, 0, 0, 0), (8, 20, 30, 10), (-6, 30, 135, -20), (12, 40, 250, 45), (-15, 10, 60, 5)]


def add_subcommand(subparsers) -> None:
    p = subparsers.add_parser("demo", help="simulate slices, register them, print truth beside estimate")
    p.add_argument("--seed", type=int, default=1)
    p.set_defaults(func=run)


def run(args) -> int:
    rng = np.random.default_rng(args.seed)
    geom = standard_geometry()
    registrars = {m: Registrar("chic", m) for m in ("model", "thesis")}
    print("standard slice: 160x160 px of 0.5 mm, 2 mm slab, SNR 20 (DESIGN §4)")
    print(f"{'truth depth/elev/dir/twist':>30} | {'method':6} | {'estimate depth/elev/dir/twist':>32} | err mm  err deg  ms")
    failures = 0
    for depth, elev, direc, twist in DEMO_POSES:
        truth = pose_from_thesis_parameters(depth, elev, direc, twist, (40.0, 40.0), geom)
        image = simulate_slice("chic", truth, geom, SimulationOptions(), rng)
        for name, reg in registrars.items():
            r = reg.register(image)
            head = f"{depth:7.1f} {elev:6.1f} {direc:7.1f} {twist:7.1f}"
            if not r.ok:
                failures += 1
                print(f"{head:>30} | {name:6} | refused: {r.reason}")
                continue
            t = thesis_parameters(r.fiducial_to_scanner, geom)
            err = invert_rigid(truth) @ r.fiducial_to_scanner
            print(f"{head:>30} | {name:6} | {t.depth_mm:7.2f} {t.elevation_deg:6.2f} {t.direction_deg:8.2f} {t.twist_deg:7.2f}"
                  f"  | {np.linalg.norm(err[:3, 3]):6.3f} {rotation_angle_deg(err):7.3f} {r.timings_ms['total']:5.1f}")
    return 1 if failures else 0
