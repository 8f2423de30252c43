"""`chic-track`: the command-line entry point. Each command group lives in its own module, which
defines ``add_subcommand(subparsers)`` registering its parsers with ``func(args) -> exit code``.
Exit codes: 0 success, 1 some slices refused or inputs unreadable, 2 usage error or no usable input."""
from __future__ import annotations

import argparse
import functools
import importlib
import importlib.metadata
import os
import sys

from ..core.errors import CHICTrackingError

COMMAND_MODULES = ["register", "simulate", "fiducial", "bench", "network", "dicom"]


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Every option's help ends with its default, unless the help already speaks of its default
    or there is none to say (no default, a flag that is off)."""

    def _get_help_string(self, action):
        if action.default is None or action.default is False or "default" in (action.help or "").lower():
            return action.help
        return super()._get_help_string(action)


@functools.cache
def version_text() -> str:
    """What ``--version`` prints: the installed package's version and the Python that runs it."""
    try:
        version = importlib.metadata.version("chictracking")
    except importlib.metadata.PackageNotFoundError:   # run from a source tree that was never installed
        version = "(not installed)"
    return f"chic-track {version} (Python {sys.version.split()[0]})"


class Parser(argparse.ArgumentParser):
    """The parser of `chic-track` and, through ``add_subparsers``, of every subcommand: defaults
    in the help; ``--version`` on every command; a command group given without its action prints
    its help."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)
        if self.add_help:   # not on the option-only parents a command borrows from
            self.add_argument("--version", action="version", version=version_text(),
                              help="print the version and exit")

    def add_subparsers(self, **kwargs):
        # Not required for argparse: the group's own help is the answer to a bare group command.
        kwargs.setdefault("metavar", "ACTION")
        sub = super().add_subparsers(**{**kwargs, "required": False})
        self.set_defaults(func=self.print_group_help)
        return sub

    def print_group_help(self, args) -> int:
        self.print_help()
        return 2


# What an option's value is, where its name alone does not say (the unit suffixes _mm, _deg, _ms
# and _s do; a count is N).
METAVARS = {"db": "PATH", "out": "PATH", "store": "DIR", "watch": "DIR", "reslice": "VOLUME",
            "fiducial": "chic|zframe|FILE", "session": "ID", "device": "NAME", "aet": "AET",
            "rate": "HZ", "rates": "HZ", "duration": "S", "seconds": "S", "period": "S",
            "depth": "MM", "step": "MM", "pixel": "MM", "slab": "MM",
            "elevation": "DEG", "direction": "DEG", "twist": "DEG",
            "speed": "FACTOR", "missing": "TUBE", "gain_error": "FRACTION", "sigma": "SIGMA"}
UNITS = {"_mm": "MM", "_deg": "DEG", "_ms": "MS", "_s": "S"}


def describe_options(parser: argparse.ArgumentParser) -> None:
    """Give every option of ``parser`` and its subcommands a metavar that says what its value is,
    and a help line that shows its default even where the option has no help text."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                describe_options(sub)
            continue
        if not action.option_strings or action.nargs == 0:
            continue
        if action.metavar is None and not action.choices:
            unit = next((m for suffix, m in UNITS.items() if action.dest.endswith(suffix)), None)
            action.metavar = METAVARS.get(action.dest) or unit or ("N" if action.type is int else None)
        if action.help is None and not (action.default is None or action.default is False
                                        or action.default is argparse.SUPPRESS):
            action.help = "(default: %(default)s)"


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="chic-track", description="Single-slice 6-DOF tracking of MRI fiducial frames")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(f"{__package__}.{name}").add_subcommand(sub)
    describe_options(parser)
    return parser


class OutputError(CHICTrackingError):
    """Standard output cannot take what a command writes: a closed pipe (`| head -1`), a full disk."""


class _GuardedOutput:
    """sys.stdout as the commands see it: a failed write or flush raises OutputError, which
    ``main`` turns into one line on stderr, however deep in a command the print was."""

    def __init__(self, stream):
        self._stream = stream

    def write(self, text):
        try:
            return self._stream.write(text)
        except OSError as exc:
            raise OutputError(exc) from exc

    def flush(self):
        try:
            self._stream.flush()
        except OSError as exc:
            raise OutputError(exc) from exc

    def __getattr__(self, name):
        return getattr(self._stream, name)


def main(argv=None) -> int:
    if sys.stdout is None:     # started with stdout closed (`>&-`): nothing it prints would be seen
        print("chic-track: standard output is closed", file=sys.stderr)
        return 2
    real_stdout = sys.stdout
    sys.stdout = _GuardedOutput(real_stdout)
    try:
        parser = build_parser()
        try:
            args = parser.parse_args(argv)
        except SystemExit as exc:
            return int(exc.code or 0)
        code = int(args.func(args) or 0)
        sys.stdout.flush()
        return code
    except OutputError as exc:
        cause = exc.__cause__
        why = ("its reader has gone (broken pipe)" if isinstance(cause, BrokenPipeError)
               else (getattr(cause, "strerror", None) or str(cause)).lower())   # raised from an OSError
        print(f"chic-track: cannot write to standard output: {why}; stopped", file=sys.stderr)
        # What is still buffered would fail again when Python flushes stdout at exit.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, real_stdout.fileno())
        os.close(devnull)
        return 1
    finally:
        sys.stdout = real_stdout


if __name__ == "__main__":
    sys.exit(main())
