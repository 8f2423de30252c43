"""The valid tracking area: crops around the predicted footprint, same pose as the full image."""

import json

import numpy as np
import pytest
from support import intake_and_track

from CHICTracking.Logic.bench.dicom_intake import simulated_slices, write_series
from CHICTracking.Logic.core.registration import Registrar
from CHICTracking.Logic.tracking.pipeline import PipelineConfig, TrackingPipeline
from CHICTracking.Logic.tracking.tracking_area import TrackingArea


@pytest.fixture(scope="module")
def slices():
    return simulated_slices(5, seed=11)


@pytest.fixture(scope="module")
def first_pose(slices):
    result = Registrar("chic").register(slices[0])
    assert result.ok, result.reason
    return result.fiducial_to_scanner


def test_crop_is_small_and_gives_the_full_image_pose(slices, first_pose):
    area = TrackingArea("chic")
    assert area.crop_for(slices[1], None) is None  # nothing found yet: full image
    crop = area.crop_for(slices[1], first_pose)
    assert crop is not None
    box = crop.bounds
    i0, i1, j0, j1 = box.i0, box.i1, box.j0, box.j1
    assert crop.image.pixels.shape == (j1 - j0, i1 - i0)
    assert crop.image.pixels.size < 0.5 * slices[1].pixels.size
    np.testing.assert_array_equal(crop.image.pixels, slices[1].pixels[j0:j1, i0:i1])
    registrar = Registrar("chic")
    full = registrar.register(slices[1], previous=first_pose)
    cropped = registrar.register(crop.image, previous=first_pose)
    assert full.ok and cropped.ok
    np.testing.assert_allclose(cropped.fiducial_to_scanner, full.fiducial_to_scanner, atol=0.02)
    # The crop's own centre is measured from its corner.
    assert cropped.as_dict("x", None)["centre_mm"] != pytest.approx(full.as_dict("x", None)["centre_mm"], abs=0.1)


def test_pipeline_tracks_in_the_area_and_reports_the_full_image(slices):
    cropping, whole = TrackingPipeline(), TrackingPipeline(PipelineConfig(crop=False))
    for image in slices[:3]:
        a, b = cropping.process(image, stream="s"), whole.process(image, stream="s")
        assert a.pose is not None and b.pose is not None
    assert a.crop_bounds is not None and b.crop_bounds is None
    # "Same pose": indistinguishable at the scale of the measurement's own standard error (the
    # background statistics of a crop differ, so bit-identity is not expected).
    line, expected = a.result.as_dict("x", None), b.result.as_dict("x", None)
    se = expected["standard_errors"]
    for key in ("depth_mm", "elevation_deg", "direction_deg", "twist_deg"):
        assert abs(line[key] - expected[key]) <= 0.2 * se[key], key
    for axis, key in enumerate(("centre_x_mm", "centre_y_mm")):
        assert abs(line["centre_mm"][axis] - expected["centre_mm"][axis]) <= 0.2 * se[key], key


def test_a_crop_that_loses_the_fiducial_is_retried_at_full_size(slices, first_pose):
    pipeline = TrackingPipeline()
    assert pipeline.process(slices[0], stream="s").pose is not None
    # The previous pose claims the fiducial sits 30 mm away in-plane: the crop misses the spots.
    shifted = pipeline.previous_pose("s")
    shifted[:3, 3] += 30.0 * slices[1].ijk_to_ras[:3, 0] / np.linalg.norm(slices[1].ijk_to_ras[:3, 0])
    with pipeline._lock:
        pipeline._streams["s"].pose = shifted
    seen = []
    register = pipeline.registrar.register
    pipeline.registrar.register = (lambda image, previous=None, target=None:
                                   seen.append(image.pixels.shape) or register(image, previous, target))
    out = pipeline.process(slices[1], stream="s")
    assert len(seen) == 2 and seen[0] != slices[1].pixels.shape and seen[1] == slices[1].pixels.shape
    assert out.pose is not None and out.crop_bounds is None
    np.testing.assert_allclose(out.pose, Registrar("chic").register(slices[1], previous=first_pose).fiducial_to_scanner,
                               atol=0.02)


def test_no_area_out_of_plane(slices, first_pose):
    area = TrackingArea("chic")
    assert area.crop_for(slices[1], None) is None
    far = first_pose.copy()
    far[:3, 3] += 200.0 * slices[1].ijk_to_ras[:3, 2] / np.linalg.norm(slices[1].ijk_to_ras[:3, 2])
    assert area.crop_for(slices[1], far) is None  # fiducial does not cross this plane


def test_area_is_lost_after_a_refusal_and_belongs_to_its_stream(slices):
    pipeline = TrackingPipeline()
    assert pipeline.process(slices[0], stream="a").pose is not None
    assert pipeline.process(slices[1], stream="b").crop_bounds is None   # another stream: no area
    blank = type(slices[1])(np.full_like(slices[1].pixels, 40.0), slices[1].ijk_to_ras)
    assert pipeline.process(blank, stream="a").pose is None
    lost = pipeline.process(slices[1], stream="a")
    assert lost.pose is not None and lost.crop_bounds is None             # lost until a pose
    assert pipeline.process(slices[2], stream="a").crop_bounds is not None


def _track_all(tmp_path, files, crop):
    db, _ = intake_and_track(tmp_path / f"crop-{crop}.sqlite", tmp_path / f"store-{crop}", files, crop=crop)
    rows = db.query("SELECT r.matrix, r.crop FROM results r ORDER BY r.image_id")
    db.close()
    return rows


def test_worker_crops_after_the_first_pose_with_unchanged_results(tmp_path, slices):
    files = write_series(slices, tmp_path / "in")
    full = _track_all(tmp_path, files, crop=False)
    cropped = _track_all(tmp_path, files, crop=True)
    assert [r["crop"] is None for r in full] == [True] * len(files)
    assert cropped[0]["crop"] is None and all(r["crop"] is not None for r in cropped[1:])
    for a, b in zip(full, cropped, strict=True):
        np.testing.assert_allclose(json.loads(b["matrix"]), json.loads(a["matrix"]), atol=0.02)
