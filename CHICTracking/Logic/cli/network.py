"""The networked `chic-track` subcommands: serve, operator, scanner-sim, robot-sim, demo, bench-net, bench-plane.

Addresses are HOST:PORT; servers bind 127.0.0.1 unless told otherwise. Lengths mm, angles
degrees, times as stated in each option. Exit codes: 0 done, 1 a run that failed its purpose
(e.g. the demo did not converge), 2 a usage error or an address that cannot be used.
"""
from __future__ import annotations

import argparse
import logging
import sys
import time

import numpy as np

from ..core.errors import CHICTrackingError, ConfigurationError
from ..core.kernel_cache import notify_first_compile
from ..core.registration import Registrar
from ..igtl.brp_procedure import OperatorCommand
from ..igtl.transport import Limits
from ..sim.robot_sim import RobotSimConfig
from ..tracking.pipeline import PipelineConfig
from ..tracking.scan_plane import MODES as SCAN_PLANE_MODES
from ..tracking.scan_plane import PlaneStep, ScanPlaneFollower
from .arguments import (
    Address,
    Served,
    add_gate_arguments,
    add_log_level_argument,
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
from .progress import say_compiling

log = logging.getLogger(__name__)


def add_subcommand(subparsers) -> None:
    common = argparse.ArgumentParser(add_help=False)
    add_log_level_argument(common)

    p = subparsers.add_parser("serve", help="track IMAGEs received over OpenIGTLink",
                              description="Track every IMAGE received; send FiducialToScanner, Correction and "
                                          "CHICStatus to every client and corrections to a robot through the gates.")
    p.add_argument("--listen", type=parse_address, default=Address("127.0.0.1", 18944), metavar="HOST:PORT")
    add_robot_arguments(p)
    add_role_arguments(p)
    p.add_argument("--db", metavar="PATH",
                   help="also record every tracked slice (its pose, verdict and corrections: `history`) and the "
                        "audit trail (targets, releases, corrections to the robot, refused connections: "
                        "`history --audit`) in this tracking database (SQLite, created if missing)")
    p.add_argument("--max-clients", type=int, default=Limits.max_clients,
                   help="connections served at once; more are refused (%(default)s)")
    p.add_argument("--max-per-host", type=int, default=Limits.max_per_host,
                   help="... of them from one peer address; a newer one from a full host replaces that host's "
                        "oldest connection that has sent nothing, else it is refused (%(default)s)")
    p.add_argument("--reserved-slots", type=int, default=Limits.reserved_slots,
                   help="... of them never given to a receive-only peer (--client only): kept for the "
                        "image, target and operator roles (%(default)s)")
    add_gate_arguments(p, PipelineConfig())
    add_web_arguments(p)
    p.add_argument("--scan-plane", choices=SCAN_PLANE_MODES, default="off",
                   help="after each accepted, continuous pose send the next scan plane (TRANSFORM PLANE_0) to the "
                        "image's sender: transverse (across the frame's axis) or best (least predicted error of the "
                        "target point); off (default) sends none")
    p.add_argument("--plane-depth", type=float, metavar="MM",
                   help="transverse: where the plane crosses the frame's axis (F-z, mm; default mid-range)")
    p.add_argument("--plane-step-mm", type=float, default=PlaneStep.max_mm,
                   help="the plane's centre moves at most this much per update (mm, %(default)s)")
    p.add_argument("--plane-step-deg", type=float, default=PlaneStep.max_deg,
                   help="... and its orientation turns at most this much (degrees, %(default)s)")
    p.add_argument("--duration", type=float,
                   help="stop after this many seconds (default: until Ctrl-C or SIGTERM)")
    add_server_log_arguments(p)
    add_port_file_argument(p, ("igtl", "web"))
    p.set_defaults(func=run_serve)

    p = subparsers.add_parser("operator", parents=[common], help="approve a robot phase, halt the robot, retract",
                              description="Send one operator command (STRING CHIC_OPERATOR) to `serve` or "
                                          "`dicom-serve --igtl-listen` from a peer with the operator role "
                                          "(--operator-from there): print what the robot procedure awaits, then "
                                          "the server's answer. Exit 0 when it was taken, 1 when refused, 2 when "
                                          "the server cannot be reached or does not answer.")
    p.add_argument("command", type=str.upper, choices=[c.value for c in OperatorCommand],
                   help="START_UP, TARGETING, MOVE_TO_TARGET (approvals), CALIBRATION, PLANNING (again), "
                        "STOP, EMERGENCY, MANUAL (halts, at any time), RETRACT_NEEDLE")
    p.add_argument("--connect", type=parse_address, default=Address("127.0.0.1", 18944), metavar="HOST:PORT")
    p.add_argument("--timeout", type=float, default=5.0, metavar="S",
                   help="seconds to wait for the server's greeting, then for the answer (%(default)g each)")
    p.set_defaults(func=run_operator)

    p = subparsers.add_parser("scanner-sim", parents=[common], help="stream simulated slices as IMAGE messages")
    p.add_argument("--connect", type=parse_address, default=Address("127.0.0.1", 18944), metavar="HOST:PORT")
    p.add_argument("--rate", type=float, default=5.0, help="images per second")
    p.add_argument("--duration", type=float, default=10.0, help="seconds")
    p.add_argument("--size", type=int, default=160, help="slice rows = columns (pixels of 0.5 mm)")
    p.add_argument("--follow-robot", type=parse_address, metavar="HOST:PORT",
                   help="image the fiducial where this robot's CURRENT_POSITION says it is (closed loop)")
    p.add_argument("--amplitude-mm", type=float, default=1.0, help="trajectory motion along R (mm)")
    p.add_argument("--amplitude-deg", type=float, default=1.0, help="trajectory rotation about S (degrees)")
    p.add_argument("--period", type=float, default=6.0, help="trajectory period (s)")
    p.add_argument("--target", action="store_true", help="also send the trajectory's base pose as TargetToScanner")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=run_scanner_sim)

    p = subparsers.add_parser("robot-sim", parents=[common], help="a simulated robot controller (plain or BRP)")
    p.add_argument("--listen", type=parse_address, default=Address("127.0.0.1", 18945), metavar="HOST:PORT")
    p.add_argument("--protocol", choices=["plain", "brp"], default="plain")
    p.add_argument("--gain-error", type=float, default=0.05, help="fractional error of executed translations")
    p.add_argument("--noise-mm", type=float, default=0.05, help="random motion error, 1 sigma (mm)")
    p.add_argument("--noise-deg", type=float, default=0.05, help="random rotation error, 1 sigma (degrees)")
    p.add_argument("--calibration-error-mm", type=float, default=1.5, help="BRP open-loop move error (mm)")
    p.add_argument("--no-ack", action="store_true", help="never acknowledge commands (fault test)")
    p.add_argument("--disconnect-after", type=int, metavar="MOVES", help="drop the link after this many moves")
    brp = RobotSimConfig()
    p.add_argument("--ack-delay-ms", type=float, default=brp.ack_delay_s * 1e3,
                   help="BRP: a command's or CLB/TGT's ACK comes this long after it (ms, %(default)g)")
    p.add_argument("--completion-delay-ms", type=float, default=brp.completion_delay_s * 1e3,
                   help="BRP: ... and the phase's or transfer's STATUS this long after the ACK (ms, %(default)g)")
    p.add_argument("--not-ready", action="store_true", help="BRP: answer START_UP with 13 NOT_READY")
    p.add_argument("--npos-ack-loss", type=float, default=brp.npos_ack_loss, metavar="FRACTION",
                   help="BRP: share of NPOS ACKs dropped, 0-1 (%(default)g)")
    p.add_argument("--reachable-name", choices=["TARGET", "REACHABLE_TARGET"], default=brp.reachable_name,
                   help="BRP: device name of the reachable target sent back "
                        "(%(default)s; later robots REACHABLE_TARGET)")
    p.add_argument("--workspace-mm", type=float, default=brp.workspace_mm,
                   help="BRP: a target farther than this from the calibrated base is refused with 10 "
                        "(mm, %(default)g)")
    p.add_argument("--move-ms", type=float, default=brp.move_s * 1e3,
                   help=f"BRP: MOVE_TO_TARGET takes this long, a CURRENT_POSITION every "
                        f"{brp.report_period_s * 1e3:g} ms (ms, %(default)g)")
    p.add_argument("--travel-s", type=float, default=brp.travel_s,
                   help="BRP: after TGT the robot travels this long to its targeting position, in TARGETING only; "
                        "a MOVE_TO_TARGET before it is there is answered 13 NOT_READY (s, %(default)g; 0: the "
                        "reference robot, which moves in MOVE_TO_TARGET)")
    p.add_argument("--duration", type=float,
                   help="stop after this many seconds (default: until Ctrl-C or SIGTERM)")
    add_port_file_argument(p, ("igtl",))
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=run_robot_sim)

    p = subparsers.add_parser("demo", parents=[common],
                              help="closed loop on loopback: scanner-sim -> serve -> robot-sim")
    p.add_argument("--protocol", choices=["plain", "brp"], default="plain")
    p.add_argument("--duration", type=float, default=8.0, help="seconds (the demo ends by itself)")
    p.add_argument("--rate", type=float, default=5.0, help="images per second")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--travel", action="store_true",
                   help="instead: the frame travels 40 mm along its axis and tilts 25 degrees, one slice at a time "
                        "through serve; the scan plane stays (off) or follows the frame (transverse, best)")
    p.add_argument("--scan-plane", choices=SCAN_PLANE_MODES,
                   help="--travel: only this mode (default: off, transverse and best in turn)")
    p.add_argument("--slices", type=int, default=40, help="--travel: slices per mode (%(default)s)")
    p.set_defaults(func=run_demo_command)

    p = subparsers.add_parser("bench-net", parents=[common], help="network latency/throughput benchmark")
    p.add_argument("--rates", type=float, nargs="+", default=[10.0, 30.0, 100.0], help="images per second")
    p.add_argument("--seconds", type=float, default=5.0, help="per rate")
    p.add_argument("--size", type=int, default=256, help="slice rows = columns")
    p.add_argument("--json", metavar="FILE", help="also write the numbers as JSON")
    p.set_defaults(func=run_bench_net)

    p = subparsers.add_parser("bench-plane", parents=[common], help="scan plane following: off, transverse, best",
                              description="The frame travels along its axis and tilts; the scan plane stays (off) "
                                          "or follows it (transverse, best): slices tracked, pose and target errors "
                                          "against the truth, next to the Cramér–Rao bound of the target point.")
    p.add_argument("--slices", type=int, default=40)
    p.add_argument("--travel-mm", type=float, default=40.0, help="along the frame's axis (mm)")
    p.add_argument("--tilt-deg", type=float, default=25.0, help="about the frame's x axis (degrees)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=run_bench_plane)


def run_serve(args) -> int:
    from ..dicom.serve_record import ServeRecord
    from ..tracking.pipeline import TrackingPipeline

    setup_logging(args.log_level)
    config = config_from_arguments(args)
    try:
        with notify_first_compile(lambda: say_compiling("serve")):
            pipeline = TrackingPipeline(config)
            pipeline.registrar.warm_up()
    except Exception as exc:  # an unknown fiducial or method is a usage error
        print(f"chic-track serve: {exc}", file=sys.stderr)
        return 2
    try:
        roles = roles_from_arguments(args)
        limits = Limits(max_clients=args.max_clients, max_per_host=args.max_per_host,
                        reserved_slots=args.reserved_slots)
        record = ServeRecord(args.db, f"serve {args.listen}", config.fiducial, config.method) if args.db else None
    except CHICTrackingError as exc:
        print(f"chic-track serve: {exc}", file=sys.stderr)
        return 2
    try:
        return _serve(args, pipeline, roles, limits, record)
    finally:
        if record is not None:
            record.close()


def _serve(args, pipeline, roles, limits, record) -> int:
    from ..igtl.tracking_server import TrackingServer

    robot = robot_from_arguments(args)
    server = TrackingServer(pipeline, args.listen.host, args.listen.port, robot=robot, roles=roles,
                            limits=limits, audit=record and record.trail)
    if record is not None:
        record.follow(server)
    if args.scan_plane != "off":
        try:
            server.scan_plane = ScanPlaneFollower(args.scan_plane, pipeline.registrar.model, args.plane_depth,
                                                  PlaneStep(args.plane_step_mm, args.plane_step_deg))
        except ConfigurationError as exc:   # e.g. a model no candidate plane keeps inside the slice
            print(f"chic-track serve: --scan-plane {args.scan_plane}: {exc}", file=sys.stderr)
            return 2
    web = supervision_from_arguments(args, pipeline.registrar.model)
    if web is not None:
        from ..web.feed import follow_tracking_server
        follow_tracking_server(web.feed, server)
        if not start_supervision("serve", web):
            return 2
    robot_text = f", {robot}" if robot else ""
    served = serve_until_stopped("serve", server.start,
                                 lambda port: f"serving on {args.listen._replace(port=port)}{robot_text}",
                                 args.listen, args.duration, lambda: statistics_line(server), args.stats_s,
                                 port_file=args.port_file,
                                 ports=lambda port: {"igtl": port, **({"web": web.port} if web is not None else {})})
    if served is Served.NOT_LISTENING:
        if web is not None:
            web.stop()
        return 2
    # the robot hears nothing more, the slice in hand is published, queues get 1 s
    server.stop(flush_s=1.0)
    if web is not None:
        web.stop()
    print(statistics_line(server), flush=True)
    return 2 if served is Served.NO_PORT_FILE else 0


def statistics_line(server) -> str:
    """`serve`'s statistics: logged while it runs (--stats-s), printed when it stops."""
    s = server.stats
    return (f"images {s.images}, tracked {s.tracked}, skipped {s.skipped}, refused {s.refused}, "
            f"poses sent {s.poses_sent}, corrections {s.corrections_sent}, to robot {s.robot_sent}, "
            f"not permitted {s.not_permitted}, targets refused {s.targets_refused}; "
            f"loop: {server.pipeline.loop_statistics.describe()}"
            + (f"; {server.robot.describe()}" if server.robot is not None else ""))


def run_operator(args) -> int:
    from ..igtl.messages import StringMessage
    from ..igtl.transport import IGTLClient

    setup_logging(args.log_level)
    client = IGTLClient(queue_size=256)
    try:
        client.connect(args.connect.host, args.connect.port, timeout=args.timeout)
    except ConnectionError as exc:
        print(f"chic-track operator: {exc}", file=sys.stderr)
        return 2
    try:
        # the server tells a new client the robot link's state: say what is being approved
        link = _greeting(client, args.timeout)
        if link is not None:
            print(f"robot link: {link.error_name} ({link.code}) {link.status_string}", flush=True)
        client.send(StringMessage(args.command, device_name="CHIC_OPERATOR"))
        deadline = time.monotonic() + args.timeout
        answer = _first(client, "CHIC_OPERATOR", max(0.0, deadline - time.monotonic()))
    finally:
        client.close(flush_s=1.0)
    if answer is None:
        print(f"chic-track operator: no answer from {args.connect} within {args.timeout:g} s", file=sys.stderr)
        return 2
    print(f"{args.command}: {answer.status_string} (code {answer.code} {answer.error_name})", flush=True)
    return 0 if answer.code == 1 else 1


def _greeting(client, timeout_s):
    """The robot link's state (STATUS CHICRobotLink) the server greets a new client with, None when
    it has no robot link: it comes before the target's owner (STATUS CHICTarget), which every new
    client is told -- waited for up to `timeout_s` s, however slow the server is to answer."""
    end, link = time.monotonic() + timeout_s, None
    while (left := end - time.monotonic()) > 0:
        received = client.receive(left)
        if received is None or received.message.message_type != "STATUS":
            continue
        if received.message.device_name == "CHICRobotLink":
            link = received.message
        elif received.message.device_name == "CHICTarget":
            break
    return link


def _first(client, device_name, timeout_s):
    """The first STATUS `device_name` to arrive within `timeout_s` s (others are skipped), or None."""
    end = time.monotonic() + timeout_s
    while (left := end - time.monotonic()) > 0:
        received = client.receive(left)
        if received is not None and received.message.message_type == "STATUS" \
                and received.message.device_name == device_name:
            return received.message
    return None


def run_scanner_sim(args) -> int:
    from ..core.simulate import SimulationOptions, standard_geometry
    from ..igtl.messages import TransformMessage
    from ..sim.demo import demo_poses
    from ..sim.scanner_sim import ScannerSim, Trajectory

    setup_logging(args.log_level)
    shape = (args.size, args.size)
    geometry = standard_geometry(shape=shape)
    base = demo_poses(geometry, shape).target
    trajectory = Trajectory(base, args.amplitude_mm, args.amplitude_deg, args.period)
    sim = ScannerSim(args.connect.host, args.connect.port, rate_hz=args.rate, trajectory=trajectory,
                     follow=args.follow_robot,
                     geometry=geometry, options=SimulationOptions(shape=shape), seed=args.seed)
    try:
        sim.connect()
    except ConnectionError as exc:
        print(f"chic-track scanner-sim: {exc}", file=sys.stderr)
        return 2
    if args.target:
        sim.client.send(TransformMessage(base, device_name="TargetToScanner"))
    try:
        sim.run(duration_s=args.duration)
    except (ConnectionError, KeyboardInterrupt) as exc:
        print(f"chic-track scanner-sim: stopped: {exc}", file=sys.stderr)
    finally:
        sim.close()
    print(f"sent {sim.sent} images ({sim.late} late)", flush=True)
    return 0


def run_robot_sim(args) -> int:
    from ..core.simulate import standard_geometry
    from ..sim.demo import demo_poses
    from ..sim.robot_sim import MotionModel, RobotSim

    setup_logging(args.log_level)
    start = demo_poses(standard_geometry()).start
    try:
        config = RobotSimConfig(protocol=args.protocol, ack=not args.no_ack,
                                disconnect_after_moves=args.disconnect_after,
                                ack_delay_s=args.ack_delay_ms / 1e3, completion_delay_s=args.completion_delay_ms / 1e3,
                                start_up_not_ready=args.not_ready, npos_ack_loss=args.npos_ack_loss,
                                reachable_name=args.reachable_name, workspace_mm=args.workspace_mm,
                                move_s=args.move_ms / 1e3, travel_s=args.travel_s, seed=args.seed,
                                motion=MotionModel(gain_error=args.gain_error, noise_mm=args.noise_mm,
                                                   noise_deg=args.noise_deg,
                                                   calibration_error_mm=args.calibration_error_mm))
    except ConfigurationError as exc:
        print(f"chic-track robot-sim: {exc}", file=sys.stderr)
        return 2
    robot = RobotSim(start, args.listen.host, args.listen.port, config=config)
    served = serve_until_stopped("robot-sim", robot.start,
                                 lambda port: f"robot-sim ({args.protocol}) on {args.listen._replace(port=port)}",
                                 args.listen, args.duration, port_file=args.port_file,
                                 ports=lambda port: {"igtl": port})
    if served is Served.NOT_LISTENING:
        return 2
    robot.stop()
    kinds: dict[str, int] = {}
    for e in robot.events:
        kinds[e.kind] = kinds.get(e.kind, 0) + 1
    print(f"robot-sim START_UP {robot.start_ups}, moves {robot.moves}; events: "
          + ", ".join(f"{k} {v}" for k, v in sorted(kinds.items())), flush=True)
    np.set_printoptions(precision=3, suppress=True)
    print(f"final pose:\n{robot.pose}", flush=True)
    return 2 if served is Served.NO_PORT_FILE else 0


def run_demo_command(args) -> int:
    from ..sim.demo import run_demo
    from ..sim.plane_following import run_travel_demo

    setup_logging(args.log_level)
    if args.scan_plane and not args.travel:
        print("chic-track demo: --scan-plane goes with --travel", file=sys.stderr)
        return 2
    if args.travel and args.slices < 2:
        print("chic-track demo: --slices must be at least 2", file=sys.stderr)
        return 2
    # the demo's server loads the kernels again in no time once this process has them
    with notify_first_compile(lambda: say_compiling("demo")):
        Registrar("chic").warm_up()
    if args.travel:
        try:
            runs = run_travel_demo((args.scan_plane,) if args.scan_plane else SCAN_PLANE_MODES, args.slices,
                                   seed=args.seed)
        except TimeoutError as exc:   # a slice the server never answered: say so, not a traceback
            print(f"chic-track demo: {exc}", file=sys.stderr)
            return 1
        # its purpose: a plane that follows keeps every slice tracked
        return 0 if all(run.fraction == 1.0 for run in runs if run.mode != "off") else 1
    summary = run_demo(duration_s=args.duration, rate_hz=args.rate, protocol=args.protocol, seed=args.seed)
    converged = summary.final_distance.distance_mm < summary.start_distance.distance_mm / 2
    return 0 if converged and summary.tracked > 0 else 1


def run_bench_plane(args) -> int:
    from ..bench.scan_plane import run_bench

    setup_logging(args.log_level)
    run_bench(slices=args.slices, travel_mm=args.travel_mm, tilt_deg=args.tilt_deg, seed=args.seed)
    return 0


def run_bench_net(args) -> int:
    from ..bench.network import run_bench

    setup_logging(args.log_level)
    run_bench(rates=args.rates, seconds=args.seconds, size=args.size, json_path=args.json)
    return 0
