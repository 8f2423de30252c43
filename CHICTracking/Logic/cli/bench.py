"""`chic-track bench`: the accuracy, CRLB, speed and Z-frame benchmark (``bench.accuracy``);
`chic-track bench-streams`: published poses against the truth on streams that test the previous
pose's scope (``bench.stream_integrity``); `chic-track bench-soak`: `serve` and `dicom-serve` under
load and faults (``bench.soak``), and `dicom-serve`'s memory under large images (``bench.dicom_memory``);
`chic-track bench-loop`: the closed loop's robot moves, end distance and fused poses (``bench.loop``)."""
from __future__ import annotations

import sys

from ..bench.accuracy import HARDER_CONDITIONS, SECTIONS, BenchOptions, run_bench
from ..bench.dicom_memory import DicomMemoryOptions
from ..bench.loop import LoopBenchOptions
from ..bench.soak import DicomSoakOptions, SoakOptions
from ..core.errors import CHICTrackingError
from ..core.kernel_cache import notify_first_compile
from ..core.registration import Registrar
from ..tracking.pipeline import PipelineConfig
from .progress import Progress, say_compiling

_DEFAULTS = BenchOptions()
SOAK_PARTS = ["serve", "dicom", "dicom-memory"]
_QUICK = BenchOptions.quick()


def add_subcommand(subparsers) -> None:
    p = subparsers.add_parser("bench", help="accuracy/CRLB/speed benchmark of both methods")
    p.add_argument("--out", default="bench-out", help="folder for bench.json and the plots")
    p.add_argument("--draws", type=int, default=_DEFAULTS.draws, help="noise draws per pose")
    p.add_argument("--depths", type=int, default=_DEFAULTS.depths, help="slices per 25-protocol group (2 mm steps)")
    p.add_argument("--harder", type=int, default=_DEFAULTS.harder,
                   help=f"random poses, split evenly over the {len(HARDER_CONDITIONS)} harder conditions (also for "
                        f"the target-point gate) "
                        f"(rounded down to a multiple of {len(HARDER_CONDITIONS)}, at least {len(HARDER_CONDITIONS)})")
    p.add_argument("--quick", action="store_true",
                   help=f"a small run ({_QUICK.draws} draws, {_QUICK.depths} depths, {_QUICK.harder} harder poses, "
                        f"{_QUICK.timing_images} timing slices)")
    p.add_argument("--sections", nargs="+", choices=SECTIONS, help="run only these parts (default: all)")
    p.add_argument("--seed", type=int, default=_DEFAULTS.seed)
    p.set_defaults(func=run)
    p = subparsers.add_parser("bench-streams",
                              help="wrong poses per front end on interleaved, reversed and jumping streams")
    p.add_argument("--count", type=int, default=60, help="unrelated poses (the other streams are a fraction of it)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=run_streams)
    soak = SoakOptions()
    p = subparsers.add_parser("bench-soak", help="serve under load and faults for minutes: answers, losses, memory",
                              description="serve in a child process at a steady image rate, with reading, slow and "
                                          "silent clients and a robot that drops the link and hangs; reports "
                                          "unanswered images, lost and dropped messages, gate violations, memory "
                                          "and latency. Then dicom-serve taking images from several storescu at "
                                          "once, killed (SIGKILL) and restarted again and again: every image "
                                          "acknowledged must be stored and tracked once. Then dicom-serve taking "
                                          "large images from several storescu at once: its peak memory within its "
                                          "budget, every image acknowledged stored and tracked, every one refused "
                                          "(0xA700) not stored. Exit 1 if anything was lost, skipped a gate, was "
                                          "tracked twice, crashed or went past its memory bound.")
    p.add_argument("--duration", type=float, default=soak.duration_s, metavar="S", help="seconds (%(default)g)")
    p.add_argument("--rate", type=float, default=soak.rate_hz, metavar="HZ", help="images per second (%(default)g)")
    p.add_argument("--size", type=int, default=soak.size, metavar="PIXELS", help="slice rows = columns (%(default)s)")
    p.add_argument("--slow-readers", type=int, default=soak.slow_readers, metavar="N",
                   help=f"clients reading {soak.slow_read_bytes_per_s} bytes/s (%(default)s)")
    p.add_argument("--silent-clients", type=int, default=soak.silent_clients, metavar="N",
                   help="clients that never read (%(default)s)")
    p.add_argument("--robot-period", type=float, default=soak.robot_period_s, metavar="S",
                   help="the robot drops the link this often (s, %(default)g)")
    p.add_argument("--robot-hang", type=float, default=soak.robot_hang_s, metavar="S",
                   help="... then a robot that never reads holds the port this long (s, %(default)g)")
    dicom = DicomSoakOptions()
    p.add_argument("--dicom-images", type=int, default=dicom.images, metavar="N",
                   help="dicom-serve: images sent, by several storescu at once (%(default)s)")
    p.add_argument("--dicom-senders", type=int, default=dicom.senders, metavar="N",
                   help="... storescu at once (%(default)s)")
    p.add_argument("--kill-every", type=int, default=dicom.kill_every, metavar="N",
                   help="... dicom-serve is killed (SIGKILL) after this many Success statuses, "
                        "and restarted (%(default)s)")
    memory = DicomMemoryOptions()
    p.add_argument("--memory-images", type=int, default=memory.images, metavar="N",
                   help="dicom-memory: large images sent, by several storescu at once (%(default)s)")
    p.add_argument("--memory-size", type=int, default=memory.size, metavar="PIXELS",
                   help="... their rows = columns (%(default)s: 128 MiB each)")
    p.add_argument("--memory-senders", type=int, default=memory.senders, metavar="N",
                   help="... storescu at once (%(default)s)")
    p.add_argument("--memory-budget-mb", type=float, default=memory.budget_mb, metavar="MIB",
                   help="... dicom-serve's --memory-budget-mb (%(default)g)")
    p.add_argument("--parts", nargs="+", choices=SOAK_PARTS,
                   help="which soaks to run (default: all)")
    p.add_argument("--json", metavar="FILE", help="also write the reports as JSON")
    p.set_defaults(func=run_soak_command)
    loop = LoopBenchOptions()
    gates = PipelineConfig()
    p = subparsers.add_parser("bench-loop", help="the closed loop: robot moves, end distance, fused poses",
                              description="The loop on a virtual clock (serve's pipeline, simulated slices at "
                                          "5/s, robot-sim's gain and noise errors): a still frame, a drifting "
                                          "frame and a 2 mm step; robot moves, final distance, time to settle, RMS "
                                          "of the single-slice and the fused pose against the truth, fusion resets; "
                                          "then the still frame's fused pose after 30 slices against one slice, "
                                          "and its standard errors against its scatter. About 20 s.")
    p.add_argument("--frames", type=int, default=loop.frames, help="frames per case (%(default)s)")
    p.add_argument("--still-runs", type=int, default=loop.still_runs, help="seeds of the still case (%(default)s)")
    p.add_argument("--drift-mm-s", type=float, default=loop.drift_mm_s, metavar="MM/S",
                   help="the drift (mm/s, %(default)s)")
    p.add_argument("--step-mm", type=float, default=loop.step_mm, help="the step (mm, %(default)s)")
    p.add_argument("--deadband-sigma", type=float, default=gates.deadband_sigma, metavar="SIGMAS",
                   help="a correction within this many standard deviations of zero is held (%(default)s)")
    p.add_argument("--min-step-mm", type=float, default=gates.min_step_mm, help="(mm per axis, %(default)s)")
    p.add_argument("--min-step-deg", type=float, default=gates.min_step_deg, help="(degrees per axis, %(default)s)")
    p.add_argument("--seed", type=int, default=loop.seed)
    p.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    p.set_defaults(func=run_loop)


def run(args) -> int:
    chosen = {"sections": tuple(args.sections or SECTIONS), "seed": args.seed}
    options = (BenchOptions.quick(**chosen) if args.quick
               else BenchOptions(draws=args.draws, depths=args.depths, harder=args.harder, **chosen))
    with notify_first_compile(lambda: say_compiling("bench")):
        Registrar("chic").warm_up()
    bar = Progress("bench")    # after the warm-up: the compile time is not the bench's
    report = run_bench(options, args.out, progress=bar)
    bar.close()
    print(report.text)
    return 0


def run_streams(args) -> int:
    from ..bench.stream_integrity import run_stream_bench
    rows = run_stream_bench(args.count, args.seed, out=sys.stdout)
    return 1 if any(r.wrong for r in rows if not r.front_end.startswith("register")) else 0


def run_soak_command(args) -> int:
    import json
    import tempfile

    from ..bench.dicom_memory import DicomMemoryReport, run_dicom_memory
    from ..bench.soak import DicomSoakReport, SoakReport, run_dicom_soak, run_soak
    reports: dict[str, SoakReport | DicomSoakReport | DicomMemoryReport] = {}
    parts = args.parts or SOAK_PARTS
    if "serve" in parts:
        serve_options = SoakOptions(duration_s=args.duration, rate_hz=args.rate, size=args.size,
                                    slow_readers=args.slow_readers, silent_clients=args.silent_clients,
                                    robot_period_s=args.robot_period, robot_hang_s=args.robot_hang,
                                    warm_s=min(SoakOptions.warm_s, args.duration / 4))
        reports["serve"] = run_soak(serve_options)
    if "dicom" in parts:
        dicom_options = DicomSoakOptions(images=args.dicom_images, senders=args.dicom_senders,
                                         kill_every=args.kill_every)
        with tempfile.TemporaryDirectory(prefix="chic-bench-soak-") as folder:
            try:
                reports["dicom"] = run_dicom_soak(dicom_options, folder)
            except FileNotFoundError as exc:
                print(f"chic-track bench-soak: {exc}", file=sys.stderr)
                return 2
    if "dicom-memory" in parts:
        memory_options = DicomMemoryOptions(images=args.memory_images, size=args.memory_size,
                                            senders=args.memory_senders, budget_mb=args.memory_budget_mb)
        with tempfile.TemporaryDirectory(prefix="chic-bench-soak-") as folder:
            try:
                reports["dicom-memory"] = run_dicom_memory(memory_options, folder)
            except FileNotFoundError as exc:
                print(f"chic-track bench-soak: {exc}", file=sys.stderr)
                return 2
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({k: r.as_dict() for k, r in reports.items()}, fh, indent=1,
                      default=lambda v: None if v != v else v)
    return 0 if all(r.ok for r in reports.values()) else 1


def run_loop(args) -> int:
    import json

    from ..bench.loop import run_loop_bench
    options = LoopBenchOptions(frames=args.frames, still_runs=args.still_runs, drift_mm_s=args.drift_mm_s,
                               step_mm=args.step_mm, seed=args.seed)
    try:
        config = PipelineConfig(deadband_sigma=args.deadband_sigma, min_step_mm=args.min_step_mm,
                                min_step_deg=args.min_step_deg)
        config.deadband()
    except CHICTrackingError as exc:
        print(f"chic-track bench-loop: {exc}", file=sys.stderr)
        return 2
    with notify_first_compile(lambda: say_compiling("bench-loop")):
        Registrar("chic").warm_up()
    bar = Progress("bench-loop")
    report = run_loop_bench(options, config, progress=bar)
    bar.close()
    print(report.text)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(report.as_dict(), fh, indent=1, default=lambda v: None if v != v else v)
    return 0
