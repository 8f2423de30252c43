"""`chic-track replay`: stream a stored session back out as OpenIGTLink IMAGE messages.

    chic-track replay --db PATH [--session ID] [--to HOST:PORT] [--speed X] [--device NAME] [--poses]

Each image of the session (received order; every frame of a multi-frame instance) is read back from
its stored file and sent as a one-slice IMAGE (``igtl.messages.image_message_from_slice``: RAS,
the corner-to-centre origin conversion is that module's) to an OpenIGTLink server — Slicer's
OpenIGTLinkIF or `chic-track serve`, which then tracks it as if it were live.  The message
timestamp is the image's original acquisition time (its receipt time when it has none), so a
server's image-age gate keeps replayed images away from a robot.

``--speed X`` keeps the original spacing between images divided by X (1 = real time, 0 = as fast
as the connection takes them).  ``--poses`` also sends the stored ``FiducialToScanner`` TRANSFORM
after each image that had an accepted pose, so Slicer shows what was tracked at the time.
Sending waits while more than ``MAX_IN_FLIGHT`` messages are queued, so nothing is dropped by the
client's send queue.  Exit 0 when every image was sent, 1 when some could not be read back (an
image `serve --db` recorded has no file: `serve` keeps no pixels), 2 for a usage error, a missing
database or session, or no connection.
"""

from __future__ import annotations

import datetime as _dt
import logging
import time
from dataclasses import dataclass

import numpy as np
import pydicom

from ..core.image_io import slices_from_dataset
from ..igtl.messages import TransformMessage, image_message_from_slice
from ..igtl.transport import IGTLClient
from .database import DatabaseError, connect_readonly, history_rows

log = logging.getLogger(__name__)

MAX_IN_FLIGHT = 8


def _timestamp(row: dict) -> float:
    text = row.get("acquisition_time") or row["received"]
    return _dt.datetime.fromisoformat(text).timestamp()


def _wait_sent(client: IGTLClient, queued: int, allowed: int, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        conn = client.connection
        if conn is None or conn.closed:
            return False
        if queued - conn.stats.sent <= allowed:
            return True
        time.sleep(0.002)
    return False


@dataclass(frozen=True)
class ReplaySummary:
    """What one replay sent: of the session's ``images``, ``sent`` went out and ``skipped`` could not
    be read back from their files; ``poses`` stored poses were sent beside them."""
    session: int
    images: int
    sent: int
    skipped: int
    poses: int


def replay(db_path, host: str, port: int, session_id: int | None = None, speed: float = 1.0,
           device: str = "Image", poses: bool = False) -> ReplaySummary:
    """Send one session (received order) to the OpenIGTLink server at ``host``:``port``.

    Raises DatabaseError for a missing database/session and ConnectionError when the peer cannot
    be reached or goes away.
    """
    conn = connect_readonly(db_path)
    try:
        if session_id is None:
            session_id = conn.execute("SELECT MAX(id) FROM sessions").fetchone()[0]
        if session_id is None or not conn.execute("SELECT 1 FROM sessions WHERE id=?",
                                                  (session_id,)).fetchone():
            raise DatabaseError(f"no session {session_id} in {db_path}")
        rows = history_rows(conn, session_id)
    finally:
        conn.close()

    client = IGTLClient()
    client.connect(host, port)
    queued = sent_poses = skipped = 0
    files: dict[str, list] = {}
    start_wall = first_t = None
    try:
        for row in rows:
            path = row["source"]
            if path is None:   # an IMAGE `serve --db` recorded: its pixels were never kept
                log.warning("skipping %s frame %s: received over OpenIGTLink, no file was stored",
                            row["device_name"], row["frame"])
                skipped += 1
                continue
            try:
                if path not in files:
                    files.clear()  # frames of one instance are consecutive: keep one file decoded
                    files[path] = slices_from_dataset(pydicom.dcmread(path))
                image = files[path][row["frame"]]
            except Exception as exc:
                log.warning("skipping %s frame %s: %s", path, row["frame"], exc)
                skipped += 1
                continue
            t = _timestamp(row)
            if speed > 0:
                if start_wall is None:
                    start_wall, first_t = time.monotonic(), t
                delay = start_wall + (t - first_t) / speed - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            messages = [image_message_from_slice(image, device_name=device, timestamp=t)]
            if poses and row.get("published") and row.get("matrix"):
                messages.append(TransformMessage(np.asarray(row["matrix"], float),
                                                 device_name="FiducialToScanner", timestamp=t))
                sent_poses += 1
            for message in messages:
                if not _wait_sent(client, queued, MAX_IN_FLIGHT) or not client.send(message):
                    raise ConnectionError("connection lost during replay")
                queued += 1
        if not _wait_sent(client, queued, 0):
            raise ConnectionError("connection lost before every message was sent")
    finally:
        client.close()
    return ReplaySummary(session_id, len(rows), len(rows) - skipped, skipped, sent_poses)
