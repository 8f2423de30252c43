"""Image geometry against hand-worked cases, readers' refusals, fiducial model checks, the CLI,
the correction maths and the Z-frame real images."""
import json
import subprocess

import numpy as np
import pydicom
import pytest
from support import chic_track

from CHICTracking.Logic.bench.zframe_reference import ZFRAME_VOLUME, zframe_report
from CHICTracking.Logic.cli.main import main as cli_main
from CHICTracking.Logic.core.correction import StepLimits, compute_correction
from CHICTracking.Logic.core.errors import ImageError, ModelError
from CHICTracking.Logic.core.fiducial_check import check_model
from CHICTracking.Logic.core.fiducial_model import FiducialModel
from CHICTracking.Logic.core.image_io import (
    SliceImage,
    image_from_array,
    read_image,
    read_images,
    slices_from_dataset,
    write_dicom_series,
    write_nrrd,
)
from CHICTracking.Logic.core.simulate import SimulationOptions, simulate_slice, standard_geometry
from CHICTracking.Logic.core.thesis_parameters import pose_from_thesis_parameters, rotation_from_angles
from CHICTracking.Logic.core.transforms import rigid, rotation_angle_deg


def _dicom(tmp_path, iop, ipp, spacing, thickness=2.0, shape=(12, 10), name="a.dcm"):
    s = SliceImage(np.arange(np.prod(shape), dtype=float).reshape(shape), np.eye(4))
    path = write_dicom_series([s], tmp_path / "w")[0]
    ds = pydicom.dcmread(path)
    ds.ImageOrientationPatient, ds.ImagePositionPatient = iop, ipp
    ds.PixelSpacing, ds.SliceThickness = spacing, thickness
    out = tmp_path / name
    ds.save_as(out)
    return out


def test_dicom_geometry_hand_worked(tmp_path):
    # Sagittal: rows along LPS +y (posterior), columns along LPS -z (inferior). Row spacing 0.6,
    # column spacing 0.5: the step along i (a row) is PixelSpacing[1].
    path = _dicom(tmp_path, [0, 1, 0, 0, 0, -1], [10, 20, 30], [0.6, 0.5], thickness=3.0)
    m = read_image(path).slice(0).ijk_to_ras
    assert np.allclose(m[:3, 0], [0, -0.5, 0])          # LPS (0,1,0)·0.5 → RAS (0,-0.5,0)
    assert np.allclose(m[:3, 1], [0, 0, -0.6])
    assert np.allclose(m[:3, 2], [3.0, 0, 0])           # row × col in LPS = (-1,0,0) → RAS (+1,0,0)
    assert np.allclose(m[:3, 3], [-10, -20, 30])        # centre of pixel (0,0)
    # pixel (i=2, j=3) sits 1 mm posterior... in RAS: y -= 1, z -= 1.8
    assert np.allclose(m @ [2, 3, 0, 1], [-10, -21, 28.2, 1])


def test_dicom_oblique_and_series_order(tmp_path):
    geom = standard_geometry((32, 32), 0.7, 2.5, centre_ras=(5, -3, 12),
                             rotation=np.array([[0.8, -0.6, 0], [0.6, 0.8, 0], [0, 0, 1.0]])
                             @ np.array([[1, 0, 0], [0, 0.6, -0.8], [0, 0.8, 0.6]]))
    slices = []
    for k in (2, 0, 1):                                  # written out of order
        g = geom.copy()
        g[:3, 3] += g[:3, 2] / 2.5 * 3.0 * k
        slices.append(SliceImage(np.full((32, 32), float(k + 1)), g))
    write_dicom_series(slices, tmp_path / "s")
    vol = read_image(tmp_path / "s")
    assert vol.num_slices == 3 and not vol.is_2d
    assert [float(vol.slice(k).pixels[0, 0]) for k in range(3)] == pytest.approx([1, 2, 3], rel=1e-3)
    assert np.allclose(vol.slice(0).ijk_to_ras, geom, atol=1e-5)
    assert np.allclose(vol.ijk_to_ras[:3, 2], geom[:3, 2] / 2.5 * 3.0, atol=1e-5)
    write_dicom_series(slices, tmp_path / "mf", multiframe=True)
    mf = read_image(tmp_path / "mf")
    assert mf.num_slices == 3 and np.allclose(mf.slice(0).ijk_to_ras, geom, atol=1e-5)


def test_nrrd_round_trip_flipped_axes(tmp_path):
    m = np.array([[0, 0, -2.0, 10], [-0.5, 0, 0, 20], [0, 0.4, 0, -5], [0, 0, 0, 1]])
    data = np.random.default_rng(0).normal(100, 5, (3, 16, 12))
    vol = image_from_array(data, m, thickness_mm=1.5)
    path = write_nrrd(vol, tmp_path / "v.nrrd")
    back = read_image(path)
    assert np.allclose(back.voxels, data, atol=1e-3)
    assert np.allclose(back.ijk_to_ras, m, atol=1e-6)
    assert back.slice(1).thickness_mm == pytest.approx(1.5)
    # The slice frame's normal is i × j, whatever the volume's k direction.
    s = back.slice(0).ijk_to_ras
    assert np.allclose(np.cross(s[:3, 0], s[:3, 1]) / 0.2 * 1.5, s[:3, 2])


def test_nrrd_hand_written_ras_2d(tmp_path):
    path = tmp_path / "h.nhdr"
    raw = tmp_path / "h.raw"
    np.arange(20, dtype=np.float32).reshape(4, 5).tofile(raw)
    path.write_text("NRRD0004\ntype: float\ndimension: 2\nspace: right-anterior-superior\nsizes: 5 4\n"
                    "space directions: (0.5,0,0) (0,0,0.25)\nspace origin: (1,2,3)\nthicknesses: nan 4\n"
                    "encoding: raw\nendian: little\ndata file: h.raw\n")
    vol = read_image(path)
    s = vol.slice(0)
    assert vol.is_2d and s.slice_index is None and s.pixels.shape == (4, 5)
    assert s.pixels[1, 2] == 7.0                          # row j=1, column i=2
    assert np.allclose(s.ijk_to_ras[:3, 3], [1, 2, 3]) and np.allclose(s.ijk_to_ras[:3, 1], [0, 0, 0.25])
    assert s.thickness_mm == pytest.approx(4.0)


def test_unusable_inputs_get_one_line_reasons(tmp_path):
    garbage = tmp_path / "garbage.bin"
    garbage.write_bytes(np.random.default_rng(1).bytes(3000))
    with pytest.raises(ImageError) as exc:
        read_images(garbage)
    assert "\n" not in str(exc.value)
    good = _dicom(tmp_path, [1, 0, 0, 0, 1, 0], [0, 0, 0], [0.5, 0.5], shape=(40, 40))
    truncated = tmp_path / "trunc.dcm"
    truncated.write_bytes(good.read_bytes()[:-900])
    with pytest.raises(ImageError, match="pixel data|unreadable") as exc:
        read_images(truncated)
    # the error carries its parts: the file it names, the reason alone, no limit passed
    assert (exc.value.source, exc.value.limit) == (str(truncated), None)
    assert str(exc.value) == f"{truncated}: {exc.value.reason}" and str(truncated) not in exc.value.reason
    ds = pydicom.dcmread(good)
    del ds.ImageOrientationPatient
    with pytest.raises(ImageError, match="no ImageOrientationPatient"):
        slices_from_dataset(ds)
    del ds.PixelData
    with pytest.raises(ImageError, match="no pixel data"):
        slices_from_dataset(ds)
    with pytest.raises(ImageError, match="no such file"):
        read_images(tmp_path / "missing")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ImageError, match="empty folder"):
        read_images(empty)


# ----------------------------------------------------------------------------- fiducial models
def test_chic_model_check_reproduces_thesis_range():
    model = FiducialModel.load("chic")
    r = check_model(model)
    assert r.max_tilt_mid_deg == pytest.approx(63.43, abs=0.1)           # thesis: 63.5°
    assert r.max_tilt_central_35mm_deg == pytest.approx(30.96, abs=0.1)  # thesis: about 31°
    assert 4.0 < r.min_spot_separation_mm < 5.0
    assert len(r.symmetries) == 1
    s = r.symmetries[0]
    assert s.angle_deg == pytest.approx(180)
    assert abs(abs(np.dot(s.axis, [np.cos(np.radians(315)), np.sin(np.radians(315)), 0])) - 1) < 1e-9
    names = model.names
    mapping = {names[k]: names[p] for k, p in enumerate(s.permutation)}
    assert mapping["R0"] == "R3" and mapping["R1"] == "R2" and mapping["B1"] == "B3" and mapping["G1"] == "G2"


def test_model_json_round_trip_scaling_and_errors(tmp_path):
    model = FiducialModel.load("chic")
    scaled = FiducialModel.from_dict(json.loads(json.dumps(model.scaled(2.0).as_dict())))
    assert check_model(scaled).max_tilt_mid_deg == pytest.approx(63.43, abs=0.1)
    assert scaled.tube_diameter_mm == 6.0
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"name": "x", "tubes": [{"name": "a", "type": "spiral"}] * 3, "tube_diameter_mm": 1}))
    with pytest.raises(ModelError, match="spiral"):
        FiducialModel.load(bad)
    with pytest.raises(ModelError, match="no built-in"):
        FiducialModel.load("nonesuch")


def test_zframe_symmetry_found():
    r = check_model(FiducialModel.load("zframe"))
    assert len(r.symmetries) == 1 and r.symmetries[0].angle_deg == pytest.approx(180)


# ----------------------------------------------------------------------------- correction
def test_correction_maths():
    rng = np.random.default_rng(3)
    from scipy.spatial.transform import Rotation
    track = rigid(Rotation.random(random_state=1).as_matrix(), rng.normal(0, 20, 3))
    delta = rigid(Rotation.from_rotvec([0.01, -0.02, 0.015]).as_matrix(), [1.0, -2.0, 0.5])
    target = track @ delta
    c = compute_correction(track.astype(np.float32), target)
    assert np.allclose(c.matrix, delta, atol=1e-5)
    assert np.allclose(track @ c.matrix, target, atol=1e-4)                   # T_track · T_corr = T_request
    assert np.allclose(c.matrix[:3, :3] @ c.matrix[:3, :3].T, np.eye(3), atol=1e-12)
    assert c.distance_mm == pytest.approx(np.linalg.norm([1, -2, 0.5]), abs=1e-4)
    assert c.angle_deg == pytest.approx(np.degrees(np.linalg.norm([0.01, -0.02, 0.015])), abs=1e-4)
    assert np.allclose(rotation_from_angles(c.elevation_deg, c.direction_deg, c.twist_deg), c.matrix[:3, :3], atol=1e-9)
    assert StepLimits(5, 5).check(c).ok
    step = StepLimits(1.0, 5).check(c)
    assert step.name == "step" and not step.ok and "step limit" in step.reason


# ----------------------------------------------------------------------------- CLI
def test_cli_register_json_and_exit_codes(tmp_path, capsys):
    geom = standard_geometry()
    rng = np.random.default_rng(0)
    truth = pose_from_thesis_parameters(2, 15, 40, 10, (40.0, 40.0), geom)
    good = simulate_slice("chic", truth, geom, SimulationOptions(), rng)
    write_dicom_series([good], tmp_path / "one")
    assert cli_main(["register", str(tmp_path / "one"), "--json"]) == 0
    line = json.loads(capsys.readouterr().out.strip())
    assert set(["source", "slice", "ok", "matrix", "spots", "rms_residual_mm", "depth_mm", "centre_mm", "elevation_deg",
                "direction_deg", "twist_deg", "method", "fiducial"]) <= set(line)
    assert line["ok"] and line["slice"] is None and line["spots"] == 9
    err = np.linalg.inv(truth) @ np.array(line["matrix"])
    assert np.linalg.norm(err[:3, 3]) < 0.2 and rotation_angle_deg(err) < 1.0
    noise = SliceImage(np.hypot(40 + rng.normal(0, 50, (160, 160)), rng.normal(0, 50, (160, 160))), geom)
    vol = image_from_array(np.stack([good.pixels, noise.pixels]), np.c_[geom[:, :2], [0, 0, 2, 0], geom[:, 3]],
                           thickness_mm=2)
    write_nrrd(vol, tmp_path / "two.nrrd")
    assert cli_main(["register", str(tmp_path / "two.nrrd"), "--json"]) == 1
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert [line["slice"] for line in lines] == [0, 1] and lines[0]["ok"] and not lines[1]["ok"] and lines[1]["error"]
    garbage = tmp_path / "g.dcm"
    garbage.write_text("not an image")
    assert cli_main(["register", str(garbage)]) == 2
    assert cli_main(["register", str(tmp_path / "one"), "--fiducial", "nonesuch"]) == 2


def test_cli_fiducial_check_json(capsys):
    assert cli_main(["fiducial", "check", "chic", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert {"max_tilt_mid_deg", "max_tilt_central_35mm_deg", "min_spot_separation_mm", "symmetries"} <= set(out)
    assert len(out["symmetries"]) == 1


def test_console_script_simulate_and_register(tmp_path):
    exe = chic_track()
    subprocess.run(exe + ["simulate", "--out", str(tmp_path / "sim"), "--elevation", "20", "--direction", "30",
                          "--slices", "2", "--plane", "coronal"], check=True, capture_output=True)
    truth = json.loads((tmp_path / "sim.truth.json").read_text())
    assert len(truth) == 2 and truth[0]["thesis"]["elevation_deg"] == pytest.approx(20)
    out = subprocess.run(exe + ["register", str(tmp_path / "sim"), "--json"], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
    for line, t in zip(out.stdout.splitlines(), truth, strict=True):
        r = json.loads(line)
        assert abs(r["depth_mm"] - t["thesis"]["depth_mm"]) < 0.3
        assert abs(r["elevation_deg"] - t["thesis"]["elevation_deg"]) < 1.0


# ----------------------------------------------------------------------------- real images
def test_zframe_real_images():
    assert ZFRAME_VOLUME.exists()
    rep = zframe_report()
    rows = {r["slice"]: r for r in rep["slices"]}
    # docs/benchmarks.md: each of slices 5-11 registers on its own with 7 rods and 0.18-0.30 mm RMS.
    assert sorted(rows) == list(range(5, 12))
    for k in range(5, 12):
        assert rows[k]["ok"], rows[k]["reason"]
        assert rows[k]["spots"] == 7 and 0.15 < rows[k]["rms_residual_mm"] < 0.31
    # docs/benchmarks.md: spread 0.71 mm / 0.72 deg; 0.56 mm / 0.30 deg from baseline.tfm
    assert rep["spread_deg"] < 1.0 and rep["spread_mm"] < 1.5
    assert rep["baseline_diff_mm"] < 1.0 and rep["baseline_diff_deg"] < 1.0
