"""`chic-track simulate` as a new user meets it, and `--version` on every command: each simulated
series is described after its options (two series simulated differently are listed apart), the
truth JSON goes beside the DICOM folder (or to --truth), so dcmtk's storescu can be given the whole
folder (+sd) and stores every file of it."""
import json
import subprocess

import pytest
from support import chic_track

from CHICTracking.Logic.bench.dicom_intake import dcmtk_tool
from CHICTracking.Logic.cli.main import build_parser, main, version_text
from CHICTracking.Logic.dicom.server import DicomServer


def run(*args) -> subprocess.CompletedProcess:
    return subprocess.run(chic_track(*map(str, args)), capture_output=True, text=True, timeout=300)


def test_two_series_simulated_differently_are_named_apart_and_their_truth_is_beside_them(tmp_path):
    a, b = tmp_path / "series" / "a", tmp_path / "series" / "b"
    assert main(["simulate", "--out", str(a), "--slices", "2", "--elevation", "20", "--direction", "30",
                 "--twist", "10"]) == 0
    assert main(["simulate", "--out", str(b), "--slices", "2", "--sigma", "80", "--seed", "3"]) == 0
    # only DICOM in the folders; the truth beside each
    assert sorted(p.name for p in a.iterdir()) == ["slice_0001.dcm", "slice_0002.dcm"]
    truth = json.loads((tmp_path / "series" / "a.truth.json").read_text())
    assert len(truth) == 2 and truth[0]["thesis"]["elevation_deg"] == pytest.approx(20)
    assert (tmp_path / "series" / "b.truth.json").exists()

    # one folder holding a slice of each: `register` names each series by its description
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    (mixed / "a.dcm").write_bytes((a / "slice_0001.dcm").read_bytes())
    (mixed / "b.dcm").write_bytes((b / "slice_0001.dcm").read_bytes())
    out = run("register", mixed)
    assert out.returncode == 0, out.stderr
    lines = sorted(out.stdout.splitlines())
    assert lines[0].startswith(f'{mixed / "a.dcm"} [series 1 "CHIC sim el 20 dir 30 tw 10"]: ok'), lines
    assert lines[1].startswith(f'{mixed / "b.dcm"} [series 1 "CHIC sim el 0 dir 0 tw 0 sigma 80 seed 3"]: ok'), lines


def test_truth_goes_where_it_is_told(tmp_path):
    truth = tmp_path / "elsewhere" / "poses.json"
    out = run("simulate", "--out", tmp_path / "dicom", "--truth", truth)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == f"wrote 1 slice(s) to {tmp_path / 'dicom'} and truth to {truth}"
    assert len(json.loads(truth.read_text())) == 1
    assert [p.name for p in (tmp_path / "dicom").iterdir()] == ["slice_0001.dcm"]


@pytest.mark.skipif(not dcmtk_tool("storescu"), reason="dcmtk storescu not installed")
def test_storescu_sends_a_whole_simulated_folder(tmp_path):
    folder = tmp_path / "series"
    assert main(["simulate", "--out", str(folder), "--slices", "3"]) == 0
    server = DicomServer(tmp_path / "t.sqlite", host="127.0.0.1", port=0)
    port = server.start()
    try:
        sent = subprocess.run([dcmtk_tool("storescu"), "-aec", "CHICTRACK", "127.0.0.1", str(port), "+sd", str(folder)],
                              capture_output=True, text=True, timeout=120)
        assert server.worker.wait_idle(60)
    finally:
        server.stop(drain_s=0)
    assert sent.returncode == 0 and "Bad DICOM file" not in sent.stderr, sent.stderr
    assert server.worker.submitted == 3


def commands(parser=None, prefix=()):
    import argparse
    parser = parser or build_parser()
    yield prefix, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from commands(sub, (*prefix, name))


def test_every_command_says_its_version(capsys):
    words = [w for w, _ in commands()]
    assert len(words) >= 19   # chic-track and every command and action
    for command in words:
        assert main([*command, "--version"]) == 0, command
        assert capsys.readouterr().out == version_text() + "\n", command
    out = run("dicom-serve", "--version")   # as a user types it: before the required --db is missed
    assert out.returncode == 0 and out.stdout.startswith("chic-track 0.1.0 (Python 3."), out.stdout + out.stderr
