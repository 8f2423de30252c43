"""The previous pose has a scope: same stream, recent, continuous — in the pipeline, `serve`,
`dicom-serve` and the Slicer logic (issue: flipped poses published as OK).

"Wrong" is more than 1 mm or 2° from the simulated truth: the noise (σ = 50) gives errors of a
few hundredths of a mm and degree (docs/design.md §4), the CHIC frame's symmetric pose is 180° away.
"""
import json

import numpy as np
import pytest
import slicer
from support import WAIT_S, intake_and_track

from CHICTracking.Logic.core.image_io import write_dicom_series
from CHICTracking.Logic.core.registration import Registrar
from CHICTracking.Logic.core.simulate import SimulationOptions, simulate_slice, standard_geometry
from CHICTracking.Logic.core.thesis_parameters import pose_from_thesis_parameters
from CHICTracking.Logic.core.transforms import exp_so3, pose_difference
from CHICTracking.Logic.igtl.messages import image_message_from_slice
from CHICTracking.Logic.igtl.tracking_server import TrackingServer
from CHICTracking.Logic.igtl.transport import IGTLClient
from CHICTracking.Logic.sim.sample_data import PIXEL_MM, SAMPLE_SHAPE, SLAB_MM, SimulatedSlice
from CHICTracking.Logic.sim.streams import reversed_normal_slices, trajectory_slices, unrelated_slices
from CHICTracking.Logic.tracking.pipeline import PipelineConfig, TrackingPipeline

WRONG_MM, WRONG_DEG = 1.0, 2.0


def wrong(truth, pose) -> bool:
    d = pose_difference(truth, pose)
    return d.distance_mm > WRONG_MM or d.angle_deg > WRONG_DEG


@pytest.fixture(scope="module")
def unrelated():
    slices = unrelated_slices(24, seed=5)
    alone = [Registrar("chic").register(s.image) for s in slices]
    assert not any(r.ok and wrong(s.fiducial_to_scanner, r.fiducial_to_scanner)
                   for s, r in zip(slices, alone, strict=True))
    return slices, sum(r.ok for r in alone)


def test_pipeline_one_stream_of_unrelated_poses(unrelated):
    slices, accepted_alone = unrelated
    pipeline = TrackingPipeline()
    outputs = [pipeline.process(s.image, stream="one") for s in slices]
    poses = [(s, o) for s, o in zip(slices, outputs, strict=True) if o.pose is not None]
    assert not [k for k, (s, o) in enumerate(poses) if wrong(s.fiducial_to_scanner, o.pose)]
    assert len(poses) >= accepted_alone
    # Every later slice was offered the previous pose and refused it as evidence, saying why.
    assert all(o.result.reacquired.startswith("previous pose not continuous") for o in outputs[1:])
    assert all("re-acquired: previous pose not continuous" in o.status_text for o in outputs[1:])


def test_serve_one_connection_of_unrelated_poses(unrelated):
    slices, accepted_alone = unrelated
    server = TrackingServer(TrackingPipeline(), port=0)
    server.start()
    client = IGTLClient(queue_size=1024)
    try:
        client.connect("127.0.0.1", server.port)
        assert client.wait_connected(WAIT_S)
        published, statuses = [], []
        for s in slices:
            client.send(image_message_from_slice(s.image, device_name="ScannerSlice"))
            pose = None
            while True:   # one image at a time: each is answered before the next is sent
                received = client.receive(timeout=WAIT_S)
                assert received is not None, "no answer from serve"
                m = received.message
                if m.device_name == "FiducialToScanner":
                    pose = m.matrix
                elif m.device_name == "CHICStatus":
                    statuses.append(m)
                    break
            published.append((s, pose))
    finally:
        client.close()
        server.stop()
    accepted = [(s, p) for s, p in published if p is not None]
    assert not [p for s, p in accepted if wrong(s.fiducial_to_scanner, p)]
    assert len(accepted) >= accepted_alone
    assert sum(m.code == 1 for m in statuses) == len(accepted)


def test_dicom_serve_one_series_per_pose(unrelated, tmp_path):
    slices, accepted_alone = unrelated
    files = []
    for k, s in enumerate(slices):
        files += write_dicom_series([s.image], tmp_path / "in" / f"{k:02d}")
    db, _ = intake_and_track(tmp_path / "db.sqlite", tmp_path / "store", files, crop=True)
    rows = db.query("SELECT r.ok, r.matrix FROM results r ORDER BY r.image_id")
    db.close()
    accepted = [(s, np.array(json.loads(r["matrix"]))) for s, r in zip(slices, rows, strict=True) if r["ok"]]
    assert len(rows) == len(slices)
    assert not [p for s, p in accepted if wrong(s.fiducial_to_scanner, p)]
    assert len(accepted) >= accepted_alone


def test_dicom_serve_coronal_then_axial_series_are_not_refused(tmp_path):
    """A coronal series' pose has its axis along A-P, in the plane of axial images: as a symmetry
    hint for axial series whose frame tilts that way it decides nothing, and every axial slice was
    refused until a restart."""
    rng = np.random.default_rng(9)
    coronal = standard_geometry(SAMPLE_SHAPE, PIXEL_MM, SLAB_MM, rotation=exp_so3(np.radians([90.0, 0, 0])))
    axial = standard_geometry(SAMPLE_SHAPE, PIXEL_MM, SLAB_MM)
    centre = (PIXEL_MM * (SAMPLE_SHAPE[1] - 1) / 2, PIXEL_MM * (SAMPLE_SHAPE[0] - 1) / 2)
    poses = [pose_from_thesis_parameters(0, 0, 0, 0, centre, coronal)]
    poses += [pose_from_thesis_parameters(depth, 20, 90, twist, centre, axial)
              for depth, twist in ((0, 10), (2, -30), (-2, 60))]
    series = []
    for geometry, pose in zip((coronal, axial, axial, axial), poses, strict=True):
        series.append([SimulatedSlice(simulate_slice("chic", pose, geometry, SimulationOptions(shape=SAMPLE_SHAPE),
                                                     rng), pose) for _ in range(2)])
    files = []
    for k, slices in enumerate(series):
        files += write_dicom_series([s.image for s in slices], tmp_path / "in" / f"{k}")
    db, _ = intake_and_track(tmp_path / "db.sqlite", tmp_path / "store", files, crop=True)
    rows = db.query("SELECT r.ok, r.reason FROM results r ORDER BY r.image_id")
    db.close()
    assert [r["ok"] for r in rows] == [1] * len(files), [r["reason"] for r in rows]


def test_slicer_logic_volume_after_volume(unrelated):
    from CHICTracking.Logic.mrml.logic import CHICTrackingLogic
    from CHICTracking.Logic.mrml.volume import update_volume_from_slice, world_matrix
    slices, accepted_alone = unrelated
    scene = slicer.vtkMRMLScene()
    logic = CHICTrackingLogic(scene)
    try:
        accepted = []
        for k, s in enumerate(slices):
            volume = scene.AddNewNodeByClass("vtkMRMLScalarVolumeNode", f"Slice{k}")
            update_volume_from_slice(volume, s.image)
            output = scene.AddNewNodeByClass("vtkMRMLLinearTransformNode", f"Pose{k}")
            result = logic.register(volume, output)
            if result.ok:
                accepted.append((s, world_matrix(output)))
        assert not [p for s, p in accepted if wrong(s.fiducial_to_scanner, p)]
        assert len(accepted) >= accepted_alone
        # The same volume registered again right after itself: its own pose is the evidence.
        again = logic.register(volume, output)
        assert again.ok and again.hint == "continuity"
    finally:
        logic.cleanup()
        scene.Clear(1)


def test_still_frame_with_the_slice_normal_reversed_every_other_image():
    slices = reversed_normal_slices(8, seed=4)
    pipeline = TrackingPipeline()
    outputs = [pipeline.process(s.image, stream="s") for s in slices]
    assert all(o.pose is not None and not wrong(s.fiducial_to_scanner, o.pose)
               for s, o in zip(slices, outputs, strict=True))
    assert outputs[0].result.hint == "image normal"
    assert [o.result.hint for o in outputs[1:]] == ["continuity"] * (len(slices) - 1)
    assert all("hint continuity" in o.status_text for o in outputs[1:])
    # Without a stream each image is a lone slice: every reversed one comes out 180° turned.
    lone = [TrackingPipeline().process(s.image) for s in slices[1::2]]
    assert all(pose_difference(s.fiducial_to_scanner, o.pose).angle_deg > 170
               for s, o in zip(slices[1::2], lone, strict=True))


def test_slow_trajectory_uses_continuity_and_a_jump_re_acquires():
    slices = trajectory_slices(16, step_mm=0.5, step_deg=0.5, jump_at=8, jump_mm=40.0, seed=3)
    pipeline = TrackingPipeline()
    outputs = [pipeline.process(s.image, stream="s") for s in slices]
    assert all(o.pose is not None and not wrong(s.fiducial_to_scanner, o.pose)
               for s, o in zip(slices, outputs, strict=True))
    hints = [o.result.hint for o in outputs]
    assert hints[1:8] == ["continuity"] * 7 and hints[9:] == ["continuity"] * 7
    assert hints[8] == "image normal" and outputs[8].result.reacquired.startswith("previous pose not continuous")


def test_streams_do_not_share_evidence_and_age_ends_it():
    """A still frame seen reversed on stream b after stream a: a's pose is no evidence for b; and
    a's own pose stops counting once it is older than the continuity limit."""
    slices = reversed_normal_slices(2, seed=6)
    now = [1000.0]
    pipeline = TrackingPipeline(PipelineConfig(continuity_age_s=10.0), clock=lambda: now[0])
    first = pipeline.process(slices[0].image, stream="a")
    other = pipeline.process(slices[1].image, stream="b")
    assert first.pose is not None and other.result.hint == "image normal" and other.previous_age_s is None
    now[0] += 5.0
    assert pipeline.process(slices[1].image, stream="a").result.hint == "continuity"
    now[0] += 10.5   # the last accepted pose of a is now 10.5 s old
    late = pipeline.process(slices[1].image, stream="a")
    assert late.result.hint == "image normal" and late.previous_age_s is None
    # A refused slice does not renew the pose: a blank image, then 10.5 s after the last pose.
    now[0] += 5.0
    blank = type(slices[0].image)(np.full_like(slices[0].image.pixels, 40.0), slices[0].image.ijk_to_ras)
    assert pipeline.process(blank, stream="a").pose is None
    now[0] += 5.5
    assert pipeline.process(slices[1].image, stream="a").previous_age_s is None


def test_bench_streams_counts_what_it_publishes():
    from CHICTracking.Logic.bench.stream_integrity import run_stream_bench
    rows = {(r.stream, r.front_end.split()[0]): r for r in run_stream_bench(count=8, seed=1)}
    assert rows[("reversed", "register")].wrong == rows[("reversed", "register")].slices // 2   # what scopes prevent
    assert all(r.wrong == 0 for key, r in rows.items() if key[1] != "register")
    assert rows[("reversed", "pipeline")].continuity == rows[("reversed", "pipeline")].slices - 1
