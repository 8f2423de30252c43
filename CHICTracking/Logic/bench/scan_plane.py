"""`chic-track bench-plane`: the scan plane fixed (off) or following the frame (transverse, best).

On `sim.plane_following.AxialTravel` (the frame travels 40 mm along its axis and tilts by 25°,
40 slices, one at a time through `serve`'s server and the scanner simulator), for each mode: the
share of slices with a published pose, the RMS error of the pose (mm, degrees) and of the target
point (TargetToScanner's origin, mm) against the truth, each next to its Cramér–Rao bound in the
planes that were imaged (RMS over the tracked slices of the 1-σ error).
"""
from __future__ import annotations

import sys

from ..sim.plane_following import PlaneRun, run_plane_following

MODES = ("off", "transverse", "best")


def _cell(value, digits=3) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def run_bench(slices: int = 40, travel_mm: float = 40.0, tilt_deg: float = 25.0, seed: int = 0,
              out=None) -> list[PlaneRun]:
    out = out or sys.stdout
    print(f"scan plane following: the frame travels {travel_mm:g} mm along its axis and tilts {tilt_deg:g} deg "
          f"over {slices} slices", file=out)
    print("| scan plane | tracked | pose RMS (mm) | CRLB (mm) | pose RMS (°) | CRLB (°) | target RMS (mm) | "
          "target CRLB (mm) |", file=out)
    print("|---|---|---|---|---|---|---|---|", file=out)
    runs = []
    for mode in MODES:
        run = run_plane_following(mode, slices=slices, travel_mm=travel_mm, tilt_deg=tilt_deg, predict=True, seed=seed)
        runs.append(run)
        cells = (run.rms_mm, run.crlb_mm, run.rms_deg, run.crlb_deg, run.target_rms_mm, run.target_crlb_mm)
        print(f"| `{mode}` | {run.tracked}/{run.slices} ({run.fraction:.0%}) | " + " | ".join(map(_cell, cells)) + " |",
              file=out, flush=True)
    return runs
