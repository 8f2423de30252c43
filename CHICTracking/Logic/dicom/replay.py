"""`chic-track replay`: a stored session back out as OpenIGTLink IMAGEs, and what the server answered.

    chic-track replay --db PATH [--session ID] [--to HOST:PORT] [--speed X] [--max-gap-s S]
                      [--answer-timeout-s S] [--device NAME] [--poses]

Each image of the session (received order; every frame of a multi-frame instance) is read back from
its stored file and sent as a one-slice IMAGE (``igtl.messages.image_message_from_slice``: RAS,
the corner-to-centre origin conversion is that module's) to an OpenIGTLink server -- `chic-track
serve` (or `dicom-serve --igtl-listen`), which tracks it as if it were live, or Slicer's
OpenIGTLinkIF.  The message timestamp is the image's original acquisition time (its receipt time
when it has none), so a server's image-age gate keeps replayed images away from a robot, and the
server's answer to each image is told apart by it (``igtl.image_answers``: the CHICStatus stamped
with the image's time, and the FiducialToScanner before it).

Pacing (``ReplayOptions``):
- `speed` 0: each image waits for the server's answer to the one before -- at most
  `answer_timeout_s`, after which that image counts as unanswered -- so `serve`'s latest-wins
  mailbox never replaces a replayed slice: every one is tracked;
- `speed` X > 0: the original spacing divided by X (`send_offsets`), no gap longer than
  `max_gap_s`, so series acquired minutes apart replay in seconds; answers are taken as they come
  (a slice that arrives while the one before is being tracked may be answered SKIPPED, and is
  reported so), the last ones waited for up to `answer_timeout_s`;
- `answer_timeout_s` 0: no answer is waited for (a server that sends none, as Slicer); at speed 0
  the images go as fast as the connection takes them. When an answer times out and nothing at all
  has come from the server (`serve` greets every client with STATUS CHICTarget), it is such a
  server: the rest are not waited for either (`ReplayReport.silent`).
Sending also waits while more than ``MAX_IN_FLIGHT`` messages are queued, so the client's send
queue drops nothing.  `poses`: the stored FiducialToScanner goes out after each image whose pose was
published (Slicer then shows what was tracked at the time; `serve` ignores it), and the report has
the poses the server sent back beside them.

The result is a ``ReplayReport``: every image's ``Outcome`` with the server's ``Answer`` (verdict
name, code, text, pose), and why the connection was lost if that cut the replay short.  Raises
DatabaseError for a missing database or session and ConnectionError when the server cannot be
reached; a connection lost later is in the report, not raised.
"""

from __future__ import annotations

import datetime as _dt
import logging
import time
from collections import Counter
from dataclasses import dataclass
from enum import Enum

import numpy as np
import pydicom

from ..core.errors import ConfigurationError
from ..core.image_io import slices_from_dataset
from ..igtl.image_answers import Answer, ImageAnswers
from ..igtl.messages import TransformMessage, image_message_from_slice
from ..igtl.transport import IGTLClient
from ..tracking.status import StatusCode, Verdict
from .history_queries import connect_readonly, history_rows
from .schema import DatabaseError

log = logging.getLogger(__name__)

MAX_IN_FLIGHT = 8
# a message that has not left the client in this long: the link is as good as lost
SEND_TIMEOUT_S = 30.0


class Outcome(Enum):
    """What became of one image of the session."""
    TRACKED = "tracked"          # answered code 1 (OK): tracked and the pose accepted
    REFUSED = "refused"          # answered with any other verdict (the answer says which)
    SKIPPED = "skipped"          # answered SKIPPED: a newer image replaced it before it was tracked
    UNANSWERED = "unanswered"    # sent, no answer within the answer timeout
    SENT = "sent"                # sent, no answer waited for (answer timeout 0, or a silent server)
    UNREADABLE = "unreadable"    # could not be read back from its stored file: not sent
    NOT_SENT = "not sent"        # the connection was lost before its turn


@dataclass(frozen=True)
class ReplayOptions:
    """`speed` 0 (answer-paced) or the acquisition spacing divided by it; `max_gap_s` the longest
    wait between two images at speed > 0; `answer_timeout_s` how long an image's answer is waited
    for (0: never); `device` the IMAGE device name; `poses` also send the stored poses."""
    speed: float = 1.0
    max_gap_s: float = 2.0
    answer_timeout_s: float = 30.0
    device: str = "Image"
    poses: bool = False

    def __post_init__(self):
        for name in ("speed", "max_gap_s", "answer_timeout_s"):
            if not getattr(self, name) >= 0:
                raise ConfigurationError(f"{name} must be 0 or more, not {getattr(self, name)}")


@dataclass(frozen=True)
class ImageReplay:
    """One image of the session: its position `index` (received order), DICOM identity, the
    `timestamp` it was sent with (s since the epoch), its `outcome`, the server's `answer` (None
    without one), the `stored_pose` the database has for it (4x4 RAS mm, None when none was
    published) and `sent_s`, when it was sent (s after the first image; None: not sent)."""
    index: int
    sop_instance_uid: str | None   # None for an IMAGE `serve --db` recorded
    frame: int
    timestamp: float
    outcome: Outcome
    answer: Answer | None = None
    stored_pose: np.ndarray | None = None
    sent_s: float | None = None


@dataclass(frozen=True)
class ReplayReport:
    """A replay of `session`: every image (received order) and `lost`, why the connection went
    before every image was sent and the answers waited for were in ("" when it held). `silent`:
    the server sent nothing at all, so answers stopped being waited for."""
    session: int
    images: tuple[ImageReplay, ...]
    lost: str = ""
    silent: bool = False

    def count(self, outcome: Outcome) -> int:
        return sum(image.outcome is outcome for image in self.images)

    @property
    def sent(self) -> int:
        return sum(image.sent_s is not None for image in self.images)

    def refusals(self) -> dict[tuple[str, int], int]:
        """The refused images by the verdict (error name) and code the server gave them."""
        return dict(Counter((image.answer.verdict, image.answer.code) for image in self.images
                            if image.outcome is Outcome.REFUSED and image.answer is not None))   # refused: answered


def send_offsets(times, speed: float, max_gap_s: float) -> list[float]:
    """When each image goes out, s after the first, from their acquisition `times` (s): each gap
    divided by `speed` and at most `max_gap_s`; a negative gap (received out of acquisition order)
    is 0. All 0 at speed 0, where the answers set the pace."""
    offsets, at = [], 0.0
    for k, t in enumerate(times):
        if k and speed > 0:
            at += min(max(t - times[k - 1], 0.0) / speed, max_gap_s)
        offsets.append(at)
    return offsets


def _timestamp(row: dict) -> float:
    text = row.get("acquisition_time") or row["received"]
    return _dt.datetime.fromisoformat(text).timestamp()


def _stored_pose(row: dict) -> np.ndarray | None:
    return np.asarray(row["matrix"], float) if row.get("published") and row.get("matrix") else None


def _session_rows(db_path, session_id: int | None) -> tuple[int, list[dict]]:
    conn = connect_readonly(db_path)
    try:
        if session_id is None:
            session_id = conn.execute("SELECT MAX(id) FROM sessions").fetchone()[0]
        if session_id is None or not conn.execute("SELECT 1 FROM sessions WHERE id=?",
                                                  (session_id,)).fetchone():
            raise DatabaseError(f"no session {session_id} in {db_path}")
        return session_id, history_rows(conn, session_id)
    finally:
        conn.close()


class _Frames:
    """The stored images, read back one file at a time (the frames of an instance are consecutive)."""

    def __init__(self):
        self._path, self._slices = None, []

    def read(self, row):
        """The `SliceImage` of `row`, or None (logged) when its file cannot be read back."""
        path = row["source"]
        if path is None:
            log.warning("cannot replay %s frame %s: received over OpenIGTLink, "
                        "no file was stored (serve keeps no pixels)",
                        row["device_name"], row["frame"])
            return None
        try:
            if path != self._path:
                self._path = None   # a file that fails is not kept
                self._slices = slices_from_dataset(pydicom.dcmread(path))
                self._path = path
            return self._slices[row["frame"]]
        except Exception as exc:
            log.warning("cannot read %s frame %s back: %s", path, row["frame"], exc)
            return None


def _wait_sent(client: IGTLClient, queued: int, allowed: int) -> bool:
    """Wait until at most `allowed` of the `queued` messages are still waiting to go out; False
    when the connection closes first, or nothing leaves for ``SEND_TIMEOUT_S``."""
    deadline = time.monotonic() + SEND_TIMEOUT_S
    while time.monotonic() < deadline:
        conn = client.connection
        if conn is None or conn.closed:
            return False
        if queued - conn.stats.sent <= allowed:
            return True
        time.sleep(0.002)   # the write loop signals nothing per message: polled, as Connection.flush
    return False


def _outcome(answer: Answer | None, awaited: bool) -> Outcome:
    if answer is None:
        return Outcome.UNANSWERED if awaited else Outcome.SENT
    if answer.code == StatusCode.OK:
        return Outcome.TRACKED
    return Outcome.SKIPPED if answer.verdict == Verdict.SKIPPED else Outcome.REFUSED


def replay(db_path, host: str, port: int, session_id: int | None = None, options: ReplayOptions = ReplayOptions(),
           progress=None) -> ReplayReport:
    """Send one session (default: the latest) to the OpenIGTLink server at ``host``:``port`` as
    `options` say, and report what it answered. ``progress(done, total)`` is called after each
    image (sent, or found unreadable)."""
    session_id, rows = _session_rows(db_path, session_id)
    offsets = send_offsets([_timestamp(row) for row in rows], options.speed, options.max_gap_s)
    answers = ImageAnswers()
    client = IGTLClient(on_message=answers.received, on_state=answers.state, queue_size=0)
    client.connect(host, port)
    frames = _Frames()
    unreadable, unawaited, timed_out = set(), set(), set()
    sent_at: dict[int, float] = {}
    awaiting = options.answer_timeout_s > 0
    silent = done = False
    queued, start = 0, None

    def send(message) -> bool:
        nonlocal queued
        if not _wait_sent(client, queued, MAX_IN_FLIGHT) or not client.send(message):
            return False
        queued += 1
        return True

    try:
        for index, row in enumerate(rows):
            image = frames.read(row)
            if image is None:
                unreadable.add(index)
            else:
                if start is None:
                    start = time.monotonic() - offsets[index]
                elif answers.wait_lost(start + offsets[index] - time.monotonic()):
                    break
                t = _timestamp(row)
                answers.expect(index, t)
                if not send(image_message_from_slice(image, device_name=options.device, timestamp=t)):
                    break
                sent_at[index] = time.monotonic() - start
                stored = _stored_pose(row)
                if options.poses and stored is not None \
                        and not send(TransformMessage(stored, device_name="FiducialToScanner", timestamp=t)):
                    break
                if not awaiting:
                    unawaited.add(index)
                elif options.speed == 0 and not answers.wait([index], options.answer_timeout_s) \
                        and not answers.lost:
                    timed_out.add(index)
                    silent = not answers.heard
                    awaiting = not silent
                    if silent:
                        log.warning("nothing at all from %s:%d in %g s: it answers no images (not chic-track serve?); "
                                    "not waiting for answers any more", host, port, options.answer_timeout_s)
            if progress is not None:
                progress(index + 1, len(rows))
        else:
            # the answers still to come are in (or time out), and what none is awaited for has left
            awaited = [k for k in sent_at if k not in unawaited | timed_out]
            done = answers.wait(awaited, options.answer_timeout_s) or not answers.lost
            done = done and (not unawaited or _wait_sent(client, queued, 0))
    finally:
        lost = answers.lost   # before our own close
        client.close(flush_s=1.0)
    images = tuple(_image(index, row, unreadable, sent_at, unawaited, answers.answer(index))
                   for index, row in enumerate(rows))
    # cut short: the connection went, or stopped taking messages
    lost = "" if done else lost or f"nothing left for {SEND_TIMEOUT_S:g} s"
    return ReplayReport(session_id, images, lost=lost, silent=silent)


def _image(index, row, unreadable, sent_at, unawaited, answer) -> ImageReplay:
    if index in unreadable:
        outcome = Outcome.UNREADABLE
    elif index not in sent_at:
        outcome = Outcome.NOT_SENT
    else:
        outcome = _outcome(answer, index not in unawaited)
    return ImageReplay(index, row["sop_instance_uid"], row["frame"], _timestamp(row), outcome, answer,
                       _stored_pose(row), sent_at.get(index))
