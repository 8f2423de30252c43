"""`dicom-serve` with dcmtk's storescu/echoscu as the real sending clients.

One in-process server for the module (full images, so its poses can be compared with `register`);
the failure cases each get their status and leave the server serving.  Disk-full and database
failures are injected into the intake directly (no sender can cause them).
"""

import errno
import shutil
import sqlite3
import subprocess

import numpy as np
import pydicom
import pytest
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.encaps import encapsulate, generate_frames
from pydicom.uid import ExplicitVRLittleEndian, generate_uid
from support import WAIT_S, wait_for

from CHICTracking.Logic.bench.dicom_intake import dcmtk_tool, simulated_poses, simulated_slices, storescu, write_series
from CHICTracking.Logic.core.crlb import pose_crlb
from CHICTracking.Logic.core.image_io import slices_from_dataset
from CHICTracking.Logic.core.thesis_parameters import thesis_parameters, wrap_deg
from CHICTracking.Logic.dicom import intake as dicom_intake
from CHICTracking.Logic.dicom.database import TrackingDB
from CHICTracking.Logic.dicom.folder_watcher import FolderWatcher
from CHICTracking.Logic.dicom.history_queries import history_rows
from CHICTracking.Logic.dicom.intake import Intake
from CHICTracking.Logic.dicom.schema import connect
from CHICTracking.Logic.dicom.server import DicomServer
from CHICTracking.Logic.tracking.pipeline import PipelineConfig, TrackingPipeline

STORESCU, ECHOSCU = dcmtk_tool("storescu"), dcmtk_tool("echoscu")
pytestmark = pytest.mark.skipif(not (STORESCU and ECHOSCU), reason="dcmtk storescu/echoscu not installed")
N_SERIES = 5


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("dicom-data")
    slices = simulated_slices(N_SERIES + 4, seed=3)
    return {"root": root,
            "series": write_series(slices[:N_SERIES], root / "series"),
            "multiframe": write_series(slices[N_SERIES:], root / "multiframe", multiframe=True)}


def full_image_pipeline():
    return TrackingPipeline(PipelineConfig(crop=False))


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("dicom-server")
    srv = DicomServer(root / "db.sqlite", root / "store", host="127.0.0.1", port=0, pipeline=full_image_pipeline())
    srv.start()
    yield srv
    srv.stop(drain_s=30)


def _send(server, files, *extra):
    return storescu("127.0.0.1", server.port, files, extra=("-v", "-nh", *extra))


def _responses(proc):
    """storescu -v prints one 'Received Store Response (...)' per file sent."""
    return [line.split("(", 1)[1].rstrip(")") for line in (proc.stdout + proc.stderr).splitlines()
            if "Received Store Response" in line]


def _rows(server):
    server.worker.wait_idle(60)
    conn = connect(server.db.path)
    try:
        return {(r["sop_instance_uid"], r["frame"]): r for r in history_rows(conn, server.session_id)}
    finally:
        conn.close()


def _echo(server):
    return subprocess.run([ECHOSCU, "-aec", server.aet, "127.0.0.1", str(server.port)],
                          capture_output=True, text=True, timeout=30).returncode


def _uid(path):
    return str(pydicom.dcmread(path, stop_before_pixels=True).SOPInstanceUID)


def test_echo(server):
    assert _echo(server) == 0


def test_series_poses_match_the_truth(server, data):
    """Every image of a series sent with dcmtk's storescu is stored, tracked and published, and its
    stored pose is the simulation's truth within 4 sigma, sigma = 1.25 x the Cramer-Rao bound (the
    bench's RMS/CRLB is 0.9-1.24), plus 0.01 mm / 0.05 deg for the model's own sigma; the uint16
    storage adds a quantisation far below the noise."""
    proc = _send(server, data["series"])
    assert proc.returncode == 0, proc.stderr
    assert _responses(proc) == ["Success"] * N_SERIES
    rows = _rows(server)
    truths = simulated_poses(N_SERIES + 4)[:N_SERIES]
    for path, truth in zip(data["series"], truths, strict=True):
        row = rows[(_uid(path), 0)]
        assert row["ok"] and row["published"] is True and row["status_code"] == 1
        image = slices_from_dataset(pydicom.dcmread(path))[0]
        tt = thesis_parameters(truth, image.ijk_to_ras)
        limit = {k: 4 * 1.25 * v for k, v in pose_crlb("chic", truth, image.ijk_to_ras).items()}
        for key in ("depth_mm", "elevation_deg", "twist_deg"):
            floor = 0.01 if key.endswith("_mm") else 0.05
            assert abs(row[key] - getattr(tt, key)) <= limit[key] + floor, key
        assert abs(wrap_deg(row["direction_deg"] - tt.direction_deg)) <= limit["direction_deg"] + 0.05
        for axis, key in enumerate(("centre_x_mm", "centre_y_mm")):
            assert abs(row["centre_mm"][axis] - tt.centre_mm[axis]) <= limit[key] + 0.01, key
        stored = pydicom.dcmread(row["source"])
        assert stored.SOPInstanceUID == _uid(path)
        np.testing.assert_array_equal(stored.pixel_array, pydicom.dcmread(path).pixel_array)


def test_multiframe_instance_tracks_every_frame(server, data):
    (path,) = data["multiframe"]
    proc = _send(server, [path])
    assert _responses(proc) == ["Success"], proc.stderr
    uid = _uid(path)
    rows = _rows(server)
    frames = sorted(f for (u, f) in rows if u == uid)
    assert frames == [0, 1, 2, 3]
    assert all(rows[(uid, f)]["ok"] for f in frames)
    assert [rows[(uid, f)]["slice"] for f in frames] == frames


def _mr(path):
    return pydicom.dcmread(path)


def _save(ds, path):
    ds.save_as(path, enforce_file_format=True)
    return path


def _new_uid(ds):
    ds.SOPInstanceUID = ds.file_meta.MediaStorageSOPInstanceUID = generate_uid()
    return ds


def _basic_text_sr(path):
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.88.11"
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = Dataset()
    ds.file_meta = meta
    ds.SOPClassUID, ds.SOPInstanceUID = meta.MediaStorageSOPClassUID, meta.MediaStorageSOPInstanceUID
    ds.StudyInstanceUID, ds.SeriesInstanceUID, ds.Modality = generate_uid(), generate_uid(), "SR"
    return _save(ds, path)


def test_unusable_datasets_refused_with_their_status(server, data, tmp_path):
    src = data["series"][0]
    no_geometry = _new_uid(_mr(src))
    del no_geometry.ImagePositionPatient
    no_pixels = _new_uid(_mr(src))
    del no_pixels.PixelData
    truncated = _new_uid(_mr(src))
    truncated.PixelData = truncated.PixelData[: len(truncated.PixelData) // 2]
    plain = _save(_new_uid(_mr(src)), tmp_path / "plain.dcm")
    jpeg_ls = tmp_path / "jpegls.dcm"
    subprocess.run([dcmtk_tool("dcmcjpls"), str(plain), str(jpeg_ls)], check=True)
    rle = tmp_path / "rle.dcm"
    subprocess.run([dcmtk_tool("dcmcrle"), str(_save(_new_uid(_mr(src)), tmp_path / "p2.dcm")), str(rle)],
                   check=True)
    corrupt = pydicom.dcmread(rle)
    frame = bytearray(next(generate_frames(corrupt.PixelData, number_of_frames=1)))
    frame[0:4] = (9).to_bytes(4, "little")  # RLE header: 9 segments, where 16-bit grey has 2
    corrupt.PixelData = encapsulate([bytes(frame)])
    corrupt_rle = _save(corrupt, tmp_path / "rle-corrupt.dcm")
    cases = [
        (_basic_text_sr(tmp_path / "sr.dcm"), 0x0122, "Refused: SOPClassNotSupported", "not an MR image"),
        (_save(no_geometry, tmp_path / "nogeo.dcm"), 0xA900, "Error: DataSetDoesNotMatchSOPClass",
         "ImagePositionPatient"),
        (_save(no_pixels, tmp_path / "nopix.dcm"), 0xA900, "Error: DataSetDoesNotMatchSOPClass",
         "no pixel data"),
        (_save(truncated, tmp_path / "trunc.dcm"), 0xC000, "Error: CannotUnderstand",
         "cannot decode pixel data"),
        (jpeg_ls, 0xC000, "Error: CannotUnderstand", "JPEG-LS"),
        (corrupt_rle, 0xC000, "Error: CannotUnderstand", "RLE Lossless"),
    ]
    # storescu proposes a compressed syntax only when asked to; the data then travel compressed.
    extra = {jpeg_ls: ("-xt",), corrupt_rle: ("-xr",)}
    before = server.db.query("SELECT COUNT(*) FROM images")[0][0]
    for path, status, text, reason in cases:
        proc = _send(server, [path], *extra.get(path, ()))
        assert _responses(proc) == [text], (path, proc.stderr)
        refusal = server.db.query("SELECT status, reason FROM refusals WHERE sop_instance_uid=?",
                                  (_uid(path),))
        assert [r[0] for r in refusal] == [status]
        assert reason in refusal[0][1]
        assert _echo(server) == 0
    assert server.db.query("SELECT COUNT(*) FROM images")[0][0] == before
    good = _save(_new_uid(_mr(src)), tmp_path / "good.dcm")
    assert _responses(_send(server, [good])) == ["Success"]


def test_duplicates(server, data, tmp_path):
    src = _save(_new_uid(_mr(data["series"][1])), tmp_path / "orig.dcm")
    assert _responses(_send(server, [src])) == ["Success"]
    uid = _uid(src)
    count = server.db.query("SELECT COUNT(*) FROM images WHERE sop_instance_uid=?", (uid,))[0][0]
    assert count == 1
    # An identical resend (a scanner retrying) is a success and adds nothing.
    assert _responses(_send(server, [src])) == ["Success"]
    changed = _mr(src)
    changed.SeriesDescription = "edited"
    changed_path = _save(changed, tmp_path / "changed.dcm")
    assert _responses(_send(server, [changed_path])) == ["Unknown Status: 0x111"]  # dcmtk has no name for 0x0111
    assert server.db.query("SELECT COUNT(*) FROM images WHERE sop_instance_uid=?", (uid,))[0][0] == 1
    status = server.db.query("SELECT status FROM refusals WHERE sop_instance_uid=?", (uid,))
    assert [r[0] for r in status] == [0x0111]


def test_folder_watcher(tmp_path, data):
    watch = tmp_path / "export"
    watch.mkdir()
    srv = DicomServer(tmp_path / "w.sqlite", tmp_path / "store", host="127.0.0.1", port=0,
                      watch_dir=watch, pipeline=full_image_pipeline())
    srv.watcher.interval_s = 0.05
    srv.start()
    try:
        (watch / "notes.txt").write_text("not DICOM")
        (watch / "slice.dcm.part").write_bytes(b"half written")
        sub = watch / "series"
        sub.mkdir()
        for path in data["series"][:2]:
            shutil.copy(path, sub / path.name)
        assert wait_for(lambda: srv.db.query("SELECT COUNT(*) FROM results")[0][0] == 2, 2 * WAIT_S)
        assert tuple(srv.db.query("SELECT COUNT(*), SUM(ok) FROM results")[0]) == (2, 2)
        refused = srv.db.query("SELECT status FROM refusals")
        assert [r[0] for r in refused] == [0xC000]  # notes.txt, once; the .part file is skipped
        uids = {r[0] for r in srv.db.query("SELECT sop_instance_uid FROM images")}
        assert uids == {_uid(p) for p in data["series"][:2]}
    finally:
        srv.stop(drain_s=5)


def test_two_associations_at_once(server, tmp_path, data):
    series = [write_series(simulated_slices(3, shape=(64, 64), fiducial=None, seed=s), tmp_path / f"s{s}")
              for s in (1, 2)]
    procs = [subprocess.Popen([STORESCU, "-aec", server.aet, "127.0.0.1", str(server.port), *map(str, files)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE) for files in series]
    assert [p.wait(60) for p in procs] == [0, 0]
    rows = _rows(server)
    for files in series:
        assert all((_uid(p), 0) in rows for p in files)


def _intake(tmp_path):
    db = TrackingDB(tmp_path / "i.sqlite")
    return db, Intake(db, tmp_path / "store", db.start_session("test"))


def test_file_write_failure_is_out_of_resources_and_leaves_nothing(tmp_path, data, monkeypatch):
    db, intake = _intake(tmp_path)

    def disk_full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(dicom_intake.os, "fsync", disk_full)
    outcome = intake.accept_part10(data["series"][0].read_bytes(), sender="test")
    assert (outcome.status, outcome.ok) == (0xA700, False)
    assert "No space left" in outcome.reason
    assert db.query("SELECT COUNT(*) FROM images")[0][0] == 0
    assert not [p for p in (tmp_path / "store").rglob("*") if p.is_file()]
    db.close()


def test_database_failure_is_out_of_resources_and_removes_the_file(tmp_path, data, monkeypatch):
    db, intake = _intake(tmp_path)

    def broken(**kwargs):
        raise sqlite3.OperationalError("disk I/O error")
    monkeypatch.setattr(db, "add_instance", broken)
    outcome = intake.accept_part10(data["series"][0].read_bytes(), sender="test")
    assert outcome.status == 0xA700 and "disk I/O error" in outcome.reason
    assert not [p for p in (tmp_path / "store").rglob("*") if p.is_file()]
    db.close()


def test_watcher_takes_a_file_only_when_stable_and_again_when_it_changes(tmp_path, data):
    db, intake = _intake(tmp_path)
    watch = tmp_path / "export"
    watch.mkdir()
    watcher = FolderWatcher(watch, intake)
    content = data["series"][2].read_bytes()
    target = watch / "img.dcm"
    target.write_bytes(content[: len(content) // 2])
    assert watcher.poll() == []            # first sight: wait one poll
    (path, first), = watcher.poll()        # unchanged since: taken, and it is truncated
    assert path == target and first.status == 0xC000
    assert watcher.poll() == []            # not retried while unchanged
    target.write_bytes(content)            # the exporter finishes the file
    assert watcher.poll() == []
    (_, second), = watcher.poll()
    assert second.ok and len(second.image_ids) == 1
    db.close()


def test_stored_paths_are_absolute(tmp_path, data, monkeypatch):
    monkeypatch.chdir(tmp_path)
    db = TrackingDB("rel.sqlite")
    intake = Intake(db, "rel-store", db.start_session("test"))
    assert intake.accept_part10(data["series"][0].read_bytes(), sender="test").ok
    (path,) = [r[0] for r in db.query("SELECT file_path FROM images")]
    assert path.startswith(str(tmp_path)) and pydicom.dcmread(path).SOPInstanceUID
    db.close()
