"""Coverage-guided fuzzing of the parsers (atheris, libFuzzer). One target per input format:

    igtl   an OpenIGTLink byte stream: framing, header v1/v2, metadata, every type we decode
    dicom  a DICOM Part 10 file through the C-STORE intake and the `register` reader
    nrrd   an NRRD file through the `register` reader
    model  a fiducial model JSON file (`--fiducial FILE`)

    python Testing/fuzz/fuzz.py run TARGET [libFuzzer options] [CORPUS_DIR ...]
    python Testing/fuzz/fuzz.py check TARGET FILE ...      # replay inputs without the fuzzer
    python Testing/fuzz/fuzz.py minimize TARGET CRASH OUT  # the smallest input failing the same way
    python Testing/fuzz/fuzz.py make-corpus [TARGET ...]   # write the seeds to corpus/<target>/

Each target module (`target_<name>.py`) defines `check(data)`, which returns for every allowed
outcome and raises for anything else (its docstring says what is allowed), `seeds()`, made with
the project's own encoders and simulators, and optionally `mutate(data, max_size, seed)`, a
structure-aware mutation libFuzzer alternates with its own byte mutations. `run` instruments for
coverage the library parser below ours as it is imported, then every function and method of our
modules listed here (function by function: their numba kernels must stay plain Python for numba).
Unless given, `run` passes -max_len (per target), -rss_limit_mb=2048 (an input that makes the
process grow past it is a crash) and -timeout=10 (an input that takes longer is a crash).
`Testing/fuzz/run.sh` runs the campaign; `Testing/test_fuzz_smoke.py` a short run of each in CI.
"""
from __future__ import annotations

import importlib
import logging
import os
import shlex
import sys
import tempfile
import types
from dataclasses import dataclass
from pathlib import Path

HERE = Path(__file__).resolve().parent


@dataclass(frozen=True)
class Target:
    libraries: tuple      # third-party packages, instrumented as they are imported
    modules: tuple        # our modules, instrumented function by function once imported
    max_len: int          # libFuzzer's -max_len (bytes)


TARGETS = {
    "igtl": Target(("pyigtl",), ("CHICTracking.Logic.igtl.messages",), 65536),
    "dicom": Target(("pydicom",), ("CHICTracking.Logic.dicom.intake", "CHICTracking.Logic.core.dicom_io",
                                   "CHICTracking.Logic.core.image_scan", "CHICTracking.Logic.core.images",
                                   "CHICTracking.Logic.core.limits"), 16384),
    "nrrd": Target(("nrrd",), ("CHICTracking.Logic.core.nrrd_io", "CHICTracking.Logic.core.image_scan",
                               "CHICTracking.Logic.core.images", "CHICTracking.Logic.core.limits"), 8192),
    "model": Target((), ("CHICTracking.Logic.core.fiducial_model",), 8192),
}


def load(name: str, instrumented: bool = False):
    """The target module `target_<name>`, with its parsers instrumented for coverage if asked."""
    if name not in TARGETS:
        raise SystemExit(f"unknown target {name!r}; targets: {', '.join(TARGETS)}")
    if str(HERE) not in sys.path:
        sys.path.insert(0, str(HERE))
    if not instrumented:
        return importlib.import_module(f"target_{name}")
    import atheris
    if TARGETS[name].libraries:
        with atheris.instrument_imports(include=list(TARGETS[name].libraries)):
            for library in TARGETS[name].libraries:
                importlib.import_module(library)
    module = importlib.import_module(f"target_{name}")
    for module_name in TARGETS[name].modules:
        _instrument_functions(atheris, sys.modules[module_name])
    return module


def _instrument_functions(atheris, module) -> None:
    """Instrument the plain functions and methods defined in `module` (numba dispatchers are not
    functions, so they are left alone)."""
    def defined_here(obj):
        return getattr(obj, "__module__", None) == module.__name__

    for obj in list(vars(module).values()):
        if isinstance(obj, type) and defined_here(obj):
            for attr in vars(obj).values():
                attr = attr.fget if isinstance(attr, property) else getattr(attr, "__func__", attr)
                if isinstance(attr, types.FunctionType):
                    atheris.instrument_func(attr)
        elif isinstance(obj, types.FunctionType) and defined_here(obj):
            atheris.instrument_func(obj)


def run(name: str, options: list) -> None:
    import atheris

    # a refusal is logged at WARNING: once per input would be most of what a campaign prints
    logging.disable(logging.CRITICAL)
    module = load(name, instrumented=True)
    defaults = {"-max_len": str(TARGETS[name].max_len), "-rss_limit_mb": "2048", "-timeout": "10"}
    given = {o.split("=", 1)[0] for o in options}
    argv = [str(_launcher(name))] + [f"{k}={v}" for k, v in defaults.items() if k not in given] + options
    extra = {"custom_mutator": module.mutate} if hasattr(module, "mutate") else {}
    atheris.Setup(argv, module.check, **extra)
    atheris.Fuzz()


def _launcher(name: str) -> Path:
    """An executable that runs this target: libFuzzer starts its argv[0] again for -fork, -merge
    and -minimize_crash, and this script's argv[0] alone does not say which target."""
    path = Path(tempfile.gettempdir()) / f"chic-fuzz-{name}-{os.getuid()}"
    path.write_text(f"#!/bin/sh\nexec {shlex.quote(sys.executable)} {shlex.quote(str(HERE / 'fuzz.py'))} "
                    f"run {name} \"$@\"\n")
    path.chmod(0o755)
    return path


def make_corpus(names) -> None:
    for name in names:
        folder = HERE / "corpus" / name
        folder.mkdir(parents=True, exist_ok=True)
        for seed_name, data in load(name).seeds().items():
            (folder / seed_name).write_bytes(data)
            print(f"{folder / seed_name}: {len(data)} bytes")


def _failure(module, data: bytes):
    """(exception type, the line of the target that raised it) of `check(data)`, None if it passes."""
    try:
        module.check(data)
    except Exception as exc:  # what a crash is: anything check lets through
        tb = exc.__traceback__
        while tb.tb_next is not None:
            tb = tb.tb_next
        return type(exc).__name__, tb.tb_frame.f_code.co_filename, tb.tb_lineno
    return None


def minimize(name: str, crash: Path, out: Path) -> None:
    """Remove chunks of bytes (halving their size down to one byte) while the input still fails
    with the same exception at the same line, as libFuzzer's -minimize_crash would (which needs
    to re-run the fuzzer's own command line)."""
    module = load(name)
    data = crash.read_bytes()
    failure = _failure(module, data)
    if failure is None:
        raise SystemExit(f"{crash}: passes; nothing to minimise")
    chunk = max(len(data) // 2, 1)
    while chunk >= 1:
        start, changed = 0, False
        while start < len(data):
            candidate = data[:start] + data[start + chunk:]
            if candidate and _failure(module, candidate) == failure:
                data, changed = candidate, True
            else:
                start += chunk
        if not changed:
            chunk //= 2
    out.write_bytes(data)
    print(f"{out}: {len(data)} bytes, fails as {failure[0]} at {Path(failure[1]).name}:{failure[2]}")


def main(argv) -> None:
    if len(argv) >= 2 and argv[0] == "run":
        run(argv[1], argv[2:])
    elif len(argv) >= 3 and argv[0] == "check":
        module = load(argv[1])
        for path in argv[2:]:
            module.check(Path(path).read_bytes())
            print(f"{path}: ok")
    elif len(argv) == 4 and argv[0] == "minimize":
        minimize(argv[1], Path(argv[2]), Path(argv[3]))
    elif argv and argv[0] == "make-corpus":
        make_corpus(argv[1:] or list(TARGETS))
    else:
        raise SystemExit(__doc__)


if __name__ == "__main__":
    main(sys.argv[1:])
