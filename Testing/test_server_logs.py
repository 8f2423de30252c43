"""What `serve` and `dicom-serve` log by default, run as a user runs them: one default level for
both, and the same idea of what earns a line -- the start-up once (the banner, on stdout), each
connection or association, refusals, the statistics every --stats-s while they change; a line per
image only in dicom-serve (its images are files), with one RMS residual; serve's refusals and
corrections sent a line a minute per kind with the count so far."""
import re
import signal
import subprocess
import threading
import time

import numpy as np
import pytest
from support import chic_track, ports_of, wait_for
from support.processes import new_port_file

from CHICTracking.Logic.bench.dicom_intake import dcmtk_tool, simulated_slices, storescu, write_series
from CHICTracking.Logic.cli.main import build_parser
from CHICTracking.Logic.core.simulate import SimulationOptions, simulate_slice, standard_geometry
from CHICTracking.Logic.igtl.messages import TransformMessage, image_message_from_slice
from CHICTracking.Logic.igtl.transport import IGTLClient, IGTLServer
from CHICTracking.Logic.sim.demo import demo_poses

GEOMETRY = standard_geometry()
POSES = demo_poses(GEOMETRY)
LINE = re.compile(r"\S+ \S+ (DEBUG|INFO|WARNING|ERROR|CRITICAL) (\S+): (.*)")


class Running:
    """A `chic-track` server process: its banner (the first stdout line), its port (--port-file)
    and its stderr lines as they come (a thread reads them, so the test can wait for one)."""

    def __init__(self, *args):
        port_file = new_port_file()
        self.proc = subprocess.Popen(chic_track(*args, "--port-file", str(port_file)), stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True)
        self.err: list[str] = []
        self._reader = threading.Thread(target=lambda: self.err.extend(self.proc.stderr), daemon=True)
        self._reader.start()
        self.banner = self.proc.stdout.readline()
        listening = ports_of(self.proc, port_file)
        self.port = listening["dicom"] if "dicom" in listening else listening["igtl"]

    def records(self, level=None) -> list[tuple[str, str, str]]:
        """(level, logger, message) of each log line so far."""
        found = [LINE.fullmatch(line.rstrip("\n")) for line in list(self.err)]
        return [m.groups() for m in found if m and (level is None or m.group(1) == level)]

    def stop(self) -> str:
        """SIGTERM; the rest of stdout once it exited 0."""
        self.proc.send_signal(signal.SIGTERM)
        out, _ = self.proc.communicate(timeout=60)
        self._reader.join(10)
        assert self.proc.returncode == 0, "".join(self.err)
        return out

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.communicate()


def option_defaults(command):
    parser = next(a for a in build_parser()._actions if a.dest == "command").choices[command]
    return {a.dest: a.default for a in parser._actions if a.dest in ("log_level", "stats_s")}


def test_both_servers_have_one_default_level_and_statistics_period():
    assert option_defaults("serve") == option_defaults("dicom-serve") == {"log_level": "info", "stats_s": 60.0}


def test_serve_logs_start_up_once_connections_refusals_and_statistics_not_every_image():
    """Five slices tracked and corrected (a correction to a plain robot each), five refused (no
    frame in them): one line for the refusals and one for the corrections, with their counts,
    the client's connection, and the statistics as they change. The robot takes the Corrections
    and says nothing (as the plain protocol allows): one that answers would be sent the next only
    once it answered the last, which is the link's business, not the log's."""
    corrections = []
    robot = IGTLServer("127.0.0.1", 0, on_message=lambda conn, received: corrections.append(received.message))
    robot.start()
    server = Running("serve", "--listen", "127.0.0.1:0", "--robot", f"127.0.0.1:{robot.port}", "--stats-s", "1")
    client = IGTLClient(queue_size=256)
    try:
        assert server.banner.startswith("serving on 127.0.0.1:"), server.banner + "".join(server.err)
        client.connect("127.0.0.1", server.port)
        client.send(TransformMessage(POSES.target, device_name="TargetToScanner"))
        rng = np.random.default_rng(4)
        for k in range(10):
            image = simulate_slice("chic", POSES.start, GEOMETRY, SimulationOptions(), rng)
            if k % 2:
                image = type(image)(np.abs(rng.normal(40.0, 50.0, image.pixels.shape)), image.ijk_to_ras)
            client.send(image_message_from_slice(image, device_name="Slice", timestamp=time.time()))
            end = time.monotonic() + 60
            while True:   # one at a time: the newest would replace a slice still waiting (SKIPPED)
                assert time.monotonic() < end, "no CHICStatus"
                received = client.receive(timeout=0.5)
                if received is not None and received.message.device_name == "CHICStatus":
                    break
        counted = "statistics: images 10, tracked 10, skipped 0, refused 5, poses sent 5, corrections 5, to robot 5"
        assert wait_for(lambda: any(counted in m for _, _, m in server.records("INFO")), 30), "".join(server.err)
        assert wait_for(lambda: len(corrections) == 5)
        out = server.stop()
    finally:
        client.close()
        server.kill()
        robot.stop()
    assert {m.device_name for m in corrections} == {"Correction"}
    info = [m for _, _, m in server.records("INFO")]
    assert out.startswith("images 10, tracked 10, skipped 0, refused 5") and "serving on" not in out
    assert not [m for m in info if "listening" in m]                       # the banner was the start-up line
    refused = [m for m in info if m.startswith("slice refused")]
    assert (len(refused) == 1 and refused[0].startswith("slice refused (NOT_FOUND): ")
            and refused[0].endswith("(1 so far)"))
    sent = [m for m in info if m.startswith("audit: correction sent")]
    assert len(sent) == 1 and sent[0].endswith("(1 so far)"), sent
    assert any(re.fullmatch(r"client \('127\.0\.0\.1', \d+\) connected \(1 now\)", m) for m in info), info
    statistics = [m for m in info if m.startswith("statistics: ")]
    assert statistics[-1].startswith(counted) and len(set(statistics)) == len(statistics)   # only when they change
    assert not [line for line in server.err if not LINE.fullmatch(line.rstrip("\n"))]


@pytest.mark.skipif(not dcmtk_tool("storescu"), reason="dcmtk storescu not installed")
def test_dicom_serve_logs_each_image_once_with_one_rms(tmp_path):
    files = write_series(simulated_slices(3, seed=2), tmp_path / "series")
    server = Running("dicom-serve", "--db", str(tmp_path / "t.sqlite"), "--listen", "127.0.0.1:0", "--no-crop",
                     "--stats-s", "1")
    try:
        assert server.banner.startswith("dicom-serve listening on 127.0.0.1:"), server.banner + "".join(server.err)
        assert server.banner.rstrip().endswith(f"store {tmp_path / 't-images'}")
        sent = storescu("127.0.0.1", server.port, files)
        assert sent.returncode == 0, sent.stderr
        counted = "statistics: session 1: images 3, tracked 3, refused 0, poses published 3"
        assert wait_for(lambda: any(counted in m for _, _, m in server.records("INFO")), 60), "".join(server.err)
        out = server.stop()
    finally:
        server.kill()
    info = server.records("INFO")
    assert out.startswith("session 1: images 3, tracked 3")
    assert not [m for _, _, m in info if "listening" in m]
    images = [m for _, name, m in info if name.endswith("dicom.worker")]
    assert len(images) == 3, images
    for m in images:
        assert m.count("rms") == 1 and re.search(r": OK tracked; spots 9, rms 0\.0\d\d mm", m), m
    associations = [m for _, name, m in info if m.startswith("association BENCH from 127.0.0.1:")]
    assert [m.rsplit(" ", 1)[1] for m in associations] == ["accepted", "released"], associations


def test_a_quality_refusal_gives_its_rms_residual_once_over():
    """The line of a slice the RMS gate refused: every RMS residual in it is the same number (the
    gate's reason had the unrounded float beside the quality text's three digits)."""
    from CHICTracking.Logic.tracking.pipeline import PipelineConfig, TrackingPipeline
    image = simulate_slice("chic", POSES.start, GEOMETRY, SimulationOptions(), np.random.default_rng(6))
    output = TrackingPipeline(PipelineConfig(max_rms_residual_mm=0.001, crop=False)).process(image)
    assert output.status_name == "QUALITY", output.status_text
    values = re.findall(r"(?:residual|rms) (\S+) mm", output.status_text)
    assert len(values) == 2 and len(set(values)) == 1 and re.fullmatch(r"0\.\d{3}", values[0]), output.status_text
