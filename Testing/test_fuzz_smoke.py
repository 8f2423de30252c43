"""The fuzzing campaign in CI (Testing/fuzz/): every input a campaign found crashing still passes,
and each target survives a short coverage-guided run from its seed corpus.

`Testing/fuzz/run.sh` is the campaign itself (10^5 executions and more per target); this is its
smoke run, about 10 s per target (40 s of the CI run for the four, plus their start-up). Each runs
in its own process: the targets trace memory, write temporary stores and are instrumented for
coverage.
"""
import subprocess
import sys
from pathlib import Path

import pytest

FUZZ = Path(__file__).with_name("fuzz")
TARGETS = ["igtl", "dicom", "nrrd", "model"]
SMOKE_SECONDS = 10

pytest.importorskip("atheris", reason="atheris has wheels for x86_64 Linux only")


def fuzz(*args, timeout):
    return subprocess.run([sys.executable, str(FUZZ / "fuzz.py"), *args], capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.parametrize("target", TARGETS)
def test_every_crash_found_stays_fixed(target):
    inputs = sorted((FUZZ / "regressions" / target).iterdir())
    assert inputs, f"no regression inputs for {target}"
    run = fuzz("check", target, *map(str, inputs), timeout=120)
    assert run.returncode == 0, run.stderr[-3000:]
    assert run.stdout.count(": ok") == len(inputs)


@pytest.mark.parametrize("target", TARGETS)
def test_short_fuzzing_run_finds_no_crash(target, tmp_path):
    run = fuzz("run", target, f"-max_total_time={SMOKE_SECONDS}", f"-artifact_prefix={tmp_path}/",
               str(tmp_path), str(FUZZ / "corpus" / target), timeout=SMOKE_SECONDS + 120)
    crashes = list(tmp_path.glob("crash-*")) + list(tmp_path.glob("oom-*")) + list(tmp_path.glob("timeout-*"))
    assert run.returncode == 0 and not crashes, run.stderr[-3000:]
    done = [line for line in run.stderr.splitlines() if "DONE" in line]
    assert done, run.stderr[-3000:]
