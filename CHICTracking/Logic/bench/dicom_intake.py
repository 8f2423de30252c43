"""`chic-track bench-dicom`: DICOM intake throughput and latency, with dcmtk's storescu as sender.

    chic-track bench-dicom [--images 60] [--size 160] [--rate HZ] [--no-crop] [--storescu-nagle] [--json]

Simulates a moving CHIC frame in a fixed standard slice (docs/design.md §4), writes the series as MR Image
Storage files, starts a ``DicomServer`` on loopback (temporary database and store) and sends the
files with ``storescu``: all in one association (burst, default) or one association per image at
``--rate`` Hz (paced, like a scanner sending each image as it is reconstructed).  Measured:

- ``accepted_images_per_s``  images acknowledged per second of storescu wall time (burst: intake
  throughput — receive, validate, fsync, commit — while the tracker works behind it);
- ``tracked_images_per_s``   images per second from the first send to the last result commit;
- ``latency_ms`` p50/p99     per image, from the moment its C-STORE data set was complete (its last
  byte: when the handler runs) to the commit of its result; in a burst this includes the wait
  behind earlier images, paced it is the intake + tracking + commit time;
- ``drain_ms``               from storescu's exit (the association's last byte) to the last result
  commit — the backlog the tracker still had when the sender finished.

The helpers ``simulated_slices`` / ``write_series`` / ``dcmtk_tool`` are also the test suite's.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from ..core.fiducial_model import FiducialModel
from ..core.image_io import SliceImage, write_dicom_series
from ..core.simulate import SimulationOptions, simulate_slice, standard_geometry
from ..core.thesis_parameters import pose_from_thesis_parameters
from ..tracking.pipeline import PipelineConfig, TrackingPipeline


def dcmtk_tool(name: str) -> str | None:
    """Path of a dcmtk binary.  /usr/bin first: a pyenv shim of the same name may shadow it."""
    candidate = Path("/usr/bin") / name
    if candidate.is_file() and os.access(candidate, os.X_OK):
        return str(candidate)
    return shutil.which(name)


def simulated_slices(n: int, shape=(160, 160), seed: int = 0, fiducial: str | None = "chic"
                     ) -> list[SliceImage]:
    """``n`` standard slices of a frame moving slowly and periodically through one fixed plane
    (steps below 0.5 mm and 1°, elevation 7–23°, within the measurement range);
    ``fiducial=None`` gives noise-only images (cheap intake load: they are refused by tracking)."""
    rng = np.random.default_rng(seed)
    geometry = standard_geometry(shape)
    if fiducial is None:
        return [SliceImage(np.abs(rng.normal(40.0, 50.0, shape)), geometry, "noise") for _ in range(n)]
    model = FiducialModel.load(fiducial)
    return [simulate_slice(model, pose, geometry, SimulationOptions(shape=shape), rng)
            for pose in simulated_poses(n, shape)]


def simulated_poses(n: int, shape=(160, 160)) -> list[np.ndarray]:
    """The true FiducialToScanner (RAS mm) of each of `simulated_slices`' slices."""
    geometry = standard_geometry(shape)
    return [pose_from_thesis_parameters(depth_mm=6.0 * np.sin(k / 15), elevation_deg=15.0 + 8.0 * np.sin(k / 10),
                                        direction_deg=30.0 + 20.0 * np.sin(k / 20), twist_deg=10.0,
                                        centre_mm=(40.0 + 2.0 * np.sin(k / 12), 38.0), ijk_to_ras=geometry)
            for k in range(n)]


def write_series(slices: list[SliceImage], folder: str | Path, multiframe: bool = False) -> list[Path]:
    return [Path(p) for p in write_dicom_series(slices, folder, multiframe=multiframe)]


def storescu(host: str, port: int, files, aet: str = "BENCH", called: str = "CHICTRACK",
             extra=(), nagle: bool = False) -> subprocess.CompletedProcess:
    """Send ``files`` in one association.  dcmtk leaves Nagle's algorithm on unless
    ``TCP_NODELAY=1`` is in its environment; then every C-STORE waits for the peer's delayed ACK
    (~40 ms, measured: ~18 images/s against any SCP), so it is set unless ``nagle``."""
    tool = dcmtk_tool("storescu")
    if tool is None:
        raise FileNotFoundError("dcmtk storescu not found (apt-get install dcmtk)")
    env = dict(os.environ)
    if not nagle:
        env["TCP_NODELAY"] = "1"
    return subprocess.run([tool, "-aet", aet, "-aec", called, *extra, host, str(port),
                           *map(str, files)], capture_output=True, text=True, timeout=600, env=env)


# storescu proposes ~120 storage SOP classes unless -R; a scanner proposes what it sends.
_PROPOSE_WHAT_IS_SENT = ("-R",)


def _percentile(values, q) -> float | None:
    return float(np.percentile(values, q)) if len(values) else None


def run_bench(images: int = 60, size: int = 160, crop: bool = True, fiducial: str = "chic",
              nagle: bool = False, rate_hz: float | None = None) -> dict:
    """Run one measurement (see module docstring); returns the numbers as a dict.

    ``rate_hz=None``: burst — every file in one association, as fast as storescu sends.
    ``rate_hz=R``: paced — one association per image, started every 1/R s (a scanner sending each
    image as it is reconstructed); then ``latency_ms`` is not inflated by a queue.
    """
    from ..dicom.server import DicomServer

    with tempfile.TemporaryDirectory(prefix="chic-bench-dicom-") as folder:
        tmp = Path(folder)
        files = write_series(simulated_slices(images, (size, size), fiducial=fiducial), tmp / "in")
        done = threading.Event()
        latencies, commits = [], []
        lock = threading.Lock()

        def on_result(pending, result_id, committed):
            with lock:
                latencies.append((committed - pending.received_unix) * 1e3)
                commits.append(committed)
                if len(commits) == images:
                    done.set()

        server = DicomServer(tmp / "bench.sqlite", tmp / "store", host="127.0.0.1", port=0,
                             pipeline=TrackingPipeline(PipelineConfig(fiducial=fiducial, crop=crop)),
                             on_result=on_result)
        port = server.start()
        failed = []
        try:
            t0 = time.time()
            if rate_hz is None:
                proc = storescu("127.0.0.1", port, files, extra=_PROPOSE_WHAT_IS_SENT, nagle=nagle)
                if proc.returncode != 0:
                    failed.append(proc.stderr.strip()[-300:])
            else:
                for k, path in enumerate(files):
                    delay = t0 + k / rate_hz - time.time()
                    if delay > 0:
                        time.sleep(delay)
                    proc = storescu("127.0.0.1", port, [path], extra=_PROPOSE_WHAT_IS_SENT, nagle=nagle)
                    if proc.returncode != 0:
                        failed.append(proc.stderr.strip()[-300:])
            t_sent = time.time()
            finished = done.wait(max(60.0, 5.0 * images))
            rows = server.db.query("SELECT COUNT(*), SUM(ok), SUM(crop IS NOT NULL) FROM results")[0]
        finally:
            server.stop(drain_s=0)
        if failed:
            raise RuntimeError(f"storescu failed {len(failed)} time(s): {failed[0]}")
        if not finished:
            raise RuntimeError(f"only {len(commits)} of {images} results committed")
        return {
            "images": images, "size": size, "crop": crop, "storescu_nagle": nagle,
            "mode": "burst" if rate_hz is None else f"paced {rate_hz:g} Hz",
            "accepted_images_per_s": images / (t_sent - t0),
            "tracked_images_per_s": images / (max(commits) - t0),
            "latency_ms": {"p50": _percentile(latencies, 50), "p99": _percentile(latencies, 99),
                           "max": max(latencies)},
            "drain_ms": max(0.0, (max(commits) - t_sent) * 1e3),
            "tracked_ok": int(rows[1] or 0), "cropped": int(rows[2] or 0), "results": int(rows[0]),
        }
