"""Benchmark (not a test): the supervision page's push latency, from the tracker's observe() to the
page in headless Chromium, at given image rates.

    python Testing/web_push_latency.py [SECONDS] [RATE ...]      # default: 20 s at 10 and 30 images/s

256² slices (bench.network.simulated_frames) are sent paced over OpenIGTLink to serve's
TrackingServer with the scan plane following (transverse), the page open on 127.0.0.1; the figure is
the page's own (window.chicSupervision.latencies: arrival time minus the frame's observed time, the
first message excluded). It needs the test extra (Selenium) and Debian's chromium, as the browser
tests do, which is why it lives here rather than in `chic-track bench-*`.
"""
import sys
import time

import numpy as np
from support import headless_chromium, wait_for

from CHICTracking.Logic.bench.network import simulated_frames
from CHICTracking.Logic.core.image_io import SliceImage
from CHICTracking.Logic.igtl.messages import image_message_from_slice
from CHICTracking.Logic.igtl.tracking_server import TrackingServer
from CHICTracking.Logic.igtl.transport import IGTLClient
from CHICTracking.Logic.tracking.pipeline import TrackingPipeline
from CHICTracking.Logic.tracking.scan_plane import ScanPlaneFollower
from CHICTracking.Logic.web.feed import PageCursor, SupervisionFeed, follow_tracking_server
from CHICTracking.Logic.web.server import SupervisionServer


def measure(driver, geometry, frames, rate: float, duration_s: float) -> str:
    pipeline = TrackingPipeline()
    server = TrackingServer(pipeline, port=0)
    server.scan_plane = ScanPlaneFollower("transverse", pipeline.registrar.model)
    feed = SupervisionFeed(pipeline.registrar.model)
    follow_tracking_server(feed, server)
    web = SupervisionServer(feed, port=0)
    web.start()
    server.start()
    client = IGTLClient(queue_size=0, on_message=lambda received: None)
    try:
        client.connect("127.0.0.1", server.port)
        driver.get(web.url)
        assert wait_for(lambda: driver.execute_script("return window.chicSupervision.messages") >= 1, 10), \
            "the page never received its first message"
        start = next_tick = time.perf_counter()
        sent = 0
        while time.perf_counter() - start < duration_s:
            client.send(image_message_from_slice(SliceImage(frames[sent % len(frames)], geometry, "bench"),
                                                 device_name="Bench", timestamp=time.time()))
            sent += 1
            next_tick += 1.0 / rate
            time.sleep(max(0.0, next_tick - time.perf_counter()))
        assert wait_for(lambda: server.stats.tracked + server.stats.skipped >= sent, 10)
        time.sleep(0.5)   # the last frame's push
        latencies = np.array(driver.execute_script("return window.chicSupervision.latencies"))
        counters = feed.message(PageCursor())["counters"]
        return (f"{rate:4.0f}/s for {duration_s:.0f} s: sent {sent}, tracked {server.stats.tracked}, skipped "
                f"{server.stats.skipped}, pushed to the page {len(latencies)} (coalesced "
                f"{counters['page_frames_coalesced']}); push latency median {np.median(latencies):.1f} ms, "
                f"p95 {np.percentile(latencies, 95):.1f} ms, worst {latencies.max():.1f} ms")
    finally:
        client.close()
        server.stop(flush_s=0.2)
        web.stop()


def main(argv) -> int:
    duration_s = float(argv[0]) if argv else 20.0
    rates = [float(r) for r in argv[1:]] or [10.0, 30.0]
    geometry, frames = simulated_frames(256)
    driver = headless_chromium()
    try:
        for rate in rates:
            print(measure(driver, geometry, frames, rate, duration_s), flush=True)
    finally:
        driver.quit()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
