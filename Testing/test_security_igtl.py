"""Who may steer over OpenIGTLink, through the real `serve` server: peer roles (NOT_PERMITTED), the
one target owner (TARGET_OWNED, CHICTarget, RELEASE_TARGET), robot reports only from the robot
link, and the audit trail in the tracking database (`history --audit`).

Other hosts are loopback aliases: a client socket bound to 127.0.0.2 or 127.0.0.3 before it
connects is, to the server, a peer at that address."""
import json
import logging
import socket
import subprocess

import numpy as np
import pytest
from support import WAIT_S, chic_listening, stop, wait_for
from support.peers import Peer

from CHICTracking.Logic.cli.main import main
from CHICTracking.Logic.core.simulate import SimulationOptions, simulate_slice, standard_geometry
from CHICTracking.Logic.dicom.serve_record import ServeRecord
from CHICTracking.Logic.igtl.access import PeerRoles, PeerSet
from CHICTracking.Logic.igtl.messages import (
    ImageMessage,
    StatusMessage,
    StringMessage,
    TransformMessage,
    image_message_from_slice,
)
from CHICTracking.Logic.igtl.robot_link import RobotLinkSpec
from CHICTracking.Logic.igtl.tracking_server import TrackingServer
from CHICTracking.Logic.igtl.transport import Limits
from CHICTracking.Logic.sim.demo import demo_poses
from CHICTracking.Logic.sim.robot_sim import RobotSim
from CHICTracking.Logic.tracking.pipeline import PipelineConfig, TrackingPipeline

GEOMETRY = standard_geometry()
POSES = demo_poses(GEOMETRY)
ANY_PEER = PeerRoles()   # frozen: one instance serves as every default


def shifted(pose, mm):
    step = np.eye(4)
    step[0, 3] = mm
    return pose @ step


@pytest.fixture(scope="module")
def start_slice():
    return simulate_slice("chic", POSES.start, GEOMETRY, SimulationOptions(), np.random.default_rng(3))


class Audited:
    """TrackingServers (no crop: the same image gives the same correction) whose audit trail goes to
    one tracking database, as `serve --db` writes it; `finish()` stops them and closes the session
    (the queued audit is then in the database)."""

    def __init__(self, db):
        self.db, self._made = db, []

    def server(self, roles=ANY_PEER, robot=None, limits=None) -> TrackingServer:
        session = ServeRecord(self.db, "serve test")
        server = TrackingServer(TrackingPipeline(PipelineConfig(crop=False)), port=0, roles=roles, robot=robot,
                                audit=session.trail, limits=limits)
        server.start()
        self._made.append((server, session))
        return server

    def finish(self):
        while self._made:
            server, session = self._made.pop()
            server.stop()
            session.close()

    def rows(self, capsys):
        """`chic-track history --audit --json` of the latest session, as dicts."""
        self.finish()
        capsys.readouterr()
        assert main(["history", "--db", str(self.db), "--audit", "--json"]) == 0
        return [json.loads(line) for line in capsys.readouterr().out.splitlines()]


@pytest.fixture
def audited(tmp_path):
    made = Audited(tmp_path / "audit.sqlite")
    yield made
    made.finish()


def test_a_target_from_a_peer_without_the_target_role_is_refused_and_changes_nothing(audited, start_slice, capsys):
    server = audited.server(PeerRoles(clients=PeerSet.parse(["127.0.0.0/8"]), images=PeerSet.parse(["127.0.0.1"]),
                                      targets=PeerSet.parse(["127.0.0.1"])))
    operator, intruder = Peer(server.port, "127.0.0.1"), Peer(server.port, "127.0.0.3")
    image = image_message_from_slice(start_slice, device_name="Scanner")
    operator.send(TransformMessage(POSES.target, device_name="TargetToScanner"))
    assert wait_for(lambda: server.pipeline.target is not None)
    operator.send(image)
    before = operator.wait("Correction").matrix

    intruder.send(TransformMessage(shifted(POSES.target, 4.0), device_name="TargetToScanner"))
    refusal = intruder.wait("CHICStatus", "NOT_PERMITTED")
    assert refusal.code == 5 and "127.0.0.3 has no target role (--target-from)" in refusal.status_string
    intruder.send(image_message_from_slice(start_slice, device_name="Forged"))
    assert "has no image role (--image-from)" in intruder.wait("CHICStatus", "NOT_PERMITTED", count=2).status_string
    np.testing.assert_allclose(server.pipeline.target, POSES.target, atol=1e-6)

    # the same image as a new stream (another device), registered afresh as the first was
    operator.send(image_message_from_slice(start_slice, device_name="Scanner2"))
    after = operator.wait("Correction", count=2).matrix
    np.testing.assert_allclose(after, before, atol=1e-6)      # the same image, the same target
    assert server.stats.images == 2 and server.stats.not_permitted == 2
    assert not operator.named("CHICStatus", "NOT_PERMITTED")  # a refusal goes to its sender only
    for peer in (operator, intruder):
        peer.close()
    rows = audited.rows(capsys)
    assert [(r["action"], r["outcome"], r["peer"]) for r in rows] == [
        ("target", "accepted", operator.address), ("target", "refused", intruder.address),
        ("image", "refused", intruder.address),
        ("release", "released", operator.address)]   # the owner's disconnect ends its ownership
    assert rows[1]["identity"] == "TargetToScanner" and rows[1]["reason"].startswith("NOT_PERMITTED: ")
    assert rows[2]["identity"] == "Forged" and "has no image role" in rows[2]["reason"]


def test_a_second_target_owner_is_refused_until_the_first_disconnects(audited, capsys):
    server = audited.server()   # default roles: loopback, which 127.0.0.2 and 127.0.0.3 are
    first, second = Peer(server.port, "127.0.0.2"), Peer(server.port, "127.0.0.3")
    # told on connect; the server may take the second connection after the first's target
    assert first.wait("CHICTarget").status_string == second.wait("CHICTarget").status_string == "no target owner"
    first.send(TransformMessage(POSES.target, device_name="TargetToScanner"))
    assert second.wait("CHICTarget", count=2).status_string == f"target owned by {first.address}"

    second.send(TransformMessage(shifted(POSES.target, 3.0), device_name="TargetToScanner"))
    refusal = second.wait("CHICStatus", "TARGET_OWNED")
    assert refusal.code == 5 and f"owned by {first.address}" in refusal.status_string
    np.testing.assert_allclose(server.pipeline.target, POSES.target, atol=1e-6)
    first.send(TransformMessage(shifted(POSES.target, 1.0), device_name="TargetToScanner"))   # the owner may
    assert wait_for(lambda: abs(server.pipeline.target[0, 3] - shifted(POSES.target, 1.0)[0, 3]) < 1e-6)
    late = Peer(server.port, "127.0.0.4")
    assert late.wait("CHICTarget").status_string == f"target owned by {first.address}"

    first.close()
    text = second.wait("CHICTarget", count=3).status_string
    assert text.startswith("no target owner") and f"set by {first.address} stays" in text
    second.send(TransformMessage(shifted(POSES.target, 3.0), device_name="TargetToScanner"))
    assert second.wait("CHICTarget", count=4).status_string == f"target owned by {second.address}"
    np.testing.assert_allclose(server.pipeline.target, shifted(POSES.target, 3.0), atol=1e-6)
    assert server.stats.targets_refused == 1
    for peer in (second, late):
        peer.close()
    rows = audited.rows(capsys)
    assert [(r["action"], r["outcome"], r["peer"]) for r in rows] == [
        ("target", "accepted", first.address), ("target", "refused", second.address),
        ("target", "accepted", first.address), ("release", "released", first.address),
        ("target", "accepted", second.address), ("release", "released", second.address)]
    assert rows[1]["reason"].startswith("TARGET_OWNED: ") and "disconnected" in rows[3]["reason"]


def test_release_target_frees_the_target_for_another_peer_and_only_the_owner_may_release(audited, capsys):
    server = audited.server()
    first, second = Peer(server.port, "127.0.0.2"), Peer(server.port, "127.0.0.3")
    first.wait("CHICTarget")
    second.wait("CHICTarget")   # both connected (told "no target owner"): the next is the first's target
    first.send(TransformMessage(POSES.target, device_name="TargetToScanner"))
    second.wait("CHICTarget", count=2)
    second.send(StringMessage("", device_name="RELEASE_TARGET"))
    assert "not the target owner" in second.wait("CHICStatus", "TARGET_OWNED").status_string
    first.send(StringMessage("", device_name="RELEASE_TARGET"))
    assert second.wait("CHICTarget", count=3).status_string.startswith("no target owner")
    second.send(TransformMessage(shifted(POSES.target, 2.0), device_name="TargetToScanner"))
    assert first.wait("CHICTarget", count=4).status_string == f"target owned by {second.address}"
    first.close()
    second.close()
    rows = audited.rows(capsys)
    assert [(r["action"], r["outcome"], r["peer"]) for r in rows][:4] == [
        ("target", "accepted", first.address), ("release", "refused", second.address),
        ("release", "released", first.address), ("target", "accepted", second.address)]


def test_a_host_in_no_role_cannot_connect_and_the_refusal_is_audited(audited, capsys):
    only_here = PeerSet.parse(["127.0.0.1"])
    server = audited.server(PeerRoles(clients=only_here, images=only_here, targets=only_here, operators=only_here))
    outsider = Peer(server.port, "127.0.0.2")
    assert outsider.closed.wait(WAIT_S) and server.server.client_count() == 0
    allowed = Peer(server.port, "127.0.0.1")
    allowed.wait("CHICTarget")
    allowed.close()
    rows = audited.rows(capsys)
    assert [(r["action"], r["outcome"], r["peer"], r["reason"]) for r in rows] == [
        ("connection", "refused", outsider.address, "not in the allow-list")]


def test_robot_reports_come_only_from_the_robot_link_and_corrections_name_their_target(audited, start_slice,
                                                                                       capsys):
    robot = RobotSim(POSES.start, port=0)
    robot.start()
    try:
        server = audited.server(robot=RobotLinkSpec("plain", "127.0.0.1", robot.port))
        link = server.robot
        operator, impostor = Peer(server.port, "127.0.0.2"), Peer(server.port, "127.0.0.3")
        assert wait_for(lambda: link.connected and link.robot_position is not None)
        impostor.send(StatusMessage(2, 0, "FAULT", "forged", device_name="CURRENT_STATUS"))
        impostor.send(TransformMessage(shifted(POSES.start, 9.0), device_name="CURRENT_POSITION"))
        assert "robot reports are taken only from the robot link" in \
            impostor.wait("CHICStatus", "NOT_PERMITTED", count=2).status_string
        np.testing.assert_allclose(link.robot_position, POSES.start, atol=1e-5)
        assert link.robot_status is None or link.robot_status.code == 1
        operator.send(TransformMessage(POSES.target, device_name="TargetToScanner"))
        assert wait_for(lambda: server.pipeline.target is not None)
        operator.send(image_message_from_slice(start_slice, device_name="Scanner"))
        assert "robot: Correction sent" in operator.wait("CHICStatus").status_string
        assert wait_for(lambda: len(robot.events_of("recv")) >= 1)
        # The operator connected after the robot's first report, so its first CURRENT_POSITION is
        # the one the robot sends once it has moved: robot -> link -> server -> operator, which
        # under load arrives well after the robot logged the correction.
        operator.wait("CURRENT_POSITION")
        # every CURRENT_POSITION a client saw is the robot's own, never the impostor's
        for position in operator.named("CURRENT_POSITION"):
            assert abs(position.matrix[0, 3] - shifted(POSES.start, 9.0)[0, 3]) > 1.0
        for peer in (operator, impostor):
            peer.close()
        rows = audited.rows(capsys)
    finally:
        robot.stop()
    sent = [r for r in rows if r["action"] == "correction"]
    assert len(sent) == 1 and sent[0]["outcome"] == "sent" and sent[0]["identity"] == "Correction"
    assert sent[0]["peer"] == f"127.0.0.1:{robot.port}"
    assert f"toward the target of {operator.address}" in sent[0]["reason"]


def test_serve_command_roles_and_audit_database(tmp_path, capsys):
    """`chic-track serve --target-from … --db …` as a user runs it, then `history --audit` in text
    and CSV: the refused target is there with its peer and reason."""
    db = tmp_path / "serve.sqlite"
    serve, ports = chic_listening("serve", "--listen", "127.0.0.1:0", "--client", "127.0.0.0/8",
                                  "--target-from", "127.0.0.2", "--db", str(db),
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        owner, other = Peer(ports["igtl"], "127.0.0.2"), Peer(ports["igtl"], "127.0.0.3")
        other.wait("CHICTarget")   # connected before the owner's target
        owner.send(TransformMessage(POSES.target, device_name="TargetToScanner"))
        other.wait("CHICTarget", count=2)
        other.send(TransformMessage(POSES.target, device_name="TargetToScanner"))
        other.wait("CHICStatus", "NOT_PERMITTED")
        out, err = stop(serve)
    finally:
        if serve.poll() is None:
            serve.kill()
            serve.communicate()
    assert serve.returncode == 0 and "not permitted 1" in out, err
    capsys.readouterr()
    assert main(["history", "--db", str(db), "--audit"]) == 0
    text = capsys.readouterr().out.splitlines()
    assert len(text) == 3 and f"{other.address}  TargetToScanner  target refused: NOT_PERMITTED" in text[1]
    assert main(["history", "--db", str(db), "--audit", "--csv"]) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[0] == "session_id,time,peer,identity,action,outcome,reason,count" and len(table) == 4


# --- issue 21: slots by role, every refused act audited (bounded), CHICStatus to the image's sender
SCANNER, OPERATOR, WATCHERS = "127.0.0.2", "127.0.0.3", "127.0.0.5"
ROLES = PeerRoles(clients=PeerSet.parse(["127.0.0.0/8"]), images=PeerSet.parse([SCANNER]),
                  targets=PeerSet.parse([OPERATOR]), operators=PeerSet.parse([OPERATOR]))


def test_idle_receive_only_clients_cannot_lock_the_scanner_or_the_operator_out(audited, start_slice, capsys):
    """Defect 1: a dozen connections from a receive-only host (they read, never send) once took
    every slot; now 2 of 6 stay for the sending roles and the host crowds out only itself."""
    server = audited.server(ROLES, limits=Limits(max_clients=6, reserved_slots=2))
    idle = []
    for _ in range(12):
        idle.append(Peer(server.port, WATCHERS))
        assert wait_for(lambda: server.server.accepted + server.server.refused == len(idle))
    assert server.server.client_count() == 4     # 6 less the 2 reserved
    assert server.server.evicted == 8            # each newer one replaced the host's oldest
    assert wait_for(lambda: sum(not peer.closed.is_set() for peer in idle) == 4)   # the 8 oldest closed
    scanner, operator = Peer(server.port, SCANNER), Peer(server.port, OPERATOR)
    operator.send(TransformMessage(POSES.target, device_name="TargetToScanner"))
    assert wait_for(lambda: server.pipeline.target is not None)
    scanner.send(image_message_from_slice(start_slice, device_name="Scanner"))
    assert scanner.wait("CHICStatus").code == 1 and scanner.wait("Correction")
    late = Peer(server.port, "127.0.0.6")         # another receive-only host: the last 2 slots are not its
    assert late.closed.wait(WAIT_S) and not scanner.closed.is_set() and not operator.closed.is_set()
    for peer in (*idle, scanner, operator, late):
        peer.close()
    rows = audited.rows(capsys)
    evicted = [r for r in rows if (r["action"], r["outcome"]) == ("connection", "evicted")]
    refused = [r for r in rows if (r["action"], r["outcome"]) == ("connection", "refused")]
    # one row per host and kind a minute, with the count
    assert len(evicted) == 1 and evicted[0]["count"] == 8 and evicted[0]["peer"].startswith(WATCHERS + ":")
    assert len(refused) == 1 and refused[0]["count"] == 1 and refused[0]["peer"] == late.address
    assert "kept for peers that send images, targets or operator commands" in refused[0]["reason"]


def test_forged_robot_reports_after_a_refused_image_are_logged_and_audited(audited, start_slice, capsys, caplog):
    """Defect 5: one refused IMAGE used the shared "first and every 100th" counter, so the forged
    CURRENT_STATUS and CURRENT_POSITION after it left no line and no audit row."""
    caplog.set_level(logging.WARNING, logger="CHICTracking.Logic.igtl.audit")
    server = audited.server(ROLES)
    impostor = Peer(server.port, "127.0.0.4")
    impostor.send(image_message_from_slice(start_slice, device_name="Forged"))
    impostor.send(StatusMessage(1, 0, "OK", "forged", device_name="CURRENT_STATUS"))
    impostor.send(TransformMessage(shifted(POSES.start, 9.0), device_name="CURRENT_POSITION"))
    impostor.wait("CHICStatus", "NOT_PERMITTED", count=3)
    assert server.stats.not_permitted == 3
    lines = [r.getMessage() for r in caplog.records]
    assert any("robot_report refused from 127.0.0.4" in line and "CURRENT_STATUS" in line for line in lines)
    assert any("image refused from 127.0.0.4" in line for line in lines)
    impostor.close()
    rows = audited.rows(capsys)
    assert [(r["action"], r["outcome"], r["identity"], r["count"]) for r in rows] == [
        ("image", "refused", "Forged", 1), ("robot_report", "refused", "CURRENT_STATUS", 2)]
    assert all(r["peer"] == impostor.address for r in rows)
    assert "robot reports are taken only from the robot link" in rows[1]["reason"]


def test_a_flood_of_refusals_is_one_audit_row_a_host_and_kind_and_one_log_line(audited, start_slice, capsys,
                                                                              caplog):
    """The audit table grew by a row per refused connection (740 in 10 s): now a row per peer host,
    action and outcome a minute carries the count, and the log has a line for each."""
    caplog.set_level(logging.WARNING, logger="CHICTracking.Logic")
    only = PeerSet.parse(["127.0.0.1", "127.0.0.3"])
    server = audited.server(PeerRoles(clients=only, images=PeerSet.parse(["127.0.0.1"]), targets=only,
                                      operators=only))
    for _ in range(200):
        socket.create_connection(("127.0.0.1", server.port), source_address=("127.0.0.9", 0)).close()
    socket.create_connection(("127.0.0.1", server.port), source_address=("127.0.0.8", 0)).close()
    intruder = Peer(server.port, "127.0.0.3")
    image = image_message_from_slice(start_slice, device_name="Forged")
    for _ in range(100):
        intruder.send(image)
    intruder.wait("CHICStatus", "NOT_PERMITTED", count=100)
    assert wait_for(lambda: server.server.refused == 201, 20)
    intruder.close()
    lines = [r.getMessage() for r in caplog.records]
    assert sum("connection refused from 127.0.0.9" in line for line in lines) == 1
    assert sum("refused ('127.0.0.9'" in line for line in lines) == 1     # the transport's own line
    assert sum("image refused from 127.0.0.3" in line for line in lines) == 1
    rows = audited.rows(capsys)
    assert sorted((r["peer"].rsplit(":", 1)[0], r["action"], r["count"]) for r in rows) == [
        ("127.0.0.3", "image", 100), ("127.0.0.8", "connection", 1), ("127.0.0.9", "connection", 200)]
    capsys.readouterr()
    assert main(["history", "--db", str(audited.db), "--audit"]) == 0
    text = capsys.readouterr().out.splitlines()
    assert sum(line.endswith("x 200 within a minute from this host") for line in text) == 1


def test_chic_status_answers_the_image_sender_and_the_watchers_not_another_scanner(audited, start_slice):
    """Every CHICStatus went to every client: a scanner could not tell which answered its image.
    Now it goes to the image's sender, stamped with the image's time, and to the clients that have
    sent no image."""
    server = audited.server()   # loopback: every peer may send images
    first, second, watcher = Peer(server.port, "127.0.0.2"), Peer(server.port, "127.0.0.3"), Peer(server.port)

    def answer(peer, stamp, count):
        status = peer.wait("CHICStatus", count=count)
        assert status.timestamp == pytest.approx(stamp, abs=1e-6)
        return status

    # each scanner's first image makes it one; until then it watched (heard the other's answers)
    first.send(image_message_from_slice(start_slice, device_name="A", timestamp=1700000001.25))
    answer(first, 1700000001.25, 1)
    second.send(image_message_from_slice(start_slice, device_name="B", timestamp=1700000002.5))
    answer(second, 1700000002.5, 2)
    first_seen, second_seen = len(first.named("CHICStatus")), len(second.named("CHICStatus"))

    second.send(ImageMessage(np.zeros((3, 8, 8), np.float32), np.eye(4), device_name="B", timestamp=1700000003.0))
    assert answer(second, 1700000003.0, second_seen + 1).error_name == "BAD_IMAGE"   # unusable: to its sender
    first.send(image_message_from_slice(start_slice, device_name="A", timestamp=1700000004.75))
    answer(first, 1700000004.75, first_seen + 1)
    # a later answer on the same connection: whatever was queued to it before has arrived
    second.send(image_message_from_slice(start_slice, device_name="B", timestamp=1700000005.0))
    answer(second, 1700000005.0, second_seen + 2)
    first.send(image_message_from_slice(start_slice, device_name="A", timestamp=1700000006.0))
    answer(first, 1700000006.0, first_seen + 2)
    assert [m.timestamp for m in first.named("CHICStatus")[first_seen:]] == pytest.approx([1700000004.75, 1700000006.0])
    assert [m.timestamp for m in second.named("CHICStatus")[second_seen:]] == pytest.approx([1700000003.0,
                                                                                          1700000005.0])
    watcher.wait("CHICStatus", count=6)     # a client that sends no images watches every answer
    assert sorted(m.timestamp for m in watcher.named("CHICStatus")) == pytest.approx(
        [1700000001.25, 1700000002.5, 1700000003.0, 1700000004.75, 1700000005.0, 1700000006.0])
    assert len(first.named("FiducialToScanner")) == len(watcher.named("FiducialToScanner"))   # poses: to all
    for peer in (first, second, watcher):
        peer.close()
