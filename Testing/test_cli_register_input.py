"""`chic-track register` given what a new user gives it, through the installed console script: a
folder with two series and corrupt files (empty, truncated, undecodable), bad files named on the
command line, NaN pixels, an empty --roi, a closed or full stdout."""
import json
import os
import subprocess

import nrrd
import numpy as np
import pydicom
import pytest
from pydicom.encaps import encapsulate
from pydicom.uid import JPEGLSLossless
from support import chic_track

from CHICTracking.Logic.core.fiducial_model import FiducialModel
from CHICTracking.Logic.core.image_io import image_from_array, write_dicom_series, write_nrrd
from CHICTracking.Logic.core.simulate import SimulationOptions, simulate_slice, standard_geometry
from CHICTracking.Logic.core.thesis_parameters import pose_from_thesis_parameters


def run(*args, **kwargs) -> subprocess.CompletedProcess:
    if "stdout" not in kwargs and "stderr" not in kwargs:
        kwargs["capture_output"] = True
    return subprocess.run(chic_track(*map(str, args)), text=True, timeout=180, **kwargs)


def simulated(n: int, elevation_deg: float, seed: int) -> list:
    """``n`` parallel CHIC slices 2 mm apart (docs/design.md §4 standard slice)."""
    geom = standard_geometry()
    pose = pose_from_thesis_parameters(0.0, elevation_deg, 30.0, 10.0, (39.75, 39.75), geom)
    rng = np.random.default_rng(seed)
    normal = geom[:3, 2] / np.linalg.norm(geom[:3, 2])
    out = []
    for k in range(n):
        g = geom.copy()
        g[:3, 3] += normal * 2.0 * k
        out.append(simulate_slice(FiducialModel.load("chic"), pose, g, SimulationOptions(), rng))
    return out


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """Two series of two slices each (series 1, "first"; series 2, "second"), an empty file, a
    truncated file, a JPEG-LS file no installed decoder reads, and a truth.json."""
    root = tmp_path_factory.mktemp("register")
    mixed = root / "mixed"
    for number, name, elevation in ((1, "first", 10.0), (2, "second", 20.0)):
        for path in write_dicom_series(simulated(2, elevation, number), root / name):
            ds = pydicom.dcmread(path)
            ds.SeriesNumber, ds.SeriesDescription = number, name
            mixed.mkdir(exist_ok=True)
            ds.save_as(mixed / f"{name}_{path.name}", enforce_file_format=True)
    good = (mixed / "first_slice_0001.dcm").read_bytes()
    (mixed / "empty.dcm").write_bytes(b"")
    (mixed / "truncated.dcm").write_bytes(good[:-900])
    ds = pydicom.dcmread(mixed / "first_slice_0001.dcm")
    ds.file_meta.TransferSyntaxUID = JPEGLSLossless
    ds.PixelData = encapsulate([b"\xff\xd8" + bytes(100)])
    ds["PixelData"].VR = "OB"
    ds.SOPInstanceUID = ds.file_meta.MediaStorageSOPInstanceUID = pydicom.uid.generate_uid()
    ds.save_as(mixed / "jpegls.dcm", enforce_file_format=True)
    (mixed / "truth.json").write_text("[]")
    return mixed


def test_folder_with_two_series_and_bad_files_registers_the_rest(folder):
    out = run("register", folder)
    assert out.returncode == 1, out.stderr           # unreadable files: 1, not 2
    lines = out.stdout.splitlines()
    bad = {line.split(":")[0]: line for line in lines if ": cannot read: " in line}
    assert set(bad) == {str(folder / n) for n in ("empty.dcm", "truncated.dcm", "jpegls.dcm")}
    assert "empty file (0 bytes)" in bad[str(folder / "empty.dcm")]
    assert "truncated" in bad[str(folder / "truncated.dcm")]
    # the decoder pydicom would use, named whole (not cut off after "missing dependencies:")
    assert "pip install pylibjpeg pylibjpeg-libjpeg" in bad[str(folder / "jpegls.dcm")]
    results = [line for line in lines if ": cannot read: " not in line]
    assert results == [line for line in results if ": ok, 9 spots" in line]
    labels = [line.split(":")[0] for line in results]
    assert labels == [f'{folder} [series 1 "first"] slice 0', f'{folder} [series 1 "first"] slice 1',
                      f'{folder} [series 2 "second"] slice 0', f'{folder} [series 2 "second"] slice 1']
    assert "truth.json" not in out.stdout              # not DICOM at all: skipped
    assert "Traceback" not in out.stderr and "Warning" not in out.stderr


def test_folder_json_has_a_line_for_every_file_and_slice(folder):
    out = run("register", folder, "--json")
    assert out.returncode == 1
    rows = [json.loads(line) for line in out.stdout.splitlines()]
    refused = [r for r in rows if not r["ok"]]
    assert sorted(os.path.basename(r["source"]) for r in refused) == ["empty.dcm", "jpegls.dcm", "truncated.dcm"]
    assert all(r["error"].startswith("cannot read: ") and r["slice"] is None for r in refused)
    ok = [r for r in rows if r["ok"]]
    uids = {pydicom.dcmread(folder / f"{n}_slice_0001.dcm").SeriesInstanceUID for n in ("first", "second")}
    assert [(r["series_number"], r["series_description"], r["slice"]) for r in ok] == [
        (1, "first", 0), (1, "first", 1), (2, "second", 0), (2, "second", 1)]
    assert {r["series_instance_uid"] for r in ok} == uids
    assert all(r["source"] == str(folder) for r in ok)


def test_files_on_the_command_line(folder, tmp_path):
    one = folder / "first_slice_0001.dcm"
    out = run("register", one, folder / "empty.dcm")
    assert out.returncode == 1
    assert out.stdout.splitlines()[0] == f"{folder / 'empty.dcm'}: cannot read: empty file (0 bytes)"
    assert out.stdout.splitlines()[1].startswith(f"{one}: ok, 9 spots")   # a lone file: no "slice None"
    nothing = run("register", folder / "empty.dcm", folder / "truncated.dcm")
    assert nothing.returncode == 2 and nothing.stdout.count(": cannot read: ") == 2
    no_pixels = tmp_path / "no_pixels.dcm"
    ds = pydicom.dcmread(one)
    del ds.PixelData
    ds.save_as(no_pixels, enforce_file_format=True)
    out = run("register", no_pixels)
    assert out.returncode == 2
    assert out.stdout.strip() == (f"{no_pixels}: cannot read: no pixel data in this MR Image Storage object: "
                                  "the file is probably truncated")


def test_a_readable_file_with_a_bad_value_gets_one_warning_line(folder, tmp_path):
    data = bytearray((folder / "first_slice_0001.dcm").read_bytes())
    at = data.find(b"\x20\x00\x11\x00IS")         # SeriesNumber, "1 " -> "x ": not an IS value
    data[at + 8:at + 10] = b"x "
    odd = tmp_path / "odd.dcm"
    odd.write_bytes(bytes(data))
    out = run("register", odd)
    assert out.returncode == 0 and ": ok, 9 spots" in out.stdout
    assert out.stderr.strip() == f"chic-track register: warning: {odd}: Invalid value for VR IS: 'x'."


def test_nan_pixels_refuse_only_their_slice(tmp_path):
    slices = simulated(3, 10.0, 5)
    stack = np.stack([s.pixels for s in slices])
    stack[1, 40, 40] = np.nan
    geom = slices[0].ijk_to_ras.copy()
    geom[:3, 2] = slices[1].ijk_to_ras[:3, 3] - slices[0].ijk_to_ras[:3, 3]
    path = write_nrrd(image_from_array(stack, geom, thickness_mm=2.0), tmp_path / "nan.nrrd")
    out = run("register", path, "--json")
    assert out.returncode == 1
    rows = [json.loads(line) for line in out.stdout.splitlines()]
    assert [r["ok"] for r in rows] == [True, False, True]
    assert rows[1]["error"] == "1 of the slice's 25600 pixels are NaN or infinite"
    assert rows[0]["series_number"] is None       # NRRD: no DICOM series
    assert "Warning" not in out.stderr


def test_an_empty_roi_is_a_usage_error(folder):
    out = run("register", folder / "first_slice_0001.dcm", "--roi", 100, 100, 0, 0)
    assert out.returncode == 2 and out.stdout == ""
    assert out.stderr.strip() == ("chic-track register: --roi 100 100 0 0 holds no pixel: give I0 J0 I1 J1 "
                                  "with 0 <= I0 < I1 and 0 <= J0 < J1")


def test_closed_or_full_stdout_gives_one_line(folder):
    one = folder / "first_slice_0001.dcm"
    read_end, write_end = os.pipe()
    os.close(read_end)                                   # the reader has gone, as after `| head -1`
    try:
        gone = run("register", one, stdout=write_end, stderr=subprocess.PIPE)
    finally:
        os.close(write_end)
    assert gone.returncode == 1
    assert gone.stderr == ("chic-track: cannot write to standard output: its reader has gone (broken pipe); "
                           "stopped\n")
    with open("/dev/full", "w") as full:
        out = run("register", one, "--json", stdout=full, stderr=subprocess.PIPE)
    assert out.returncode == 1
    assert out.stderr == "chic-track: cannot write to standard output: no space left on device; stopped\n"
    closed = run("register", one, stdout=None, stderr=subprocess.PIPE, preexec_fn=lambda: os.close(1))
    assert closed.returncode == 2 and closed.stderr == "chic-track: standard output is closed\n"


def test_numeric_trouble_on_a_refused_slice_reaches_the_user_as_its_reason_only(tmp_path):
    # intensities near the float range: scaled to 1e300 the thesis method registers as at any
    # scale; up to the largest finite double its smoothing overflows (numpy warns), and each slice
    # is refused with a reason, the run goes on, nothing raw is printed
    slices = simulated(2, 10.0, 9)
    geom = slices[0].ijk_to_ras.copy()
    geom[:3, 2] = slices[1].ijk_to_ras[:3, 3] - slices[0].ijk_to_ras[:3, 3]
    path = write_nrrd(image_from_array(np.stack([s.pixels for s in slices]), geom, thickness_mm=2.0),
                      tmp_path / "huge.nrrd")
    data, header = nrrd.read(str(path))              # write_nrrd writes float32: 1e300 needs float64
    unit = data.astype(np.float64) / data.max()
    nrrd.write(str(path), unit * 1e300, header)
    out = run("register", path, "--method", "thesis")
    assert out.returncode == 0, out.stdout
    assert [line.split(": ", 1)[1].startswith("ok, ") for line in out.stdout.splitlines()] == [True, True]
    assert out.stderr == ""
    nrrd.write(str(path), unit * np.finfo(np.float64).max, header)
    out = run("register", path, "--method", "thesis")
    assert out.returncode == 1
    assert [line.split(": ", 1)[1].startswith("refused: ") for line in out.stdout.splitlines()] == [True, True]
    assert out.stderr == ""
