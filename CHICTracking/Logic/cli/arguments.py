"""What several commands share: network addresses, the tracking gates, logging, the stop on a signal."""
from __future__ import annotations

import argparse
import logging
import signal
import sys
import time
from enum import Enum
from typing import NamedTuple

from ..core.registration import TARGET_TOLERANCE_MM
from ..core.target_error import PointFrame, TargetPoint
from ..igtl.brp_procedure import Pace
from ..igtl.brp_protocol import BRPTimeouts
from ..igtl.brp_session import BRPSettings
from ..tracking.pipeline import PipelineConfig
from .port_file import remove_port_file, write_port_file

log = logging.getLogger(__name__)

LOG_LEVELS = ("debug", "info", "warning", "error", "critical")


class Address(NamedTuple):
    """A TCP address as sockets take it: ``host`` (name or IP) and ``port`` (0: any free port)."""
    host: str
    port: int

    def __str__(self) -> str:
        return f"[{self.host}]:{self.port}" if ":" in self.host else f"{self.host}:{self.port}"


def parse_address(text: str, default_host: str = "127.0.0.1") -> Address:
    """``HOST:PORT``, ``[IPv6]:PORT`` or a bare ``PORT`` (on ``default_host``) as an :class:`Address`.

    Raises ``argparse.ArgumentTypeError`` (a usage error) when it is none of these."""
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = default_host, text
    try:
        number = int(port)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not HOST:PORT: {text!r}") from None
    if not 0 <= number <= 65535:
        raise argparse.ArgumentTypeError(f"port out of range: {text!r}")
    return Address(host.strip("[]") or default_host, number)


def add_target_point_arguments(parser, without: str, default_mm: float = PipelineConfig.max_target_error_mm) -> None:
    """--target-fiducial or --target-ras, and --max-target-error-mm: the point whose predicted error
    is reported and decides the precision (`target_point_from_arguments`); ``without`` says what
    decides when neither is given."""
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--target-fiducial", type=float, nargs=3, metavar=("X", "Y", "Z"),
                       help="a point fixed to the fiducial (mm, fiducial frame; a tool's tip): its predicted error is "
                            "reported and decides the precision instead of the axis and spin standard errors "
                            f"({without})")
    where.add_argument("--target-ras", type=float, nargs=3, metavar=("R", "A", "S"),
                       help="... or a point in scanner RAS (mm): the point of the fiducial the pose puts there")
    parser.add_argument("--max-target-error-mm", type=float, default=default_mm,
                        help=f"precision at the target point: its predicted 1σ error at most this (mm, %(default)s: "
                             f"then {TARGET_TOLERANCE_MM:g} mm at the target is a 3σ event)")


def target_point_from_arguments(args) -> TargetPoint | None:
    """The `TargetPoint` of `add_target_point_arguments` options, or None without one."""
    if args.target_fiducial is not None:
        return TargetPoint(tuple(args.target_fiducial), PointFrame.FIDUCIAL)
    if args.target_ras is not None:
        return TargetPoint(tuple(args.target_ras), PointFrame.SCANNER)
    return None


def add_gate_arguments(parser, defaults: PipelineConfig) -> None:
    """The fiducial, method, gate and crop options of `serve` and `dicom-serve`, with `defaults`."""
    parser.add_argument("--fiducial", default=defaults.fiducial, help="chic, zframe or a model JSON file")
    parser.add_argument("--method", choices=["model", "thesis"], default=defaults.method)
    parser.add_argument("--max-rms-mm", type=float, default=defaults.max_rms_residual_mm,
                        help="pose gate: RMS spot residual (mm, %(default)s)")
    parser.add_argument("--min-spots", type=int, default=defaults.min_spots,
                        help="pose gate: spots needed (%(default)s)")
    parser.add_argument("--max-step-mm", type=float, default=defaults.max_translation_mm,
                        help="robot gate: correction translation (mm, %(default)s)")
    parser.add_argument("--max-step-deg", type=float, default=defaults.max_rotation_deg,
                        help="robot gate: correction rotation (degrees, %(default)s)")
    parser.add_argument("--max-image-age-ms", type=float, default=defaults.max_image_age_s * 1e3,
                        help="robot gate: acquisition time to tracked (ms, %(default)s)")
    parser.add_argument("--deadband-sigma", type=float, default=defaults.deadband_sigma, metavar="SIGMAS",
                        help="deadband: a correction within this many standard deviations of zero (the "
                             "pose's and the robot's resolution's) is held, not sent (%(default)s)")
    parser.add_argument("--min-step-mm", type=float, default=defaults.min_step_mm,
                        help="deadband: the robot's resolution, translation (mm per axis, %(default)s)")
    parser.add_argument("--min-step-deg", type=float, default=defaults.min_step_deg,
                        help="deadband: the robot's resolution, rotation (degrees per axis, %(default)s)")
    parser.add_argument("--no-crop", action="store_true",
                        help="always track the full image (default: the valid tracking area after a pose)")
    parser.add_argument("--hint-ras", type=float, nargs=3, metavar=("R", "A", "S"), default=defaults.hint_ras,
                        help="the symmetry hint of a lone slice: a RAS direction the frame's axis hint points along "
                             "(default: the image normal)")
    parser.add_argument("--continuity-s", type=float, default=defaults.continuity_age_s,
                        help="a stream's previous pose is evidence for its next slice for this long "
                             "(s, %(default)s)")
    parser.add_argument("--continuity-mm", type=float, default=defaults.continuity_mm,
                        help="... and when the new pose is within this distance of it (mm, %(default)s)")
    parser.add_argument("--continuity-deg", type=float, default=defaults.continuity_deg,
                        help="... and this rotation (degrees, %(default)s); otherwise the image normal "
                             "decides the symmetry, as for a lone slice")
    add_target_point_arguments(parser, "none: the TargetToScanner's origin while a target is set, else the axis "
                                       "and spin standard errors", defaults.max_target_error_mm)


def config_from_arguments(args) -> PipelineConfig:
    """The `PipelineConfig` of options added by `add_gate_arguments`."""
    return PipelineConfig(fiducial=args.fiducial, method=args.method, max_rms_residual_mm=args.max_rms_mm,
                          min_spots=args.min_spots, max_translation_mm=args.max_step_mm,
                          max_rotation_deg=args.max_step_deg, max_image_age_s=args.max_image_age_ms / 1e3,
                          crop=not args.no_crop, continuity_age_s=args.continuity_s,
                          continuity_mm=args.continuity_mm, continuity_deg=args.continuity_deg,
                          hint_ras=tuple(args.hint_ras) if args.hint_ras else None,
                          deadband_sigma=args.deadband_sigma, min_step_mm=args.min_step_mm,
                          min_step_deg=args.min_step_deg, target_point=target_point_from_arguments(args),
                          max_target_error_mm=args.max_target_error_mm)


def add_robot_arguments(parser, robot_help: str = "robot controller (it is the server)") -> None:
    """The robot link options of `serve` and `dicom-serve`."""
    defaults = BRPTimeouts()
    parser.add_argument("--robot", type=parse_address, metavar="HOST:PORT", help=robot_help)
    parser.add_argument("--protocol", choices=["plain", "brp"], default="plain")
    parser.add_argument("--brp-ack-timeout-ms", type=float, default=defaults.ack_s * 1e3,
                        help="BRP: a command's or transfer's ACK must arrive within this (ms, %(default)s)")
    parser.add_argument("--brp-completion-timeout-ms", type=float, default=defaults.completion_s * 1e3,
                        help="BRP: ... and the phase's STATUS within this of the ACK (ms, %(default)s)")
    parser.add_argument("--brp-npos-window", type=int, default=defaults.npos_window,
                        help="BRP: NPOS awaiting their ACK at most; a pose beyond it is skipped (%(default)s)")
    parser.add_argument("--brp-missing-acks", type=int, default=defaults.missing_acks_fault,
                        help="BRP: NPOS ACKs missing in a row that are a fault (%(default)s)")
    settings = BRPSettings()
    parser.add_argument("--brp-pace", choices=[p.value for p in Pace], default=settings.pace.value,
                        help="BRP: operator (default): START_UP, TARGETING and MOVE_TO_TARGET each wait for an "
                             "operator's approval (STRING CHIC_OPERATOR from an --operator-from peer); auto: no "
                             "approval is asked -- for simulations, demos and tests only")
    parser.add_argument("--brp-ready-timeout-s", type=float, default=settings.ready_timeout_s,
                        help="BRP: a robot that answers 13 NOT_READY is asked again (back-off 0.5 s doubling to "
                             "4 s) for this long, then the operator decides (s, %(default)g)")


def robot_from_arguments(args):
    """The `RobotLinkSpec` of `add_robot_arguments` options, or None without --robot."""
    if args.robot is None:
        return None
    from ..igtl.robot_link import RobotLinkSpec
    timeouts = BRPTimeouts(ack_s=args.brp_ack_timeout_ms / 1e3, completion_s=args.brp_completion_timeout_ms / 1e3,
                           npos_ack_s=args.brp_ack_timeout_ms / 1e3, npos_window=args.brp_npos_window,
                           missing_acks_fault=args.brp_missing_acks)
    settings = BRPSettings(timeouts=timeouts, pace=Pace(args.brp_pace), ready_timeout_s=args.brp_ready_timeout_s)
    return RobotLinkSpec(args.protocol, args.robot.host, args.robot.port, settings)


def add_web_arguments(parser) -> None:
    """The supervision page options of `serve` and `dicom-serve`."""
    parser.add_argument("--web", type=parse_address, metavar="HOST:PORT",
                        help="also serve the live supervision page (read-only) there, e.g. 127.0.0.1:8080; "
                             "a HOST other than 127.0.0.1 requires the access token")
    parser.add_argument("--web-token", metavar="TOKEN",
                        help="the page's access token (default: generated and printed when HOST is not "
                             "127.0.0.1; none on 127.0.0.1)")


def supervision_from_arguments(args, model):
    """The supervision page of `add_web_arguments` options for fiducial `model`, not started (its
    ``feed`` is still to be connected to the command's tracker); None without --web."""
    if args.web is None:
        return None
    from ..web.feed import SupervisionFeed
    from ..web.server import SupervisionServer
    return SupervisionServer(SupervisionFeed(model), args.web.host, args.web.port, token=args.web_token)


def start_supervision(command: str, web) -> bool:
    """Start the page and print its address (with the token); False, after a one-line error on
    stderr, when it cannot listen (the command then exits 2)."""
    try:
        web.start()
    except OSError as exc:
        print(f"chic-track {command}: cannot serve the supervision page on {web.host}:{web.port}: {exc}",
              file=sys.stderr)
        return False
    print(f"supervision page on {web.url}", flush=True)
    return True


def add_role_arguments(parser) -> None:
    """The OpenIGTLink peer roles of `serve` and `dicom-serve` (``igtl.access.PeerRoles``): each an
    IP/CIDR list, loopback (127.0.0.0/8, ::1) by default; 0.0.0.0/0 and ::/0 mean anyone."""
    parser.add_argument("--client", "--allow", dest="client", nargs="+", metavar="IP/CIDR",
                        help="OpenIGTLink peers that may connect and receive poses, corrections and STATUS "
                             "(default: loopback; --allow is the old name)")
    parser.add_argument("--image-from", nargs="+", metavar="IP/CIDR",
                        help="... that may also send IMAGE (default: loopback)")
    parser.add_argument("--target-from", nargs="+", metavar="IP/CIDR",
                        help="... that may also send TargetToScanner and RELEASE_TARGET (default: loopback)")
    parser.add_argument("--operator-from", nargs="+", metavar="IP/CIDR",
                        help="... that may also send STRING CHIC_OPERATOR: approve the robot's START_UP, TARGETING "
                             "and MOVE_TO_TARGET, halt it, retract the needle (default: loopback)")


def roles_from_arguments(args):
    """The `PeerRoles` of `add_role_arguments` options; ConfigurationError for an entry that is no
    IP address or network."""
    from ..igtl.access import LOOPBACK, PeerRoles, PeerSet
    def peers(given):
        return PeerSet.parse(given) if given else LOOPBACK
    return PeerRoles(clients=peers(args.client), images=peers(args.image_from), targets=peers(args.target_from),
                     operators=peers(args.operator_from))


def add_log_level_argument(parser, default: str = "warning") -> None:
    parser.add_argument("--log-level", type=str.lower, choices=LOG_LEVELS, default=default)


# `serve` and `dicom-serve` log alike. At INFO a line for: the start-up (the banner, on stdout), each
# connection and association, each refusal (serve: the first of each verdict or robot refusal kind
# in a minute, with the count so far -- its images come tens a second; dicom-serve: each image,
# tracked or refused, one line), and the statistics every --stats-s while they change.
SERVER_LOG_LEVEL = "info"
STATISTICS_EVERY_S = 60.0


def add_server_log_arguments(parser) -> None:
    """`--log-level` and `--stats-s` of the two servers, with one default for both."""
    add_log_level_argument(parser, default=SERVER_LOG_LEVEL)
    parser.add_argument("--stats-s", type=float, default=STATISTICS_EVERY_S,
                        help="log the statistics line this often while it changes (s, %(default)g; 0: only at the end)")


def setup_logging(level: str) -> None:
    """Log records to stderr, one line each, at ``level`` (one of LOG_LEVELS) and above."""
    logging.basicConfig(level=getattr(logging, level.upper()),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)


class StopSignals:
    """While entered, SIGINT (Ctrl-C) and SIGTERM (what systemd and container runtimes send) both
    ask for the same orderly stop instead of ending the process: `wait` returns, and the command
    stops its servers, prints its statistics line and exits 0. Leaving the block puts the previous
    handlers back, so a second signal while that stop runs ends the process as usual. Main thread
    only (Python runs signal handlers there)::

        with StopSignals() as stop:
            server.start()
            stop.wait(duration)     # a signal during start-up ends the wait at once
        server.stop()
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.received = ""
        self._previous = {}

    def __enter__(self) -> StopSignals:
        for sig in self.SIGNALS:
            self._previous[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)

    def _handler(self, signum, frame) -> None:
        # only an assignment: a handler runs between any two bytecodes of the main thread, also
        # while it holds a lock an Event would need
        self.received = signal.Signals(signum).name

    def wait(self, duration_s: float | None = None) -> None:
        """Block until a stop signal arrives or `duration_s` s pass (None: no limit); `received` then
        names the signal ("SIGINT", "SIGTERM"), or is "" when the time ran out."""
        end = None if duration_s is None else time.monotonic() + duration_s
        while not self.received:
            left = 0.05 if end is None else min(0.05, end - time.monotonic())
            if left <= 0:
                break
            time.sleep(left)
        if self.received:
            log.info("%s: stopping", self.received)


class Served(Enum):
    """How `serve_until_stopped` ended."""
    NOT_LISTENING = "not listening"        # start() failed: nothing to stop; the command exits 2
    STOPPED = "stopped"                    # a stop signal or the duration: stop in order, exit 0
    NO_PORT_FILE = "no port file"          # listening, but --port-file could not be written: stop, exit 2


def serve_until_stopped(command: str, start, banner, address, duration_s: float | None = None,
                        statistics=None, every_s: float = 0.0, port_file=None, ports=None) -> Served:
    """Start a server and keep it until SIGINT/SIGTERM or `duration_s`: `start()` binds `address`
    and returns the port it got; `banner(port)` is the line printed once it listens, and
    `ports(port)` the ports written to `port_file` (--port-file, `port_file.py`; None: none) then,
    and removed from it at the stop. Meanwhile `statistics()` (optional: the statistics line) is
    logged every `every_s` s (0: never) when it has changed since the last time. A one-line error
    on stderr when it cannot listen or write the port file."""
    with StopSignals() as stop:
        try:
            port = start()
        except OSError as exc:
            print(f"chic-track {command}: cannot listen on {address}: {exc}", file=sys.stderr)
            return Served.NOT_LISTENING
        if port_file is not None:
            try:
                write_port_file(port_file, ports(port))
            except OSError as exc:
                print(f"chic-track {command}: cannot write --port-file {port_file}: {exc.strerror or exc}",
                      file=sys.stderr)
                return Served.NO_PORT_FILE
        print(banner(port), flush=True)
        try:
            end = None if duration_s is None else time.monotonic() + duration_s
            period = every_s if statistics is not None and every_s > 0 else None
            logged = statistics() if period else ""   # the banner said it all so far
            while True:
                left = None if end is None else end - time.monotonic()
                if stop.received or (left is not None and left <= 0):
                    break
                waits = [w for w in (period, left) if w is not None]
                stop.wait(min(waits) if waits else None)
                if period is not None and not stop.received and (end is None or time.monotonic() < end):
                    line = statistics()
                    if line != logged:
                        log.info("statistics: %s", line)
                        logged = line
        finally:
            if port_file is not None:
                remove_port_file(port_file)
    return Served.STOPPED
