"""The memory budget of `dicom-serve` (README "Security", docs/design.md §9), through the real server
with pynetdicom and dcmtk's storescu as senders: every instance reserves what taking it costs
(`intake_cost`) before its pixel data are read; one with no room waits, then is refused with 0xA700
and is not stored (never acknowledged and then lost); the frames waiting to be tracked are bounded
by bytes (the worker's cache gives them back to intake and reads them from their files later), so
twenty-odd images queued behind a busy tracker cost the budget, not twenty-odd decoded frames.
Decoded frames are float32 where that is exact (16-bit samples), float64 where it is not.

The tracker is held busy by a result hook that waits (`on_result` runs on the worker's thread with
the tracked frame still reserved), so the backlog is there whatever the machine's speed."""
import threading
import tracemalloc

import numpy as np
import pydicom
import pytest
from pynetdicom import AE
from pynetdicom.sop_class import MRImageStorage
from support import wait_for

from CHICTracking.Logic.bench.dicom_intake import dcmtk_tool, simulated_slices, storescu, write_series
from CHICTracking.Logic.core.image_io import frame_dtype, slices_from_dataset
from CHICTracking.Logic.dicom.database import TrackingDB
from CHICTracking.Logic.dicom.folder_watcher import FolderWatcher
from CHICTracking.Logic.dicom.intake import Intake, StoreStatus, intake_cost
from CHICTracking.Logic.dicom.memory_budget import MIB, MemoryBudget
from CHICTracking.Logic.dicom.server import DicomServer
from CHICTracking.Logic.tracking.pipeline import PipelineConfig, TrackingPipeline


def cost_of(path) -> int:
    return intake_cost(path.stat().st_size, 0, pydicom.dcmread(path, stop_before_pixels=True))


class BusyTracker:
    """`on_result` for the server: every result waits for `go` (the worker keeps its frame
    reserved meanwhile); `tracked` counts the results."""

    def __init__(self):
        self.go, self.tracked, self._lock = threading.Event(), 0, threading.Lock()

    def __call__(self, pending, result_id, committed_unix):
        with self._lock:
            self.tracked += 1
        self.go.wait(120)


@pytest.fixture
def busy():
    tracker = BusyTracker()
    yield tracker
    tracker.go.set()


def server_for(tmp_path, busy, budget_bytes, wait_s):
    server = DicomServer(tmp_path / "db.sqlite", tmp_path / "store", port=0, on_result=busy,
                         pipeline=TrackingPipeline(PipelineConfig(crop=False)),
                         memory_budget_mb=budget_bytes / MIB, memory_wait_s=wait_s)
    server.start()
    return server


def c_store(port, path):
    ae = AE(ae_title="SCANNER")
    ae.add_requested_context(MRImageStorage, pydicom.uid.ExplicitVRLittleEndian)
    ae.acse_timeout = ae.network_timeout = ae.dimse_timeout = 60
    assoc = ae.associate("127.0.0.1", port, ae_title="CHICTRACK")
    assert assoc.is_established
    status = assoc.send_c_store(pydicom.dcmread(path))
    assoc.release()
    return status


def stored(server):
    return [r[0] for r in server.db.query("SELECT sop_instance_uid FROM images ORDER BY id")]


def test_an_image_with_no_room_waits_then_is_refused_with_0xA700_and_is_not_stored(tmp_path, busy):
    files = write_series(simulated_slices(2, shape=(256, 256), fiducial=None), tmp_path / "in")
    frame_bytes = 256 * 256 * 4
    # room for one image being taken, not beside the frame the tracker holds
    server = server_for(tmp_path, busy, cost_of(files[1]) + frame_bytes // 2, wait_s=1.0)
    try:
        assert c_store(server.port, files[0]).Status == 0x0000
        assert wait_for(lambda: busy.tracked == 1)
        refused = c_store(server.port, files[1])
        assert refused.Status == StoreStatus.OUT_OF_RESOURCES
        assert refused.ErrorComment == "no memory for it now: send it again later"
        assert stored(server) == [pydicom.dcmread(files[0]).SOPInstanceUID]
        (reason,), = server.db.query("SELECT reason FROM refusals")
        assert reason.startswith("no room in the --memory-budget-mb ") and "MiB after 1 s: send it again" in reason
        # the same image, given time: it waits for the tracker to give its frame back, and is stored
        server.intake.memory_wait_s = 120
        answer = []
        sender = threading.Thread(target=lambda: answer.append(c_store(server.port, files[1])))
        sender.start()
        assert wait_for(lambda: server.budget.waiting == 1)
        busy.go.set()
        sender.join(120)
        assert answer[0].Status == 0x0000
        assert len(stored(server)) == 2
        assert server.worker.wait_idle(60)
    finally:
        busy.go.set()
        server.stop(drain_s=0)


def test_an_image_larger_than_the_whole_budget_is_refused_at_once(tmp_path):
    path = write_series(simulated_slices(1, shape=(256, 256), fiducial=None), tmp_path / "in")[0]
    db = TrackingDB(tmp_path / "db.sqlite")
    try:
        intake = Intake(db, tmp_path / "store", db.start_session("t"), budget=MemoryBudget(cost_of(path) - 1),
                        memory_wait_s=3600)   # it never fits: no wait
        outcome = intake.accept_part10(path.read_bytes(), sender="test")
        assert outcome.status == StoreStatus.OUT_OF_RESOURCES and outcome.comment == "over the memory budget"
        assert "MiB to decode, over the whole --memory-budget-mb" in outcome.reason and not outcome.no_room
        assert intake.budget.in_use == 0
    finally:
        db.close()


@pytest.mark.skipif(not dcmtk_tool("storescu"), reason="dcmtk storescu not installed")
def test_images_queued_behind_a_busy_tracker_cost_the_budget_and_none_is_lost(tmp_path, busy):
    """The worker kept up to 64 decoded frames in memory whatever their size (float64): 24 images
    of 512 x 512 queued behind it cost 62 MiB at their peak; with a budget of four images' intake
    (14 MiB) the frames past it are dropped and read back from their files, and every image is
    acknowledged, stored and then tracked."""
    files = write_series(simulated_slices(25, shape=(512, 512), fiducial=None), tmp_path / "in")
    cost, size = cost_of(files[0]), files[0].stat().st_size
    server = server_for(tmp_path, busy, 4 * cost, wait_s=60.0)
    try:
        assert c_store(server.port, files[0]).Status == 0x0000
        assert wait_for(lambda: busy.tracked == 1)   # the tracker is busy from here on
        tracemalloc.start()
        try:
            tracemalloc.reset_peak()
            base = tracemalloc.get_traced_memory()[0]
            senders, results = [], []
            for k in range(4):
                chunk = files[1 + k::4]
                senders.append(threading.Thread(target=lambda c=chunk: results.append(
                    storescu("127.0.0.1", server.port, c, aet="SCANNER", extra=("-nh",)))))
                senders[-1].start()
            for sender in senders:
                sender.join(300)
            peak = tracemalloc.get_traced_memory()[1] - base
        finally:
            tracemalloc.stop()
        assert [r.returncode for r in results] == [0] * 4, [r.stderr for r in results]
        assert len(stored(server)) == 25
        # the budget, plus what each of the four senders' data sets holds before its turn
        # (pynetdicom's buffer and ours, and a PDU of at most 1 MiB being read)
        assert peak <= 4 * cost + 4 * (2 * size + MIB) + 2 * MIB, f"{peak / MIB:.1f} MiB"
        assert server.budget.peak_bytes <= server.budget.limit_bytes
        busy.go.set()
        assert server.worker.wait_idle(120)
        assert server.db.query("SELECT COUNT(*) FROM results")[0][0] == 25
    finally:
        busy.go.set()
        server.stop(drain_s=0)


def test_a_watched_file_refused_for_want_of_room_is_taken_again(tmp_path):
    watch = tmp_path / "export"
    path = write_series(simulated_slices(1, shape=(64, 64), fiducial=None), watch)[0]
    db = TrackingDB(tmp_path / "db.sqlite")
    try:
        budget = MemoryBudget(cost_of(path))
        intake = Intake(db, tmp_path / "store", db.start_session("t"), budget=budget, memory_wait_s=0)
        watcher = FolderWatcher(watch, intake)
        held = budget.reserve(budget.limit_bytes, 0)   # another image being taken
        assert watcher.poll() == []                    # seen; stable from the next poll on
        assert watcher.poll() == []                    # refused: no room
        assert db.query("SELECT COUNT(*) FROM refusals")[0][0] == 1
        held.release()
        [(_, outcome)] = watcher.poll()
        assert outcome.ok and db.query("SELECT COUNT(*) FROM images")[0][0] == 1
    finally:
        db.close()


def test_frames_are_float32_where_that_is_exact_and_float64_where_it_is_not(tmp_path):
    path = write_series(simulated_slices(1, shape=(64, 64), fiducial=None), tmp_path / "in")[0]
    ds = pydicom.dcmread(path)
    stored_values = ds.pixel_array.astype(np.float64) * float(ds.RescaleSlope) + float(ds.RescaleIntercept)
    [image] = slices_from_dataset(ds)
    assert image.pixels.dtype == np.float32 and frame_dtype(ds) == np.float32
    # 16-bit samples are exact in float32; their rescale within 2^-24 of the value
    np.testing.assert_allclose(image.pixels, stored_values, rtol=2.0 ** -23, atol=0)
    for keyword, value in (("RescaleSlope", "1e300"), ("RescaleIntercept", "1e35")):
        extreme = pydicom.dcmread(path)
        setattr(extreme, keyword, value)
        [image] = slices_from_dataset(extreme)
        assert image.pixels.dtype == np.float64 and np.isfinite(image.pixels).all()
    wide = pydicom.dcmread(path)
    samples = wide.pixel_array.astype(np.uint32)
    wide.BitsAllocated, wide.BitsStored, wide.HighBit = 32, 32, 31
    wide.PixelData = samples.tobytes()
    assert slices_from_dataset(wide)[0].pixels.dtype == np.float64
