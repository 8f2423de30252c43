"""What `chic-track --help` and its commands tell a new user: defaults, metavars that say what a
value is, choices, a command group without its action, the fiducial report, the bench's numbers,
one set of gate defaults for `serve` and `dicom-serve`."""
import argparse
import json
import re
import subprocess
from pathlib import Path

import pytest
from support import chic_track

from CHICTracking.Logic.bench.accuracy import HARDER_CONDITIONS, BenchOptions, harder_conditions
from CHICTracking.Logic.cli.fiducial import report_lines
from CHICTracking.Logic.cli.main import build_parser
from CHICTracking.Logic.core.fiducial_check import check_model
from CHICTracking.Logic.core.fiducial_model import FiducialModel
from CHICTracking.Logic.core.registration import Registrar
from CHICTracking.Logic.tracking.pipeline import PipelineConfig

ROOT = Path(__file__).resolve().parents[1]


def run(*args) -> subprocess.CompletedProcess:
    return subprocess.run(chic_track(*map(str, args)), capture_output=True, text=True, timeout=120)


def commands(parser=None, prefix=()):
    """(command words, parser) of every command and action."""
    parser = parser or build_parser()
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield (*prefix, name), sub
                yield from commands(sub, (*prefix, name))


def test_every_option_says_its_default_and_what_its_value_is():
    missing = []
    for words, parser in commands():
        text = re.sub(r"\s+", "", parser.format_help())      # argparse wraps lines, also at hyphens
        for action in parser._actions:
            if not action.option_strings or action.nargs == 0 or action.default is None or action.default is False:
                continue
            forms = {str(action.default)} | ({f"{action.default:g}"} if isinstance(action.default, float) else set())
            if not any(re.sub(r"\s+", "", f) in text for f in forms):
                missing.append(f"{' '.join(words)} {action.option_strings[0]}: default {action.default!r} not shown")
        for action in parser._actions:
            # an untyped metavar is argparse's upper-cased option name: it says nothing a user reads
            if action.option_strings and action.nargs != 0 and not action.choices and action.metavar is None:
                missing.append(f"{' '.join(words)} {action.option_strings[0]}: no metavar")
    assert not missing, "\n".join(missing)


def test_serve_help_through_the_console_script():
    out = run("serve", "--help")
    assert out.returncode == 0
    text = " ".join(out.stdout.split())
    assert "--listen HOST:PORT" in text and "--robot HOST:PORT" in text
    assert "--log-level {debug,info,warning,error,critical}" in text
    assert "--max-rms-mm MM pose gate: RMS spot residual (mm, 0.3)" in text
    assert "--listen HOST:PORT (default: 127.0.0.1:18944)" in text
    assert "--duration S stop after" in text


def test_a_bogus_log_level_is_refused_by_every_command_that_takes_one(capsys):
    with_level = [words for words, parser in commands()
                  if any("--log-level" in a.option_strings for a in parser._actions)]
    assert {"serve", "dicom-serve", "demo", "robot-sim", "scanner-sim", "bench-net"} <= {w[0] for w in with_level}
    for words in with_level:
        required = ["--db", "x.sqlite"] if words == ("dicom-serve",) else []
        with pytest.raises(SystemExit) as exit_:
            build_parser().parse_args([*words, *required, "--log-level", "bogus"])
        assert exit_.value.code == 2, words
        assert "argument --log-level: invalid choice: 'bogus'" in capsys.readouterr().err, words
    out = run("dicom-serve", "--db", "x.sqlite", "--log-level", "bogus")     # as a user meets it
    assert out.returncode == 2 and "invalid choice: 'bogus'" in out.stderr


def test_a_command_group_without_its_action_prints_its_help():
    out = run("fiducial")
    assert out.returncode == 2
    assert out.stdout.startswith("usage: chic-track fiducial") and "check" in out.stdout
    bare = run()
    assert bare.returncode == 2 and "register" in bare.stdout and "dicom-serve" in bare.stdout


def test_fiducial_check_reads_as_a_report_and_json_stays_machine_form(capsys):
    out = run("fiducial", "check", "chic")
    assert out.returncode == 0
    text = out.stdout
    assert "{" not in text and "[" not in text                 # no Python dict or list printed
    assert "up to 63.4° from the frame's axis for a plane through its middle" in text
    assert "smallest spot separation over that range: 4.36 mm between two spot centres" in text
    assert "more than a tube diameter (3 mm): the spots stay apart" in text
    assert "180° turn about the line at 135°/315° in F's x-y plane" in text
    assert "R0 <-> R3" in text and "B2 stays" in text
    model = FiducialModel.load("zframe")
    zframe = "\n".join(report_lines(check_model(model).as_dict(model.names), model.tube_diameter_mm))
    assert "0.03 mm" in zframe and "less than a tube diameter (6 mm)" in zframe and "F's y axis" in zframe
    args = build_parser().parse_args(["fiducial", "check", "chic", "--json"])
    assert args.func(args) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["symmetries"][0]["tube_map"]["R0"] == "R3" and report["max_tilt_mid_deg"] == 63.4


def test_bench_quick_help_and_code_agree_on_the_harder_poses():
    quick = BenchOptions.quick()
    out = run("bench", "--help")
    assert f"{quick.harder} harder poses" in " ".join(out.stdout.split())
    # the harder set is split evenly over its conditions: what the help says is what runs
    assert quick.harder % len(HARDER_CONDITIONS) == 0
    import numpy as np
    counts = harder_conditions({"model": Registrar("chic")}, 2 * len(HARDER_CONDITIONS), np.random.default_rng(0))
    assert sum(c["model"]["n"] for c in counts.values()) == 2 * len(HARDER_CONDITIONS)


def test_serve_and_dicom_serve_share_one_set_of_gate_defaults():
    parser = build_parser()
    serve = parser.parse_args(["serve"])
    dicom = parser.parse_args(["dicom-serve", "--db", "x.sqlite"])
    gates = ("max_rms_mm", "min_spots", "max_step_mm", "max_step_deg", "max_image_age_ms", "continuity_s",
             "continuity_mm", "continuity_deg", "fiducial", "method", "no_crop", "max_target_error_mm",
             "target_fiducial", "target_ras")
    assert {g: getattr(dicom, g) for g in gates} == {g: getattr(serve, g) for g in gates}
    defaults = PipelineConfig()
    assert (serve.max_rms_mm, serve.max_step_mm, serve.max_step_deg) == (
        defaults.max_rms_residual_mm, defaults.max_translation_mm, defaults.max_rotation_deg)
    # every gate value README and the user docs show is that default
    readme = "\n".join(path.read_text() for path in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))])
    shown = {"--max-rms-mm": defaults.max_rms_residual_mm, "--max-step-mm": defaults.max_translation_mm,
             "--max-step-deg": defaults.max_rotation_deg, "--min-spots": defaults.min_spots,
             "--max-target-error-mm": defaults.max_target_error_mm}
    for option, value in shown.items():
        for found in re.findall(rf"{option} ([0-9.]+)", readme):
            assert float(found) == value, f"README shows {option} {found}, the default is {value}"


def test_the_target_point_options_reach_every_front_ends_pipeline():
    """`register`, `serve` and `dicom-serve` take the same target point options; the servers' reach
    their PipelineConfig (the point the precision is judged at, and its limit)."""
    from CHICTracking.Logic.cli.arguments import config_from_arguments
    from CHICTracking.Logic.core.target_error import PointFrame, TargetPoint
    parser = build_parser()
    for words in (["serve"], ["dicom-serve", "--db", "x.sqlite"]):
        tip = config_from_arguments(parser.parse_args([*words, "--target-fiducial", "0", "0", "80",
                                                       "--max-target-error-mm", "0.5"]))
        assert tip.target_point == TargetPoint((0.0, 0.0, 80.0), PointFrame.FIDUCIAL) and tip.max_target_error_mm == 0.5
        ras = config_from_arguments(parser.parse_args([*words, "--target-ras", "1", "2", "3"]))
        assert ras.target_point == TargetPoint((1.0, 2.0, 3.0), PointFrame.SCANNER)
        assert config_from_arguments(parser.parse_args(words)).target_point is None
    register = parser.parse_args(["register", "x.nrrd"])
    assert register.max_target_error_mm == PipelineConfig().max_target_error_mm and register.target_fiducial is None
    out = run("serve", "--max-target-error-mm", "-1", "--duration", "0.1")
    assert out.returncode == 2 and "max_target_error_mm -1.0 is not a positive length (mm)" in out.stderr
