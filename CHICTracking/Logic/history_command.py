"""`chic-track history`: export the poses and errors of a tracking database.

    chic-track history --db PATH [--session ID | --all] [--csv | --json]

One record per received image, in received order (``tracking_db.history_rows``):
``sop_instance_uid``, ``series_instance_uid``, ``frame``, ``received``, ``acquisition_time``,
``ok`` (null while not tracked yet), ``error``, ``matrix`` (FiducialToScanner, row-major 4x4, mm),
the quality fields of ``register --json`` (``spots``, ``rms_residual_mm``, ``depth_mm``,
``centre_mm``, ``elevation_deg``, ``direction_deg``, ``twist_deg``, ``method``, ``fiducial``), the
``crop`` tracked in (pixel bounds i0, i1, j0, j1, or null) and ``latency_ms`` (receipt → result
committed).  ``--json`` (default): one JSON object per line.  ``--csv``: a header row, the matrix
flattened to ``m00..m33`` and ``centre_mm`` to ``centre_x_mm``/``centre_y_mm``.
Exit 0; 2 when the database cannot be opened or the session does not exist.
"""

from __future__ import annotations

import csv
import json
import sys

from CHICTracking.Logic.tracking_db import HISTORY_FIELDS, DatabaseError, connect_readonly, history_rows

_CSV_MATRIX = [f"m{r}{c}" for r in range(4) for c in range(4)]


def csv_columns() -> list[str]:
    cols = []
    for name in HISTORY_FIELDS:
        if name == "matrix":
            cols += _CSV_MATRIX
        elif name == "centre_mm":
            cols += ["centre_x_mm", "centre_y_mm"]
        elif name == "crop":
            cols += ["crop_i0", "crop_i1", "crop_j0", "crop_j1"]
        else:
            cols.append(name)
    return cols


def csv_record(row: dict) -> dict:
    out = {k: v for k, v in row.items() if k not in ("matrix", "centre_mm", "crop")}
    matrix = row.get("matrix")
    for n, name in enumerate(_CSV_MATRIX):
        out[name] = matrix[n // 4][n % 4] if matrix else None
    centre = row.get("centre_mm") or (None, None)
    out["centre_x_mm"], out["centre_y_mm"] = centre
    crop = row.get("crop") or (None, None, None, None)
    out["crop_i0"], out["crop_i1"], out["crop_j0"], out["crop_j1"] = crop
    return out


def add_subcommand(subparsers) -> None:
    p = subparsers.add_parser("history", help="export poses and errors from a tracking database",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("--db", required=True, help="tracking database written by dicom-serve")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--session", type=int, help="session id (default: the latest)")
    which.add_argument("--all", action="store_true", help="every session")
    fmt = p.add_mutually_exclusive_group()
    fmt.add_argument("--csv", action="store_true", help="CSV with a header row")
    fmt.add_argument("--json", action="store_true", help="one JSON object per line (default)")
    p.set_defaults(func=run)


def run(args, out=None) -> int:
    out = out or sys.stdout
    try:
        conn = connect_readonly(args.db)
    except DatabaseError as exc:
        print(f"chic-track history: {exc}", file=sys.stderr)
        return 2
    try:
        if args.session is not None and not conn.execute(
                "SELECT 1 FROM sessions WHERE id=?", (args.session,)).fetchone():
            print(f"chic-track history: no session {args.session} in {args.db}", file=sys.stderr)
            return 2
        rows = history_rows(conn, args.session, all_sessions=args.all)
    finally:
        conn.close()
    if args.csv:
        writer = csv.DictWriter(out, fieldnames=csv_columns(), lineterminator="\n")
        writer.writeheader()
        for row in rows:
            writer.writerow(csv_record(row))
    else:
        for row in rows:
            out.write(json.dumps(row) + "\n")
    return 0
