"""What the supervision page makes of what it shows, in headless Chromium (Debian's chromium and
chromium-driver through Selenium, as test_web_supervision): the time plots on the images'
acquisition time, a burst of DICOM images (one acquisition time) drawn as a column of points and
not as a vertical line; the direction and its error shown as undefined ("—") where the elevation is
within 2σ of 0, and left out of its plot; the gates labelled from one table (no "robot robot")."""
import contextlib
import datetime as dt
import re
import time
from pathlib import Path

import numpy as np
import pydicom
import pytest
import support
from support import headless_chromium, wait_for

from CHICTracking.Logic.core.direction_rule import direction_defined
from CHICTracking.Logic.core.fiducial_model import FiducialModel
from CHICTracking.Logic.core.image_io import write_dicom_series
from CHICTracking.Logic.core.simulate import SimulationOptions, simulate_slice, standard_geometry
from CHICTracking.Logic.core.thesis_parameters import pose_from_thesis_parameters
from CHICTracking.Logic.dicom.server import DicomServer
from CHICTracking.Logic.igtl.messages import TransformMessage, image_message_from_slice
from CHICTracking.Logic.igtl.robot_link import RobotLinkSpec
from CHICTracking.Logic.igtl.tracking_server import TrackingServer
from CHICTracking.Logic.igtl.transport import IGTLClient
from CHICTracking.Logic.sim.demo import demo_poses
from CHICTracking.Logic.sim.robot_sim import RobotSim
from CHICTracking.Logic.tracking.pipeline import PipelineConfig, TrackingPipeline
from CHICTracking.Logic.web.feed import SupervisionFeed, follow_dicom_server, follow_tracking_server
from CHICTracking.Logic.web.server import SupervisionServer
from CHICTracking.Logic.web.snapshot import GATE_LABELS

GEOMETRY = standard_geometry()
MODEL = FiducialModel.load("chic")
CENTRE = (39.75, 39.75)
SERIES_COLOUR = (0x9F, 0xC4, 0xFF)   # supervision.js: the thesis parameters' plots


@pytest.fixture(scope="module")
def browser():
    if not (Path(support.CHROMIUM).exists() and Path(support.CHROMEDRIVER).exists()):
        pytest.skip("Debian's chromium and chromium-driver are not installed (Testing/install-test-deps.sh)")
    pytest.importorskip("selenium.webdriver")
    driver = headless_chromium()
    yield driver
    driver.quit()


def text(driver, element_id) -> str:
    return driver.find_element("id", element_id).text


def dicom_files(folder, elevation, depths, acquired: dt.datetime, step_s: float, seed: int) -> list[Path]:
    """One series of simulated slices at `elevation` (degrees), one per depth (mm), acquired
    `step_s` apart from `acquired` on (0: all at once, as one volume)."""
    rng = np.random.default_rng(seed)
    slices = [simulate_slice(MODEL, pose_from_thesis_parameters(depth, elevation, 30.0, 10.0, CENTRE, GEOMETRY),
                             GEOMETRY, SimulationOptions(), rng) for depth in depths]
    paths = write_dicom_series(slices, folder)
    for k, path in enumerate(paths):
        ds = pydicom.dcmread(path)
        ds.AcquisitionDateTime = (acquired + dt.timedelta(seconds=k * step_s)).strftime("%Y%m%d%H%M%S.%f")
        ds.save_as(path, enforce_file_format=True)
    return paths


def plotted(driver, canvas, series) -> dict:
    return driver.execute_script(f"return window.chicSupervision.plotted['{canvas}']['{series}']")


def colour_at(driver, canvas, x, y) -> tuple:
    """The colour the canvas shows at CSS pixel (x, y)."""
    return tuple(driver.execute_script("""
        const c = document.getElementById(arguments[0]), d = window.devicePixelRatio || 1;
        const x = Math.round(arguments[1] * d), y = Math.round(arguments[2] * d);
        return [...c.getContext('2d').getImageData(x, y, 1, 1).data];
        """, canvas, x, y)[:3])


def test_plots_on_acquisition_time_a_burst_as_points_and_no_direction_near_zero_tilt(browser, tmp_path):
    now = dt.datetime.now().astimezone().replace(tzinfo=None)
    # a volume: four slices with one acquisition time; then a series acquired 10 s apart, sent
    # together with it in one burst (received within a second), tilted 0.0 degrees: no direction
    burst = dicom_files(tmp_path / "volume", 12.0, [-3.0, -1.0, 1.0, 3.0], now - dt.timedelta(seconds=60), 0.0, 1)
    spread = dicom_files(tmp_path / "spread", 0.0, [0.0, 0.0, 0.0, 0.0], now - dt.timedelta(seconds=40), 10.0, 2)
    server = DicomServer(tmp_path / "t.sqlite", host="127.0.0.1", port=0,
                         pipeline=TrackingPipeline(PipelineConfig(crop=False)))
    feed = SupervisionFeed(MODEL)
    follow_dicom_server(feed, server)
    web = SupervisionServer(feed, port=0)
    web.start()
    server.start()
    try:
        browser.get(web.url)
        for path in burst + spread:
            assert server.intake.accept_part10(path.read_bytes(), sender="test").ok
        assert wait_for(lambda: browser.execute_script("return window.chicSupervision.history.length") == 8, 60)
        views = [feed.view(frame) for frame in range(1, 9)]
        assert all(v["status"]["name"] == "OK" for v in views), [v["status"] for v in views]

        depth = plotted(browser, "plot-depth_mm", "depth_mm")
        xs = [x for x, _ in depth["points"]]
        assert len(xs) == 8
        # the volume: one acquisition time, one x, four depths; its points are not joined
        assert max(xs[:4]) - min(xs[:4]) < 0.5 and len({round(y) for _, y in depth["points"][:4]}) == 4
        # the series: 10 s apart on the axis, though received within a second (received time
        # would put all eight on one x); 20 s after the volume
        gaps = np.diff(xs[4:])
        assert np.all(gaps > 3) and np.ptp(gaps) < 1.0, xs
        assert (xs[4] - xs[0]) == pytest.approx(2 * gaps.mean(), abs=1.0), xs
        assert depth["lines"] == 4   # volume to series, then each step of the series: none within the volume
        for x, y in depth["points"]:   # each frame drawn where the page says it is
            assert colour_at(browser, "plot-depth_mm", x, y) == SERIES_COLOUR, (x, y)

        # the direction: where the elevation is within 2 sigma of 0, "—" and out of its plot
        undefined = [not direction_defined(v["thesis"]["elevation_deg"], v["standard_errors"]) for v in views]
        assert [v["direction_defined"] for v in views] == [not u for u in undefined]
        assert undefined[:4] == [False] * 4 and any(undefined[4:]), [v["thesis"] for v in views]
        assert len(plotted(browser, "plot-direction_deg", "direction_deg")["points"]) == undefined.count(False)
        for u, v in zip(undefined, views, strict=True):
            if u:    # there the error bar is tens of degrees: what a reader would take for an alarm
                assert v["standard_errors"]["direction_deg"] > 5 * v["standard_errors"]["elevation_deg"], v
        newest = undefined[-1]
        assert wait_for(lambda: text(browser, "frame-info").startswith("frame 8 "), 10)
        shown = (text(browser, "thesis-direction_deg"), text(browser, "se-direction_deg"))
        assert (shown == ("—", "—")) == newest and (shown[0] != "—") == (not newest), shown
        if not newest:   # one more slice at zero elevation until the newest is one without a direction
            for seed in range(10, 30):
                path, = dicom_files(tmp_path / f"more{seed}", 0.0, [0.0], now, 0.0, seed)
                frame = feed.frame
                assert server.intake.accept_part10(path.read_bytes(), sender="test").ok
                assert wait_for(lambda frame=frame: feed.frame > frame, 30)
                view = feed.view(feed.frame)
                if not view["direction_defined"]:
                    break
            assert wait_for(lambda: text(browser, "frame-info").startswith(f"frame {feed.frame} "), 10)
        assert (text(browser, "thesis-direction_deg"), text(browser, "se-direction_deg")) == ("—", "—")
        assert re.fullmatch(r"\d+\.\d\d", text(browser, "thesis-twist_deg"))   # the twist is defined still
    finally:
        server.stop(drain_s=0)
        web.stop()


@contextlib.contextmanager
def _plain_robot_session(browser):
    """serve with a plain robot-sim, followed by the page the browser shows; yields the demo's poses,
    the robot, the server (its target taken), the page's feed and a connected client."""
    poses = demo_poses(GEOMETRY)
    robot = RobotSim(poses.start, port=0)
    robot.start()
    server = TrackingServer(TrackingPipeline(), port=0, robot=RobotLinkSpec("plain", "127.0.0.1", robot.port))
    feed = SupervisionFeed(MODEL)
    follow_tracking_server(feed, server)
    web = SupervisionServer(feed, port=0)
    web.start()
    server.start()
    client = IGTLClient(queue_size=64)
    try:
        browser.get(web.url)
        client.connect("127.0.0.1", server.port)
        client.send(TransformMessage(poses.target, device_name="TargetToScanner"))
        assert wait_for(lambda: server.pipeline.target is not None, 10)
        yield poses, robot, server, feed, client
    finally:
        client.close()
        server.stop(flush_s=0.2)
        web.stop()
        robot.stop()


def test_the_gates_are_labelled_from_one_table(browser):
    """serve with a plain robot: every gate's row says what the gate is, once ("robot link", not
    "robot robot"), and the page's labels come from GATE_LABELS."""
    with _plain_robot_session(browser) as (poses, robot, server, feed, client):
        image = simulate_slice(MODEL, poses.start, GEOMETRY, SimulationOptions(), np.random.default_rng(3))
        client.send(image_message_from_slice(image, device_name="Slice", timestamp=time.time()))
        assert wait_for(lambda: feed.frame == 1, 30)
        rows = lambda: browser.execute_script(  # noqa: E731
            "return [...document.querySelectorAll('#gates tr')].map(r => [r.dataset.gate, r.cells[1].textContent])")
        assert wait_for(lambda: len(rows()) == 7, 10), rows()
    names = [name for name, _ in rows()]
    assert names == ["registration", "quality", "target", "step", "image_age", "deadband", "robot"]
    assert rows() == [[name, GATE_LABELS[name]] for name in names]
    for _, label in rows():
        words = label.split()
        assert len(set(words)) == len(words), label
    # every gate a verdict can name has a label: the pipeline's (GateVerdict names) and the links'
    assert set(GATE_LABELS) == set(names) | {"workphase"}


def test_the_robot_accuracy_table_shows_the_feeds_last_moves(browser):
    """serve with a plain robot-sim: a slice off the target sends a correction, the robot moves, and
    a slice of where it went (acquired after it said it was done) completes the move's sample; the
    page's "Robot accuracy" rows are the feed's, newest first."""
    rng = np.random.default_rng(5)
    with _plain_robot_session(browser) as (poses, robot, server, feed, client):
        for _ in range(6):   # each slice where the robot is now, once the one before was tracked
            frame = feed.frame
            image = simulate_slice(MODEL, robot.pose, GEOMETRY, SimulationOptions(), rng)
            client.send(image_message_from_slice(image, device_name="Slice", timestamp=time.time()))
            assert wait_for(lambda before=frame: feed.frame > before, 30)
            if feed.accuracy_records:
                break
        records = feed.accuracy_records
        assert records, "no move sampled"
        rows = lambda: browser.execute_script(  # noqa: E731
            "return [...document.querySelectorAll('#accuracy tbody tr')]"
            ".map(r => [Number(r.dataset.t), ...[...r.cells].slice(1).map(c => c.textContent)])")
        cell = lambda v: "–" if v is None else f"{v:.3f}"  # noqa: E731
        expected = [[r["t"], f"{r['protocol']} {r['move']}", *(cell(r[k]) for k in (
            "tracked_mm", "tracked_deg", "tracked_target_mm", "reported_mm", "reported_deg", "predicted_mm"))]
            for r in reversed(records)]
        assert wait_for(lambda: rows() == expected, 10), (rows(), expected)
    assert records[0]["move"] == "correction" and records[0]["reported_mm"] is not None
