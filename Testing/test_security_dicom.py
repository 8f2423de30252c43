"""Who may send images to the Storage SCP, through the real `dicom-serve` server: hosts (closed as
they are accepted, audited once per host per minute), each allowed host's own share of connections,
the ACSE timeout, calling and called AE titles (A-ASSOCIATE-RJ with the PS3.8 codes, nothing stored
or tracked), TLS with a client CA (plaintext and unsigned clients refused, a signed one served, a
silent peer holding nobody off), all of it in `history --audit`.

Other hosts are loopback aliases (the client socket bound to 127.0.0.2, .3 or .5). Certificates are
made at test time with the `openssl` command (a CA, a server and a client certificate it signed,
and a self-signed client certificate it did not)."""
import json
import logging
import select
import shutil
import socket
import ssl
import subprocess
import time

import pydicom
import pytest
from pynetdicom import AE
from pynetdicom.sop_class import MRImageStorage, Verification
from support import WAIT_S, chic_listening, stop, wait_for

from CHICTracking.Logic.bench.dicom_intake import dcmtk_tool, simulated_slices, storescu, write_series
from CHICTracking.Logic.cli.main import build_parser, main
from CHICTracking.Logic.dicom.peer_policy import AssociationPolicy
from CHICTracking.Logic.dicom.server import DicomServer
from CHICTracking.Logic.dicom.tls import server_context
from CHICTracking.Logic.igtl.access import PeerSet
from CHICTracking.Logic.tracking.pipeline import PipelineConfig, TrackingPipeline

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl command not installed")


def _openssl(folder, *args):
    subprocess.run(["openssl", *args], cwd=folder, check=True, capture_output=True, timeout=60)


def _signed(folder, name, subject, extensions):
    _openssl(folder, "req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", subject)
    (folder / f"{name}.ext").write_text(extensions)
    _openssl(folder, "x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
             "-days", "1", "-out", f"{name}.pem", "-extfile", f"{name}.ext")


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    folder = tmp_path_factory.mktemp("pki")
    _openssl(folder, "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", "ca.key", "-out", "ca.pem", "-days", "1", "-subj", "/CN=CHICTracking test CA")
    _signed(folder, "server", "/CN=127.0.0.1", "subjectAltName=IP:127.0.0.1\nextendedKeyUsage=serverAuth\n")
    _signed(folder, "client", "/CN=SCANNER", "extendedKeyUsage=clientAuth\n")
    _openssl(folder, "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", "rogue.key", "-out", "rogue.pem", "-days", "1", "-subj", "/CN=SCANNER")
    return folder


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    """Three single-slice MR files, one per client that tries (distinct SOP Instance UIDs); noise
    only: what is tested is who may store, and a stored image is tracked (and refused) all the same."""
    return write_series(simulated_slices(3, seed=5, fiducial=None), tmp_path_factory.mktemp("series"))


def client_context(pki, cert=None):
    context = ssl.create_default_context(ssl.Purpose.SERVER_AUTH, cafile=str(pki / "ca.pem"))
    if cert is not None:
        context.load_cert_chain(str(pki / f"{cert}.pem"), str(pki / f"{cert}.key"))
    return context


def associate(port, aet="SCANNER", source="127.0.0.1", tls=None, called="CHICTRACK"):
    ae = AE(ae_title=aet)
    ae.add_requested_context(MRImageStorage, pydicom.uid.ExplicitVRLittleEndian)
    ae.add_requested_context(Verification)
    # the server's answer, not its speed, is under test: a loaded machine answers late
    ae.acse_timeout = ae.network_timeout = WAIT_S
    return ae.associate("127.0.0.1", port, ae_title=called, bind_address=(source, 0),
                        tls_args=(tls, "127.0.0.1") if tls is not None else None)


def silent_sockets(port, source, count):
    """`count` TCP connections from `source` that never send a byte."""
    sockets = []
    for _ in range(count):
        sock = socket.socket()
        sock.bind((source, 0))
        sock.connect(("127.0.0.1", port))
        sockets.append(sock)
    return sockets


def closed_by_peer(sock) -> bool:
    """True once the server has closed `sock` (end of stream or reset); False while it is open."""
    ready, _, _ = select.select([sock], [], [], 0)
    if not ready:
        return False
    try:
        return sock.recv(1) == b""
    except OSError:
        return True


def store(assoc, path):
    ds = pydicom.dcmread(path)
    status = assoc.send_c_store(ds)
    assoc.release()
    return status.Status


def rejection(assoc):
    reply = assoc.acceptor.primitive
    return (reply.result, reply.result_source, reply.diagnostic) if assoc.is_rejected else None


class Servers:
    """DicomServers on one database; `stop(server)` (the audit is then in the database), and the
    fixture stops the rest."""

    def __init__(self, tmp_path):
        self.tmp_path, self.running = tmp_path, []

    def __call__(self, **kwargs) -> DicomServer:
        server = DicomServer(self.tmp_path / "db.sqlite", self.tmp_path / "store", port=0,
                             pipeline=TrackingPipeline(PipelineConfig(crop=False)), **kwargs)
        server.start()
        self.running.append(server)
        return server

    def stop(self, server):
        self.running.remove(server)
        server.stop(drain_s=0)


@pytest.fixture
def scp(tmp_path):
    servers = Servers(tmp_path)
    yield servers
    for server in list(servers.running):
        servers.stop(server)


def audit_rows(db, capsys):
    capsys.readouterr()
    assert main(["history", "--db", str(db), "--audit", "--json"]) == 0
    return [json.loads(line) for line in capsys.readouterr().out.splitlines()]


def stored_uids(server):
    return [r[0] for r in server.db.query("SELECT sop_instance_uid FROM images ORDER BY id")]


def test_an_ae_title_not_on_the_list_or_a_host_not_allowed_is_refused_and_nothing_is_stored(scp, images, tmp_path,
                                                                                           capsys):
    server = scp(policy=AssociationPolicy(aets=("SCANNER",), hosts=PeerSet.parse(["127.0.0.1"])))
    wrong_title = associate(server.port, aet="INTRUDER")
    wrong_host = associate(server.port, aet="SCANNER", source="127.0.0.2")
    # PS3.8 Table 9-21: rejected-permanent, by the service user, calling AE title not recognised; the
    # host is closed as it is accepted: no association request of it is read, so none is answered
    assert rejection(wrong_title) == (1, 1, 3)
    assert not wrong_host.is_established and rejection(wrong_host) is None
    good = associate(server.port)
    assert good.is_established and store(good, images[0]) == 0x0000
    assert server.worker.wait_idle(60)
    uid = pydicom.dcmread(images[0]).SOPInstanceUID
    assert stored_uids(server) == [uid]
    assert server.db.query("SELECT COUNT(*) FROM results")[0][0] == 1
    assert [p.name for p in (tmp_path / "store").rglob("*.dcm")] == [f"{uid}.dcm"]
    assert wait_for(lambda: server.refused_associations == 1 and server.refused_connections == 1)
    scp.stop(server)
    rows = audit_rows(tmp_path / "db.sqlite", capsys)
    assert [(r["action"], r["outcome"], r["identity"], r["peer"].rsplit(":", 1)[0]) for r in rows] == [
        ("association", "refused", "INTRUDER", "127.0.0.1"), ("connection", "refused", "", "127.0.0.2")]
    assert "not in --allow-aet" in rows[0]["reason"] and "not in --allow-host" in rows[1]["reason"]


@pytest.mark.skipif(not dcmtk_tool("storescu"), reason="dcmtk storescu not installed")
def test_an_association_calling_another_ae_title_is_rejected_unless_any_is_accepted(scp, images, tmp_path, capsys):
    """`storescu -aec WRONG` was stored: the called AE title was never looked at."""
    server = scp()
    assert rejection(associate(server.port, called="WRONG")) == (1, 1, 7)   # called AE title not recognised
    wrong = storescu("127.0.0.1", server.port, images[:1], aet="SCANNER", called="WRONG")
    assert wrong.returncode != 0 and "Called AE Title Not Recognized" in wrong.stderr + wrong.stdout
    assert stored_uids(server) == []
    assert server.refused_associations == 2
    scp.stop(server)
    rows = audit_rows(tmp_path / "db.sqlite", capsys)
    # both from one host within a minute: one row with their count (the audit trail's flood bound)
    assert [(r["action"], r["outcome"], r["count"]) for r in rows] == [("association", "refused", 2)]
    assert "called AE title 'WRONG' is not ours (CHICTRACK" in rows[0]["reason"]
    relaxed = scp(policy=AssociationPolicy(any_called_aet=True))
    assert storescu("127.0.0.1", relaxed.port, images[:1], aet="SCANNER", called="WRONG").returncode == 0
    assert stored_uids(relaxed) == [pydicom.dcmread(images[0]).SOPInstanceUID]


def test_silent_sockets_from_a_foreign_host_cost_nothing_and_are_logged_once(scp, images, tmp_path, capsys, caplog):
    """10 silent connections from a host outside --allow-host held pynetdicom's 10 association
    slots until the ACSE timeout: the scanner was refused "local limit exceeded", and nothing was
    logged. Now each is closed as it is accepted; one log line and one audit row for the host while
    it keeps trying, which counts them all (the audit trail's row a minute per host and kind)."""
    caplog.set_level(logging.INFO, logger="CHICTracking")
    server = scp(policy=AssociationPolicy(hosts=PeerSet.parse(["127.0.0.1/32"])))
    foreign = silent_sockets(server.port, "127.0.0.5", 10)
    try:
        scanner = associate(server.port)
        assert scanner.is_established, rejection(scanner)
        assert store(scanner, images[1]) == 0x0000
        assert wait_for(lambda: all(closed_by_peer(s) for s in foreign), timeout=20)
    finally:
        for sock in foreign:
            sock.close()
    assert server.refused_connections == 10
    assert len([r for r in caplog.records if "127.0.0.5" in r.getMessage()]) == 1
    scp.stop(server)
    rows = [r for r in audit_rows(tmp_path / "db.sqlite", capsys) if r["action"] == "connection"]
    assert [(r["outcome"], r["peer"], r["count"]) for r in rows] == [("refused", "127.0.0.5", 10)]
    assert rows[0]["reason"] == "host 127.0.0.5 not in --allow-host (127.0.0.1/32)"


def test_an_allowed_host_holds_only_its_own_share_and_silent_sockets_end_at_the_acse_timeout(scp, images, tmp_path,
                                                                                            capsys):
    """Idle sockets from one allowed host (127.0.0.3) take its 8 connections, no more: the scanner
    (127.0.0.1) has its own. None of them outlives the 5 s ACSE timeout (pynetdicom's default, 30 s)."""
    server = scp()
    idle = silent_sockets(server.port, "127.0.0.3", 10)
    try:
        # two closed as they are accepted (with pynetdicom's own limit: none, for 30 s)
        assert wait_for(lambda: sum(closed_by_peer(s) for s in idle) >= 2, timeout=20)
        scanner = associate(server.port)
        assert scanner.is_established, rejection(scanner)
        assert store(scanner, images[2]) == 0x0000
        assert server.refused_connections == 2
        assert wait_for(lambda: all(closed_by_peer(s) for s in idle), timeout=20)
    finally:
        for sock in idle:
            sock.close()
    assert server.refused_connections == 2
    scp.stop(server)
    rows = [r for r in audit_rows(tmp_path / "db.sqlite", capsys) if r["action"] == "connection"]
    assert [(r["peer"], r["count"]) for r in rows] == [("127.0.0.3", 2)]
    assert rows[0]["reason"] == "host 127.0.0.3 already holds 8 connections (--max-associations-per-host 8)"


def test_tls_with_a_ca_refuses_plaintext_and_unsigned_clients_and_serves_a_signed_one(scp, pki, images, tmp_path,
                                                                                   capsys):
    server = scp(ssl_context=server_context(pki / "server.pem", pki / "server.key", pki / "ca.pem"))
    plaintext = associate(server.port)
    unsigned = associate(server.port, tls=client_context(pki, "rogue"))
    no_certificate = associate(server.port, tls=client_context(pki))
    assert not plaintext.is_established and not unsigned.is_established and not no_certificate.is_established
    signed = associate(server.port, tls=client_context(pki, "client"))
    assert signed.is_established and store(signed, images[1]) == 0x0000
    assert server.worker.wait_idle(60)
    assert stored_uids(server) == [pydicom.dcmread(images[1]).SOPInstanceUID]
    assert wait_for(lambda: server.refused_associations == 3)
    scp.stop(server)
    rows = audit_rows(tmp_path / "db.sqlite", capsys)
    # one host, one kind, within a minute: one row that counts the three
    assert [(r["action"], r["outcome"], r["count"]) for r in rows] == [("association", "refused", 3)]
    assert rows[0]["reason"].startswith("TLS handshake failed")


def test_a_silent_peer_does_not_hold_off_tls_associations(scp, pki):
    """A TCP connection that never starts its handshake: pynetdicom's own server would shake hands
    on its accept thread and wait for it, with nobody else served meanwhile."""
    server = scp(ssl_context=server_context(pki / "server.pem", pki / "server.key", pki / "ca.pem"))
    silent = socket.create_connection(("127.0.0.1", server.port))
    try:
        # accepted after the silent one: a listen backlog is first in, first out
        raw = socket.create_connection(("127.0.0.1", server.port), timeout=WAIT_S)
        with client_context(pki, "client").wrap_socket(raw, server_hostname="127.0.0.1") as tls:
            assert tls.version() in ("TLSv1.2", "TLSv1.3")
    finally:
        silent.close()
    started = time.monotonic()
    scp.stop(server)
    assert time.monotonic() - started < 5


@pytest.mark.skipif(not dcmtk_tool("storescu"), reason="dcmtk storescu not installed")
def test_dcmtk_storescu_over_tls_with_the_signed_certificate(scp, pki, images):
    server = scp(ssl_context=server_context(pki / "server.pem", pki / "server.key", pki / "ca.pem"))
    signed = storescu("127.0.0.1", server.port, images[2:], aet="SCANNER",
                      extra=["+tls", str(pki / "client.key"), str(pki / "client.pem"), "+cf", str(pki / "ca.pem")])
    assert signed.returncode == 0, signed.stderr
    unsigned = storescu("127.0.0.1", server.port, images[:1], aet="SCANNER",
                        extra=["+tls", str(pki / "rogue.key"), str(pki / "rogue.pem"), "+cf", str(pki / "ca.pem")])
    assert unsigned.returncode != 0
    assert server.worker.wait_idle(60)
    assert stored_uids(server) == [pydicom.dcmread(images[2]).SOPInstanceUID]


def test_dicom_serve_listens_on_loopback_unless_told_and_takes_the_peer_options(pki, images, tmp_path, capsys):
    defaults = build_parser().parse_args(["dicom-serve", "--db", "x.sqlite"])
    assert (defaults.listen.host, defaults.listen.port) == ("127.0.0.1", 11112)
    assert (defaults.aet, defaults.accept_any_called_aet, defaults.acse_timeout_s, defaults.max_associations_per_host,
            defaults.memory_budget_mb, defaults.memory_wait_s) == ("CHICTRACK", False, 5.0, 8, 1024.0, 10.0)
    db = tmp_path / "cli.sqlite"
    serve, ports = chic_listening("dicom-serve", "--listen", "127.0.0.1:0", "--db", str(db), "--allow-aet", "SCANNER",
                                  "--allow-host", "127.0.0.1", "--tls-cert", str(pki / "server.pem"), "--tls-key",
                                  str(pki / "server.key"), "--tls-ca", str(pki / "ca.pem"), "--log-level", "warning",
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        port = ports["dicom"]
        tls = client_context(pki, "client")
        assert rejection(associate(port, aet="OTHER", tls=tls)) == (1, 1, 3)
        assert not associate(port, source="127.0.0.2", tls=tls).is_established   # closed on accept
        assert store(associate(port, tls=tls), images[0]) == 0x0000
        out, err = stop(serve)
    finally:
        if serve.poll() is None:
            serve.kill()
            serve.communicate()
    assert serve.returncode == 0 and "images 1" in out, err
    capsys.readouterr()
    assert main(["history", "--db", str(db), "--audit"]) == 0
    text = capsys.readouterr().out.splitlines()
    assert len(text) == 2 and "OTHER  association refused: calling AE title 'OTHER' not in --allow-aet" in text[0]
    assert "127.0.0.2  -  connection refused: host 127.0.0.2 not in --allow-host (127.0.0.1/32)" in text[1]
