"""`dicom-serve` as a new user meets it: what a refused image's sender is told (a short, complete
ErrorComment) and what `chic-track history --refusals` shows afterwards (the whole reason); one log
line per tracked image; a start that fails leaves nothing behind; README's two storescu commands."""
import copy
import csv
import io
import json
import logging
import re
import socket
import subprocess
import sys
import urllib.request
from pathlib import Path

import numpy as np
import pydicom
import pytest
from pydicom.encaps import encapsulate
from pydicom.uid import CTImageStorage, ExplicitVRLittleEndian, JPEGLSLossless, MRImageStorage, generate_uid
from pynetdicom import AE
from support import WAIT_S, chic_listening, chic_track, stop

from CHICTracking.Logic.bench.dicom_intake import dcmtk_tool, simulated_slices, write_series
from CHICTracking.Logic.dicom.database import TrackingDB
from CHICTracking.Logic.dicom.history_queries import REFUSAL_FIELDS
from CHICTracking.Logic.dicom.schema import connect
from CHICTracking.Logic.dicom.server import DicomServer
from CHICTracking.Logic.tracking.pipeline import PipelineConfig, TrackingPipeline

ROOT = Path(__file__).resolve().parents[1]
JPEGLS_REASON = ("no decoder for JPEG-LS Lossless Image Compression is installed: pip install pylibjpeg "
                 "pylibjpeg-libjpeg (or gdcm, or pyjpegls)")


def run(*args) -> subprocess.CompletedProcess:
    return subprocess.run(chic_track(*map(str, args)), capture_output=True, text=True, timeout=120)


def variant(path: Path, **changes) -> pydicom.Dataset:
    """The data set of ``path`` with a new SOP Instance UID and ``changes``."""
    ds = pydicom.dcmread(path)
    ds.SOPInstanceUID = ds.file_meta.MediaStorageSOPInstanceUID = generate_uid()
    for name, value in changes.items():
        setattr(ds, name, value)
    return ds


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    return write_series(simulated_slices(3, seed=11), tmp_path_factory.mktemp("refusals") / "series")


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("refusal-server")
    srv = DicomServer(root / "db.sqlite", root / "store", port=0, pipeline=TrackingPipeline(PipelineConfig(crop=False)))
    srv.start()
    yield srv
    srv.stop(drain_s=30)


def send(server, datasets, port=None) -> list:
    """C-STORE each data set in one association (to `server`, or to a dicom-serve on `port`); the
    response data sets."""
    ae = AE(ae_title="TESTSCU")
    ae.add_requested_context(MRImageStorage, ExplicitVRLittleEndian)
    ae.add_requested_context(MRImageStorage, JPEGLSLossless)   # its own context: one syntax is accepted per context
    ae.add_requested_context(CTImageStorage, ExplicitVRLittleEndian)
    assoc = ae.associate("127.0.0.1", port or server.port, ae_title="CHICTRACK")
    assert assoc.is_established
    try:
        return [assoc.send_c_store(ds) for ds in datasets]
    finally:
        assoc.release()


def test_refused_images_get_a_short_phrase_and_history_keeps_the_whole_reason(server, files):
    jpegls = variant(files[0])
    jpegls.file_meta.TransferSyntaxUID = JPEGLSLossless
    jpegls.PixelData = encapsulate([b"\xff\xd8" + bytes(100)])
    jpegls["PixelData"].VR = "OB"
    ct = variant(files[0], SOPClassUID=CTImageStorage)
    ct.file_meta.MediaStorageSOPClassUID = CTImageStorage
    flat = variant(files[0])
    del flat.ImageOrientationPatient
    answers = send(server, [jpegls, ct, flat])
    assert [(a.Status, a.ErrorComment) for a in answers] == [
        (0xC000, "cannot decode JPEG-LS Lossless Image Compression"),
        (0x0122, "not an MR image: CT Image Storage"),
        (0xA900, "no ImageOrientationPatient, so the image has no geometry")]
    db = server.db.path

    text = run("history", "--db", db, "--refusals")
    assert text.returncode == 0, text.stderr
    lines = text.stdout.splitlines()
    assert len(lines) == 3
    assert f"{jpegls.SOPInstanceUID}  0xC000 cannot understand: {JPEGLS_REASON}" in lines[0]
    assert f"{ct.SOPInstanceUID}  0x0122 SOP class not supported: not an MR image: CT Image Storage" in lines[1]
    assert "0xA900 data set does not match SOP class: no ImageOrientationPatient" in lines[2]

    rows = [json.loads(line) for line in run("history", "--db", db, "--refusals", "--json").stdout.splitlines()]
    assert [(r["status"], r["status_code"], r["sop_instance_uid"]) for r in rows] == [
        ("0xC000", 0xC000, jpegls.SOPInstanceUID), ("0x0122", 0x0122, ct.SOPInstanceUID),
        ("0xA900", 0xA900, flat.SOPInstanceUID)]
    assert rows[0]["reason"] == JPEGLS_REASON and rows[1]["sop_class_uid"] == CTImageStorage
    assert rows[0]["sender"].startswith("TESTSCU@127.0.0.1:")

    table = list(csv.DictReader(io.StringIO(run("history", "--db", db, "--refusals", "--csv").stdout)))
    assert list(table[0]) == list(REFUSAL_FIELDS) and [r["reason"] for r in table] == [r["reason"] for r in rows]
    # the refused images are in no image record
    assert not {r["sop_instance_uid"] for r in rows} & {
        json.loads(line)["sop_instance_uid"] for line in run("history", "--db", db).stdout.splitlines()}


def test_dicom_serve_counts_and_shows_the_data_sets_it_refused(files, tmp_path):
    """What a new user met (issue 26): two data sets refused -- the same SOP Instance UID with other
    pixels (0x0111), one without pixel data (0xA900) -- are on the supervision page's refusal list
    with their status and reason, in its counters, and in the statistics line dicom-serve prints as
    it stops."""
    proc, ports = chic_listening("dicom-serve", "--listen", "127.0.0.1:0", "--db", str(tmp_path / "db.sqlite"),
                                 "--web", "127.0.0.1:0", "--no-crop", "--drain-s", str(WAIT_S), stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE,
                                 text=True)
    try:
        good = variant(files[0])
        other = copy.deepcopy(good)
        other.PixelData = bytes(len(good.PixelData))
        empty = variant(files[1])
        del empty.PixelData
        answers = send(None, [good, other, empty], port=ports["dicom"])
        assert [a.Status for a in answers] == [0x0000, 0x0111, 0xA900]
        # each refusal reaches the page before its C-STORE is answered
        with urllib.request.urlopen(f"http://127.0.0.1:{ports['web']}/state", timeout=WAIT_S) as response:
            state = json.loads(response.read())
        out, err = stop(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    listed = {r["status"]: r for r in state["refusals"] if r["kind"] == "data set"}
    assert set(listed) == {"0x0111", "0xA900"} and state["counters"]["data_sets_refused"] == 2
    assert listed["0x0111"]["text"] == (f"duplicate SOP instance: SOP Instance UID {good.SOPInstanceUID} already "
                                        "stored with different content")
    assert listed["0x0111"]["sop_instance_uid"] == good.SOPInstanceUID and listed["0x0111"]["frame"] is None
    assert listed["0xA900"]["text"] == "data set does not match SOP class: no pixel data"
    assert listed["0xA900"]["sender"].startswith("TESTSCU@127.0.0.1:")
    line = re.search(r"session 1: images 1, tracked 1, refused 0, poses published 1, untracked 0, "
                     r"refused on receipt 2 \((0x\w{4} 1), (0x\w{4} 1)\)\n", out)
    assert line and {line[1], line[2]} == {"0x0111 1", "0xA900 1"}, out


def test_each_tracked_image_gets_one_info_log_line(server, files, caplog):
    caplog.set_level(logging.INFO, logger="CHICTracking.Logic.dicom.worker")
    datasets = [variant(f) for f in files[1:]]
    assert [a.Status for a in send(server, datasets)] == [0, 0]
    assert server.worker.wait_idle(60)
    for ds in datasets:
        mine = [r for r in caplog.records
                if r.name == "CHICTracking.Logic.dicom.worker" and ds.SOPInstanceUID in r.getMessage()]
        assert len(mine) == 1 and mine[0].levelno == logging.INFO
        # the spots and the RMS residual once (the STATUS text's), the loop's and the target's parts
        # (fusion, no target), then the time and the outcome
        assert re.fullmatch(rf"tracked {ds.SOPInstanceUID} frame 0: OK tracked; spots 9, rms 0\.0\d\d mm[^;]*"
                            r"(?:; [^;]+)+, [0-9.]+ ms, published", mine[0].getMessage()), mine[0].getMessage()
        assert mine[0].getMessage().count("rms") == 1


def test_a_refused_image_gets_one_info_log_line_saying_what_and_why(server, files, caplog):
    """An image intake stores but registration refuses (noise, no fiducial): one INFO line, from
    the worker, naming the image and the reason; the pipeline adds none."""
    caplog.set_level(logging.INFO)
    noise = variant(files[0], SeriesInstanceUID=generate_uid())
    pixels = noise.pixel_array
    noise.PixelData = np.random.default_rng(3).integers(0, 100, pixels.shape).astype(pixels.dtype).tobytes()
    caplog.clear()
    assert [a.Status for a in send(server, [noise])] == [0]
    assert server.worker.wait_idle(60)
    # besides the association's own two lines (accepted, released)
    lines = [r for r in caplog.records if r.name.startswith("CHICTracking") and r.levelno >= logging.INFO
             and not r.getMessage().startswith("association TESTSCU from ")]
    assert len(lines) == 1 and lines[0].levelno == logging.INFO, [r.getMessage() for r in lines]
    assert re.fullmatch(rf"refused {noise.SOPInstanceUID} frame 0: NOT_FOUND not tracked: 0 spots found; "
                        r"chic needs at least 8 of its 9, [0-9.]+ ms, not published", lines[0].getMessage()), \
        lines[0].getMessage()


def test_a_start_that_fails_leaves_no_database_or_store_it_created(tmp_path):
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    port = taken.getsockname()[1]
    try:
        fresh = tmp_path / "fresh"
        fresh.mkdir()
        out = run("dicom-serve", "--listen", f"127.0.0.1:{port}", "--db", fresh / "tracking.sqlite")
        assert out.returncode == 2 and "cannot listen on 127.0.0.1" in out.stderr
        assert list(fresh.iterdir()) == []
        # a database and store that were there before stay
        kept = tmp_path / "kept"
        kept.mkdir()
        TrackingDB(kept / "tracking.sqlite").close()
        (kept / "tracking-images").mkdir()
        out = run("dicom-serve", "--listen", f"127.0.0.1:{port}", "--db", kept / "tracking.sqlite")
        assert out.returncode == 2
        assert {p.name for p in kept.iterdir()} == {"tracking.sqlite", "tracking-images"}
        conn = connect(kept / "tracking.sqlite")
        assert conn.execute("SELECT COUNT(*) FROM sessions").fetchone()[0] == 1   # the failed start's, ended
        conn.close()
    finally:
        taken.close()


def test_readme_storescu_commands_as_written(server, files, tmp_path):
    readme = (ROOT / "docs" / "user-guide.md").read_text()   # README's DICOM section lives there
    dcmtk = re.search(r"`(TCP_NODELAY=1 /usr/bin/storescu -aec CHICTRACK host 11112 series/\*\.dcm)`", readme)
    pynetdicom = re.search(r"`(python -m pynetdicom storescu -aec CHICTRACK host 11112 series/)`", readme)
    assert dcmtk and pynetdicom, "the user guide's storescu examples changed: update this test"
    # README's reason to name dcmtk's by its path: inside the venv `storescu` is pynetdicom's
    assert Path(sys.executable).with_name("storescu").exists() and dcmtk_tool("storescu") == "/usr/bin/storescu"
    before = len(server.db.query("SELECT id FROM images"))
    for n, command in enumerate((dcmtk[1], pynetdicom[1])):
        folder = tmp_path / f"series{n}"
        folder.mkdir()
        for f in files:
            variant(f).save_as(folder / f.name, enforce_file_format=True)
        line = (command.replace("host 11112", f"127.0.0.1 {server.port}").replace("series/", f"{folder}/")
                .replace("python -m", f"{sys.executable} -m"))
        done = subprocess.run(["bash", "-c", line], capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stdout + done.stderr
    assert len(server.db.query("SELECT id FROM images")) == before + 2 * len(files)
