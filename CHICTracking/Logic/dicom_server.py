"""`chic-track dicom-serve`: the DICOM input server (thesis §3.2) — Storage SCP, C-ECHO, watcher.

    chic-track dicom-serve --listen 0.0.0.0:11112 --aet CHICTRACK --db tracking.sqlite \
        [--store DIR] [--watch DIR] [--fiducial chic] [--method model] [--no-crop] \
        [--igtl-listen HOST:PORT [--robot HOST:PORT --protocol plain|brp]] [gate options]

The SCP accepts every storage SOP class in every transfer syntax at negotiation, so that what it
cannot use is answered with a C-STORE failure status and a reason (``ErrorComment``) rather than
an opaque negotiation refusal; the rules and codes are in ``dicom_intake``.  (Accepting only the
syntaxes it can decode would leave a sender that cannot convert — dcmtk's storescu has no JPEG-LS
decoder — failing on its side with no reason given.)  A C-STORE is answered
Success only after the file is on disk and its row is committed.  Tracking runs behind the
acknowledgement in ``TrackingWorker`` (the database is its queue), through the same
``TrackingPipeline`` as `chic-track serve`; with ``--igtl-listen`` the results go out to OpenIGTLink
clients and the robot through `serve`'s server and gates (``dicom_publish``).

``DicomServer`` is the embeddable object (tests, benchmark); ``add_subcommand`` wires the CLI.
On start it prints one line ``dicom-serve listening on HOST:PORT aet AET session N`` to stdout
(with ``--listen HOST:0`` the port is the one the system picked).  SIGINT/SIGTERM stop it: no new
associations, the worker finishes what is queued (up to ``--drain-s``), the session is closed.
"""

from __future__ import annotations

import logging
import signal
import sys
import threading
from pathlib import Path

from pydicom.dataset import Dataset
from pynetdicom import AE, ALL_TRANSFER_SYNTAXES, AllStoragePresentationContexts, evt
from pynetdicom.sop_class import Verification

from CHICTracking.Logic.dicom_intake import Intake, IntakeOutcome
from CHICTracking.Logic.dicom_publish import IGTLPublisher
from CHICTracking.Logic.folder_watcher import FolderWatcher
from CHICTracking.Logic.fiducial_model import ModelError
from CHICTracking.Logic.tracking_db import DatabaseError, TrackingDB, utc_now
from CHICTracking.Logic.tracking_pipeline import (PipelineConfig, TrackingPipeline, add_gate_arguments,
                                                  config_from_arguments)
from CHICTracking.Logic.tracking_server import TrackingServer
from CHICTracking.Logic.tracking_worker import TrackingWorker

log = logging.getLogger(__name__)


def parse_listen(text: str) -> tuple[str, int]:
    """'HOST:PORT' → (host, port); raises ValueError with a one-line reason."""
    host, sep, port = text.rpartition(":")
    if not sep or not host:
        raise ValueError(f"{text!r}: expected HOST:PORT")
    try:
        value = int(port)
    except ValueError:
        raise ValueError(f"{text!r}: port is not a number") from None
    if not 0 <= value <= 65535:
        raise ValueError(f"{text!r}: port out of range")
    return host.strip("[]"), value


class DicomServer:
    """Storage SCP + folder watcher + tracking worker sharing one database and one session.

    ``pipeline`` defaults to a ``TrackingPipeline`` for ``fiducial``/``method`` (with the valid
    tracking area; a pipeline with ``PipelineConfig(crop=False)`` tracks full images);
    ``igtl_listen`` (host, port) adds the OpenIGTLink side (``dicom_publish``) with an optional
    ``robot`` link and peer ``allow``-list; ``on_result`` is passed to ``TrackingWorker``.
    """

    def __init__(self, db_path: str | Path, store_dir: str | Path | None = None, *,
                 host: str = "127.0.0.1", port: int = 11112, aet: str = "CHICTRACK",
                 watch_dir: str | Path | None = None, fiducial: str = "chic", method: str = "model",
                 pipeline: TrackingPipeline | None = None,
                 igtl_listen: tuple[str, int] | None = None, robot=None, allow=None,
                 on_result=None, acse_timeout_s: float = 30.0):
        if robot is not None and igtl_listen is None:
            raise ValueError("a robot link needs --igtl-listen: the target comes from its clients")
        self.pipeline = pipeline or TrackingPipeline(PipelineConfig(fiducial=fiducial, method=method))
        self.db = TrackingDB(db_path)
        self.store_dir = Path(store_dir) if store_dir else _default_store(Path(db_path))
        self.host, self.port, self.aet = host, port, aet
        source = (f"dicom-serve {aet}@{host}:{port}" + (f" watch {watch_dir}" if watch_dir else "")
                  + (f" igtl {igtl_listen[0]}:{igtl_listen[1]}" if igtl_listen else ""))
        self.session_id = self.db.start_session(source, self.pipeline.config.fiducial,
                                                self.pipeline.config.method)
        # The OpenIGTLink side is `serve`'s server on the same pipeline: its clients set the target
        # and receive what DICOM images yield; a robot link sits behind the same gates.
        self.tracking_server = None
        publish = None
        if igtl_listen is not None:
            self.tracking_server = TrackingServer(self.pipeline, *igtl_listen, robot=robot, allow=allow)
            publish = IGTLPublisher(self.tracking_server, self.db)
        self.worker = TrackingWorker(self.db, self.pipeline, publish=publish, on_result=on_result)
        self.intake = Intake(self.db, self.store_dir, self.session_id, on_stored=self._stored)
        self.watcher = FolderWatcher(watch_dir, self.intake) if watch_dir else None
        self._acse_timeout_s = acse_timeout_s
        self._server = None
        self._igtl_started = False

    def _stored(self, outcome: IntakeOutcome) -> None:
        self.worker.submit(outcome.image_ids, outcome.slices, outcome.acquired_unix)

    # --- DICOM handlers (run on the association's thread) -------------------------------------
    def _on_echo(self, event) -> int:
        return 0x0000

    def _on_store(self, event):
        received = utc_now()  # the handler runs once the data set's last byte is in
        requestor = event.assoc.requestor
        sender = f"{requestor.ae_title}@{requestor.address}:{requestor.port}"
        try:
            part10 = event.encoded_dataset(include_meta=True)
        except Exception as exc:
            log.exception("cannot take the data set from %s", sender)
            return _failure(0xC000, f"cannot read data set: {exc}")
        # Parsed from the Part 10 bytes (not event.dataset) so the file meta, transfer syntax
        # included, is exactly what is stored.
        outcome = self.intake.accept_part10(part10, sender=sender,
                                            negotiated_sop_class=event.context.abstract_syntax,
                                            received=received)
        return 0x0000 if outcome.ok else _failure(outcome.status, outcome.reason)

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
        ae.acse_timeout = self._acse_timeout_s
        ae.maximum_pdu_size = 1 << 20  # large PDUs cut per-PDU overhead; bounded per association
        for context in AllStoragePresentationContexts:
            ae.add_supported_context(context.abstract_syntax, ALL_TRANSFER_SYNTAXES)
        ae.add_supported_context(Verification)
        handlers = [(evt.EVT_C_STORE, self._on_store), (evt.EVT_C_ECHO, self._on_echo)]
        self._server = ae.start_server((self.host, self.port), block=False, evt_handlers=handlers)
        self.port = self._server.server_address[1]
        log.info("listening on %s:%d as %s, session %d, store %s", self.host, self.port, self.aet,
                 self.session_id, self.store_dir)
        return self.port

    def stop(self, drain_s: float = 10.0) -> None:
        """Stop accepting, let the worker finish the queue (up to ``drain_s``), close the session."""
        if self._server is not None:
            self._server.shutdown()
            self._server = None
        if self.watcher is not None:
            self.watcher.stop()
        if drain_s > 0 and not self.worker.wait_idle(drain_s):
            log.warning("stopping with images still untracked; they are tracked at the next start")
        self.worker.stop()
        if self._igtl_started:
            self.tracking_server.stop()
        self.db.end_session(self.session_id)
        self.db.close()


def _failure(status: int, reason: str) -> Dataset:
    rsp = Dataset()
    rsp.Status = status
    rsp.ErrorComment = reason[:64]  # LO: 64 characters at most; the full reason is in the log/DB
    return rsp


def _default_store(db_path: Path) -> Path:
    return db_path.with_name(db_path.stem + "-images")


# --- CLI ------------------------------------------------------------------------------------------
def add_subcommand(subparsers) -> None:
    p = subparsers.add_parser("dicom-serve", help="DICOM Storage SCP + folder watcher feeding the tracker",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("--listen", default="0.0.0.0:11112", help="HOST:PORT (port 0: any free port)")
    p.add_argument("--aet", default="CHICTRACK", help="our AE title")
    p.add_argument("--db", required=True, help="tracking database (SQLite, created if missing)")
    p.add_argument("--store", help="folder for received files (default: <db stem>-images beside the db)")
    p.add_argument("--watch", help="also take DICOM files appearing in this folder")
    p.add_argument("--igtl-listen", metavar="HOST:PORT",
                   help="also run the OpenIGTLink tracking server (as `serve`): clients get the poses, "
                        "CHICStatus and corrections of DICOM images and may send TargetToScanner")
    p.add_argument("--robot", metavar="HOST:PORT", help="robot controller (needs --igtl-listen)")
    p.add_argument("--protocol", choices=["plain", "brp"], default="plain")
    p.add_argument("--allow", nargs="+", metavar="IP", help="OpenIGTLink peers accepted (default any)")
    # the looser defaults dicom-serve has always documented (README): 0.5 mm, 10 mm, 10 degrees
    add_gate_arguments(p, PipelineConfig(max_rms_residual_mm=0.5, max_translation_mm=10.0, max_rotation_deg=10.0))
    p.add_argument("--drain-s", type=float, default=10.0,
                   help="on shutdown, wait this long for queued images to be tracked")
    p.add_argument("--log-level", default="INFO")
    p.set_defaults(func=run)


def run(args) -> int:
    logging.basicConfig(level=getattr(logging, str(args.log_level).upper(), logging.INFO),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("pynetdicom").setLevel(logging.WARNING)
    try:
        host, port = parse_listen(args.listen)
        igtl = parse_listen(args.igtl_listen) if args.igtl_listen else None
        config = config_from_arguments(args)
        robot = None
        if args.robot:
            from CHICTracking.Logic.robot_link import robot_link
            robot = robot_link(args.protocol, *parse_listen(args.robot))
        server = DicomServer(args.db, args.store, host=host, port=port, aet=args.aet,
                             watch_dir=args.watch, pipeline=TrackingPipeline(config),
                             igtl_listen=igtl, robot=robot, allow=args.allow)
    except (ValueError, OSError, DatabaseError, ModelError) as exc:
        print(f"chic-track dicom-serve: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        bound = server.start()
    except OSError as exc:
        print(f"chic-track dicom-serve: cannot listen on {args.listen}: {exc}", file=sys.stderr)
        server.stop(drain_s=0)
        return 2
    igtl_text = f" igtl {igtl[0]}:{server.tracking_server.port}" if igtl else ""
    print(f"dicom-serve listening on {host}:{bound} aet {args.aet} session {server.session_id}{igtl_text}",
          flush=True)
    stop.wait()
    server.stop(drain_s=args.drain_s)
    return 0
