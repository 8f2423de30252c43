"""The DICOM and database commands: `dicom-serve`, `history`, `replay`, `bench-dicom`.

    chic-track dicom-serve --db PATH [--listen HOST:PORT] [--ae-title AET] [--store DIR] [--watch DIR]
        [--allow-aet TITLE ...] [--allow-host IP/CIDR ...] [--accept-any-called-aet]
        [--tls-cert PEM [--tls-key PEM] [--tls-ca PEM]] [--acse-timeout-s S] [--max-associations-per-host N]
        [--memory-budget-mb MIB] [--memory-wait-s S]
        [--igtl-listen HOST:PORT [--robot HOST:PORT --protocol plain|brp]
         [--client IP/CIDR ...] [--image-from IP/CIDR ...] [--target-from IP/CIDR ...]] [gate options]
        [--web HOST:PORT [--web-token TOKEN]] [--port-file PATH]
    chic-track history --db PATH [--session ID | --all] [--csv | --json] [--refusals | --audit | --accuracy]
    chic-track replay --db PATH [--session ID] [--to HOST:PORT] [--speed X] [--max-gap-s S] [--answer-timeout-s S]
        [--device NAME] [--poses]
    chic-track bench-dicom [--images 60] [--size 160] [--rate HZ] [--no-crop] [--storescu-nagle] [--json]

`history` writes one record per received image (``dicom.history_queries.history_rows``) of a database
`dicom-serve` or `serve --db` wrote: with ``--json`` (default) one JSON object per line; with
``--csv`` a header row, the matrix flattened to ``m00..m33``, ``centre_mm`` to
``centre_x_mm``/``centre_y_mm``, ``standard_errors`` to ``standard_error_depth_mm`` … (one column
each, ``core.thesis_parameters.STANDARD_ERROR_KEYS``), ``crop`` to ``crop_i0..crop_j1`` and
``target_error_axes_mm`` to ``target_error_axis1_mm..target_error_axis3_mm``.
``history --refusals`` lists the data sets refused on receipt instead (``dicom.history_queries.refusal_rows``):
one line per refusal (time, sender, SOP Instance UID, C-STORE status, whole reason), or ``--json`` /
``--csv`` of its fields. ``history --audit`` lists the audit trail instead (``dicom.history_queries.audit_rows``):
one line per row (time, peer, AE title or device, action, outcome, reason, and "x N" when the row
stands for N refusals or evictions from that host within a minute), or ``--json`` / ``--csv`` of its fields.
``history --accuracy``: requested against reached (``dicom.history_queries.accuracy_rows``,
``tracking.robot_accuracy``): per session the number of moves sampled and, for tracked and reported
against requested, tracked against reported and the robot's motion error (reported against where
the commanded motion from its start leads), the bias (mean difference vector, mm and degrees, and
at the target point), the RMS and the worst; ``--json`` / ``--csv`` one row per sample
(``session_id`` and ``robot_accuracy.ACCURACY_COLUMNS``, matrices as JSON text in CSV).
`replay` prints what the server answered (``dicom.replay.ReplayReport``), progress on stderr meanwhile;
with ``--poses`` first a line per pose the server sent back. Exit codes: 0 done; 1 `replay` could
not read some images back, had an image unanswered or lost its connection (a line on stderr),
`bench-dicom` failed; 2 a usage error, a database or session that cannot be opened, an address that
cannot be used or reached.
"""
from __future__ import annotations

import csv
import json
import logging
import sys

import numpy as np

from ..bench import dicom_intake as bench_dicom
from ..core.errors import CHICTrackingError
from ..core.kernel_cache import notify_first_compile
from ..core.thesis_parameters import STANDARD_ERROR_KEYS
from ..core.transforms import pose_difference
from ..dicom import replay as replay_module
from ..dicom import server as server_module
from ..dicom.history_queries import (
    AUDIT_FIELDS,
    HISTORY_FIELDS,
    REFUSAL_FIELDS,
    accuracy_rows,
    audit_rows,
    connect_readonly,
    history_rows,
    refusal_counts,
    refusal_rows,
)
from ..dicom.intake import status_phrase
from ..dicom.memory_budget import DEFAULT_BUDGET_BYTES, MIB
from ..dicom.replay import Outcome, ReplayOptions
from ..dicom.schema import connect
from ..tracking.pipeline import PipelineConfig, TrackingPipeline
from ..tracking.robot_accuracy import ACCURACY_COLUMNS, sample_from_record, summarize, table_cells
from ..tracking.status import StatusCode
from .arguments import (
    Address,
    Served,
    add_gate_arguments,
    add_robot_arguments,
    add_role_arguments,
    add_server_log_arguments,
    add_web_arguments,
    config_from_arguments,
    parse_address,
    robot_from_arguments,
    roles_from_arguments,
    serve_until_stopped,
    setup_logging,
    start_supervision,
    supervision_from_arguments,
)
from .port_file import add_port_file_argument
from .progress import Progress, say_compiling

_CSV_MATRIX = [f"m{r}{c}" for r in range(4) for c in range(4)]
_CSV_TARGET_AXES = [f"target_error_axis{k}_mm" for k in (1, 2, 3)]
_CSV_STANDARD_ERRORS = {key: f"standard_error_{key}" for key in STANDARD_ERROR_KEYS}


def add_subcommand(subparsers) -> None:
    p = subparsers.add_parser("dicom-serve", help="DICOM Storage SCP + folder watcher feeding the tracker",
                              description=server_module.__doc__.split("\n\n")[0])
    p.add_argument("--listen", type=parse_address, default=Address("127.0.0.1", 11112), metavar="HOST:PORT",
                   help="DICOM address (port 0: any free port; default 127.0.0.1:11112, this machine only)")
    p.add_argument("--ae-title", "--aet", dest="aet", default="CHICTRACK",
                   help="our AE title; an association calling another is rejected (default %(default)s)")
    p.add_argument("--accept-any-called-aet", action="store_true",
                   help="accept associations whatever AE title they call")
    p.add_argument("--allow-aet", nargs="+", metavar="TITLE",
                   help="calling AE titles that may associate (default: any); others are rejected")
    p.add_argument("--allow-host", nargs="+", metavar="IP/CIDR",
                   help="hosts that may connect (default: loopback); others are closed as they are accepted")
    p.add_argument("--acse-timeout-s", type=float, default=5.0, metavar="S",
                   help="an association request must arrive this soon after the connection (%(default)g)")
    p.add_argument("--max-associations-per-host", type=int, default=8, metavar="N",
                   help="connections one allowed host may hold at once; each host has its own (%(default)s)")
    p.add_argument("--memory-budget-mb", type=float, default=DEFAULT_BUDGET_BYTES / MIB, metavar="MIB",
                   help="pixel data being taken and frames waiting to be tracked, at most (%(default)g)")
    p.add_argument("--memory-wait-s", type=float, default=10.0, metavar="S",
                   help="an image with no room in the budget waits this long, then is refused "
                        "(0xA700) (%(default)g)")
    p.add_argument("--tls-cert", metavar="PEM", help="serve DICOM over TLS with this certificate")
    p.add_argument("--tls-key", metavar="PEM", help="its private key (default: in --tls-cert)")
    p.add_argument("--tls-ca", metavar="PEM",
                   help="require a client certificate signed by this CA (needs --tls-cert)")
    p.add_argument("--db", required=True, help="tracking database (SQLite, created if missing)")
    p.add_argument("--store", help="folder for received files (default: <db stem>-images beside the db)")
    p.add_argument("--watch", help="also take DICOM files appearing in this folder")
    p.add_argument("--igtl-listen", type=parse_address, metavar="HOST:PORT",
                   help="also run the OpenIGTLink tracking server (as `serve`): clients get the poses, "
                        "CHICStatus and corrections of DICOM images and may send TargetToScanner")
    add_robot_arguments(p, "robot controller (needs --igtl-listen)")
    add_role_arguments(p)
    # the same gates with the same defaults as `serve`: both send to a robot through one pipeline
    add_gate_arguments(p, PipelineConfig())
    add_web_arguments(p)
    p.add_argument("--drain-s", type=float, default=10.0,
                   help="on shutdown, wait this long for queued images to be tracked")
    add_server_log_arguments(p)
    add_port_file_argument(p, ("dicom", "igtl", "web"))
    p.set_defaults(func=run_dicom_serve)

    p = subparsers.add_parser("history", help="export poses and errors from a tracking database",
                              description="Export the poses and errors of a tracking database, one record per image.")
    p.add_argument("--db", required=True, help="tracking database written by dicom-serve or serve --db")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--session", type=int, help="session id (default: the latest)")
    which.add_argument("--all", action="store_true", help="every session")
    fmt = p.add_mutually_exclusive_group()
    fmt.add_argument("--csv", action="store_true", help="CSV with a header row")
    fmt.add_argument("--json", action="store_true",
                     help="one JSON object per line (default without --refusals or --audit)")
    p.add_argument("--refusals", action="store_true",
                   help="the data sets refused on receipt instead: time, sender, SOP Instance UID, C-STORE "
                        "status and the whole reason (text, one line each, unless --json or --csv)")
    p.add_argument("--audit", action="store_true",
                   help="the audit trail instead: targets, releases, corrections sent to a robot, refused "
                        "associations, connections and messages, evicted connections (text, one line each, "
                        "refusals from one host counted a minute a line, unless --json or --csv)")
    p.add_argument("--accuracy", action="store_true",
                   help="requested against reached instead: per session the bias, RMS and worst of the "
                        "robot's moves (mm, degrees, mm at the target; text unless --json or --csv, which "
                        "give one row per move)")
    p.set_defaults(func=run_history)

    p = subparsers.add_parser("replay", help="stream a stored session out as OpenIGTLink IMAGE messages",
                              description=replay_module.__doc__.split("\n\n")[0])
    p.add_argument("--db", required=True, help="tracking database written by dicom-serve")
    p.add_argument("--session", type=int, help="session id (default: the latest)")
    p.add_argument("--to", type=parse_address, default=Address("127.0.0.1", 18944), metavar="HOST:PORT",
                   help="OpenIGTLink server")
    p.add_argument("--speed", type=float, default=1.0,
                   help="1 the acquisition spacing, 2 twice as fast; 0 each image as soon as the one before "
                        "is answered, so none is skipped (default %(default)g)")
    p.add_argument("--max-gap-s", type=float, default=2.0, metavar="S",
                   help="at --speed above 0, never wait longer than this between two images (%(default)g)")
    p.add_argument("--answer-timeout-s", type=float, default=30.0, metavar="S",
                   help="wait this long for the server's answer (CHICStatus) to an image before counting it "
                        "unanswered; 0 waits for none, for a server that sends none, such as Slicer (%(default)g)")
    p.add_argument("--device", default="Image", help="IMAGE device name")
    p.add_argument("--poses", action="store_true",
                   help="also send the stored FiducialToScanner poses, and print the poses the server sent back")
    p.set_defaults(func=run_replay)

    p = subparsers.add_parser("bench-dicom", help="DICOM intake benchmark (storescu over loopback)",
                              description=bench_dicom.__doc__.split("\n\n")[0])
    p.add_argument("--images", type=int, default=60, help="simulated CHIC slices to send")
    p.add_argument("--size", type=int, default=160, help="image rows = columns (pixels of 0.5 mm)")
    p.add_argument("--no-crop", action="store_true", help="track full images (no tracking area)")
    p.add_argument("--rate", type=float, help="paced: one association per image at this rate (Hz); "
                                              "default: burst, all images in one association")
    p.add_argument("--storescu-nagle", action="store_true",
                   help="run storescu without TCP_NODELAY=1 (its default; ~40 ms per C-STORE)")
    p.add_argument("--json", action="store_true", help="one JSON object instead of the summary line")
    p.set_defaults(func=run_bench_dicom)


# --- dicom-serve ------------------------------------------------------------------------------
def run_dicom_serve(args) -> int:
    setup_logging(args.log_level)
    logging.getLogger("pynetdicom").setLevel(logging.WARNING)
    try:
        with notify_first_compile(lambda: say_compiling("dicom-serve")):
            pipeline = TrackingPipeline(config_from_arguments(args))
            pipeline.registrar.warm_up()     # the kernels load before the first image, not on it
        robot = robot_from_arguments(args)
        server = server_module.DicomServer(args.db, args.store, host=args.listen.host, port=args.listen.port,
                                           aet=args.aet, watch_dir=args.watch, pipeline=pipeline,
                                           igtl_listen=args.igtl_listen, robot=robot,
                                           roles=roles_from_arguments(args), policy=_policy(args),
                                           ssl_context=_tls_context(args), acse_timeout_s=args.acse_timeout_s,
                                           max_associations_per_host=args.max_associations_per_host,
                                           memory_budget_mb=args.memory_budget_mb, memory_wait_s=args.memory_wait_s)
    except (ValueError, OSError, CHICTrackingError) as exc:
        print(f"chic-track dicom-serve: {exc}", file=sys.stderr)
        return 2

    def banner(bound):
        igtl, tracking_server = args.igtl_listen, server.tracking_server   # --igtl-listen: it has one
        igtl_text = f" igtl {igtl._replace(port=tracking_server.port)}" if igtl and tracking_server else ""
        return (f"dicom-serve listening on {args.listen._replace(port=bound)} aet {args.aet} "
                f"session {server.session_id}{igtl_text} store {server.store_dir}")

    web = supervision_from_arguments(args, server.pipeline.registrar.model)
    if web is not None:
        from ..web.feed import follow_dicom_server
        follow_dicom_server(web.feed, server)
        if not start_supervision("dicom-serve", web):
            server.discard()
            return 2
    def ports(bound):
        listening = {"dicom": bound}
        if args.igtl_listen and server.tracking_server is not None:
            listening["igtl"] = server.tracking_server.port
        if web is not None:
            listening["web"] = web.port
        return listening

    served = serve_until_stopped("dicom-serve", server.start, banner, args.listen,
                                 statistics=lambda: session_statistics(args.db, server.session_id),
                                 every_s=args.stats_s, port_file=args.port_file, ports=ports)
    if served is Served.NOT_LISTENING:
        server.discard()   # a failed start leaves no database or store folder it created
        if web is not None:
            web.stop()
        return 2
    server.stop(drain_s=args.drain_s)
    if web is not None:
        web.stop()
    print(session_statistics(args.db, server.session_id), flush=True)
    return 2 if served is Served.NO_PORT_FILE else 0


def _policy(args):
    from ..dicom.peer_policy import AssociationPolicy
    from ..igtl.access import LOOPBACK, PeerSet
    return AssociationPolicy(aets=tuple(t.strip() for t in args.allow_aet) if args.allow_aet else None,
                             hosts=PeerSet.parse(args.allow_host) if args.allow_host else LOOPBACK,
                             any_called_aet=args.accept_any_called_aet)


def _tls_context(args):
    from ..core.errors import ConfigurationError
    from ..dicom.tls import server_context
    if args.tls_cert is None:
        if args.tls_key or args.tls_ca:
            raise ConfigurationError("--tls-key and --tls-ca need --tls-cert")
        return None
    return server_context(args.tls_cert, args.tls_key, args.tls_ca)


def session_statistics(db_path, session_id: int) -> str:
    """The statistics line of a `dicom-serve` session, read back from its database: logged while
    it runs (--stats-s), printed once it is closed. ``refused`` counts the tracked images whose
    CHICStatus was not OK (as `serve`'s line does); ``refused on receipt`` the data sets answered
    with a C-STORE failure, by status (``history --refusals`` lists them)."""
    # not connect_readonly: a read-only connection cannot fold the WAL back in, and would leave
    # the -wal and -shm files the server's close has just removed
    conn = connect(db_path)
    try:
        rows = history_rows(conn, session_id)
        on_receipt = refusal_counts(conn, session_id)
    finally:
        conn.close()
    tracked = [r for r in rows if r["ok"] is not None]
    refused = sum(r["status_code"] != StatusCode.OK for r in tracked)
    published = sum(bool(r["published"]) for r in tracked)
    by_status = ", ".join(f"{c.hex} {c.count}" for c in on_receipt)
    return (f"session {session_id}: images {len(rows)}, tracked {len(tracked)}, refused {refused}, "
            f"poses published {published}, untracked {len(rows) - len(tracked)}, refused on receipt "
            f"{sum(c.count for c in on_receipt)}" + (f" ({by_status})" if by_status else ""))


# --- history ----------------------------------------------------------------------------------
def csv_columns() -> list[str]:
    cols = []
    for name in HISTORY_FIELDS:
        if name == "matrix":
            cols += _CSV_MATRIX
        elif name == "centre_mm":
            cols += ["centre_x_mm", "centre_y_mm"]
        elif name == "standard_errors":
            cols += list(_CSV_STANDARD_ERRORS.values())
        elif name == "crop":
            cols += ["crop_i0", "crop_i1", "crop_j0", "crop_j1"]
        elif name == "target_error_axes_mm":
            cols += _CSV_TARGET_AXES
        else:
            cols.append(name)
    return cols


def csv_record(row: dict) -> dict:
    out = {k: v for k, v in row.items()
           if k not in ("matrix", "centre_mm", "standard_errors", "crop", "target_error_axes_mm")}
    matrix = row.get("matrix")
    for n, name in enumerate(_CSV_MATRIX):
        out[name] = matrix[n // 4][n % 4] if matrix else None
    centre = row.get("centre_mm") or (None, None)
    out["centre_x_mm"], out["centre_y_mm"] = centre
    errors = row.get("standard_errors") or {}
    out.update({column: errors.get(key) for key, column in _CSV_STANDARD_ERRORS.items()})
    crop = row.get("crop") or (None, None, None, None)
    out["crop_i0"], out["crop_i1"], out["crop_j0"], out["crop_j1"] = crop
    out.update(zip(_CSV_TARGET_AXES, row.get("target_error_axes_mm") or (None, None, None), strict=True))
    return out


def run_history(args, out=None) -> int:
    out = out or sys.stdout
    try:
        conn = connect_readonly(args.db)
    except CHICTrackingError as exc:
        print(f"chic-track history: {exc}", file=sys.stderr)
        return 2
    try:
        if args.session is not None and not conn.execute(
                "SELECT 1 FROM sessions WHERE id=?", (args.session,)).fetchone():
            print(f"chic-track history: no session {args.session} in {args.db}", file=sys.stderr)
            return 2
        if sum((args.refusals, args.audit, args.accuracy)) > 1:
            print("chic-track history: --refusals, --audit and --accuracy are different lists: give one",
                  file=sys.stderr)
            return 2
        if args.accuracy:
            rows = accuracy_rows(conn, args.session, all_sessions=args.all)
            if args.csv or args.json:
                return write_records([table_cells(r) if args.csv else r for r in rows],
                                     ("session_id",) + ACCURACY_COLUMNS, None, args, out)
            out.writelines(line + "\n" for line in accuracy_lines(rows))
            return 0
        if args.refusals:
            return write_records(refusal_rows(conn, args.session, all_sessions=args.all), REFUSAL_FIELDS, refusal_line,
                                 args, out)
        if args.audit:
            return write_records(audit_rows(conn, args.session, all_sessions=args.all), AUDIT_FIELDS, audit_line,
                                 args, out)
        rows = history_rows(conn, args.session, all_sessions=args.all)
    finally:
        conn.close()
    if args.csv:
        writer = csv.DictWriter(out, fieldnames=csv_columns(), lineterminator="\n")
        writer.writeheader()
        for row in rows:
            writer.writerow(csv_record(row))
    else:
        for row in rows:
            out.write(json.dumps(row) + "\n")
    return 0


def write_records(rows, fields, text_line, args, out) -> int:
    """`history --refusals` / `--audit`: `text_line(row)` per row, or ``--json`` lines, or ``--csv``
    of `fields`."""
    if args.csv:
        writer = csv.DictWriter(out, fieldnames=fields, lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
    elif args.json:
        for row in rows:
            out.write(json.dumps(row) + "\n")
    else:
        for row in rows:
            out.write(text_line(row) + "\n")
    return 0


def accuracy_lines(rows) -> list[str]:
    """`history --accuracy` as text: per session its samples' summary (``robot_accuracy.summarize``)."""
    sessions: dict[int, list] = {}
    for row in rows:
        sessions.setdefault(row["session_id"], []).append(sample_from_record(row))
    if not sessions:
        return ["no accuracy samples (no move of a robot was recorded)"]
    lines = []
    for session_id, samples in sessions.items():
        summary = summarize(samples)
        kinds = ", ".join(sorted({f"{s.protocol} {s.move}" for s in samples}))
        lines.append(f"session {session_id}: {summary.count} move(s) ({kinds})")
        for name, stats in (("tracked vs requested", summary.tracked), ("reported vs requested", summary.reported),
                            ("tracked vs reported", summary.tracking), ("robot motion error", summary.motion)):
            if stats is not None:
                lines.append(f"  {name}: {stats.describe()}")
    return lines


def refusal_line(row) -> str:
    name = status_phrase(row["status_code"])
    return (f"{row['received']}  {row['sender'] or '-'}  {row['sop_instance_uid'] or '-'}  "
            f"{row['status']} {name}: {row['reason']}")


def audit_line(row) -> str:
    times = f"  x {row['count']} within a minute from this host" if row["count"] > 1 else ""
    return (f"{row['time']}  {row['peer']}  {row['identity'] or '-'}  {row['action']} {row['outcome']}: "
            f"{row['reason'] or '-'}{times}")


# --- replay -----------------------------------------------------------------------------------
def run_replay(args) -> int:
    try:
        options = ReplayOptions(speed=args.speed, max_gap_s=args.max_gap_s, answer_timeout_s=args.answer_timeout_s,
                                device=args.device, poses=args.poses)
    except CHICTrackingError as exc:
        print(f"chic-track replay: {exc}", file=sys.stderr)
        return 2
    bar = Progress("replay")
    try:
        report = replay_module.replay(args.db, args.to.host, args.to.port, args.session, options, progress=bar)
    except (CHICTrackingError, ConnectionError) as exc:
        print(f"chic-track replay: {exc}", file=sys.stderr)
        return 2
    finally:
        bar.close()
    if report.lost:
        print(f"chic-track replay: connection to {args.to} lost after {report.sent} of {len(report.images)} "
              f"images were sent ({report.lost}); answers so far: {answer_counts(report)}", file=sys.stderr)
        return 1
    if args.poses:
        for image in report.images:
            if image.answer is not None and image.answer.pose is not None:
                print(pose_line(image))
    print(summary_line(report, args.to), flush=True)
    return 1 if report.count(Outcome.UNREADABLE) or report.count(Outcome.UNANSWERED) else 0


def summary_line(report, to) -> str:
    """replay's last line: the images sent to `to`, what the server answered, what could not be read."""
    answers = answer_counts(report) if report.count(Outcome.SENT) < report.sent else "no answer waited for"
    unreadable = report.count(Outcome.UNREADABLE)
    return (f"replayed session {report.session} to {to}: {report.sent} of {len(report.images)} images sent; {answers}"
            + (f"; {unreadable} could not be read back" if unreadable else "")
            + ("; the server sent nothing back (not chic-track serve? --answer-timeout-s 0 waits for no answer)"
               if report.silent else ""))


def answer_counts(report) -> str:
    """What the server answered, in `serve`'s words: tracked (code 1), refused (by verdict and
    code), skipped, unanswered; and the images sent without waiting for an answer, if any."""
    refusals = "; ".join(f"{verdict or '?'} code {code}: {n}" for (verdict, code), n in report.refusals().items())
    text = (f"tracked {report.count(Outcome.TRACKED)}, refused {report.count(Outcome.REFUSED)}"
            + (f" ({refusals})" if refusals else "")
            + f", skipped {report.count(Outcome.SKIPPED)}, unanswered {report.count(Outcome.UNANSWERED)}")
    sent = report.count(Outcome.SENT)
    return text + (f", {sent} not waited for" if sent else "")


def pose_line(image) -> str:
    """The pose the server sent back for one replayed image (FiducialToScanner, RAS mm), and how far
    it is from the stored one."""
    matrix = np.round(image.answer.pose, 5).tolist()
    stored = ""
    if image.stored_pose is not None:
        d = pose_difference(image.stored_pose, image.answer.pose)
        stored = f"; {d.distance_mm:.3f} mm {d.angle_deg:.3f} deg from the stored pose"
    return (f"image {image.index} {image.sop_instance_uid} frame {image.frame}: "
            f"FiducialToScanner {json.dumps(matrix)}{stored}")


# --- bench-dicom ------------------------------------------------------------------------------
def run_bench_dicom(args) -> int:
    try:
        out = bench_dicom.run_bench(args.images, args.size, crop=not args.no_crop, nagle=args.storescu_nagle,
                                    rate_hz=args.rate)
    except (RuntimeError, FileNotFoundError) as exc:
        print(f"chic-track bench-dicom: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(out))
    else:
        lat = out["latency_ms"]
        print(f"{out['mode']}, {out['images']} images {out['size']}x{out['size']} crop={out['crop']}: "
              f"accepted {out['accepted_images_per_s']:.1f} img/s, tracked {out['tracked_images_per_s']:.1f} "
              f"img/s ({out['tracked_ok']} ok, {out['cropped']} cropped); "
              f"last byte->committed result p50 {lat['p50']:.1f} ms, "
              f"p99 {lat['p99']:.1f} ms; storescu done->last result {out['drain_ms']:.0f} ms")
    return 0
