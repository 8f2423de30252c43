"""`chic-track register --target-fiducial / --target-ras / --max-target-error-mm` through the
console script: the predicted error at a point is calibrated against the scatter of that point
over seeded noise, the precision gate judges by it where a point is given (and names it), and the
axis/spin standard errors decide only without one."""
import json
import math
import subprocess

import numpy as np
import pytest
from support import chic_track

from CHICTracking.Logic.core.image_io import image_from_array, write_nrrd
from CHICTracking.Logic.core.registration import MAX_SE
from CHICTracking.Logic.core.simulate import SimulationOptions, add_rician_noise, render_slice, standard_geometry
from CHICTracking.Logic.core.thesis_parameters import pose_from_thesis_parameters

SHAPE = (112, 112)        # 56 mm: the frame at up to 30 deg tilt, 4 mm off centre, and slices register fast
STEP_MM = 0.25
POINT_F = (0.0, 0.0, 80.0)
# A calibrated prediction: one draw's squared error has mean trace(C) and, at worst (all of it
# along one axis), relative SD sqrt(2); the ratio sqrt(mean e^2 / mean predicted^2) then has a
# relative SD of about (sqrt(2)/2)/sqrt(N). The band 0.8-1.25 is +-ln 1.25 in log: N draws put
# four of those SDs inside it.
BAND = (0.8, 1.25)
DRAWS = math.ceil((4 * (math.sqrt(2) / 2) / math.log(BAND[1])) ** 2)


def run(*args) -> subprocess.CompletedProcess:
    return subprocess.run(chic_track(*map(str, args)), capture_output=True, text=True, timeout=300)


def _write(path, pixels, geom):
    """The slices as one NRRD volume STEP_MM apart along ``geom``'s normal (2 mm slabs)."""
    volume_geom = geom.copy()
    volume_geom[:3, 2] = geom[:3, 2] / np.linalg.norm(geom[:3, 2]) * STEP_MM
    write_nrrd(image_from_array(np.stack(pixels), volume_geom, str(path), thickness_mm=2.0), path)


def _slice_geometry(geom, k):
    g = geom.copy()
    g[:3, 3] += geom[:3, 2] / np.linalg.norm(geom[:3, 2]) * STEP_MM * k
    return g


def series(path, elevation, direction, twist, slices, sigma=50.0, seed=0):
    """An NRRD series of ``slices`` parallel slices through one still pose, each with its own
    Rician noise (a different cross-section and draw); returns FiducialToScanner."""
    geom = standard_geometry(SHAPE)
    centre = (0.5 * 0.5 * (SHAPE[1] - 1), 0.5 * 0.5 * (SHAPE[0] - 1))
    pose = pose_from_thesis_parameters(-0.5 * STEP_MM * (slices - 1), elevation, direction, twist, centre, geom)
    options = SimulationOptions(shape=SHAPE, sigma=sigma)
    rng = np.random.default_rng(seed)
    _write(path, [add_rician_noise(render_slice("chic", pose, _slice_geometry(geom, k), options, rng), sigma, rng)
                  for k in range(slices)], geom)
    return pose


def moving_series(path, slices, seed, draws_per_pose=4):
    """An NRRD series of a frame seen at a new seeded pose every ``draws_per_pose`` slices (depth
    +-8 mm, tilt 0-30 deg, any direction and twist, centre within 4 mm of the image's), each slice
    with its own Rician noise of sigma 50-100 (the standard slice's to the harder conditions');
    returns each slice's FiducialToScanner. A pose is rendered once and moved with the slice it
    is put in, as the slices are parallel."""
    geom = standard_geometry(SHAPE)
    rng = np.random.default_rng(seed)
    middle = 0.5 * 0.5 * (SHAPE[0] - 1)
    normal = geom[:3, 2] / np.linalg.norm(geom[:3, 2])
    poses, pixels = [], []
    for k in range(slices):
        if k % draws_per_pose == 0:
            pose = pose_from_thesis_parameters(rng.uniform(-8, 8), rng.uniform(0, 30), rng.uniform(0, 360),
                                               rng.uniform(-180, 180), rng.uniform(middle - 4, middle + 4, 2), geom)
            clean = render_slice("chic", pose, geom, SimulationOptions(shape=SHAPE), rng)
        shift = np.eye(4)
        shift[:3, 3] = normal * STEP_MM * k
        poses.append(shift @ pose)
        pixels.append(add_rician_noise(clean, rng.uniform(50, 100), rng))
    _write(path, pixels, geom)
    return poses


def lines(out) -> list:
    return [json.loads(line) for line in out.stdout.splitlines()]


def test_the_predicted_error_at_a_point_is_calibrated(tmp_path):
    """Over DRAWS seeded slices of a moving frame, the RMS distance of the estimated point
    (0, 0, 80) mm of F from the true one over the RMS of `target_error_mm` lies in 0.8-1.25; each
    ellipsoid's semi-axes are largest first and make up `target_error_mm`."""
    path = tmp_path / "moving.nrrd"
    truths = moving_series(path, DRAWS, seed=24)
    # a limit none reaches: the prediction is judged here, not the gate
    out = run("register", path, "--json", "--target-fiducial", *POINT_F, "--max-target-error-mm", 10)
    assert out.returncode == 0, out.stdout + out.stderr
    rows = lines(out)
    assert len(rows) == DRAWS and all(r["ok"] for r in rows)
    x = np.r_[POINT_F, 1.0]
    errors = [np.sum((np.asarray(r["matrix"]) @ x - truth @ x)[:3] ** 2) for r, truth in zip(rows, truths, strict=True)]
    predicted = [r["target_error_mm"] ** 2 for r in rows]
    for r in rows:
        axes = r["target_error_axes_mm"]
        assert axes == sorted(axes, reverse=True)
        assert np.hypot.reduce(axes) == pytest.approx(r["target_error_mm"], abs=2e-4)   # 4 decimals
    ratio = np.sqrt(np.mean(errors) / np.mean(predicted))
    assert BAND[0] <= ratio <= BAND[1], (ratio, len(errors))


def test_the_point_gate_replaces_the_axis_and_spin_gate(tmp_path):
    """Noise 2.6x the standard at 0 deg tilt puts the axis's standard error past MAX_SE's 0.6 deg:
    alone, refused by it; with a point near the frame (its origin) the angles matter only through
    a short lever arm, and the point's small predicted error accepts the same slices."""
    path = tmp_path / "noisy.nrrd"
    series(path, 0.0, 0.0, 10.0, slices=3, sigma=130.0, seed=11)
    alone = lines(run("register", path, "--json"))
    assert all(not r["ok"] and r["error"].startswith("pose too imprecise to use: standard error axis_deg")
               for r in alone), alone
    with_point = lines(run("register", path, "--json", "--target-fiducial", 0, 0, 0))
    assert all(r["ok"] for r in with_point), with_point
    assert all(r["standard_errors"]["axis_deg"] > MAX_SE["axis_deg"] for r in with_point)
    assert all(r["target_error_mm"] < 0.2 for r in with_point)


def test_a_far_point_refuses_by_its_error_and_says_so(tmp_path):
    """The standard slice passes the axis/spin gate alone; 200 mm along the axis the same angles'
    error is over 1 mm: refused by the point's error, with the figure and the limit."""
    path = tmp_path / "standard.nrrd"
    series(path, 0.0, 0.0, 10.0, slices=2, seed=12)
    assert all(r["ok"] and "target_error_mm" not in r for r in lines(run("register", path, "--json")))
    far = run("register", path, "--target-fiducial", 0, 0, 200, "--max-target-error-mm", 0.6)
    assert far.returncode == 1
    text = far.stdout.splitlines()
    assert len(text) == 2
    for line in text:
        assert "refused: pose too imprecise to use: predicted error at the target " in line
        figure = float(line.split("predicted error at the target ")[1].split(" mm")[0])
        assert figure > 0.6 and line.endswith(f"{figure:.2f} mm > 0.6 mm")
    # a RAS point there (the frame's axis is the normal) is the same point
    middle = 0.5 * 0.5 * (SHAPE[0] - 1)
    truth = pose_from_thesis_parameters(-0.5 * STEP_MM, 0.0, 0.0, 10.0, (middle, middle), standard_geometry(SHAPE))
    ras = (truth @ np.r_[0.0, 0.0, 200.0, 1.0])[:3]
    by_ras = run("register", path, "--target-ras", *ras, "--max-target-error-mm", 0.6)
    assert by_ras.stdout.count("predicted error at the target") == 2 and by_ras.returncode == 1


def test_bad_target_options_are_usage_errors(tmp_path):
    path = tmp_path / "one.nrrd"
    series(path, 0.0, 0.0, 0.0, slices=1)
    both = run("register", path, "--target-fiducial", 0, 0, 1, "--target-ras", 0, 0, 1)
    assert both.returncode == 2 and "not allowed with argument" in both.stderr
    zero = run("register", path, "--target-fiducial", 0, 0, 1, "--max-target-error-mm", 0)
    assert zero.returncode == 2 and "--max-target-error-mm 0: give a positive length (mm)" in zero.stderr
