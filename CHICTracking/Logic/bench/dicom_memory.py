"""`chic-track bench-soak --parts dicom-memory`: `dicom-serve`'s memory under large images.

`images` noise-only MR slices of `size` x `size` 16-bit pixels (8192: 128 MiB each, a whole volume's
worth of pixels in one frame) go to `dicom-serve --memory-budget-mb budget_mb` (a child process,
full-image tracking) from `senders` dcmtk storescu at once, each told not to halt on a failure.
Reported: each C-STORE's answer (Success, or 0xA700 when the budget had no room in time), the
images stored and tracked, and the server's resident memory at the start and at its peak (VmHWM).
OK when every acknowledged image is stored and tracked, every refused one is not stored, and the
peak stays within `bound_mib`: the start, the budget, the tracker's work on one frame (about 20
bytes a pixel, outside the budget) and what each sender's data set holds before its turn (twice
its bytes).
"""
from __future__ import annotations

import os
import re
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pydicom

from ..core.image_io import SliceImage, write_dicom_series
from ..core.simulate import standard_geometry
from .dicom_intake import dcmtk_tool
from .soak import memory_mib, start_dicom_serve, wait_results

TRACKER_BYTES_PER_PIXEL = 24   # the registration's work on one full frame (measured: 20)
SLACK_MIB = 128.0


@dataclass(frozen=True)
class DicomMemoryOptions:
    """Images, pixels (rows = columns), storescu at once, MiB."""
    images: int = 12
    size: int = 8192
    senders: int = 4
    budget_mb: float = 1024.0


@dataclass
class DicomMemoryReport:
    options: DicomMemoryOptions
    statuses: dict = field(default_factory=dict)   # C-STORE answer at the senders -> count
    acknowledged: int = 0
    refused: int = 0                               # 0xA700, out of resources
    stored: int = 0
    tracked: int = 0
    refused_but_stored: int = 0
    acknowledged_not_stored: int = 0
    rss_mib: dict = field(default_factory=dict)    # start, peak
    bound_mib: float = 0.0
    wall_s: float = 0.0

    @property
    def ok(self) -> bool:
        return (self.acknowledged + self.refused == self.options.images and not self.acknowledged_not_stored
                and not self.refused_but_stored and self.tracked == self.stored
                and self.rss_mib.get("peak", float("inf")) <= self.bound_mib)

    def as_dict(self) -> dict:
        d = asdict(self)
        d["ok"] = self.ok
        return d


def write_noise_images(count: int, size: int, folder: Path) -> list[Path]:
    """`count` MR files of `size` x `size` noise, one series each, written one at a time (their
    pixels are made in bands of rows, so the writer holds one image at a time)."""
    rng = np.random.default_rng(0)
    paths = []
    for n in range(count):
        pixels = np.empty((size, size), np.float32)
        for j in range(0, size, 512):
            pixels[j:j + 512] = np.abs(rng.normal(40.0, 50.0, (min(512, size - j), size)))
        paths += write_dicom_series([SliceImage(pixels, standard_geometry((size, size)), "noise")], folder / f"{n:03d}")
        del pixels
    return paths


def _send(tool: str, port: int, files, answers: dict, lock) -> None:
    """One storescu association for `files`, going on after a failure; each file's answer (the
    status text storescu prints) into `answers`."""
    proc = subprocess.Popen([tool, "-v", "-nh", "-aec", "CHICTRACK", "127.0.0.1", str(port), *map(str, files)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, "TCP_NODELAY": "1"})
    assert proc.stdout is not None   # a PIPE
    current = None
    for line in proc.stdout:
        if "Sending file:" in line:
            current = line.split("Sending file:", 1)[1].strip()
        elif current is not None and (answer := re.search(r"Received Store Response \(([^)]*)\)", line)):
            with lock:
                answers[current] = answer[1]
            current = None
    proc.wait()


def run_dicom_memory(options: DicomMemoryOptions, folder, out=None) -> DicomMemoryReport:
    """The run of the module docstring, in `folder` (the images, the database, the store)."""
    out = out or sys.stdout
    tool = dcmtk_tool("storescu")
    if tool is None:
        raise FileNotFoundError("dcmtk storescu not found (apt-get install dcmtk)")
    folder = Path(folder)
    report = DicomMemoryReport(options)
    print(f"bench-soak dicom-memory: {options.images} images of {options.size} x {options.size} from "
          f"{options.senders} storescu at once, --memory-budget-mb {options.budget_mb:g}", file=out, flush=True)
    files = write_noise_images(options.images, options.size, folder / "in")
    uid_of = {str(p): str(pydicom.dcmread(p, stop_before_pixels=True).SOPInstanceUID) for p in files}
    db = folder / "tracking.sqlite"
    t0 = time.monotonic()
    server, port = start_dicom_serve(db, folder / "store", "--memory-budget-mb", f"{options.budget_mb:g}")
    try:
        start = memory_mib(server.pid)
        answers: dict[str, str] = {}   # path -> the status storescu printed
        lock = threading.Lock()
        senders = [threading.Thread(target=_send, args=(tool, port, files[k::options.senders], answers, lock))
                   for k in range(options.senders)]
        for sender in senders:
            sender.start()
        for sender in senders:
            sender.join()
        conn = sqlite3.connect(db)
        try:
            stored_count = conn.execute("SELECT COUNT(*) FROM images").fetchone()[0]
        finally:
            conn.close()
        wait_results(db, stored_count, 600)
        report.rss_mib = {"start": start, "peak": memory_mib(server.pid, "VmHWM")}
    finally:
        server.send_signal(signal.SIGTERM)
        server.wait(120)
    report.wall_s = time.monotonic() - t0
    for answer in answers.values():
        report.statuses[answer] = report.statuses.get(answer, 0) + 1
    acknowledged = {p for p, a in answers.items() if a == "Success"}
    refused = {p for p, a in answers.items() if "OutOfResources" in a}
    report.acknowledged, report.refused = len(acknowledged), len(refused)
    conn = sqlite3.connect(db)
    try:
        stored = {r[0] for r in conn.execute("SELECT sop_instance_uid FROM images")}
        report.tracked = conn.execute("SELECT COUNT(DISTINCT image_id) FROM results").fetchone()[0]
    finally:
        conn.close()
    report.stored = len(stored)
    report.acknowledged_not_stored = sum(uid_of[p] not in stored for p in acknowledged)
    report.refused_but_stored = sum(uid_of[p] in stored for p in refused)
    pixels = options.size * options.size
    report.bound_mib = (report.rss_mib["start"] + options.budget_mb + pixels * TRACKER_BYTES_PER_PIXEL / 2 ** 20
                        + options.senders * 2 * files[0].stat().st_size / 2 ** 20 + SLACK_MIB)
    m = report.rss_mib
    print(f"dicom-serve: {report.acknowledged} acknowledged, {report.refused} refused (0xA700) of {options.images}; "
          f"stored {report.stored}, tracked {report.tracked}; acknowledged but not stored "
          f"{report.acknowledged_not_stored}, refused but stored {report.refused_but_stored}; RSS MiB: start "
          f"{m['start']:.0f}, peak {m['peak']:.0f} (bound {report.bound_mib:.0f}); {report.wall_s:.0f} s; "
          f"{'OK' if report.ok else 'FAILED'}", file=out, flush=True)
    return report

