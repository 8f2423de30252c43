"""What a tracking server (`serve`, `dicom-serve`'s OpenIGTLink side) answered to the IMAGEs one
client sent: the client's side of "after every image, STATUS CHICStatus" (``tracking_server``).

The server stamps the CHICStatus of an image with the image's own header timestamp (s since the
epoch) and sends it to the image's sender; when the pose gates passed, TRANSFORM FiducialToScanner
with the same stamp comes just before it on the same connection. So the answer to an image is the
first CHICStatus whose stamp is that image's, and its pose the FiducialToScanner stamped so
before it. The stamps travel as OpenIGTLink's 32.32 fixed point (nanoseconds) and are floats here
(a quarter of a microsecond apart at today's dates): equal within `STAMP_TOLERANCE_S`. Images that
share a stamp (the frames of one multi-frame instance) are answered oldest first: their counts
are right, which of them a SKIPPED answer was for is not known.

Use one as the `IGTLClient`'s callbacks (`on_message=answers.received, on_state=answers.state`,
both on the I/O thread); `expect(key, timestamp)` before sending an image, `wait(keys, timeout_s)`
from the sending thread.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np

from .transport import ClientState

# the stamp's round trip (float -> 32.32 -> float, twice) moves it by a few float steps of 0.24 us;
# images stamped closer than this are told apart by their order, as images sharing a stamp are
STAMP_TOLERANCE_S = 5e-6


@dataclass(frozen=True)
class Answer:
    """The server's CHICStatus for one image: OpenIGTLink status `code` (``tracking.status``),
    its `verdict` (the error-name field: OK, NOT_FOUND, SKIPPED, ...) and `text`; `pose` the
    FiducialToScanner (4x4, scanner RAS, mm) sent with it, None when none was."""
    code: int
    verdict: str
    text: str
    pose: np.ndarray | None = None


class ImageAnswers:
    """The answers to the images a client sent, by the key it gave each (thread-safe)."""

    def __init__(self):
        self._cond = threading.Condition()
        self._pending: dict = {}            # key -> stamp, in the order expected
        self._poses: list = []              # (stamp, matrix) received for a pending stamp
        self._answers: dict = {}
        self.heard = False                  # anything at all came from the server
        self.lost = ""                      # why the connection went, "" while it holds

    def expect(self, key, timestamp: float) -> None:
        """An image stamped `timestamp` (s) is about to be sent under `key`."""
        with self._cond:
            self._pending[key] = float(timestamp)

    def answer(self, key) -> Answer | None:
        with self._cond:
            return self._answers.get(key)

    def wait(self, keys, timeout_s: float) -> bool:
        """Wait up to `timeout_s` s until every one of `keys` is answered, or the connection is
        lost: True when they all are."""
        end = time.monotonic() + timeout_s
        with self._cond:
            while not all(key in self._answers for key in keys):
                left = end - time.monotonic()
                if self.lost or left <= 0:
                    return False
                self._cond.wait(left)
            return True

    def wait_lost(self, timeout_s: float) -> bool:
        """Wait up to `timeout_s` s, returning early (True) if the connection is lost meanwhile."""
        end = time.monotonic() + timeout_s
        with self._cond:
            while not self.lost and (left := end - time.monotonic()) > 0:
                self._cond.wait(left)
            return bool(self.lost)

    # -- the client's callbacks (I/O thread) ----------------------------------------------------
    def received(self, received) -> None:
        message = received.message
        with self._cond:
            self.heard = True
            if message.message_type == "TRANSFORM" and message.device_name == "FiducialToScanner":
                if self._pending_key(message.timestamp) is not None:
                    self._poses.append((message.timestamp, np.array(message.matrix, dtype=float)))
            elif message.message_type == "STATUS" and message.device_name == "CHICStatus":
                key = self._pending_key(message.timestamp)
                if key is None:
                    return   # another image's (ours are all answered, or this came to a watcher)
                del self._pending[key]
                self._answers[key] = Answer(message.code, message.error_name, message.status_string,
                                            self._take_pose(message.timestamp))
                self._cond.notify_all()

    def state(self, state: ClientState, detail: str) -> None:
        if state == ClientState.DISCONNECTED:   # "closed" is the client's own close
            with self._cond:
                self.lost = detail or state
                self._cond.notify_all()

    def _pending_key(self, stamp: float):
        return next((key for key, t in self._pending.items() if abs(t - stamp) <= STAMP_TOLERANCE_S), None)

    def _take_pose(self, stamp: float) -> np.ndarray | None:
        for n, (t, matrix) in enumerate(self._poses):
            if abs(t - stamp) <= STAMP_TOLERANCE_S:
                del self._poses[n]
                return matrix
        return None
