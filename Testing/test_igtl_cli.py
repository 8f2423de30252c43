"""The networked subcommands as a user runs them: `chic-track demo`, and serve / scanner-sim /
robot-sim as three separate processes of the installed `chic-track` console script on loopback."""
import argparse
import re
import socket
import subprocess

import numpy as np
import pytest
from support import chic_listening, chic_track, stop
from support.peers import Peer

from CHICTracking.Logic.cli.main import main


@pytest.mark.parametrize("protocol", ["plain", "brp"])
def test_demo_converges(protocol, capsys):
    # BRP: the robot travels to its targeting position first (1 s in the demo), then NPOS correct it
    duration = {"plain": "3", "brp": "10"}[protocol]
    assert main(["demo", "--protocol", protocol, "--duration", duration, "--rate", "5"]) == 0
    out = capsys.readouterr().out
    assert "summary:" in out
    start = re.search(r"start ([0-9.]+) mm / ([0-9.]+) deg", out)
    end = re.search(r"end ([0-9.]+) mm / ([0-9.]+) deg", out)
    assert (float(start.group(1)), float(start.group(2))) == (3.0, 2.0)
    # Converged: within ~3x what remains after a step (the robot's 0.05 mm / 0.05 deg motion noise
    # on top of the pose's own error, median 0.03 mm / 0.14 deg in the demo's summary).
    assert float(end.group(1)) < 0.5 and float(end.group(2)) < 0.5
    if protocol == "brp":
        assert "MOVE_TO_TARGET" in out


def test_three_processes_closed_loop():
    """robot-sim, serve and scanner-sim as three processes, each bound to a port it chose (0):
    the robot converges onto the target in distance and angle."""
    from CHICTracking.Logic.core.simulate import standard_geometry
    from CHICTracking.Logic.core.transforms import pose_difference
    from CHICTracking.Logic.sim.demo import demo_poses

    # robot-sim and serve run until SIGTERM once scanner-sim is done: a fixed duration would race a
    # slow start of scanner-sim on a loaded machine.
    piped = dict(stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    robot, robot_ports = chic_listening("robot-sim", "--listen", "127.0.0.1:0", **piped)
    robot_port = robot_ports["igtl"]
    serve, serve_ports = chic_listening("serve", "--listen", "127.0.0.1:0", "--robot", f"127.0.0.1:{robot_port}",
                                        **piped)
    watcher = Peer(serve_ports["igtl"])   # sends no image: hears every image's verdict
    try:
        scanner = subprocess.run(chic_track("scanner-sim", "--connect", f"127.0.0.1:{serve_ports['igtl']}",
                                            "--follow-robot", f"127.0.0.1:{robot_port}", "--rate", "5",
                                            "--duration", "2.5", "--target"),
                                 capture_output=True, text=True, timeout=120)
        assert scanner.returncode == 0, scanner.stderr
        sent = int(re.search(r"sent (\d+) images", scanner.stdout).group(1))
        watcher.wait("CHICStatus", count=sent)   # serve has answered the last one
    finally:
        watcher.close()
        serve_out, serve_err = stop(serve)
        robot_out, robot_err = stop(robot)
    assert serve.returncode == 0, serve_err
    assert robot.returncode == 0, robot_err
    line = next(line for line in serve_out.splitlines() if line.startswith("images "))
    stats = {name: int(n) for name, n in (item.rsplit(" ", 1) for item in line.split("; ")[0].split(", "))}
    # every image arrived and was tracked or, as newer ones came while one was tracked, skipped
    # (how many depends on the machine); the robot got corrections
    assert sent >= 10 and stats["images"] == sent and stats["tracked"] + stats["skipped"] == sent, serve_out
    assert stats["tracked"] >= 2 and stats["to robot"] >= 1, serve_out
    final = np.array([float(v) for v in re.findall(r"-?\d+\.?\d*", robot_out.split("final pose:", 1)[1])]).reshape(4, 4)
    # The scanner's target is the demo's; the robot starts 3 mm / 2 deg from it.
    left = pose_difference(demo_poses(standard_geometry()).target, final)
    assert left.distance_mm < 0.5 and left.angle_deg < 0.5, left


def test_serve_bad_address_and_fiducial_are_usage_errors(capsys):
    assert main(["serve", "--listen", "localhost:notaport"]) == 2
    assert main(["serve", "--listen", "127.0.0.1:0", "--fiducial", "no-such-model", "--duration", "0"]) == 2
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    try:
        assert main(["serve", "--listen", f"127.0.0.1:{busy.getsockname()[1]}", "--duration", "0"]) == 2
    finally:
        busy.close()


def test_a_port_file_that_cannot_be_written_is_a_one_line_error(tmp_path, capsys):
    """--port-file in a folder that is not there: the command listened, says why it cannot tell
    where, stops and exits 2 (a script waiting for the file would wait for ever)."""
    missing = tmp_path / "no-such-folder" / "ports.json"
    capsys.readouterr()
    assert main(["robot-sim", "--listen", "127.0.0.1:0", "--port-file", str(missing), "--duration", "0"]) == 2
    assert capsys.readouterr().err.splitlines() == [
        f"chic-track robot-sim: cannot write --port-file {missing}: No such file or directory"]
    assert list(tmp_path.iterdir()) == []


def _address_options():
    """{(command, option): the type= of every option whose metavar is HOST:PORT}."""
    from CHICTracking.Logic.cli.main import build_parser
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return {(command, action.option_strings[-1]): action.type for command, parser in sub.choices.items()
            for action in parser._actions if action.metavar == "HOST:PORT"}


def test_one_address_parser_for_every_command():
    from CHICTracking.Logic.cli.arguments import Address, parse_address
    assert parse_address("18944") == Address("127.0.0.1", 18944)
    assert parse_address("0.0.0.0:11112") == Address("0.0.0.0", 11112)
    assert parse_address("[::1]:104") == Address("::1", 104)
    assert parse_address(":0") == Address("127.0.0.1", 0)
    for bad in ("host:port", "127.0.0.1:65536", "-1", ""):
        with pytest.raises(argparse.ArgumentTypeError):
            parse_address(bad)
    options = _address_options()
    assert {("serve", "--listen"), ("serve", "--robot"), ("dicom-serve", "--listen"), ("dicom-serve", "--igtl-listen"),
            ("dicom-serve", "--robot"), ("replay", "--to"), ("scanner-sim", "--connect"),
            ("scanner-sim", "--follow-robot"), ("robot-sim", "--listen")} <= set(options)
    assert all(parse is parse_address for parse in options.values()), options


def test_dicom_serve_takes_a_bare_port_as_serve_does(tmp_path, capsys):
    assert main(["dicom-serve", "--db", str(tmp_path / "t.sqlite"), "--listen", "notaport"]) == 2
    assert "--listen: not HOST:PORT" in capsys.readouterr().err
    server, ports = chic_listening("dicom-serve", "--db", str(tmp_path / "t.sqlite"), "--listen", "0",
                                   "--log-level", "warning", stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    out, err = stop(server)
    assert server.returncode == 0, err
    assert out.startswith(f"dicom-serve listening on 127.0.0.1:{ports['dicom']} "), out
