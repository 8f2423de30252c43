"""Registration core: round trips from known poses with seeded noise, refusals, ambiguities.

Tolerances come from the noise injected: the Cramér–Rao bound of each simulated image (σ = 50)
times 5, plus a small floor for what the straight-tube spot profile leaves out (0.01 mm, 0.05°).
"""
import numpy as np
import pytest

from CHICTracking.Logic.core.crlb import pose_crlb
from CHICTracking.Logic.core.errors import ImageError
from CHICTracking.Logic.core.fiducial_model import FiducialModel
from CHICTracking.Logic.core.image_io import SliceImage, image_from_array
from CHICTracking.Logic.core.pose_model import predict_spots, tilt_sign_partner
from CHICTracking.Logic.core.registration import Registrar
from CHICTracking.Logic.core.simulate import SimulationOptions, simulate_slice, spot_truth, standard_geometry
from CHICTracking.Logic.core.stage_timer import StageTimer
from CHICTracking.Logic.core.thesis_parameters import pose_from_thesis_parameters, thesis_parameters, wrap_deg
from CHICTracking.Logic.core.transforms import (
    angle_between_deg,
    exp_so3,
    invert_rigid,
    plane_to_scanner,
    pose_difference,
)

GEOM = standard_geometry()
CHIC_POSES = [(0, 0, 0, 0), (6, 10, 70, -20), (-8, 20, 150, 35), (4, 30, 250, 80), (-3, 40, 320, -120)]


@pytest.fixture(scope="module")
def registrars():
    return {m: Registrar("chic", m) for m in ("model", "thesis")}


# One draw of an error whose RMS is ratio x CRLB stays under SIGMAS x that in all but ~1e-4 of
# draws (per parameter, Gaussian). The ratios are the bench's RMS/CRLB (docs/benchmarks.md; `chic-track bench
# --sections protocol`, 1500 slices, with the bound of the spot centres, core.crlb).
SIGMAS = 4.0
MODEL_RATIO = {"depth_mm": 1.14, "centre": 1.08, "axis_deg": 1.06, "twist_deg": 1.29}
THESIS_RATIO = {"depth_mm": 1.55, "centre": 1.92, "axis_deg": 3.0, "twist_deg": 1.63}
# One spot missing, against the bound of the spots present (core.crlb leaves out the tubes
# SimulationOptions.missing names): RMS/CRLB of the model method over the 558 registered of 600
# seeded slices (one random tube missing; depth +-10 mm, tilt 0-30 deg, any direction and twist,
# centre 20-60 mm; sigma 50), each known to +-3 % (1/sqrt(2 x 558)). They are near the nine-spot
# ratios: what the lost spot costs is in the bound, not in a worse fit.
MISSING_RATIO = {"depth_mm": 1.14, "centre": 1.10, "axis_deg": 1.17, "twist_deg": 1.14}


def _check(result, truth, geom, bound, ratio=None, mm_floor=0.01, deg_floor=0.05):
    """Each error within SIGMAS x (its method's RMS/CRLB ratio) x its bound (+ a floor for the
    model's own sigma)."""
    ratio = {k: SIGMAS * v for k, v in (ratio or MODEL_RATIO).items()}
    assert result.ok, result.reason
    te, tt = thesis_parameters(result.fiducial_to_scanner, geom), thesis_parameters(truth, geom)
    assert abs(te.depth_mm - tt.depth_mm) < ratio["depth_mm"] * bound["depth_mm"] + mm_floor
    assert (np.hypot(*np.subtract(te.centre_mm, tt.centre_mm))
            < ratio["centre"] * np.hypot(bound["centre_x_mm"], bound["centre_y_mm"]) + mm_floor)
    assert angle_between_deg(result.fiducial_to_scanner[:3, 2], truth[:3, 2]) \
        < ratio["axis_deg"] * bound["axis_deg"] + deg_floor
    assert abs(wrap_deg(te.twist_deg - tt.twist_deg)) < ratio["twist_deg"] * bound["twist_deg"] + deg_floor


@pytest.mark.parametrize("params", CHIC_POSES)
def test_model_method_round_trip(registrars, params):
    rng = np.random.default_rng(hash(params) % 2 ** 32)
    truth = pose_from_thesis_parameters(*params, (40.0, 40.0), GEOM)
    image = simulate_slice("chic", truth, GEOM, SimulationOptions(), rng)
    result = registrars["model"].register(image)
    _check(result, truth, GEOM, pose_crlb("chic", truth, GEOM))
    assert result.spots == 9 and result.hint == "image normal"
    assert sorted(result.spot_tubes) == sorted(FiducialModel.load("chic").names)


def test_oblique_scanner_plane_and_256(registrars):
    from scipy.spatial.transform import Rotation
    geom = standard_geometry((256, 256), centre_ras=(12, -30, 40),
                             rotation=Rotation.from_euler("xyz", [25, -35, 60], degrees=True).as_matrix())
    truth = pose_from_thesis_parameters(3, 25, 200, 10, (50.0, 70.0), geom)
    opts = SimulationOptions(shape=(256, 256))
    image = simulate_slice("chic", truth, geom, opts, np.random.default_rng(5))
    _check(registrars["model"].register(image), truth, geom, pose_crlb("chic", truth, geom, opts))


def test_zframe_round_trip():
    geom = standard_geometry((200, 200))
    reg = Registrar("zframe", "model")
    opts = SimulationOptions(shape=(200, 200))
    for params in [(0, 0, 0, 10), (5, 12, 60, -15)]:
        truth = pose_from_thesis_parameters(*params, (50.0, 50.0), geom)
        image = simulate_slice("zframe", truth, geom, opts, np.random.default_rng(11))
        result = reg.register(image)
        # The z-frame's model floor (0.25 mm, for the real frame) dominates its spot weights, which
        # the bound of the simulated rods does not know: twice the CHIC ratios.
        _check(result, truth, geom, pose_crlb("zframe", truth, geom, opts),
               ratio={k: 2 * v for k, v in MODEL_RATIO.items()}, mm_floor=0.05, deg_floor=0.1)


@pytest.mark.parametrize("seed", [2, 3, 4])
def test_thesis_method_round_trip(registrars, seed):
    truth = pose_from_thesis_parameters(5, 30, 40, 10, (40.0, 40.0), GEOM)
    image = simulate_slice("chic", truth, GEOM, SimulationOptions(), np.random.default_rng(seed))
    _check(registrars["thesis"].register(image), truth, GEOM, pose_crlb("chic", truth, GEOM), ratio=THESIS_RATIO)


def test_thesis_closed_form_exact_on_true_spots():
    from CHICTracking.Logic.core.classification import classify_thesis
    from CHICTracking.Logic.core.pose_thesis import thesis_pose
    model = FiducialModel.load("chic")
    for params in [(5, 30, 40, 10), (-10, 20, 120, -30), (10, 40, 200, 15)]:
        truth = pose_from_thesis_parameters(*params, (40.0, 40.0), GEOM)
        spots = spot_truth(model, truth, GEOM)
        uv = np.array([spots[n] for n in model.names]) * 0.5
        labels = classify_thesis(model, uv)
        assert labels == {n: k for k, n in enumerate(model.names)}
        tp = thesis_pose(model, labels, uv)
        assert np.allclose(tp.helix_depths_mm, thesis_parameters(truth, GEOM).depth_mm, atol=1e-9)
        assert np.allclose(plane_to_scanner(GEOM) @ tp.fiducial_to_plane, truth, atol=1e-9)
        assert (tp.elevation_deg, tp.twist_deg) == pytest.approx((params[1], params[3]), abs=1e-9)


def test_reported_standard_errors_match_the_scatter(registrars):
    """Calibration: over 40 seeded noise draws of one pose, the RMS error of each parameter over
    the mean standard error the registration reported lies in 0.7-1.4 (an RMS over 40 draws is
    known to about 1/sqrt(80) = 11 %: the band is 3 of those either side). The precision gate
    (MAX_SE) trusts these errors, so they must be neither optimistic nor padded."""
    truth = pose_from_thesis_parameters(0, 20, 30, 0, (40.0, 40.0), GEOM)
    tt = thesis_parameters(truth, GEOM)
    keys = ("depth_mm", "twist_deg", "axis_deg")
    errors, reported = {k: [] for k in keys}, {k: [] for k in keys}
    for seed in range(40):
        r = registrars["model"].register(simulate_slice("chic", truth, GEOM, SimulationOptions(),
                                                        np.random.default_rng(1000 + seed)))
        assert r.ok, r.reason
        te = thesis_parameters(r.fiducial_to_scanner, GEOM)
        errors["depth_mm"].append(te.depth_mm - tt.depth_mm)
        errors["twist_deg"].append(wrap_deg(te.twist_deg - tt.twist_deg))
        # axis_deg is the whole angle between the axes, its standard error that angle's RMS
        errors["axis_deg"].append(angle_between_deg(r.fiducial_to_scanner[:3, 2], truth[:3, 2]))
        for k in reported:
            reported[k].append(r.standard_errors[k])
    for k in errors:
        ratio = np.sqrt(np.mean(np.square(errors[k]))) / np.mean(reported[k])
        assert 0.7 < ratio < 1.4, (k, ratio)


# ----------------------------------------------------------------------------- refusals
def _noise(shape=(160, 160), seed=0):
    rng = np.random.default_rng(seed)
    return SliceImage(np.hypot(40 + rng.normal(0, 50, shape), rng.normal(0, 50, shape)), GEOM)


def test_no_fiducial_is_refused(registrars):
    for reg in registrars.values():
        r = reg.register(_noise())
        assert not r.ok and r.fiducial_to_scanner is None
        assert "spots" in r.reason


def test_stage_times_go_to_the_innermost_stage_and_list_the_finished_ones():
    ticks = iter(range(100))
    timer = StageTimer(clock=lambda: next(ticks) / 1e3)     # a millisecond per reading
    with timer.stage("classification"):       # opened at 1
        with timer.stage("pose"):             # 2 .. 3: pose, not classification
            pass
    # classification: 1 .. 2 and 3 .. 4; pose listed only once it finishes at the top level
    assert timer.ms == {"classification": 2.0}
    with pytest.raises(RuntimeError), timer.stage("detection"):   # 5 .. 6, cut short: not listed
        raise RuntimeError
    with timer.stage("pose"):                 # 7 .. 8, with the nested 2 .. 3
        pass
    assert timer.total() == {"classification": 2.0, "pose": 2.0, "total": 9.0}
    r = Registrar("chic").register(_noise())
    assert not r.ok and set(r.timings_ms) == {"detection", "total"}     # refused before labelling


def test_four_spot_ring_is_refused(registrars):
    model = FiducialModel.load("chic")
    truth = pose_from_thesis_parameters(0, 10, 0, 0, (40.0, 40.0), GEOM)
    opts = SimulationOptions(missing=tuple(n for n in model.names if not n.startswith("R")))
    image = simulate_slice(model, truth, GEOM, opts, np.random.default_rng(1))
    for reg in registrars.values():
        r = reg.register(image)
        assert not r.ok and ("4 spots" in r.reason or "needs" in r.reason)


def test_one_missing_spot_still_registers(registrars):
    truth = pose_from_thesis_parameters(2, 20, 100, 5, (40.0, 40.0), GEOM)
    image = simulate_slice("chic", truth, GEOM, SimulationOptions(missing=("B2",)), np.random.default_rng(4))
    r = registrars["model"].register(image)
    _check(r, truth, GEOM, pose_crlb("chic", truth, GEOM, SimulationOptions(missing=("B2",))), ratio=MISSING_RATIO)
    assert r.spots == 8 and "B2" not in r.spot_tubes
    assert not registrars["thesis"].register(image).ok


def test_the_bound_counts_only_the_spots_present():
    """A spot the image does not hold carries no information: the bound without B2 is above the
    nine-spot bound in every parameter (by more than rounding in depth and axis, which lean on
    every helix), and naming a tube the model does not have changes nothing."""
    truth = pose_from_thesis_parameters(2, 20, 100, 5, (40.0, 40.0), GEOM)
    nine = pose_crlb("chic", truth, GEOM)
    eight = pose_crlb("chic", truth, GEOM, SimulationOptions(missing=("B2",)))
    assert all(eight[k] >= nine[k] * (1 - 1e-9) for k in nine), (eight, nine)
    assert eight["depth_mm"] > 1.01 * nine["depth_mm"] and eight["axis_deg"] > 1.01 * nine["axis_deg"]
    assert pose_crlb("chic", truth, GEOM, SimulationOptions(missing=("nonesuch",))) == pytest.approx(nine, rel=1e-12)


def test_uniform_and_nan_and_4d_inputs():
    reg = Registrar("chic")
    r = reg.register(SliceImage(np.full((64, 64), 7.0), GEOM))
    assert not r.ok and "uniform" in r.reason
    with pytest.raises(ImageError, match="NaN"):
        image_from_array(np.full((64, 64), np.nan), GEOM)
    with pytest.raises(ImageError, match="4-D"):
        image_from_array(np.zeros((2, 3, 64, 64)), GEOM)
    bad = np.zeros((64, 64))
    bad[3, 3] = np.nan
    r = reg.register(SliceImage(bad, GEOM))
    assert not r.ok and "NaN" in r.reason


def test_plane_beyond_the_frame_end_is_refused(registrars):
    # Axis crossing 20 mm from the middle with a 30° tilt: three tubes end before the plane.
    truth = pose_from_thesis_parameters(20, 30, 0, 0, (40.0, 40.0), GEOM)
    image = simulate_slice("chic", truth, GEOM, SimulationOptions(), np.random.default_rng(6))
    r = registrars["model"].register(image)
    assert not r.ok and "spots found" in r.reason


def test_slab_reaching_past_a_tube_end_is_refused():
    # Every tube is cut, but at 17 mm depth and 30° tilt R3's slab runs past the frame's end. The
    # truncated spot biases its centre, which the χ² test already catches at the model's own sigma;
    # a looser model sigma lets the fit pass, so that the range check itself is what refuses.
    model = FiducialModel.load("chic")
    model.model_sigma_mm = 0.3
    truth = pose_from_thesis_parameters(17, 30, 0, 0, (40.0, 40.0), GEOM)
    r = Registrar(model).register(simulate_slice(model, truth, GEOM, SimulationOptions(), np.random.default_rng(6)))
    assert not r.ok and r.spots == 9
    assert r.reason.startswith("plane outside the measurement range") and "R3" in r.reason


# ----------------------------------------------------------------------------- ambiguities
def test_flip_symmetry_resolved_by_hint():
    model = FiducialModel.load("chic")
    truth = pose_from_thesis_parameters(4, 15, 60, 20, (40.0, 40.0), GEOM)
    image = simulate_slice(model, truth, GEOM, SimulationOptions(), np.random.default_rng(8))
    default = Registrar(model).register(image)
    flipped = Registrar(model, hint_ras=-GEOM[:3, 2]).register(image)
    assert default.ok and flipped.ok
    assert default.fiducial_to_scanner[:3, 2] @ GEOM[:3, 2] > 0 > flipped.fiducial_to_scanner[:3, 2] @ GEOM[:3, 2]
    assert flipped.rms_residual_mm == pytest.approx(default.rms_residual_mm, rel=1e-6)
    def tube_at(r):
        return dict(zip(r.spot_tubes, map(tuple, np.round(r.spot_positions_ras, 6)), strict=True))

    a, b = tube_at(default), tube_at(flipped)
    assert a["R0"] == b["R3"] and a["B1"] == b["B3"] and a["G1"] == b["G2"]
    assert default.hint == "image normal" and flipped.hint == "given direction"


def test_tilt_sign_partner_keeps_straight_tubes_and_moves_helices():
    model = FiducialModel.load("chic")
    truth = pose_from_thesis_parameters(0, 25, 40, 0, (40.0, 40.0), GEOM)
    f2p = invert_rigid(plane_to_scanner(GEOM)) @ truth
    uv = predict_spots(model, f2p).uv_mm
    uv2 = predict_spots(model, tilt_sign_partner(f2p)).uv_mm
    straight = np.array([t.w_deg_per_mm == 0 for t in model.tubes])
    assert np.allclose(uv[straight], uv2[straight], atol=1e-9)
    assert np.min(np.linalg.norm(uv[~straight] - uv2[~straight], axis=1)) > 0.1   # noise moves spots ~0.01 mm
    reg = Registrar(model)
    r = reg.register(simulate_slice(model, truth, GEOM, SimulationOptions(), np.random.default_rng(12)))
    assert r.ok and angle_between_deg(r.fiducial_to_scanner[:3, 2], truth[:3, 2]) < 1.0


# The same plane as GEOM with the slice normal reversed (rows run the other way).
REVERSED = standard_geometry(rotation=np.diag([1.0, -1.0, -1.0]))


def _rotation_error_deg(result, truth) -> float:
    return pose_difference(truth, result.fiducial_to_scanner).angle_deg


def test_continuity_decides_when_the_slice_normal_reverses():
    """A still frame imaged again with the normal reversed: on its own the slice gives the symmetric
    pose 180° away (the image normal now points the other way); with the previous pose it must not."""
    truth = pose_from_thesis_parameters(1, 12, 30, 5, (40.0, 40.0), GEOM)
    reg = Registrar("chic")
    first = reg.register(simulate_slice("chic", truth, GEOM, SimulationOptions(), np.random.default_rng(20)))
    assert first.ok and first.hint == "image normal" and _rotation_error_deg(first, truth) < 2
    image = simulate_slice("chic", truth, REVERSED, SimulationOptions(), np.random.default_rng(21))
    alone = reg.register(image)
    assert alone.ok and _rotation_error_deg(alone, truth) > 170
    tracked = reg.register(image, previous=first.fiducial_to_scanner)
    assert tracked.ok and tracked.hint == "continuity" and tracked.reacquired == ""
    _check(tracked, truth, REVERSED, pose_crlb("chic", truth, REVERSED))


def test_slow_motion_is_tracked_by_continuity():
    truth = pose_from_thesis_parameters(1, 12, 30, 5, (40.0, 40.0), GEOM)
    reg = Registrar("chic")
    first = reg.register(simulate_slice("chic", truth, GEOM, SimulationOptions(), np.random.default_rng(20)))
    moved = truth.copy()   # 1° and 0.7 mm on, seen with the normal reversed
    moved[:3, :3] = exp_so3(np.radians([1.0, 0.0, 0.0])) @ truth[:3, :3]
    moved[:3, 3] += [0.5, -0.4, 0.3]
    second = reg.register(simulate_slice("chic", moved, REVERSED, SimulationOptions(), np.random.default_rng(22)),
                          previous=first.fiducial_to_scanner)
    assert second.hint == "continuity"
    _check(second, moved, REVERSED, pose_crlb("chic", moved, REVERSED))


def test_a_previous_pose_far_away_is_not_evidence():
    """40 mm away: neither symmetric candidate continues it, so the slice decides as on its own and
    the result says why the previous pose did not count."""
    truth = pose_from_thesis_parameters(1, 12, 30, 5, (40.0, 40.0), GEOM)
    far = truth.copy()
    far[:3, 3] += [40.0, 0, 0]
    image = simulate_slice("chic", truth, GEOM, SimulationOptions(), np.random.default_rng(23))
    reg = Registrar("chic")
    alone, tracked = reg.register(image), reg.register(image, previous=far)
    assert tracked.ok and tracked.hint == "image normal"
    assert tracked.reacquired.startswith("previous pose not continuous") and "40.0 mm" in tracked.reacquired
    np.testing.assert_allclose(tracked.fiducial_to_scanner, alone.fiducial_to_scanner, atol=1e-6)
    assert tracked.as_dict()["reacquired"] == tracked.reacquired and alone.as_dict()["reacquired"] is None


def test_bubbles_and_blobs(registrars):
    truth = pose_from_thesis_parameters(-2, 15, 10, 30, (40.0, 40.0), GEOM)
    opts = SimulationOptions(bubbles=1, blobs=2)
    image = simulate_slice("chic", truth, GEOM, opts, np.random.default_rng(31))
    r = registrars["model"].register(image)
    assert r.ok, r.reason
    err = invert_rigid(truth) @ r.fiducial_to_scanner
    assert np.linalg.norm(err[:3, 3]) < 0.3


@pytest.mark.parametrize("centre", [(20.3, 31.7), (40.0, 12.45), (9.8, 50.2)])
def test_detection_peak_is_sub_pixel(centre):
    """Candidates sit at the smoothed peak to a fraction of a pixel (noise-free round blob), not
    on the pixel grid: the spot fit starts from them and its window is sized around them."""
    from CHICTracking.Logic.core.spot_detection import detect_spots
    jj, ii = np.mgrid[0:64, 0:64]
    pixels = 40.0 + 1000.0 * np.exp(-((ii - centre[0]) ** 2 + (jj - centre[1]) ** 2) / (2 * 2.5 ** 2))
    found = detect_spots(pixels, (0.5, 0.5), 3.0)
    assert len(found) == 1
    np.testing.assert_allclose(found.ij[0], centre, atol=0.1)


# Each refusal path, triggered by an input built for it (docs/user-guide.md: what a registration checks).
def _chic_with(change):
    d = FiducialModel.load("chic").as_dict()
    change(d)
    return FiducialModel.from_dict(d)


def test_residual_the_noise_cannot_explain_is_refused():
    """Tube R0 0.5 mm further out than the model says: 0.15 mm RMS is well under the 0.5 mm RMS
    gate, but about 300 noise sigmas: the chi-square gate refuses it (model_sigma_mm untouched)."""
    moved = _chic_with(lambda d: d["tubes"][0].update(radius_mm=13.0))
    truth = pose_from_thesis_parameters(0, 20, 30, 0, (40.0, 40.0), GEOM)
    r = Registrar("chic").register(simulate_slice(moved, truth, GEOM, SimulationOptions(), np.random.default_rng(1)))
    assert not r.ok and "more than the noise explains" in r.reason and r.fiducial_to_scanner is None


def test_tilt_sign_the_image_cannot_tell_is_refused():
    """With every tube straight, the mirrored tilt predicts the same spots: ambiguous, refused."""
    straight = _chic_with(lambda d: [t.update(w_deg_per_mm=0.0) for t in d["tubes"]])
    truth = pose_from_thesis_parameters(0, 20, 30, 0, (40.0, 40.0), GEOM)
    r = Registrar(straight).register(simulate_slice(straight, truth, GEOM, SimulationOptions(),
                                                    np.random.default_rng(1)))
    assert not r.ok and r.reason.startswith("tilt sign ambiguous")


def test_pose_too_imprecise_is_refused():
    """sigma 300 (6x the standard): spots are found and fitted, but the standard errors exceed the
    precision gate (MAX_SE), so a 2 deg / 1 mm error would no longer be a 3-sigma event."""
    truth = pose_from_thesis_parameters(0, 5, 0, 0, (40.0, 40.0), GEOM)
    r = Registrar("chic").register(simulate_slice("chic", truth, GEOM, SimulationOptions(sigma=300),
                                                  np.random.default_rng(0)))
    assert not r.ok and r.reason.startswith("pose too imprecise to use: standard error")
    assert r.spots >= 8


def test_a_hint_perpendicular_to_the_axis_decides_nothing():
    truth = pose_from_thesis_parameters(0, 20, 30, 0, (40.0, 40.0), GEOM)
    model = FiducialModel.load("chic")
    axis = truth[:3, :3] @ np.asarray(model.axis_hint, float)
    across = np.cross(axis, [1.0, 0.0, 0.0])
    r = Registrar("chic", hint_ras=across / np.linalg.norm(across)).register(
        simulate_slice("chic", truth, GEOM, SimulationOptions(), np.random.default_rng(2)))
    assert not r.ok and "given direction is nearly perpendicular to the fiducial axis" in r.reason


def test_no_false_accept_under_the_harder_conditions():
    """docs/benchmarks.md: under sigma 100, uneven tube gain, bubbles, a missing spot, bright blobs, oblique
    planes, 256x256 and all at once, no pose off by more than 1 mm or 2 deg is returned ok. 12
    seeded random poses per condition (96 slices; the benchmark's sample is larger): zero false
    accepts, and enough accepted in each condition for the zero to mean something."""
    from CHICTracking.Logic.bench.accuracy import harder_conditions
    out = harder_conditions({"model": Registrar("chic")}, 96, np.random.default_rng(77))
    for condition, by_method in out.items():
        h = by_method["model"]
        assert h["n"] == 12 and h["bad_ok"] == 0, (condition, h)
        assert h["ok"] >= 5, (condition, h)
