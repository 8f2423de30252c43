"""`chic-track` commands as subprocesses: the console script a user runs, where a command that
listens on port 0 got its ports (`--port-file`, read here rather than parsed from its banner), and
an orderly stop."""
import itertools
import json
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# A command's start on a loaded machine: Python, numba's cache, pynetdicom, uvicorn.
START_S = 120.0
# SIGTERM to exit: the servers stop in order (queues flushed, a DICOM drain, the database closed).
STOP_S = 60.0

_PORT_FILES = tempfile.TemporaryDirectory(prefix="chic-ports-")
_numbers = itertools.count()


def chic_track(*args) -> list:
    """A `chic-track` command line as a user types it: the console script the install put beside
    this Python (not `python -m`, which would bypass the entry point)."""
    script = Path(sys.executable).with_name("chic-track")
    assert script.exists(), f"{script}: the package is not installed (pip install -e .)"
    return [str(script), *args]


def new_port_file() -> Path:
    """A path no command has written yet, for its --port-file."""
    return Path(_PORT_FILES.name) / f"ports-{next(_numbers)}.json"


def ports_of(proc, port_file, timeout: float = START_S, log=None) -> dict:
    """The ports `proc`, a command started with ``--port-file port_file``, listens on: the JSON it
    writes there once listening ({"igtl": ..., "dicom": ..., "web": ...}). If the process ends
    first -- it could not listen, an option was wrong -- AssertionError at once with what it
    printed on stderr (or the tail of the file `log`, where its stderr went), not a wait until
    `timeout`; after `timeout` s without the file, it is killed and the same error says so."""
    end = time.monotonic() + timeout
    while True:
        try:
            return json.loads(Path(port_file).read_text())
        except FileNotFoundError:   # not yet written (or removed again by a command that stopped)
            pass
        if proc.poll() is not None:
            raise AssertionError(f"{_name(proc)} exited with {proc.returncode} without listening:\n{_said(proc, log)}")
        if time.monotonic() > end:
            proc.kill()
            raise AssertionError(f"{_name(proc)} not listening after {timeout:.0f} s:\n{_said(proc, log)}")
        time.sleep(0.02)


def chic_listening(*args, log=None, timeout: float = START_S, **popen):
    """Start ``chic-track *args --port-file ...`` (`popen`: subprocess.Popen's arguments) and wait
    until it listens: (process, its ports as `ports_of` reads them)."""
    port_file = new_port_file()
    proc = subprocess.Popen(chic_track(*args, "--port-file", str(port_file)), **popen)
    try:
        return proc, ports_of(proc, port_file, timeout, log)
    except BaseException:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        raise


def stop(proc, sig=signal.SIGTERM, timeout: float = STOP_S):
    """Send `sig` (unless it has ended) and wait for the exit: (stdout, stderr) as far as they were
    piped ("" otherwise). A process still running after `timeout` s is killed and the test fails."""
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        raise AssertionError(f"{_name(proc)} still running {timeout:.0f} s after {sig.name}; stderr:\n"
                             f"{_text(err)[-3000:]}") from None
    return out or "", err or ""


def _name(proc) -> str:
    args = proc.args if isinstance(proc.args, (list, tuple)) else [proc.args]
    return " ".join(Path(str(args[0])).name if k == 0 else str(a) for k, a in enumerate(args[:2]))


def _said(proc, log) -> str:
    if log is not None:
        return Path(log).read_text()[-3000:] if Path(log).exists() else f"(no {log})"
    if proc.stderr is None and proc.stdout is None:
        return "(its output was not captured)"
    try:
        out, err = proc.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        return "(it did not end)"
    return (_text(err) + _text(out))[-3000:]


def _text(data) -> str:
    return data.decode(errors="replace") if isinstance(data, bytes) else (data or "")
