"""The live supervision page (`serve --web`, `dicom-serve --web`), driven in headless Chromium.

One browser session (Debian's chromium and chromium-driver, through Selenium; nothing downloaded)
watches a real `TrackingServer` fed by the scanner simulator, with a BRP robot simulator behind it,
and reads what a person sees: where the spot markers and the predicted tube crossings are drawn on
screen, mapped back to slice pixels and compared with the simulated truth (within a pixel, before
and after zooming); the thesis parameters against the truth (within 5 of the standard errors shown),
the correction, the gates, the robot's BRP phase, the frame counters, a refusal and its reason;
with `--scan-plane transverse`, the plane's state (FOLLOWED, HELD and why) and numbers against the
PLANE_0 and CHICScanPlane the image's sender got, and an image refused unread (BAD_IMAGE) in the
refusals with its reason.
Without a browser: the access token on a non-local bind (HTTP and the event stream), a stalled page
that never slows the tracker, dicom-serve's feed, and both commands' --web option.
"""
import http.client
import io
import json
import os
import re
import shutil
import socket
import subprocess
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pydicom
import pytest
import support
from support import WAIT_S, chic_track, headless_chromium, ports_of, stop, wait_for
from support.processes import new_port_file

from CHICTracking.Logic.core.correction import compute_correction
from CHICTracking.Logic.core.fiducial_model import FiducialModel
from CHICTracking.Logic.core.image_io import SliceImage, write_dicom_series
from CHICTracking.Logic.core.registration import MAX_TARGET_ERROR_MM
from CHICTracking.Logic.core.simulate import (
    SimulationOptions,
    add_rician_noise,
    simulate_slice,
    spot_truth,
    standard_geometry,
)
from CHICTracking.Logic.core.thesis_parameters import thesis_parameters
from CHICTracking.Logic.igtl.brp_procedure import Pace
from CHICTracking.Logic.igtl.brp_session import BRPSettings
from CHICTracking.Logic.igtl.messages import ImageMessage, TransformMessage, image_message_from_slice
from CHICTracking.Logic.igtl.robot_link import RobotLinkSpec
from CHICTracking.Logic.igtl.tracking_server import TrackingServer
from CHICTracking.Logic.igtl.transport import IGTLClient
from CHICTracking.Logic.sim.demo import demo_poses
from CHICTracking.Logic.sim.robot_sim import RobotSim, RobotSimConfig
from CHICTracking.Logic.sim.scanner_sim import ScannerSim, Trajectory
from CHICTracking.Logic.tracking.pipeline import TrackingPipeline
from CHICTracking.Logic.tracking.scan_plane import ScanPlaneFollower
from CHICTracking.Logic.web.feed import PageCursor, SupervisionFeed, follow_dicom_server, follow_tracking_server
from CHICTracking.Logic.web.server import SupervisionServer

CHROMIUM, CHROMEDRIVER = Path(support.CHROMIUM), Path(support.CHROMEDRIVER)
GEOMETRY = standard_geometry()
POSES = demo_poses(GEOMETRY)
MODEL = FiducialModel.load("chic")
THESIS = ("depth_mm", "centre_x_mm", "centre_y_mm", "elevation_deg", "direction_deg", "twist_deg")
ROOT = Path(__file__).resolve().parents[1]

# Each marker's on-screen centre, mapped back to slice pixel coordinates through the canvas's
# on-screen box (pixel (0,0)'s centre is (0,0)); with the frame number the page shows.
READ_OVERLAY = """
const box = document.getElementById('slice').getBoundingClientRect();
const canvas = document.getElementById('slice');
const at = (e) => { const r = e.getBoundingClientRect();
  return [e.dataset.tube, ((r.left + r.right) / 2 - box.left) / box.width * canvas.width - 0.5,
          ((r.top + r.bottom) / 2 - box.top) / box.height * canvas.height - 0.5]; };
return {frame: Number(document.getElementById('frame-info').textContent.match(/frame (\\d+)/)[1]),
        width: box.width, spots: [...document.querySelectorAll('circle.spot')].map(at),
        predicted: [...document.querySelectorAll('g.predicted')].map(at)};
"""


def blank_slice(seed=0) -> SliceImage:
    """Background and Rician noise of the standard slice, without the frame."""
    options = SimulationOptions()
    pixels = add_rician_noise(np.full(options.shape, float(options.background)), options.sigma,
                              np.random.default_rng(seed))
    return SliceImage(pixels, GEOMETRY, "blank")


def text(driver, element_id) -> str:
    return driver.find_element("id", element_id).text


def status(url, headers=None) -> int:
    try:
        with urllib.request.urlopen(urllib.request.Request(url, headers=headers or {}), timeout=WAIT_S) as response:
            return response.status
    except urllib.error.HTTPError as exc:
        return exc.code


@pytest.fixture(scope="module")
def browser():
    if not (CHROMIUM.exists() and CHROMEDRIVER.exists()):
        pytest.skip("Debian's chromium and chromium-driver are not installed (Testing/install-test-deps.sh)")
    pytest.importorskip("selenium.webdriver")
    driver = headless_chromium()
    yield driver
    driver.quit()


@pytest.fixture(scope="module")
def session():
    """serve's TrackingServer with a brisk BRP robot simulator, its page on 127.0.0.1 (no token),
    and a scanner simulator connected to it that sends frames when the test says so."""
    robot = RobotSim(POSES.start, port=0, config=RobotSimConfig(protocol="brp", ack_delay_s=0.01,
                                                                completion_delay_s=0.02, move_s=0.2, travel_s=0.2))
    robot.start()
    pipeline = TrackingPipeline()
    server = TrackingServer(pipeline, port=0, robot=RobotLinkSpec("brp", "127.0.0.1", robot.port,
                                                                  BRPSettings(pace=Pace.AUTO)))
    feed = SupervisionFeed(pipeline.registrar.model)
    follow_tracking_server(feed, server)
    web = SupervisionServer(feed, port=0)
    web.start()
    server.start()
    scanner = ScannerSim("127.0.0.1", server.port, trajectory=Trajectory(POSES.start, 0.5, 0.5, 4.0), seed=3)
    scanner.connect()
    scanner.client.send(TransformMessage(POSES.target, device_name="TargetToScanner"))
    yield server, feed, web, scanner
    scanner.close()
    server.stop(flush_s=0.2)
    web.stop()
    robot.stop()


def send_and_wait(feed, scanner, t) -> np.ndarray:
    """One simulated frame at trajectory time `t`, tracked and in the feed; returns its true pose."""
    frame = feed.frame
    scanner.send_frame(t)
    assert wait_for(lambda: feed.frame > frame)
    return scanner._truth_poses[-1]


def test_the_page_shows_the_live_session(browser, session):
    server, feed, web, scanner = session
    assert web.token is None and web.url == f"http://127.0.0.1:{web.port}/"
    for k in range(3):
        send_and_wait(feed, scanner, 0.1 * k)

    # opened late, the page has the session at once: the newest frame and all three records
    browser.get(web.url)
    assert wait_for(lambda: text(browser, "counter-tracked") == "3"
                    and browser.execute_script("return window.chicSupervision.history.length") == 3
                    and browser.execute_script("return window.chicSupervision.shown") == 3)

    # live: frames until the BRP robot is in MOVE_TO_TARGET (its phase on the page) and takes NPOS
    # (MOVE_TO_TARGET completed), then one more
    t = 0.3
    deadline = time.monotonic() + 2 * WAIT_S
    while text(browser, "phase") != "MOVE_TO_TARGET" or "MOVE_TO_TARGET" not in server.robot.protocol_state.completed:
        assert time.monotonic() < deadline, text(browser, "link")
        send_and_wait(feed, scanner, t)
        t += 0.1
        time.sleep(0.05)
    assert "brp" in text(browser, "link")
    truth = send_and_wait(feed, scanner, t)
    newest = feed.frame
    assert wait_for(lambda: browser.execute_script(READ_OVERLAY)["frame"] == newest)
    assert wait_for(lambda: text(browser, "status-name") == "OK"), text(browser, "status-text")

    # the overlay lies on the true spot centres, before and after zooming in: within a quarter pixel
    # (the issue asks one; the spot centres' own errors are about 0.01 pixel at this noise, and a
    # marker drawn half a pixel off, at the pixel's corner, is 0.7 pixel away)
    expected = {name: ij for name, ij in spot_truth(MODEL, truth, GEOMETRY).items() if ij is not None}
    assert len(expected) == 9
    unzoomed = browser.execute_script(READ_OVERLAY)
    browser.execute_script("""
        const vp = document.getElementById('viewport'), r = vp.getBoundingClientRect();
        vp.dispatchEvent(new WheelEvent('wheel', {deltaY: -600, clientX: r.left + 230, clientY: r.top + 260,
                                                  bubbles: true, cancelable: true}));""")
    zoomed = browser.execute_script(READ_OVERLAY)
    assert zoomed["width"] > 2 * unzoomed["width"]
    for drawn in (unzoomed, zoomed):
        for kind in ("spots", "predicted"):
            found = {tube: (i, j) for tube, i, j in drawn[kind]}
            assert set(found) == set(expected), kind
            for tube, (i, j) in found.items():
                assert np.hypot(i - expected[tube][0], j - expected[tube][1]) < 0.25, \
                    (kind, tube, (i, j), expected[tube])

    # the numbers: as the server computed them, and the truth within 5 of the standard errors shown
    view = feed.view(newest)
    true = thesis_parameters(truth, GEOMETRY)
    true = dict(zip(THESIS, (true.depth_mm, *true.centre_mm, true.elevation_deg, true.direction_deg, true.twist_deg),
                    strict=True))
    for key in THESIS:
        shown, sigma = float(text(browser, f"thesis-{key}")), float(text(browser, f"se-{key}"))
        assert shown == pytest.approx(view["thesis"][key], abs=0.006)
        assert sigma == pytest.approx(view["standard_errors"][key], abs=6e-4)
        assert abs(shown - true[key]) < 5 * sigma + 0.006, (key, shown, true[key], sigma)
    assert float(text(browser, "rms")) == pytest.approx(view["rms_mm"], abs=6e-4) and view["rms_mm"] < 0.05
    # a target is set: the precision is judged at its origin, and the page shows the error there
    assert float(text(browser, "target-error")) == pytest.approx(view["target_error_mm"], abs=6e-4)
    assert 0 < view["target_error_mm"] < MAX_TARGET_ERROR_MM
    correction, se = compute_correction(truth, POSES.target), view["standard_errors"]
    assert abs(float(text(browser, "correction-mm")) - correction.distance_mm) \
        < 5 * np.hypot(se["depth_mm"], se["centre_x_mm"]) + 0.006
    assert abs(float(text(browser, "correction-deg")) - correction.angle_deg) \
        < 5 * np.hypot(se["axis_deg"], se["spin_deg"]) + 0.006
    gates = browser.execute_script("return [...document.querySelectorAll('#gates tr')]"
                                   ".map(r => [r.dataset.gate, r.cells[0].textContent])")
    assert gates == [[name, "✔"] for name in ("registration", "quality", "target", "step", "image_age", "deadband",
                                              "workphase")]
    # the fused pose beside the slice's: the frame moves (a breathing trajectory the robot does not
    # report), so the chi2 test keeps starting it again, or it holds a few slices
    fused = view["fused"]
    assert fused is not None and fused["slices"] >= 1
    assert text(browser, "fused-info").startswith(f"FiducialToScannerFused: {fused['slices']} slice")
    for key in THESIS:
        assert float(text(browser, f"fused-{key}")) == pytest.approx(fused["thesis"][key], abs=0.006)

    # a refusal and its reason appear, as CHICStatus said them
    frame = feed.frame
    scanner.client.send(image_message_from_slice(blank_slice(), device_name="ScannerSlice", timestamp=time.time()))
    assert wait_for(lambda: feed.frame > frame)
    refusal = [r for r in feed.message(PageCursor())["refusals"] if r["status"] == "NOT_FOUND"][-1]
    assert refusal["text"].startswith("not tracked: ")
    rows = lambda: browser.execute_script(  # noqa: E731
        "return [...document.querySelectorAll('#refusals tr')].map(r => [...r.cells].map(c => c.textContent))")
    assert wait_for(lambda: any(row[2] == "NOT_FOUND" and row[3] == refusal["text"] for row in rows())), rows()
    assert text(browser, "status-name") == "NOT_FOUND"
    registration = browser.execute_script("const r = document.querySelector('#gates tr'); "
                                          "return [...r.cells].map(c => c.textContent)")
    assert registration[0] == "✘" and registration[1] == "registration" and registration[2] in refusal["text"]

    # the frame counters (refreshed by the heartbeat) and the push latency, over ten more frames
    for k in range(10):
        send_and_wait(feed, scanner, t + 0.1 * (k + 1))
    s = server.stats
    assert wait_for(lambda: [text(browser, f"counter-{k}") for k in ("received", "tracked", "skipped")]
                    == [str(s.images), str(s.tracked), str(s.skipped)])
    latencies = browser.execute_script("return window.chicSupervision.latencies")
    print(f"push latency, observe() to the page: median {np.median(latencies):.1f} ms, max {max(latencies):.1f} ms "
          f"over {len(latencies)} frames")
    assert len(latencies) >= 10 and np.median(latencies) < 100
    browser.find_element("id", "reset-view").click()
    assert browser.execute_script(READ_OVERLAY)["width"] == pytest.approx(unzoomed["width"])


def numbers(text_shown) -> np.ndarray:
    return np.array([float(v) for v in re.findall(r"-?\d+\.\d+", text_shown)])


def test_the_page_shows_the_scan_plane_and_every_refusal(browser, session, tmp_path):
    server, feed, web, scanner = session
    received = []   # what the server sends this image sender (PLANE_0, CHICScanPlane go only to it)
    sender = IGTLClient(on_message=lambda r: received.append(r.message), queue_size=0)
    sender.connect("127.0.0.1", server.port)
    server.scan_plane = ScanPlaneFollower("transverse", MODEL)
    browser.get(web.url)

    def send(message, answer="CHICScanPlane") -> dict:
        """`message` to the server; the newest of each device name it sent back, once `answer` came."""
        start = len(received)
        sender.send(message)
        assert wait_for(lambda: any(m.device_name == answer for m in received[start:]))
        return {m.device_name: m for m in received[start:]}

    def plane_shown() -> dict:
        return {k: text(browser, f"plane-{k}")
                for k in ("mode", "state", "reason", "centre", "normal", "tilt", "frame")}

    try:
        image = simulate_slice("chic", POSES.start, GEOMETRY, SimulationOptions(), np.random.default_rng(11))
        sent = send(image_message_from_slice(image, device_name="ScannerSlice", timestamp=time.time()))
        followed, frame = sent["CHICScanPlane"], feed.frame
        assert followed.error_name == "FOLLOWED", followed.status_string
        plane, pose = sent["PLANE_0"].matrix, sent["FiducialToScanner"].matrix
        assert wait_for(lambda: plane_shown()["frame"] == f"#{frame}"), plane_shown()
        shown = plane_shown()
        assert shown["mode"] == "transverse" and shown["state"] == "FOLLOWED", shown
        assert shown["reason"] == followed.status_string
        # the plane as PLANE_0 carried it, to the digits shown (rounded twice: the view's JSON, the
        # page's text); its tilt from the axis of the pose sent
        assert np.abs(numbers(shown["centre"]) - plane[:3, 3]).max() <= 0.0056
        assert np.abs(numbers(shown["normal"]) - plane[:3, 2]).max() <= 5.6e-5
        tilt = np.degrees(np.arccos(np.clip(plane[:3, 2] @ pose[:3, 2], -1, 1)))
        assert abs(float(shown["tilt"]) - tilt) <= 0.0056

        # tracking lost: the last plane is held, and the page says why, as CHICScanPlane did
        held = send(image_message_from_slice(blank_slice(1), device_name="ScannerSlice", timestamp=time.time()))
        assert "PLANE_0" not in held and held["CHICScanPlane"].error_name == "HELD", \
            {name: getattr(m, "status_string", "") for name, m in held.items()}
        assert wait_for(lambda: plane_shown()["state"] == "HELD"), plane_shown()
        assert plane_shown() == {**shown, "state": "HELD", "reason": held["CHICScanPlane"].status_string,
                                 "frame": f"#{frame} (held)"}
        assert held["CHICScanPlane"].status_string.startswith("scan plane held: ")

        # an image refused before tracking (not one slice): in the refusals with CHICStatus's reason
        volume = ImageMessage(np.zeros((3, 16, 16), np.float32), ijk_to_world_matrix=GEOMETRY,
                              device_name="ScannerSlice", timestamp=time.time())
        bad = send(volume, answer="CHICStatus")["CHICStatus"]
        assert bad.error_name == "BAD_IMAGE" and "3 slices" in bad.status_string
        rows = lambda: browser.execute_script(  # noqa: E731
            "return [...document.querySelectorAll('#refusals tr')].map(r => [...r.cells].map(c => c.textContent))")
        assert wait_for(lambda: rows() and rows()[0][0] == "image"
                        and rows()[0][2:] == ["BAD_IMAGE", bad.status_string]), rows()
        assert feed.frame == frame + 1 and text(browser, "counter-bad_images") == str(server.stats.bad_images)

        # tracked again, for the picture README and the user guide show
        image = simulate_slice("chic", POSES.start, GEOMETRY, SimulationOptions(), np.random.default_rng(12))
        send(image_message_from_slice(image, device_name="ScannerSlice", timestamp=time.time()))
        assert wait_for(lambda: browser.execute_script("return window.chicSupervision.shown") == frame + 2)
        browser.save_screenshot(str(tmp_path / "supervision.png"))
        if os.environ.get("CHIC_SUPERVISION_SCREENSHOT"):   # README's picture: docs/supervision.png
            shutil.copy(tmp_path / "supervision.png", os.environ["CHIC_SUPERVISION_SCREENSHOT"])
    finally:
        server.scan_plane = None
        sender.close()


def tracked_output():
    image = simulate_slice("chic", POSES.start, GEOMETRY, SimulationOptions(), np.random.default_rng(5))
    return image, TrackingPipeline().process(image)


def test_a_non_local_bind_requires_the_token(browser):
    feed = SupervisionFeed(MODEL)
    feed.observe(*tracked_output())
    web = SupervisionServer(feed, "127.0.0.2", 0)
    web.start()
    try:
        token, base = web.token, f"http://127.0.0.2:{web.port}"
        assert token and len(token) >= 20 and web.url == f"{base}/?token={token}"
        for path in ("/", "/state", "/events", "/slice/1", "/static/supervision.js"):
            assert status(base + path) == 401, path
            assert status(base + path + "?token=wrong") == 403, path
            assert status(base + path, {"Authorization": "Bearer wrong"}) == 403, path
        assert status(f"{base}/slice/1", {"Cookie": f"chic_supervision_token={token}"}) == 200
        request = urllib.request.Request(f"{base}/events", headers={"Authorization": f"Bearer {token}"})
        with urllib.request.urlopen(request, timeout=WAIT_S) as events:
            first = json.loads(events.readline().decode().removeprefix("data: "))
        assert first["frame"]["status"]["name"] == "OK"

        # in the browser: refused without the token; with it, the cookie it sets carries the page's
        # own requests (event stream, pixels)
        browser.get(base + "/")
        assert "401" in browser.find_element("tag name", "body").text
        browser.get(web.url)
        assert wait_for(lambda: text(browser, "status-name") == "OK"
                        and browser.execute_script("return window.chicSupervision.shown") == 1)
    finally:
        web.stop()


def test_the_page_shows_what_awaits_the_operator_and_never_approves(browser):
    """A BRP robot in operator pace (the default): the page names the phase awaiting approval; it
    has no route that changes anything (the page is read-only), and nothing reached the robot."""
    robot = RobotSim(POSES.start, port=0, config=RobotSimConfig(protocol="brp", ack_delay_s=0.01,
                                                                completion_delay_s=0.02, travel_s=0.2))
    robot.start()
    server = TrackingServer(TrackingPipeline(), port=0, robot=RobotLinkSpec("brp", "127.0.0.1", robot.port))
    feed = SupervisionFeed(MODEL)
    follow_tracking_server(feed, server)
    web = SupervisionServer(feed, port=0, heartbeat_s=0.1)
    web.start()
    server.start()
    try:
        browser.get(web.url)
        assert wait_for(lambda: text(browser, "awaiting") == "START_UP"), text(browser, "link")
        assert "awaiting operator: START_UP" in text(browser, "link")
        for path in ("/", "/state", "/events"):
            request = urllib.request.Request(f"http://127.0.0.1:{web.port}{path}", data=b"START_UP", method="POST")
            with pytest.raises(urllib.error.HTTPError) as refused:
                urllib.request.urlopen(request, timeout=WAIT_S)
            assert refused.value.code == 405, path
        assert robot.events_of("recv") == [] and robot.start_ups == 0
    finally:
        server.stop()
        web.stop()
        robot.stop()


def request(port, path, host, method="GET", headers=None, address="127.0.0.1") -> int:
    """The status of one HTTP request to the page on `address`:`port` with this ``Host`` header, as
    a browser would send it for a page whose name resolves to that address (DNS rebinding)."""
    connection = http.client.HTTPConnection(address, port, timeout=WAIT_S)
    try:
        connection.putrequest(method, path, skip_host=True, skip_accept_encoding=True)
        connection.putheader("Host", host)
        for name, value in (headers or {}).items():
            connection.putheader(name, value)
        connection.endheaders()
        return connection.getresponse().status
    finally:
        connection.close()


def test_a_local_page_answers_only_its_own_host_names():
    """DNS rebinding: a page elsewhere whose name now resolves to 127.0.0.1 asks with its own name
    in ``Host``; the local page (no token) answered it with the pose state and the pixels."""
    feed = SupervisionFeed(MODEL)
    feed.observe(*tracked_output())
    web = SupervisionServer(feed, port=0)
    web.start()
    try:
        port = web.port
        for host in (f"127.0.0.1:{port}", f"localhost:{port}", f"LocalHost:{port}", f"[::1]:{port}"):
            assert request(port, "/state", host) == 200, host
        assert request(port, "/slice/1", f"127.0.0.1:{port}") == 200
        for path in ("/", "/state", "/events", "/slice/1", "/static/supervision.js"):
            for host in (f"attacker.example:{port}", "attacker.example", f"127.0.0.1:{port + 1}", "127.0.0.1",
                         f"127.0.0.2:{port}", ""):
                assert request(port, path, host) == 421, (path, host)
        # a request that could change something from another origin is refused before any route
        assert request(port, "/state", f"127.0.0.1:{port}", "POST", {"Origin": "http://attacker.example"}) == 403
        assert request(port, "/state", f"127.0.0.1:{port}", "POST", {"Origin": "null"}) == 403
        assert request(port, "/state", f"127.0.0.1:{port}", "POST", {"Origin": f"http://127.0.0.1:{port}"}) == 405
    finally:
        web.stop()

    token = SupervisionServer(feed, "127.0.0.2", 0)   # with a token, the token decides, as before
    token.start()
    try:
        bearer = {"Authorization": f"Bearer {token.token}"}
        host = f"chic.hospital.example:{token.port}"
        assert request(token.port, "/state", host, headers=bearer, address="127.0.0.2") == 200
        assert request(token.port, "/state", host, address="127.0.0.2") == 401
    finally:
        token.stop()


def test_a_stalled_page_never_slows_the_tracker():
    feed = SupervisionFeed(MODEL)
    image, output = tracked_output()
    web = SupervisionServer(feed, port=0, heartbeat_s=0.05)
    web.start()
    page = socket.socket()
    page.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)   # a page that reads almost nothing
    page.connect(("127.0.0.1", web.port))
    try:
        page.sendall(f"GET /events HTTP/1.1\r\nHost: 127.0.0.1:{web.port}\r\n\r\n".encode())
        data = b""
        while b"\n\n" not in data:   # the page's first message: the (empty) state as it opened
            data += page.recv(4096)
        assert data.startswith(b"HTTP/1.1 200")
        took = []

        def tracker():
            for _ in range(300):
                t0 = time.perf_counter()
                feed.observe(image, output)
                took.append(time.perf_counter() - t0)

        thread = threading.Thread(target=tracker, daemon=True)
        thread.start()
        thread.join(WAIT_S)
        # what the tracker thread pays per frame, with the page stalled: a few attribute reads. A
        # frame that waited on the page would wait for the whole stall (seconds); one preemption of
        # this thread on a loaded 2-core machine is tens of ms, hence the bounds
        assert not thread.is_alive() and len(took) == 300
        assert max(took) < 0.25 and sum(took) < 0.5, (max(took), sum(took))
        data, messages = data[data.index(b"\n\n") + 2:], []   # from the second message on
        deadline = time.monotonic() + WAIT_S
        while not (messages and messages[-1]["frame"] and messages[-1]["frame"]["frame"] == 300):
            assert time.monotonic() < deadline
            data += page.recv(1 << 16)
            *complete, data = data.split(b"\n\n")
            messages += [json.loads(m[m.index(b"data: ") + 6:]) for m in complete if b"data: " in m]
        # latest wins, counted; and every history record still reached the page
        assert sum(m["frame"] is not None for m in messages) < 300
        assert messages[-1]["page_coalesced"] > 0 and messages[-1]["counters"]["page_frames_coalesced"] > 0
        assert sorted(r["frame"] for m in messages for r in m["history"]) == list(range(1, 301))
    finally:
        page.close()
        web.stop()


def test_dicom_serve_feeds_the_page(tmp_path):
    from CHICTracking.Logic.dicom.server import DicomServer
    image = simulate_slice("chic", POSES.start, GEOMETRY, SimulationOptions(), np.random.default_rng(7))
    path, = write_dicom_series([image], tmp_path / "in")
    server = DicomServer(tmp_path / "t.sqlite", host="127.0.0.1", port=0)
    feed = SupervisionFeed(server.pipeline.registrar.model)
    follow_dicom_server(feed, server)
    server.start()
    try:
        assert server.intake.accept_part10(Path(path).read_bytes(), sender="test").ok
        assert wait_for(lambda: feed.frame == 1, 30)
        message = feed.message(PageCursor())
    finally:
        server.stop(drain_s=0)
    view = message["frame"]
    assert view["status"]["name"] == "OK" and message["link"] is None
    assert {k: message["counters"][k] for k in ("received", "tracked", "skipped")} \
        == {"received": 1, "tracked": 1, "skipped": 0}
    truth = spot_truth(MODEL, POSES.start, GEOMETRY)
    assert len(view["spots"]) == 9
    for spot in view["spots"]:
        assert np.hypot(spot["i"] - truth[spot["tube"]][0], spot["j"] - truth[spot["tube"]][1]) < 0.25


def test_the_page_lists_the_data_sets_dicom_serve_refused(browser, tmp_path):
    """A data set refused on receipt never becomes a frame: the page lists it by its kind with its
    C-STORE status and reason, and counts it (issue 26)."""
    from CHICTracking.Logic.dicom.server import DicomServer
    image = simulate_slice("chic", POSES.start, GEOMETRY, SimulationOptions(), np.random.default_rng(8))
    path, = write_dicom_series([image], tmp_path / "in")
    empty = pydicom.dcmread(path)
    del empty.PixelData
    part10 = io.BytesIO()
    empty.save_as(part10, enforce_file_format=True)
    server = DicomServer(tmp_path / "t.sqlite", host="127.0.0.1", port=0)
    feed = SupervisionFeed(server.pipeline.registrar.model)
    follow_dicom_server(feed, server)
    web = SupervisionServer(feed, port=0)
    web.start()
    server.start()
    try:
        browser.get(web.url)
        assert server.intake.accept_part10(part10.getvalue(), sender="TESTSCU@127.0.0.1:4000").status == 0xA900
        rows = lambda: browser.execute_script(  # noqa: E731
            "return [...document.querySelectorAll('#refusals tr')].map(r => [...r.cells].map(c => c.textContent))")
        assert wait_for(lambda: rows() and rows()[0][0] == "data set"), rows()
        assert rows()[0][2:] == ["0xA900", "data set does not match SOP class: no pixel data"]
        assert wait_for(lambda: text(browser, "counter-data_sets_refused") == "1")
        assert text(browser, "counter-refusals") == "0" and feed.frame == 0   # no frame was tracked
    finally:
        server.stop(drain_s=0)
        web.stop()


def test_serve_and_dicom_serve_print_the_page_with_its_token(tmp_path):
    """The lines users read -- the page's address with its token, then the command's banner -- and
    the ports a script reads from --port-file: the same."""
    files = [new_port_file(), new_port_file()]
    serve = subprocess.Popen(chic_track("serve", "--listen", "127.0.0.1:0", "--web", "127.0.0.2:0",
                                        "--port-file", str(files[0])),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    dicom = subprocess.Popen(chic_track("dicom-serve", "--db", str(tmp_path / "t.sqlite"), "--listen", "127.0.0.1:0",
                                        "--igtl-listen", "127.0.0.1:0", "--web", "127.0.0.1:0", "--web-token",
                                        "given-token", "--log-level", "warning", "--port-file", str(files[1])),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        for process, port_file, token, banner in (
                (serve, files[0], None, "serving on 127.0.0.1:{igtl}"),
                (dicom, files[1], "given-token", "dicom-serve listening on 127.0.0.1:{dicom} aet CHICTRACK session 1 "
                                                 "igtl 127.0.0.1:{igtl} store " + str(tmp_path / "t-images"))):
            ports = ports_of(process, port_file)
            line = process.stdout.readline()
            found = re.fullmatch(r"supervision page on (http://[0-9.]+:(\d+)/)\?token=(\S+)\n", line)
            assert found, line
            assert int(found.group(2)) == ports["web"]
            if token is not None:
                assert found.group(3) == token
            assert status(found.group(1) + "state") == 401
            assert status(f"{found.group(1)}state?token={found.group(3)}") == 200
            # then the command's own banner: it stops on SIGTERM from now on
            assert process.stdout.readline() == banner.format(**ports) + "\n"
            assert set(ports) == ({"igtl", "web"} if process is serve else {"dicom", "igtl", "web"})
    finally:
        for process in (serve, dicom):
            stop(process)
    assert serve.returncode == 0 and dicom.returncode == 0
    assert not files[0].exists() and not files[1].exists()   # removed as they stopped
    assert not list(files[0].parent.glob("*.tmp"))             # and no half-written file left behind
