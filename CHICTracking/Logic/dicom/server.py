"""`chic-track dicom-serve`: the DICOM input server (thesis §3.2) — Storage SCP, C-ECHO, watcher.

    chic-track dicom-serve --listen 127.0.0.1:11112 --ae-title CHICTRACK --db tracking.sqlite \
        [--allow-aet TITLE ...] [--allow-host IP/CIDR ...] [--accept-any-called-aet] \
        [--tls-cert PEM [--tls-key PEM] [--tls-ca PEM]] [--acse-timeout-s 5] [--max-associations-per-host 8] \
        [--memory-budget-mb 1024] [--memory-wait-s 10] \
        [--store DIR] [--watch DIR] [--fiducial chic] [--method model] [--no-crop] \
        [--igtl-listen HOST:PORT [--robot HOST:PORT --protocol plain|brp]] [gate options]

Peers: a connection from a host not in ``policy.hosts`` (loopback by default), or from a host that
already holds ``max_associations_per_host`` connections, is closed as it is accepted (``admission``),
counted (``refused_connections``), logged and audited once per host per minute. An association
request must arrive within ``acse_timeout_s`` of the connection (with TLS, the handshake first
within as long). One calling an AE title not ours, or from a calling AE title not on the policy's
list, is rejected with an A-ASSOCIATE-RJ before any data set (``peer_policy``), logged, counted
(``refused_associations``) and audited; with TLS (``tls``) a failed handshake is refused the same
way. The audit trail (``igtl.audit``) of this server and of its OpenIGTLink side goes into the
session's ``audit`` table.

Memory: the instances being taken and the frames waiting to be tracked share a budget of
``memory_budget_mb`` (``memory_budget``); an instance with no room for it after ``memory_wait_s``
is refused with 0xA700 before its pixel data are read.

The SCP accepts every storage SOP class in every transfer syntax at negotiation, so that what it
cannot use is answered with a C-STORE failure status and a reason (``ErrorComment``) rather than
an opaque negotiation refusal; the rules and codes are in ``intake``.  (Accepting only the
syntaxes it can decode would leave a sender that cannot convert — dcmtk's storescu has no JPEG-LS
decoder — failing on its side with no reason given.)  A C-STORE is answered
Success only after the file is on disk and its row is committed.  Tracking runs behind the
acknowledgement in ``TrackingWorker`` (the database is its queue), through the same
``TrackingPipeline`` as `chic-track serve`; with ``--igtl-listen`` the results go out to OpenIGTLink
clients and the robot through `serve`'s server and gates (``publish``).

``DicomServer`` is the embeddable object (tests, benchmark); ``cli.dicom`` wires the CLI.
On start it prints one line ``dicom-serve listening on HOST:PORT aet AET session N [igtl HOST:PORT]
store DIR`` to stdout (with ``--listen HOST:0`` the port is the one the system picked).  SIGINT/SIGTERM stop it: no new
associations, the worker finishes what is queued (up to ``--drain-s``), the session is closed.
"""

from __future__ import annotations

import logging
from pathlib import Path

from pydicom.dataset import Dataset
from pynetdicom import AE, ALL_TRANSFER_SYNTAXES, AllStoragePresentationContexts, evt
from pynetdicom.sop_class import Verification  # type: ignore[attr-defined]  # made at import

from ..core.errors import ConfigurationError
from ..igtl.audit import REFUSED, AuditAction, AuditTrail
from ..igtl.tracking_server import TrackingServer
from ..tracking.pipeline import PipelineConfig, TrackingPipeline
from .accuracy_store import AccuracyStore
from .admission import HostAdmission
from .audit_store import AuditStore
from .database import TrackingDB, utc_now
from .folder_watcher import FolderWatcher
from .intake import Intake, StoreStatus
from .memory_budget import DEFAULT_BUDGET_BYTES, MIB, MemoryBudget
from .peer_policy import AssociationPolicy
from .publish import IGTLPublisher
from .schema import connect
from .tls import _AssociationServer, start_scp
from .worker import TrackingWorker

log = logging.getLogger(__name__)


class DicomServer:
    """Storage SCP + folder watcher + tracking worker sharing one database and one session.

    ``pipeline`` defaults to a ``TrackingPipeline`` for ``fiducial``/``method`` (with the valid
    tracking area; a pipeline with ``PipelineConfig(crop=False)`` tracks full images);
    ``igtl_listen`` (host, port) adds the OpenIGTLink side (``publish``) with an optional
    ``robot`` link and its peer ``roles`` (``igtl.access.PeerRoles``); ``on_result`` is passed to
    ``TrackingWorker``. ``policy`` (``peer_policy.AssociationPolicy``, default: any calling AE title
    from loopback, calling ours) says who may associate; ``ssl_context`` (``tls.server_context``)
    turns TLS on. Bounds (module docstring): ``acse_timeout_s`` (s), ``max_associations_per_host``,
    ``memory_budget_mb`` (MiB) and ``memory_wait_s`` (s).
    """

    def __init__(self, db_path: str | Path, store_dir: str | Path | None = None, *,
                 host: str = "127.0.0.1", port: int = 11112, aet: str = "CHICTRACK",
                 watch_dir: str | Path | None = None, fiducial: str = "chic", method: str = "model",
                 pipeline: TrackingPipeline | None = None,
                 igtl_listen: tuple[str, int] | None = None, robot=None, roles=None,
                 on_result=None, acse_timeout_s: float = 5.0, policy: AssociationPolicy | None = None,
                 ssl_context=None, max_associations_per_host: int = 8,
                 memory_budget_mb: float = DEFAULT_BUDGET_BYTES / MIB, memory_wait_s: float = 10.0):
        if robot is not None and igtl_listen is None:
            raise ConfigurationError("a robot link needs --igtl-listen: the target comes from its clients")
        if not acse_timeout_s > 0 or not memory_budget_mb > 0 or not memory_wait_s >= 0:
            raise ConfigurationError(f"--acse-timeout-s ({acse_timeout_s:g}) and --memory-budget-mb "
                                     f"({memory_budget_mb:g}) must be positive, --memory-wait-s "
                                     f"({memory_wait_s:g}) 0 or more")
        if max_associations_per_host < 1:
            raise ConfigurationError(f"--max-associations-per-host must be at least 1, not {max_associations_per_host}")
        self.pipeline = pipeline or TrackingPipeline(PipelineConfig(fiducial=fiducial, method=method))
        # a start that fails removes again what this server created (`discard`)
        self._new_db = not Path(db_path).exists()
        self.db = TrackingDB(db_path)
        self.store_dir = Path(store_dir) if store_dir else _default_store(Path(db_path))
        self._new_store = not self.store_dir.exists()
        self.host, self.port, self.aet = host, port, aet
        source = (f"dicom-serve {aet}@{host}:{port}" + (f" watch {watch_dir}" if watch_dir else "")
                  + (f" igtl {igtl_listen[0]}:{igtl_listen[1]}" if igtl_listen else ""))
        self.session_id = self.db.start_session(source, self.pipeline.config.fiducial,
                                                self.pipeline.config.method)
        self.policy = policy or AssociationPolicy()
        self._ssl_context = ssl_context
        self._audit_store = AuditStore(self.db, self.session_id)
        self.audit = AuditTrail(self._audit_store)
        self.admission = HostAdmission(self.policy.hosts, max_associations_per_host, self._report_refused)
        # The OpenIGTLink side is `serve`'s server on the same pipeline: its clients set the target
        # and receive what DICOM images yield; a robot link sits behind the same gates.
        self.tracking_server = None
        publish = None
        if igtl_listen is not None:
            self.tracking_server = TrackingServer(self.pipeline, *igtl_listen, robot=robot, roles=roles,
                                                  audit=self.audit)
            publish = IGTLPublisher(self.tracking_server, self.db)
        # each move the robot carried out, requested against reached
        self._accuracy_store = None
        if self.tracking_server is not None and self.tracking_server.robot is not None:
            self._accuracy_store = AccuracyStore(self.db, self.session_id)
            self.tracking_server.accuracy_observers.append(self._accuracy_store)
        self.budget = MemoryBudget(int(memory_budget_mb * MIB))
        self.worker = TrackingWorker(self.db, self.pipeline, publish=publish, on_result=on_result, budget=self.budget)
        self.intake = Intake(self.db, self.store_dir, self.session_id, on_stored=self.worker.submit,
                             budget=self.budget, memory_wait_s=memory_wait_s)
        self.watcher = FolderWatcher(watch_dir, self.intake) if watch_dir else None
        self._acse_timeout_s = acse_timeout_s
        self._server: _AssociationServer | None = None
        self._igtl_started = False
        self._open_associations: set[int] = set()   # accepted and not ended: their end gets a line

    # --- peers refused (on the accept and the association threads) --------------------------------
    @property
    def refused_connections(self) -> int:
        """Connections closed as they were accepted: host not allowed, or over its share."""
        return self.admission.refused

    @property
    def refused_associations(self) -> int:
        """Associations refused so far: an AE title not allowed, or the TLS handshake failed."""
        return self.audit.count(AuditAction.ASSOCIATION, REFUSED)

    def _report_refused(self, host: str, reason: str) -> None:
        self.audit.record(AuditAction.CONNECTION, REFUSED, host, "", reason)

    # --- DICOM handlers (run on the association's thread) -------------------------------------
    def _on_requested(self, event) -> None:
        assoc = event.assoc
        request = assoc.requestor.primitive
        rejection = self.policy.check(request.calling_ae_title, request.called_ae_title, self.aet)
        if rejection is None:
            return
        self.audit.record(AuditAction.ASSOCIATION, REFUSED, (assoc.requestor.address, assoc.requestor.port),
                          request.calling_ae_title.strip(), rejection.reason)
        # what pynetdicom does for its own rejections: the A-ASSOCIATE-RJ, then the association ends
        # once the peer has closed (or the ARTIM timer ran out)
        assoc.acse.send_reject(rejection.result, rejection.source, rejection.diagnostic)
        assoc.kill()

    def _on_handshake_failed(self, address, reason) -> None:
        self.audit.record(AuditAction.ASSOCIATION, REFUSED, address, "", reason)

    def _on_association(self, event) -> None:
        # a line when an association is accepted and one when it ends, as `serve` logs its
        # connections; a refused one has its audit line (a minute per host), no more
        requestor = event.assoc.requestor
        if event.event is evt.EVT_ACCEPTED:
            self._open_associations.add(id(event.assoc))
            what = "accepted"
        elif id(event.assoc) in self._open_associations:
            self._open_associations.discard(id(event.assoc))
            what = "released" if event.event is evt.EVT_RELEASED else "aborted"
        else:
            return
        log.info("association %s from %s:%d %s", requestor.ae_title.strip() or "-", requestor.address,
                 requestor.port, what)

    def _on_echo(self, event) -> int:
        return 0x0000

    def _on_store(self, event):
        received = utc_now()  # the handler runs once the data set's last byte is in
        requestor = event.assoc.requestor
        sender = f"{requestor.ae_title}@{requestor.address}:{requestor.port}"
        try:
            part10 = event.encoded_dataset(include_meta=True)
            # ours is the copy kept (the intake's memory budget counts it): pynetdicom's buffer of
            # the data set goes now, not once the answer has been sent
            event.request.DataSet = None
        except Exception:
            log.exception("cannot take the data set from %s", sender)
            return _failure(StoreStatus.CANNOT_UNDERSTAND, "cannot read the data set")
        # Parsed from the Part 10 bytes (not event.dataset) so the file meta, transfer syntax
        # included, is exactly what is stored.
        outcome = self.intake.accept_part10(part10, sender=sender,
                                            negotiated_sop_class=event.context.abstract_syntax,
                                            received=received)
        return int(StoreStatus.SUCCESS) if outcome.ok else _failure(outcome.status, outcome.comment)

    # --- life cycle ------------------------------------------------------------------------------
    def start(self) -> int:
        """Start the OpenIGTLink side, worker, watcher and SCP; returns the DICOM TCP port."""
        if self.tracking_server is not None:
            self.tracking_server.start()
            self._igtl_started = True
        self.worker.start()
        if self.watcher is not None:
            self.watcher.start()
        ae = AE(ae_title=self.aet)
        ae.acse_timeout = self._acse_timeout_s   # from the connection to its A-ASSOCIATE-RQ, among others
        # pynetdicom's limit is one pool for every peer; each host's share is admission's
        ae.maximum_associations = _UNSHARED
        ae.maximum_pdu_size = 1 << 20  # large PDUs cut per-PDU overhead; bounded per association
        for context in AllStoragePresentationContexts:
            assert context.abstract_syntax is not None   # each storage context names its SOP class
            ae.add_supported_context(context.abstract_syntax, ALL_TRANSFER_SYNTAXES)
        ae.add_supported_context(Verification)
        handlers = [(evt.EVT_REQUESTED, self._on_requested), (evt.EVT_C_STORE, self._on_store),
                    (evt.EVT_C_ECHO, self._on_echo)]
        handlers += [(event, self._on_association) for event in (evt.EVT_ACCEPTED, evt.EVT_RELEASED, evt.EVT_ABORTED)]
        self._server = start_scp(ae, (self.host, self.port), handlers, self._ssl_context, self._on_handshake_failed,
                                 self.admission, handshake_timeout_s=self._acse_timeout_s)
        self.port = self._server.server_address[1]
        # the command prints its banner on stdout: one start-up line
        log.debug("listening on %s:%d as %s, session %d, store %s", self.host, self.port, self.aet,
                  self.session_id, self.store_dir)
        return self.port

    def stop(self, drain_s: float = 10.0) -> None:
        """Stop accepting, stop sending to the robot (images tracked during the drain reach the
        database and the OpenIGTLink clients, never the robot), let the worker finish the queue
        (up to ``drain_s``), close the session."""
        if self.tracking_server is not None:
            self.tracking_server.stop_robot(flush_s=1.0)
        if self._server is not None:
            self._server.shutdown()
            self._server = None
        if self.watcher is not None:
            self.watcher.stop()
        if drain_s > 0 and not self.worker.wait_idle(drain_s):
            log.warning("stopping with images still untracked; they are tracked at the next start")
        self.worker.stop()
        if self._igtl_started and self.tracking_server is not None:
            self.tracking_server.stop()
        if self._accuracy_store is not None:
            self._accuracy_store.close()
        self._audit_store.close()
        self.db.end_session(self.session_id)
        self.db.close()

    def discard(self) -> None:
        """After a start that failed (the port in use): `stop`, then remove the database and the
        store folder if this server created them and they hold no image (the watcher may have
        taken one before the SCP failed to listen), so a failed start leaves nothing behind."""
        self.stop(drain_s=0)
        if self._new_db:
            conn = connect(self.db.path)
            try:
                received = conn.execute("SELECT COUNT(*) FROM images").fetchone()[0]
            finally:
                conn.close()
            if received:
                return
            for suffix in ("", "-wal", "-shm"):
                Path(f"{self.db.path}{suffix}").unlink(missing_ok=True)
        if self._new_store:
            try:
                self.store_dir.rmdir()   # only while empty: a file in it was received
            except OSError:
                pass


# pynetdicom's shared limit, out of the way: every host's connections are bounded on accept
_UNSHARED = 1 << 16


def _failure(status: StoreStatus, comment: str) -> Dataset:
    """A C-STORE failure response; ``comment`` (``intake.error_comment``, 64 characters at most)
    is the short form of the reason, which is in the log and the ``refusals`` table whole."""
    rsp = Dataset()
    rsp.Status = int(status)
    rsp.ErrorComment = comment
    return rsp


def _default_store(db_path: Path) -> Path:
    return db_path.with_name(db_path.stem + "-images")
