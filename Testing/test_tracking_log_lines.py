"""What the pipeline logs at INFO (tracking.pipeline): a re-acquisition once per loss of continuity,
not once per slice of a stream of unrelated slices; a refused slice once, for its final verdict
(not for a tracking area the full image then retried), and not at all when the front end logs
its own line (dicom.worker). The result and the STATUS text keep saying "re-acquired" every time."""
import logging

import numpy as np
import pytest

from CHICTracking.Logic.core.image_io import SliceImage
from CHICTracking.Logic.sim.streams import trajectory_slices, unrelated_slices
from CHICTracking.Logic.tracking.pipeline import PipelineConfig, TrackingPipeline

LOGGER = "CHICTracking.Logic.tracking.pipeline"


def _lines(caplog, text):
    """(level, message) of the pipeline's records containing `text`, in order."""
    return [(r.levelno, r.getMessage()) for r in caplog.records if r.name == LOGGER and text in r.getMessage()]


@pytest.fixture(scope="module")
def stream():
    """A moving frame (continuity), three unrelated slices, the frame again and on (continuity
    regained), then one more unrelated slice."""
    moving = trajectory_slices(7, seed=3)
    unrelated = unrelated_slices(4, seed=5)
    return moving[:3] + unrelated[:3] + moving[3:] + unrelated[3:]


def test_reacquisition_is_info_once_per_loss_of_continuity(stream, caplog):
    caplog.set_level(logging.DEBUG, logger=LOGGER)
    pipeline = TrackingPipeline(PipelineConfig(crop=False))
    outputs = [pipeline.process(s.image, stream="one") for s in stream]
    reacquired = [bool(o.result.reacquired) for o in outputs]
    # slices 3-5 unrelated, 6 (the frame again) unrelated to 5, 7-9 continuous, 10 unrelated
    assert reacquired == [False] * 3 + [True] * 4 + [False] * 3 + [True], reacquired
    assert all("re-acquired: previous pose not continuous" in outputs[k].status_text
               for k, r in enumerate(reacquired) if r)
    levels = [level for level, _ in _lines(caplog, "re-acquired")]
    assert levels == [logging.INFO, logging.DEBUG, logging.DEBUG, logging.DEBUG, logging.INFO], levels


def test_a_refused_slice_is_one_info_line_or_none(stream, caplog):
    """The tracking area of the stream's last accepted pose finds nothing in a slice of noise, the
    full image is retried and refuses it too: one line, not one per attempt."""
    geometry = stream[0].image.ijk_to_ras
    rng = np.random.default_rng(0)
    shape = stream[0].image.pixels.shape
    noise = SliceImage(np.hypot(40 + rng.normal(0, 50, shape), rng.normal(0, 50, shape)), geometry)
    pipeline = TrackingPipeline(PipelineConfig(crop=True))
    assert pipeline.process(stream[0].image, stream="one").pose is not None
    caplog.set_level(logging.INFO, logger=LOGGER)
    refused = pipeline.process(noise, stream="one")
    assert refused.status_name == "NOT_FOUND" and refused.crop_bounds is None
    info = [(level, text) for level, text in _lines(caplog, "") if level >= logging.INFO]
    assert info == [(logging.INFO, f"slice refused (NOT_FOUND): {refused.status_text}")], info

    caplog.clear()
    assert pipeline.process(stream[1].image, stream="one").pose is not None
    assert pipeline.process(noise, stream="one", log_refusal=False).status_name == "NOT_FOUND"
    assert [text for level, text in _lines(caplog, "") if level >= logging.INFO] == []
