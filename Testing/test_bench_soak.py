"""`chic-track bench-soak` in CI: a short version of the serve soak (the full one is 10 minutes;
docs/benchmarks.md "Reliability"), with the robot dropped and hung within it, and a small dicom-memory run
(six 1024 x 1024 images, a 16 MiB budget; the full one is twelve of 8192 x 8192 in 1 GiB). The
dicom-serve half (SIGKILL and restart under storescu load) is test_dicom_kill9's scenario and is
not repeated here."""
import json
import subprocess

import pytest
from support import chic_track

from CHICTracking.Logic.bench.dicom_intake import dcmtk_tool


def test_short_soak_loses_nothing_and_skips_no_gate(tmp_path):
    report_path = tmp_path / "soak.json"
    run = subprocess.run(chic_track("bench-soak", "--parts", "serve", "--duration", "6", "--robot-period", "2.5",
                                    "--robot-hang", "1", "--json", str(report_path)),
                         capture_output=True, text=True, timeout=180)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    report = json.loads(report_path.read_text())["serve"]
    assert report["images_sent"] >= 150 and report["unanswered"] == 0 and report["answered_twice"] == 0
    assert report["lost"] == 0 and report["readers_disconnected"] == 0
    assert report["gate_violations"] == [] and report["crashes"] == []
    robot = report["robot"]
    assert robot["drops"] >= 1 and robot["hangs"] >= 1 and robot["received"] > 0
    assert report["statuses"].get("NOT_FOUND", 0) > 0        # the blank images were refused
    assert len(report["clients"]) == 8


@pytest.mark.skipif(not dcmtk_tool("storescu"), reason="dcmtk storescu not installed")
def test_dicom_memory_soak_keeps_to_its_bound_and_loses_nothing(tmp_path):
    report_path = tmp_path / "soak.json"
    run = subprocess.run(chic_track("bench-soak", "--parts", "dicom-memory", "--memory-images", "6", "--memory-size",
                                    "1024", "--memory-senders", "3", "--memory-budget-mb", "16",
                                    "--json", str(report_path)), capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    report = json.loads(report_path.read_text())["dicom-memory"]
    assert report["ok"] and report["acknowledged"] + report["refused"] == 6
    assert report["stored"] == report["acknowledged"] == report["tracked"]
    assert report["rss_mib"]["peak"] <= report["bound_mib"]
