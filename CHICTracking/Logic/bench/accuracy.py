"""`chic-track bench --out DIR`: accuracy, robustness and speed of both methods on simulated
slices (thesis §5.3.2 groups, the 25-group protocol of Table 6-2, docs/design.md §4 harder conditions),
the Cramér–Rao bound of the same images, the precision gate at a target point against the
axis/spin gate on the harder conditions, per-stage timings, plots, and the Z-frame real images.

Every noise draw is registered by both methods from the same image. Errors are estimate − truth
in the thesis parameters (mm, degrees; angles wrapped), plus the angle between the estimated and
true axes ("axis"). Direction is undefined at zero tilt and left out of its statistics there.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from ..core.crlb import pose_crlb
from ..core.fiducial_model import FiducialModel
from ..core.image_io import SliceImage
from ..core.registration import MAX_TARGET_ERROR_MM, TARGET_TOLERANCE_MM, Registrar, precision_verdict
from ..core.simulate import SimulationOptions, add_rician_noise, render_slice, standard_geometry
from ..core.target_error import PointFrame, TargetPoint, point_error
from ..core.thesis_parameters import pose_from_thesis_parameters, thesis_parameters, wrap_deg
from ..core.transforms import angle_between_deg, invert_rigid, rotation_angle_deg
from .zframe_reference import zframe_report

PARAMS = ("x0", "y0", "depth", "twist", "elevation", "direction")
CENTRE = (40.0, 40.0)
TILTS_25 = (0, 10, 20, 30, 40)
TWISTS_25 = (0, 5, 10, 15, 20)


def _errors(est, truth, geom):
    te, tt = thesis_parameters(est, geom), thesis_parameters(truth, geom)
    return {"x0": te.centre_mm[0] - tt.centre_mm[0], "y0": te.centre_mm[1] - tt.centre_mm[1],
            "depth": te.depth_mm - tt.depth_mm, "twist": float(wrap_deg(te.twist_deg - tt.twist_deg)),
            "elevation": te.elevation_deg - tt.elevation_deg,
            "direction": float(wrap_deg(te.direction_deg - tt.direction_deg)) if tt.elevation_deg > 0.5 else np.nan,
            "axis": angle_between_deg(est[:3, 2], truth[:3, 2]),
            "translation": float(np.linalg.norm((invert_rigid(truth) @ est)[:3, 3])),
            "rotation": rotation_angle_deg(invert_rigid(truth) @ est)}


def _run_set(poses, registrars, draws, rng, step):
    """Register ``draws`` noisy standard slices of every (label, pose) with every registrar."""
    geom = standard_geometry()
    options = SimulationOptions()
    rows = []
    for label, params in poses:
        depth, elevation, direction, twist = params
        truth = pose_from_thesis_parameters(depth, elevation, direction, twist, CENTRE, geom)
        clean = render_slice("chic", truth, geom, options, rng)
        bound = pose_crlb("chic", truth, geom, options)
        for _ in range(draws):
            image = SliceImage(add_rician_noise(clean, options.sigma, rng), geom, "bench")
            for name, reg in registrars.items():
                r = reg.register(image)
                row = {"label": label, "params": params, "method": name, "ok": r.ok, "reason": r.reason,
                       "timings": r.timings_ms, "crlb": bound}
                if r.ok:
                    row.update(_errors(r.fiducial_to_scanner, truth, geom))
                rows.append(row)
            step()
    return rows


def _stats(rows, key):
    v = np.array([r[key] for r in rows if r["ok"] and np.isfinite(r.get(key, np.nan))])
    if not len(v):
        return {"mean": np.nan, "sd": np.nan, "rms": np.nan, "n": 0}
    return {"mean": float(v.mean()), "sd": float(v.std(ddof=1)) if len(v) > 1 else 0.0,
            "rms": float(np.sqrt(np.mean(v ** 2))), "n": int(len(v))}


CRLB_KEY = {"x0": "centre_x_mm", "y0": "centre_y_mm", "depth": "depth_mm", "twist": "twist_deg",
            "elevation": "elevation_deg", "direction": "direction_deg", "axis": "axis_deg"}


def _crlb_rms(rows, key):
    b = [r["crlb"][CRLB_KEY[key]] for r in rows if r["ok"] and r["crlb"] and np.isfinite(r.get(key, np.nan))]
    return float(np.sqrt(np.mean(np.square(b)))) if b else np.nan


def _table(title, rows, methods):
    lines = [title, f"{'':10}{'':8}{'mean':>9}{'SD':>9}{'RMS':>9}{'CRLB':>9}{'RMS/CRLB':>9}{'n':>6}"]
    summary: dict[str, dict] = {}
    for m in methods:
        mr = [r for r in rows if r["method"] == m]
        summary[m] = {}
        for key in PARAMS + ("axis",):
            s = _stats(mr, key)
            s["crlb"] = _crlb_rms(mr, key)
            s["ratio"] = s["rms"] / s["crlb"] if s["crlb"] and np.isfinite(s["crlb"]) else np.nan
            summary[m][key] = s
            unit = "mm" if key in ("x0", "y0", "depth") else "deg"
            lines.append(f"{m:10}{key + ' ' + unit:14}{s['mean']:9.4f}{s['sd']:9.4f}{s['rms']:9.4f}{s['crlb']:9.4f}"
                         f"{s['ratio']:9.2f}{s['n']:6d}")
        ok = sum(r["ok"] for r in mr)
        lines.append(f"{m:10}registered {ok}/{len(mr)}")
    return "\n".join(lines), summary


def _timing(registrars, shape, n, rng):
    """Per-stage times of single-slice registration (both methods) and of tracking (model method,
    each slice given the previous one's pose) on a slowly moving fiducial."""
    geom = standard_geometry(shape)
    opts = SimulationOptions(shape=shape)
    centre = (0.5 * 0.5 * (shape[1] - 1), 0.5 * 0.5 * (shape[0] - 1))
    images = []
    start = rng.uniform([-10, 0, 0, -90], [10, 40, 360, 90])
    for k in range(n):
        params = start + k * np.array([0.1, 0.2, 0.5, 0.3])
        depth, elevation, direction, twist = params
        p = pose_from_thesis_parameters(depth, elevation, direction, twist, centre, geom)
        images.append(SliceImage(add_rician_noise(render_slice("chic", p, geom, opts, rng), opts.sigma, rng), geom))
    out = {}
    runs = [(name, reg, False) for name, reg in registrars.items()] + [("tracking", registrars["model"], True)]
    for name, reg, track in runs:
        reg.register(images[0])
        stages: dict[str, list[float]] = {"detection": [], "classification": [], "pose": [], "total": []}
        previous = None
        for im in images:
            r = reg.register(im, previous=previous if track else None)
            previous = r.fiducial_to_scanner if r.ok else None
            for st in stages:
                stages[st].append(r.timings_ms.get(st, np.nan))
        out[name] = {st: {"median_ms": float(np.nanmedian(v)), "p95_ms": float(np.nanpercentile(v, 95))}
                     for st, v in stages.items()}
    return out


HARDER_CONDITIONS = ("sigma 100", "gain 55-100%", "bubbles", "missing spot", "blobs", "oblique plane", "256x256",
                     "all combined")


@dataclass(frozen=True)
class HarderImage:
    """One slice of the harder conditions: its ``condition``, the ``image``, the true
    FiducialToScanner ``truth`` (RAS, mm) and the slice's ``geometry`` (IJKToRAS)."""
    condition: str
    image: SliceImage
    truth: np.ndarray
    geometry: np.ndarray


def harder_images(n_total, rng):
    """`n_total` random poses split evenly over the harder conditions (docs/design.md §4), in the
    order of HARDER_CONDITIONS: a generator of :class:`HarderImage`."""
    model = FiducialModel.load("chic")
    per = max(n_total // len(HARDER_CONDITIONS), 1)
    for cond in HARDER_CONDITIONS:
        for _ in range(per):
            allc = cond == "all combined"
            shape = (256, 256) if cond == "256x256" or allc else (160, 160)
            rot = (Rotation.from_euler("xyz", rng.uniform(-40, 40, 3), degrees=True).as_matrix()
                   if cond == "oblique plane" or allc else None)
            geom = standard_geometry(shape, rotation=rot)
            opts = SimulationOptions.harder(model, rng, shape=shape) if allc else SimulationOptions(shape=shape)
            if cond == "sigma 100":
                opts.sigma = 100.0
            if cond == "gain 55-100%":
                opts.tube_gain = {n: float(g)
                                  for n, g in zip(model.names, rng.uniform(0.55, 1.0, len(model.names)), strict=True)}
            if cond == "bubbles":
                opts.bubbles = 3
            if cond == "blobs":
                opts.blobs = 2
            if cond == "missing spot" or allc:
                opts.missing = (str(rng.choice(model.names)),)
            centre = (rng.uniform(20, 0.5 * shape[1] - 20), rng.uniform(20, 0.5 * shape[0] - 20))
            truth = pose_from_thesis_parameters(rng.uniform(-15, 15), rng.uniform(0, 30), rng.uniform(0, 360),
                                                rng.uniform(-180, 180), centre, geom)
            image = SliceImage(add_rician_noise(render_slice(model, truth, geom, opts, rng), opts.sigma, rng), geom)
            yield HarderImage(cond, image, truth, geom)


def harder_conditions(registrars, n_total, rng, step=lambda: None) -> dict:
    """Registration rate and worst accepted error per harder condition (and all combined), over
    `n_total` random poses split evenly: {condition: {method: {n, ok, bad_ok (accepted yet off by more
    than 1 mm or 2 deg), max_t (mm), max_r (deg), reasons}}}."""
    out: dict[str, dict[str, dict[str, Any]]] = {
        cond: {m: {"n": 0, "ok": 0, "bad_ok": 0, "max_t": 0.0, "max_r": 0.0, "reasons": {}} for m in registrars}
        for cond in HARDER_CONDITIONS}
    for shot in harder_images(n_total, rng):
        for m, reg in registrars.items():
            r = reg.register(shot.image)
            h = out[shot.condition][m]
            h["n"] += 1
            if r.ok:
                h["ok"] += 1
                e = _errors(r.fiducial_to_scanner, shot.truth, shot.geometry)
                h["max_t"] = max(h["max_t"], e["translation"])
                h["max_r"] = max(h["max_r"], e["rotation"])
                h["bad_ok"] += e["translation"] > 1.0 or e["rotation"] > 2.0
            else:
                key = r.reason.split(":")[0].split("(")[0].strip()
                h["reasons"][key] = h["reasons"].get(key, 0) + 1
        step()
    return out


TARGET_LEVER_ARMS_MM = (20.0, 80.0, 120.0)


def target_gates(n_total, rng, step=lambda: None, lever_arms_mm=TARGET_LEVER_ARMS_MM) -> dict:
    """The precision gate at a target point against the axis/spin gate, on the harder conditions
    (model method): each slice is registered once without a precision limit at the point, then
    judged by ``precision_verdict`` with no point (the axis and spin standard errors) and with a
    point on F's axis ``lever_arms_mm`` from its origin (the default ``MAX_TARGET_ERROR_MM``).
    Returns {"all" | "all combined": {gate: {n, ok, wrong (accepted yet off by more than 1 mm or
    2 deg), off_mm ({lever arm: accepted yet more than TARGET_TOLERANCE_MM off at that point})}}},
    the gates named "axis/spin" and "point L mm"."""
    points = {arm: TargetPoint((0.0, 0.0, float(arm)), PointFrame.FIDUCIAL) for arm in lever_arms_mm}
    gates = ["axis/spin"] + [f"point {arm:g} mm" for arm in lever_arms_mm]
    out: dict[str, dict[str, dict[str, Any]]] = {
        part: {g: {"n": 0, "ok": 0, "wrong": 0, "off_mm": {arm: 0 for arm in lever_arms_mm}} for g in gates}
        for part in ("all", "all combined")}
    registrar = Registrar("chic", max_target_error_mm=math.inf)
    for shot in harder_images(n_total, rng):
        r = registrar.register(shot.image, target=points[lever_arms_mm[0]])
        parts = ("all", "all combined") if shot.condition == "all combined" else ("all",)
        for part in parts:
            for g in gates:
                out[part][g]["n"] += 1
        step()
        if not r.ok:
            continue
        e = _errors(r.fiducial_to_scanner, shot.truth, shot.geometry)
        wrong = e["translation"] > 1.0 or e["rotation"] > 2.0
        off = {arm: float(np.linalg.norm((r.fiducial_to_scanner - shot.truth)[:3] @ np.r_[p.position_mm, 1.0]))
               for arm, p in points.items()}
        assert r.standard_errors is not None   # an accepted result has its standard errors
        verdicts = {"axis/spin": precision_verdict(r.standard_errors, None)}
        for arm, p in points.items():
            verdicts[f"point {arm:g} mm"] = precision_verdict(r.standard_errors,
                                                              point_error(r.fiducial_to_scanner, r.covariance, p))
        for part in parts:
            for g, verdict in verdicts.items():
                if verdict.ok:
                    h = out[part][g]
                    h["ok"] += 1
                    h["wrong"] += wrong
                    for arm in lever_arms_mm:
                        h["off_mm"][arm] += off[arm] > TARGET_TOLERANCE_MM
    return out


def _plots(rows, out: Path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(2, 3, figsize=(14, 8))
    for ax, (key, xi, xlabel) in zip(axes.ravel(), [("axis", 1, "tilt (deg)"), ("depth", 1, "tilt (deg)"),
                                                      ("twist", 3, "twist (deg)"), ("elevation", 1, "tilt (deg)"),
                                                      ("depth", 0, "depth (mm)"), ("direction", 1, "tilt (deg)")],
                                     strict=True):
        for m, mk in (("model", "o"), ("thesis", "x")):
            pts = [(r["params"][xi], r[key]) for r in rows
                   if r["method"] == m and r["ok"] and np.isfinite(r.get(key, np.nan))]
            if pts:
                x, y = np.array(pts).T
                ax.plot(x + (0.3 if m == "thesis" else -0.3), y, mk, ms=3, alpha=0.5, label=m)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(f"{key} error ({'mm' if key == 'depth' else 'deg'})")
        ax.axhline(0, color="k", lw=0.5)
        ax.legend()
    fig.suptitle("25-group protocol: errors against tilt, twist and depth (cf. thesis Figs 6-4 to 6-8)")
    fig.tight_layout()
    fig.savefig(out / "errors_25_groups.png", dpi=90)
    plt.close(fig)


SECTIONS = ("thesis-groups", "protocol", "harder", "target", "timing", "zframe")


@dataclass(frozen=True)
class BenchOptions:
    """What `run_bench` measures: ``draws`` noise draws per pose, ``depths`` slices per 25-protocol
    group (2 mm apart), ``harder`` random poses over the eight harder conditions, ``timing_images``
    slices per timing run, the ``sections`` to run (default all) and the random ``seed``."""
    draws: int = 6
    depths: int = 10
    harder: int = 400
    timing_images: int = 40
    sections: tuple = SECTIONS
    seed: int = 7

    @classmethod
    def quick(cls, **overrides) -> BenchOptions:
        """A small run: 2 draws, 3 depths, 80 harder poses, 10 timing slices."""
        return cls(**{"draws": 2, "depths": 3, "harder": 80, "timing_images": 10, **overrides})


@dataclass(frozen=True)
class BenchReport:
    """``text``: the tables as printed; ``data``: the figures of bench.json."""
    text: str
    data: dict


def run_bench(options: BenchOptions, out_dir, progress=None) -> BenchReport:
    """Run ``options.sections``; write bench.txt, bench.json and the plots to ``out_dir``.

    ``progress(done, total)`` is called after every registered image of the counted sections."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sections = options.sections
    rng = np.random.default_rng(options.seed)
    registrars = {m: Registrar("chic", m) for m in ("model", "thesis")}
    report: dict[str, Any] = {"draws": options.draws}
    text = []

    thesis_groups = ([(f"normal {d} mm from end", (-25 + d, 0, 0, 0)) for d in (5, 10, 20, 30, 40)]
                     + [(f"30° tilt {d} mm from end", (-25 + d, 30, 0, 0)) for d in (10, 20, 30, 40)]
                     + [(f"tilt {a}°", (0, a, 0, 0)) for a in (15, 30, 45, 60)]
                     + [(f"twist {t}°", (0, 0, 0, t)) for t in (15, 30, 45, 60, 90)])
    depths = np.arange(options.depths) * 2.0 - (options.depths - 1)
    protocol = [(f"twist {tw} tilt {ti} depth {d:g}", (float(d), ti, ti, tw))
                for tw in TWISTS_25 for ti in TILTS_25 for d in depths]
    n_total = (("thesis-groups" in sections) * len(thesis_groups)
               + ("protocol" in sections) * len(protocol)) * options.draws \
        + (("harder" in sections) + ("target" in sections)) * len(HARDER_CONDITIONS) \
        * max(options.harder // len(HARDER_CONDITIONS), 1)
    done = 0

    def step():
        nonlocal done
        done += 1
        if progress is not None:
            progress(done, n_total)

    if "thesis-groups" in sections:
        rows = _run_set(thesis_groups, registrars, options.draws, rng, step)
        t, s = _table("Thesis §5.3.2 simulation groups (normal sections 5-40 mm from the end, 30° tilted, "
                      "tilts 15-60°, twists 15-90°)",
                      rows, registrars)
        text.append(t)
        report["thesis_groups"] = s
        report["thesis_groups_refusals"] = [(r["label"], r["method"], r["reason"]) for r in rows if not r["ok"]]

    if "protocol" in sections:
        rows25 = _run_set(protocol, registrars, options.draws, rng, step)
        t, s = _table("25-group protocol (Table 6-2: twist 0-20° x tilt 0-40°, 2 mm depth steps), Table 6-3 form",
                      rows25, registrars)
        text.append(t)
        report["protocol_25"] = s
        per_tilt = {}
        lines = ["Axis direction RMS by tilt (model method) vs CRLB; target <= 0.5/0.3/0.2/0.15/0.1 deg"]
        for ti in TILTS_25:
            sub = [r for r in rows25 if r["method"] == "model" and r["params"][1] == ti]
            st = _stats(sub, "axis")
            bound = _crlb_rms(sub, "axis")
            per_tilt[ti] = {"rms_deg": st["rms"], "crlb_deg": bound}
            lines.append(f"  tilt {ti:2d}°: axis RMS {st['rms']:.3f}°  CRLB {bound:.3f}°  "
                         f"ratio {st['rms'] / bound:.2f}")
        text.append("\n".join(lines))
        report["axis_by_tilt"] = per_tilt
        _plots(rows25, out)

    if "harder" in sections:
        hard = harder_conditions(registrars, options.harder, rng, step)
        lines = ["Harder conditions (docs/design.md §4), each alone and all together; "
                 "random poses in the central range",
                 f"  {'condition':16}{'method':8}{'registered':>12}{'ok but >1 mm/2°':>17}{'max err among ok':>20}"]
        for cond, per in hard.items():
            for m, h in per.items():
                lines.append(f"  {cond:16}{m:8}{h['ok']:5d}/{h['n']:<3d}{100 * h['ok'] / max(h['n'], 1):5.1f}%"
                             f"{h['bad_ok']:12d}"
                             f"{h['max_t']:11.3f} mm {h['max_r']:5.2f}°")
            top = sorted(per["model"]["reasons"].items(), key=lambda kv: -kv[1])[:3]
            if top:
                lines.append("      model refusals: " + "; ".join(f"{n}x {r}" for r, n in top))
        text.append("\n".join(lines))
        report["harder"] = hard

    if "target" in sections:
        gates = target_gates(options.harder, rng, step)
        arms = "/".join(f"{a:g}" for a in TARGET_LEVER_ARMS_MM)
        lines = [f"Precision gate at a target point on F's axis (<= {MAX_TARGET_ERROR_MM:g} mm 1σ) "
                 "against the axis/spin "
                 f"gate (<= 0.6°), harder conditions (model method)",
                 f"  {'':14}{'gate':14}{'accepted':>10}{'ok but >1 mm/2°':>17}   "
                 f">{TARGET_TOLERANCE_MM:g} mm off at {arms} mm"]
        for part, per in gates.items():
            for g, h in per.items():
                lines.append(f"  {part:14}{g:14}{h['ok']:5d}/{h['n']:<4d}{h['wrong']:13d}   "
                             + "/".join(str(h["off_mm"][a]) for a in TARGET_LEVER_ARMS_MM))
        text.append("\n".join(lines))
        report["target"] = gates

    if "timing" in sections:
        timing = {f"{s[0]}x{s[1]}": _timing(registrars, s, options.timing_images, rng)
                  for s in ((160, 160), (256, 256))}
        lines = ["Time per slice (ms, median / p95) on this machine; "
                 "'tracking' = the model method given the previous pose"]
        for size, per in timing.items():
            for m, st in per.items():
                lines.append(f"  {size} {m:8} "
                             + "  ".join(f"{k} {v['median_ms']:.1f}/{v['p95_ms']:.1f}" for k, v in st.items()))
        text.append("\n".join(lines))
        report["timing"] = timing

    if "zframe" in sections:
        z = zframe_report()
        text.append(z["text"])
        report["zframe"] = {k: v for k, v in z.items() if k != "text"}

    full = "\n\n".join(text)
    (out / "bench.txt").write_text(full + "\n")
    (out / "bench.json").write_text(json.dumps(report, indent=1, default=float))
    return BenchReport(full, report)

