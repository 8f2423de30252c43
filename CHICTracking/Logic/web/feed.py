"""The supervision page's view of a session: fed by the tracker, read by the pages, never blocking.

`SupervisionFeed.observe(image, output, published, plane)` is the observer a front end calls on its
tracker thread after each slice (one of `TrackingServer.slice_observers`, `TrackingWorker.on_slice`). It only
keeps references to the newest few frames (and to the scan plane's decision and the last plane
sent) and appends the frame's small history record (time plots, refusals), then wakes the
listeners: no image work, no JSON, no I/O, no waiting on a page. `untracked(name, text, timestamp)`
(`TrackingServer.on_untracked`, on its I/O thread) adds an image that never reached the tracker
(BAD_IMAGE, SKIPPED) to the refusals, as cheaply, without waking the pages: the next frame or
heartbeat brings it (a SKIPPED image's newer one is about to be observed; at 30 images/s, half of
them skipped, a wake-up each would double the messages a loaded browser must keep up with).
`accuracy(sample)` (one of `TrackingServer.accuracy_observers`, on the tracker thread) keeps the
last `ACCURACY_KEPT` moves the robot carried out, requested against reached (``snapshot.accuracy_point``),
and wakes the pages; every message carries them all (five small records).
`refused_on_receipt(refusal)` (`dicom.intake.Intake.on_refused`, on an association's thread) adds a
DICOM data set `dicom-serve` refused with a C-STORE failure, counted apart (``data_sets_refused``),
and wakes the pages: no frame need follow it. The refusals, each with its `RefusalKind`, are every
frame that gave no published pose or a CHICStatus other than OK, every image that was not tracked,
and every data set refused on receipt.
The page's view of a frame (`snapshot.frame_view`: pixel coordinates, window, …) is built when a
page asks for it, on the web server's thread, once per frame, and only for the newest.

Each page asks `message(cursor)` with its own `PageCursor`: the newest frame's view if it has not
sent that frame yet, the history and refusal records it has not seen, the counters and the robot
link. So each page's queue is one "something new" flag — latest wins — and the frames a slow page
never saw are counted (`PageCursor.coalesced`, summed in the counters as ``page_frames_coalesced``)
while its time plots still get every record kept (the last `history_size`).

`follow_tracking_server` and `follow_dicom_server` connect a feed to `serve`'s and `dicom-serve`'s
objects: the observer hook, the frame counters and the robot link.
"""
from __future__ import annotations

import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from ..core.fiducial_model import FiducialModel
from ..igtl.robot_reports import LinkState
from .snapshot import accuracy_point, frame_view, history_point, scan_plane_view

ACCURACY_KEPT = 5   # the page's "Robot accuracy" table: the last five moves


class RefusalKind(StrEnum):
    """What an entry of the page's refusal list is (its ``kind``)."""
    SLICE = "slice"         # a tracked frame: no published pose, or a CHICStatus other than OK
    IMAGE = "image"         # an IMAGE answered without being tracked (BAD_IMAGE, SKIPPED)
    DATA_SET = "data set"   # a DICOM data set refused on receipt, with its C-STORE status


@dataclass
class PageCursor:
    """What one page has been sent: the newest frame, the last history and refusal sequence numbers,
    how many messages; `coalesced` counts frames that were replaced by newer ones before this page
    was sent them."""
    frame: int = 0
    history_seq: int = 0
    refusal_seq: int = 0
    messages: int = 0
    coalesced: int = 0


class SupervisionFeed:
    """Thread-safe: `observe` from the tracker thread, everything else from any thread.

    `counters()` (settable) returns the front end's frame counters, a dict of ints (e.g. received,
    tracked, skipped); `link()` (settable) returns the robot link as a dict (code, name, text,
    protocol, phase) or None without a robot; `plane_mode()` (settable) the scan plane's mode
    (transverse, best) or None when it is off.
    """

    def __init__(self, model: FiducialModel, history_size: int = 600, refusal_size: int = 200,
                 frames_kept: int = 8, clock=time.time):
        self.model = model
        self.counters = lambda: {}
        self.link = lambda: None
        self.plane_mode = lambda: None
        self._clock = clock
        self._lock = threading.Lock()
        # frame -> (image, output, published, observed_time, plane decision, last plane sent)
        self._frames: OrderedDict = OrderedDict()
        self._plane = None   # the last plane sent: (plane 4x4, the pose it came from, its frame)
        self._frames_kept = frames_kept
        self._views: OrderedDict = OrderedDict()    # frame -> its view, built on demand
        self._frame = 0
        self._history: deque = deque(maxlen=history_size)   # (seq, record)
        self._refusals: deque = deque(maxlen=refusal_size)   # (seq, record)
        self._refusal_seq = 0
        self._refusal_count = 0
        self._data_sets_refused = 0
        self._coalesced = 0
        self._accuracy: deque = deque(maxlen=ACCURACY_KEPT)
        self._listeners: list = []

    # -- the tracker's side ------------------------------------------------------------------
    def observe(self, image, output, published=None, plane=None) -> None:
        """One tracked slice: the full `SliceImage`, its `TrackingOutput`, what was published
        (`igtl.tracking_server.Published`, or None) and the scan plane's decision after it
        (`tracking.scan_plane.PlaneDecision`, or None when the plane does not follow)."""
        now = self._clock()
        with self._lock:
            self._frame += 1
            frame = self._frame
            if plane is not None and plane.plane is not None:
                self._plane = (plane.plane, output.acting_pose, frame)
            self._frames[frame] = (image, output, published, now, plane, self._plane)
            while len(self._frames) > self._frames_kept:
                old, _ = self._frames.popitem(last=False)
                self._views.pop(old, None)
            record = history_point(output, published, frame)
            self._history.append((frame, record))
            if not (record["ok"] and record["published"]):
                self._refusal_count += 1
                self._add_refusal({**record, "kind": RefusalKind.SLICE})
            listeners = list(self._listeners)
        for wake in listeners:
            wake()

    def untracked(self, name: str, text: str, timestamp: float | None = None) -> None:
        """An image that was answered without being tracked: its CHICStatus `name` and `text`, and
        its acquisition `timestamp` (s since the epoch; None: now)."""
        record = {"frame": None, "t": timestamp or self._clock(), "ok": False, "published": False,
                  "kind": RefusalKind.IMAGE, "status": name, "text": text}
        with self._lock:
            self._add_refusal(record)

    def refused_on_receipt(self, refusal) -> None:
        """A DICOM data set refused on receipt (a `dicom.intake.IntakeRefusal`): listed with its
        C-STORE status (``0xA900``) and its status's name and reason, its sender and SOP Instance
        UID; counted; the pages woken."""
        record = {"frame": None, "t": refusal.received, "ok": False, "published": False,
                  "kind": RefusalKind.DATA_SET, "status": refusal.status.hex,
                  "text": f"{refusal.status.phrase}: {refusal.reason}", "sender": refusal.sender,
                  "sop_instance_uid": refusal.sop_instance_uid}
        with self._lock:
            self._data_sets_refused += 1
            self._add_refusal(record)
            listeners = list(self._listeners)
        for wake in listeners:
            wake()

    def accuracy(self, sample) -> None:
        """A move the robot carried out (a ``tracking.robot_accuracy.AccuracySample``): kept among
        the last `ACCURACY_KEPT`, the pages woken."""
        record = accuracy_point(sample)
        with self._lock:
            self._accuracy.append(record)
            listeners = list(self._listeners)
        for wake in listeners:
            wake()

    @property
    def accuracy_records(self) -> list[dict]:
        """The last `ACCURACY_KEPT` moves' records, oldest first."""
        with self._lock:
            return list(self._accuracy)

    def _add_refusal(self, record) -> None:   # with the lock held
        self._refusal_seq += 1
        self._refusals.append((self._refusal_seq, record))

    # -- the pages' side -------------------------------------------------------------------------
    def add_listener(self, wake) -> None:
        """``wake()`` is called (on the tracker thread; it must not block) after every frame."""
        with self._lock:
            self._listeners.append(wake)

    def remove_listener(self, wake) -> None:
        with self._lock:
            if wake in self._listeners:
                self._listeners.remove(wake)

    @property
    def frame(self) -> int:
        """The newest frame's number (0: none yet)."""
        with self._lock:
            return self._frame

    def view(self, frame: int | None = None) -> dict | None:
        """The page's view of `frame` (default the newest), or None when it is no longer kept."""
        with self._lock:
            frame = self._frame if frame is None else frame
            if frame in self._views:
                return self._views[frame]
            kept = self._frames.get(frame)
        if kept is None:
            return None
        image, output, published, observed, decision, plane = kept
        view = frame_view(image, output, published, self.model, frame, observed)
        view["scan_plane"] = scan_plane_view(self.plane_mode(), decision, plane)
        with self._lock:
            if frame in self._frames:
                self._views[frame] = view
        return view

    def pixels(self, frame: int) -> tuple[tuple[int, int], bytes] | None:
        """((rows, cols), the pixels as little-endian float32, row after row) of a kept frame."""
        with self._lock:
            kept = self._frames.get(frame)
        if kept is None:
            return None
        pixels = np.asarray(kept[0].pixels)
        return pixels.shape, np.ascontiguousarray(pixels, dtype="<f4").tobytes()

    def message(self, cursor: PageCursor) -> dict:
        """What `cursor`'s page has not been sent yet (and moves the cursor on)."""
        newest = self.frame
        view = None
        if newest != cursor.frame:
            view = self.view(newest)
            # the frames between the last one this page got and the newest never reach it (before
            # its first message the page was not open: nothing was withheld from it)
            skipped = max(0, newest - cursor.frame - 1) if cursor.messages else 0
            cursor.coalesced += skipped
            with self._lock:
                self._coalesced += skipped
            cursor.frame = newest
        with self._lock:
            history = [r for seq, r in self._history if seq > cursor.history_seq]
            refusals = [r for seq, r in self._refusals if seq > cursor.refusal_seq]
            if self._history:
                cursor.history_seq = self._history[-1][0]
            if self._refusals:
                cursor.refusal_seq = self._refusals[-1][0]
            cursor.messages += 1
            counters = {"frames": self._frame, "refusals": self._refusal_count,
                        "data_sets_refused": self._data_sets_refused, "page_frames_coalesced": self._coalesced}
            accuracy = list(self._accuracy)
        counters.update(self.counters())
        return {"server_time": self._clock(), "frame": view, "history": history, "refusals": refusals,
                "counters": counters, "link": self.link(), "page_coalesced": cursor.coalesced,
                "accuracy": accuracy}


def follow_tracking_server(feed: SupervisionFeed, server) -> None:
    """Feed `feed` from `serve`'s `TrackingServer`: its observer hooks, stats, robot link (and its
    accuracy samples) and scan plane mode."""
    server.slice_observers.append(feed.observe)
    server.accuracy_observers.append(feed.accuracy)
    server.on_untracked = feed.untracked
    feed.plane_mode = lambda: getattr(server.scan_plane, "mode", None)
    stats = server.stats
    feed.counters = lambda: {"received": stats.images, "tracked": stats.tracked, "skipped": stats.skipped,
                             "bad_images": stats.bad_images, "refused": stats.refused}
    feed.link = lambda: robot_link_view(server.robot, server.link_state)


def follow_dicom_server(feed: SupervisionFeed, dicom_server) -> None:
    """Feed `feed` from `dicom-serve`'s `DicomServer`: its worker's observer hook, its intake's
    refusals, and the robot link of its OpenIGTLink side when it has one. dicom-serve tracks every
    image it stores (nothing is skipped); received counts the frames stored during this run."""
    worker = dicom_server.worker
    worker.on_slice = feed.observe
    dicom_server.intake.on_refused = feed.refused_on_receipt
    feed.counters = lambda: {"received": worker.submitted, "tracked": worker.tracked, "skipped": 0}
    tracking_server = dicom_server.tracking_server
    if tracking_server is not None:
        feed.link = lambda: robot_link_view(tracking_server.robot, tracking_server.link_state)
        tracking_server.accuracy_observers.append(feed.accuracy)


def robot_link_view(robot, link_state) -> dict | None:
    """The robot link as the page shows it (read-only): the last CHICRobotLink (code, name, text),
    the protocol, the BRP workphase, the phase awaiting the operator and why nothing goes out, the
    distance from the robot to the target (mm), whether a gated pose would reach the robot now
    (`ready`) and whether it is halted; None without a robot link."""
    if robot is None:
        return None
    link = link_state if link_state is not None else LinkState(13, "CONNECTING", "no link state yet")
    view = robot.view()
    return {"code": int(link.code), "name": link.name, "text": link.text, "protocol": str(view.protocol),
            "phase": view.phase, "pace": view.pace, "awaiting": view.awaiting, "waiting": view.waiting,
            "remaining_mm": view.remaining_mm, "ready": robot.ready, "halted": robot.halted}
