"""`chic-track replay` delivers every slice and reports what the server answered (issue 26).

- at --speed 0 each image waits for its CHICStatus, so `serve`'s latest-wins mailbox skips none:
  a real `chic-track serve` tracks every replayed slice, and replay prints serve's own counts,
  the slice without a fiducial as refused (NOT_FOUND), and with --poses the poses serve sent back;
- at --speed above 0 no gap is longer than --max-gap-s: series acquired 15 minutes apart replay
  in seconds (the schedule itself checked without a clock);
- a server that closes the connection mid-replay is an error: one line, exit 1;
- an image refused for its sender's role is answered (stamped) at once, not waited for.
"""
import argparse
import re
import subprocess

import pydicom
import pytest
from support import chic_listening, chic_track, intake_and_track, stop

from CHICTracking.Logic.bench.dicom_intake import simulated_slices, write_series
from CHICTracking.Logic.cli import dicom as dicom_commands
from CHICTracking.Logic.dicom import replay
from CHICTracking.Logic.igtl.access import PeerRoles, PeerSet
from CHICTracking.Logic.igtl.messages import StatusMessage
from CHICTracking.Logic.igtl.tracking_server import TrackingServer
from CHICTracking.Logic.igtl.transport import IGTLServer
from CHICTracking.Logic.tracking.pipeline import TrackingPipeline

TRACKED = 8   # simulated slices with the frame; then one of noise only


@pytest.fixture(scope="module")
def session_db(tmp_path_factory):
    """A stored session of 8 simulated CHIC slices and one noise slice, acquired 15 minutes apart."""
    root = tmp_path_factory.mktemp("delivery")
    files = write_series(simulated_slices(TRACKED, seed=3), root / "in")
    files += write_series(simulated_slices(1, shape=(64, 64), fiducial=None), root / "noise")
    for k, path in enumerate(files):
        ds = pydicom.dcmread(path)
        ds.AcquisitionDateTime = f"20261212{8 + k // 4:02d}{15 * (k % 4):02d}00.000000"
        ds.save_as(path)
    db, session = intake_and_track(root / "d.sqlite", root / "store", files)
    db.end_session(session)
    db.close()
    return root / "d.sqlite"


def test_speed_0_delivers_every_slice_and_prints_what_serve_answered(session_db):
    serve, ports = chic_listening("serve", "--listen", "127.0.0.1:0", stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True)
    try:
        done = subprocess.run(chic_track("replay", "--db", str(session_db), "--to", f"127.0.0.1:{ports['igtl']}",
                                         "--speed", "0", "--poses"), capture_output=True, text=True, timeout=600)
    finally:
        out, err = stop(serve)
    assert done.returncode == 0, done.stderr
    # "images 9, tracked 9, skipped 0, refused 1, poses sent 8, ...; loop: ...": the statistics serve
    # prints at its stop, the counts before the loop's part
    counts = out.strip().splitlines()[-1].split("; ")[0]
    stats = {name: int(n) for name, n in (item.rsplit(" ", 1) for item in counts.split(", "))}
    images = TRACKED + 1
    assert (stats["images"], stats["tracked"], stats["skipped"], stats["refused"]) == (images, images, 0, 1), out
    *pose_lines, summary = done.stdout.strip().splitlines()
    assert f"{images} of {images} images sent" in summary
    # serve's "tracked" counts what its tracker took; replay's "tracked" what it accepted
    assert f"tracked {TRACKED}, refused 1 (NOT_FOUND code 4: 1), skipped 0, unanswered 0" in summary, summary
    assert len(pose_lines) == stats["poses sent"] == TRACKED
    for line in pose_lines:   # the same images, tracked again by the same pipeline: the stored poses
        distance, angle = map(float, re.search(r"; ([\d.]+) mm ([\d.]+) deg from the stored pose", line).groups())
        assert distance < 0.01 and angle < 0.01, line


def test_the_schedule_keeps_the_spacing_divided_by_the_speed_and_no_gap_over_the_maximum():
    minutes_15 = [900.0 * k for k in range(5)]
    assert replay.send_offsets(minutes_15, speed=1.0, max_gap_s=2.0) == [0.0, 2.0, 4.0, 6.0, 8.0]
    assert replay.send_offsets([0.0, 0.2, 0.6, 0.5], speed=2.0, max_gap_s=2.0) == pytest.approx([0, 0.1, 0.3, 0.3])
    assert replay.send_offsets([0.0, 10.0, 11.0], speed=4.0, max_gap_s=2.0) == pytest.approx([0, 2.0, 2.25])
    assert replay.send_offsets(minutes_15, speed=0.0, max_gap_s=2.0) == [0.0] * 5


def test_series_acquired_15_minutes_apart_replay_in_seconds(session_db):
    server = TrackingServer(TrackingPipeline(), port=0)
    port = server.start()
    try:
        report = replay.replay(session_db, "127.0.0.1", port,
                               options=replay.ReplayOptions(speed=1.0, max_gap_s=0.5))
    finally:
        server.stop()
    assert not report.lost and report.sent == TRACKED + 1 and report.count(replay.Outcome.UNANSWERED) == 0
    sent = [image.sent_s for image in report.images]
    # on the schedule (the loop waits for each offset), and never 15 minutes: 8 gaps of 0.5 s, with
    # room for a loaded machine's late sends
    assert all(s >= 0.5 * k - 1e-6 for k, s in enumerate(sent)), sent
    assert sent[-1] < 8 * 0.5 + 30, sent


def _replay_command(db, port, *flags):
    parser = argparse.ArgumentParser()
    dicom_commands.add_subcommand(parser.add_subparsers())
    args = parser.parse_args(["replay", "--db", str(db), "--to", f"127.0.0.1:{port}", *flags])
    return args.func(args)


def test_a_server_that_closes_mid_replay_is_a_one_line_error(session_db, capsys):
    """A server that answers two images the way serve does and closes on the third."""
    images = []

    def on_message(conn, received):
        message = received.message
        if message.message_type != "IMAGE":
            return
        images.append(message)
        if len(images) == 3:
            conn.close("closed by the test")
            return
        data = StatusMessage(1, 0, "OK", "tracked", device_name="CHICStatus", timestamp=message.timestamp)
        server.send(conn, data)

    server = IGTLServer("127.0.0.1", 0, on_message=on_message)
    port = server.start()
    try:
        code = _replay_command(session_db, port, "--speed", "0")
    finally:
        server.stop()
    out, err = capsys.readouterr()
    assert code == 1
    assert out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"chic-track replay: connection to 127.0.0.1:{port} lost after 3 of "
                                                   f"{TRACKED + 1} images were sent (peer closed)"), err
    assert "tracked 2, refused 0, skipped 0, unanswered 1" in lines[0]


def test_an_image_refused_for_its_senders_role_is_answered_not_waited_for(session_db):
    roles = PeerRoles(images=PeerSet.parse(["192.0.2.1"]))   # loopback may connect, not send images
    server = TrackingServer(TrackingPipeline(), port=0, roles=roles)
    port = server.start()
    try:
        report = replay.replay(session_db, "127.0.0.1", port, options=replay.ReplayOptions(speed=0))
    finally:
        server.stop()
    assert not report.lost
    assert report.refusals() == {("NOT_PERMITTED", 5): TRACKED + 1}
    assert server.stats.not_permitted == TRACKED + 1 and server.stats.images == 0
