"""`chic-track bench-streams`: is every published pose one that its slice, or its stream, defends?

Streams from ``sim.streams`` go through each front end the way a user feeds them, and every
published pose is compared with the simulated truth ("wrong": more than 1 mm or 2° off — the
CHIC frame's symmetric pose is 180° away, the noise a few hundredths of a mm and degree):

- ``unrelated``: unrelated poses, axial and oblique slices alternating, through `register` alone
  (the reference), the pipeline as one stream, `serve` over one OpenIGTLink connection, and
  `dicom-serve`'s intake and worker with one series per pose;
- ``reversed``: a still frame with the slice normal reversed on every other image (pipeline);
- ``trajectory``: 0.5 mm and 0.5° per image with a 40 mm jump half-way (pipeline).

Each row: slices, poses published, wrong ones, and what decided the symmetry (continuity, the
image normal after a re-acquisition). The Slicer logic runs the same pipeline; its figure comes
from ``Testing/test_tracking_scope.py`` (this package may not import the scene logic).
"""
from __future__ import annotations

import json
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..core.image_io import write_dicom_series
from ..core.registration import Registrar, SymmetryHint
from ..core.transforms import pose_difference
from ..dicom.database import TrackingDB
from ..dicom.intake import Intake
from ..dicom.worker import TrackingWorker
from ..igtl.messages import image_message_from_slice
from ..igtl.tracking_server import TrackingServer
from ..igtl.transport import IGTLClient
from ..sim.streams import reversed_normal_slices, trajectory_slices, unrelated_slices
from ..tracking.pipeline import TrackingPipeline

WRONG_MM, WRONG_DEG = 1.0, 2.0


@dataclass(frozen=True)
class StreamFigures:
    """One front end on one stream: `slices` in, `published` poses out, `wrong` of them more
    than 1 mm or 2° from the truth; `continuity` how many the previous pose decided,
    `reacquired` how many were offered a previous pose that did not count."""
    stream: str
    front_end: str
    slices: int
    published: int
    wrong: int
    continuity: int = 0
    reacquired: int = 0


def _wrong(truth, pose) -> bool:
    d = pose_difference(truth, pose)
    return d.distance_mm > WRONG_MM or d.angle_deg > WRONG_DEG


def _figures(stream, front_end, slices, poses, results=()) -> StreamFigures:
    published = [(s, p) for s, p in zip(slices, poses, strict=True) if p is not None]
    return StreamFigures(stream, front_end, len(slices), len(published),
                         sum(_wrong(s.fiducial_to_scanner, p) for s, p in published),
                         sum(getattr(r, "hint", None) == SymmetryHint.CONTINUITY for r in results),
                         sum(bool(getattr(r, "reacquired", "")) for r in results))


def _alone(name, slices) -> StreamFigures:
    registrar = Registrar("chic")
    results = [registrar.register(s.image) for s in slices]
    return _figures(name, "register (each slice alone)", slices, [r.fiducial_to_scanner for r in results], results)


def _pipeline(name, slices) -> StreamFigures:
    pipeline = TrackingPipeline()
    outputs = [pipeline.process(s.image, stream=name) for s in slices]
    return _figures(name, "pipeline (one stream)", slices, [o.pose for o in outputs],
                    [o.result for o in outputs if o.result is not None])


def _serve(name, slices) -> StreamFigures:
    server = TrackingServer(TrackingPipeline(), port=0)
    server.start()
    client = IGTLClient(queue_size=1024)
    poses, statuses = [], []
    try:
        client.connect("127.0.0.1", server.port)
        client.wait_connected(5)
        for s in slices:
            client.send(image_message_from_slice(s.image, device_name="ScannerSlice"))
            pose = None
            while True:   # one image at a time, so latest-wins never skips one
                received = client.receive(timeout=10)
                if received is None:
                    raise TimeoutError("serve did not answer an image within 10 s")
                if received.message.device_name == "FiducialToScanner":
                    pose = received.message.matrix
                elif received.message.device_name == "CHICStatus":
                    statuses.append(received.message.status_string)
                    break
            poses.append(pose)
    finally:
        client.close()
        server.stop()
    figures = _figures(name, "serve (one connection)", slices, poses)
    return StreamFigures(**{**asdict(figures), "continuity": sum("hint continuity" in t for t in statuses),
                            "reacquired": sum("re-acquired" in t for t in statuses)})


def _dicom_serve(name, slices, folder: Path) -> StreamFigures:
    files = []
    for k, s in enumerate(slices):
        files += write_dicom_series([s.image], folder / "in" / f"{k:03d}")
    db = TrackingDB(folder / "tracking.sqlite")
    session = db.start_session("bench-streams")
    worker = TrackingWorker(db, TrackingPipeline())
    intake = Intake(db, folder / "store", session, on_stored=worker.submit, budget=worker.budget)
    worker.start()
    try:
        for path in files:
            intake.accept_part10(path.read_bytes(), sender="bench")
        worker.wait_idle(600)
    finally:
        worker.stop()
    rows = db.query("SELECT r.ok, r.matrix FROM results r JOIN images i ON i.id = r.image_id"
                    " WHERE i.session_id = ? ORDER BY r.image_id", (session,))
    db.close()
    poses = [np.array(json.loads(r["matrix"])) if r["ok"] else None for r in rows]
    return _figures(name, "dicom-serve (one series per pose)", slices, poses)


def run_stream_bench(count: int = 60, seed: int = 0, out=None) -> list[StreamFigures]:
    """Every stream through its front ends; prints a table to `out` (a text file) when given."""
    rows = []
    unrelated = unrelated_slices(count, seed=seed)
    with tempfile.TemporaryDirectory() as tmp:
        rows += [_alone("unrelated", unrelated), _pipeline("unrelated", unrelated), _serve("unrelated", unrelated),
                 _dicom_serve("unrelated", unrelated, Path(tmp))]
    reversed_ = reversed_normal_slices(max(count // 3, 4), seed=seed + 1)
    rows += [_alone("reversed", reversed_), _pipeline("reversed", reversed_)]
    trajectory = trajectory_slices(max(count // 2, 8), jump_at=max(count // 4, 4), seed=seed + 2)
    rows += [_alone("trajectory", trajectory), _pipeline("trajectory", trajectory)]
    if out is not None:
        print(f"{'stream':<11} {'front end':<34} {'slices':>6} {'published':>9} {'wrong':>5} "
              f"{'continuity':>10} {'re-acquired':>11}", file=out)
        for r in rows:
            print(f"{r.stream:<11} {r.front_end:<34} {r.slices:>6} {r.published:>9} {r.wrong:>5} "
                  f"{r.continuity:>10} {r.reacquired:>11}", file=out)
    return rows
