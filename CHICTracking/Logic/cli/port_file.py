"""`--port-file PATH` of the commands that listen (`serve`, `dicom-serve`, `robot-sim`): the ports
they bound, for a script or a test that starts them on port 0 and needs to know where they are.

Once every socket of the command listens, it writes one JSON object to PATH, e.g.
``{"dicom": 41234, "igtl": 41235, "web": 41236}``, with a key for each server it runs:

    igtl    the OpenIGTLink port (`serve`, `dicom-serve --igtl-listen`, `robot-sim`)
    dicom   the DICOM port (`dicom-serve`)
    web     the supervision page's port (`--web`)

The object is written to a temporary file in PATH's folder, then renamed to PATH, so a reader
never sees part of it; the command removes PATH when it stops.
"""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

KEYS = {"igtl": "its OpenIGTLink port", "dicom": "its DICOM port", "web": "the supervision page's port"}


def add_port_file_argument(parser, keys) -> None:
    """`--port-file PATH` for a command whose servers are `keys` (names of KEYS)."""
    described = "; ".join(f'"{key}": {KEYS[key]}' for key in keys)
    parser.add_argument("--port-file", type=Path, metavar="PATH",
                        help=f"once listening, write the bound ports to PATH as one JSON object ({described}; "
                             "a key only for a server that runs), atomically (a temporary file, then renamed); "
                             "removed on exit. For scripts that listen on port 0")


def write_port_file(path: Path, ports: dict[str, int]) -> None:
    """Write `ports` (KEYS -> port) to `path` as JSON, atomically; OSError when it cannot."""
    path = Path(path)
    fd, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as out:
            json.dump(ports, out, sort_keys=True)
            out.write("\n")
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def remove_port_file(path: Path) -> None:
    """The command stops: its ports are no longer where the file says."""
    Path(path).unlink(missing_ok=True)
