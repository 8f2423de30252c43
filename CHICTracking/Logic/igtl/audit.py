"""The audit trail: every decision about who steers the robot, logged, counted and handed to a sink.

What is recorded (docs/security.md): every TargetToScanner taken or refused and every
RELEASE_TARGET, every correction (plain) or pose (BRP NPOS) sent to a robot with the peer whose
target it was computed from, every operator command (approved or refused, with the phase, the
target and the pose in use), every OpenIGTLink connection and DICOM association refused, every
connection closed to make room (evicted), and every message refused NOT_PERMITTED (an IMAGE, target
or operator command outside its sender's role, a forged robot report). Each is an `AuditEvent`;
`AuditTrail.record` counts it by (action, outcome), logs it (INFO when accepted or sent; a refusal
or eviction at WARNING, the first of each peer host, action and outcome in a minute, with the count
so far: a flood costs a line a minute; a correction sent, which comes with every image, at INFO
the first to each robot in a minute with the count so far, every one at DEBUG) and passes it to
the sink -- `dicom-serve`, and `serve --db`, write it to the tracking database's ``audit`` table
(``dicom.audit_store``, which keeps one row per peer host, action and outcome a minute for refusals
and evictions, with their count, and a row for every correction). Without a sink the log is the
whole record (every correction in it at DEBUG).
"""
from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass
from enum import StrEnum

from .throttle import LogThrottle

log = logging.getLogger(__name__)


class AuditAction(StrEnum):
    """What a request was about (``AuditEvent.action``; the value is what the log and the
    database's audit rows say)."""
    ASSOCIATION = "association"     # a DICOM association
    CONNECTION = "connection"       # an OpenIGTLink or DICOM connection
    TARGET = "target"               # a TargetToScanner
    RELEASE = "release"             # RELEASE_TARGET, or the owner's disconnect
    CORRECTION = "correction"       # a correction (plain) or pose (BRP NPOS) sent to the robot
    OPERATOR = "operator"           # an operator's command
    IMAGE = "image"                 # an IMAGE refused NOT_PERMITTED
    ROBOT_REPORT = "robot_report"   # a robot report (CURRENT_POSITION, TARGET...) from a client
    MESSAGE = "message"             # any other message refused NOT_PERMITTED


class AuditOutcome(StrEnum):
    """What happened to a request (``AuditEvent.outcome``; the value is what the log and the
    database's audit rows say)."""
    ACCEPTED = "accepted"
    REFUSED = "refused"
    SENT = "sent"
    RELEASED = "released"
    EVICTED = "evicted"
    APPROVED = "approved"   # an operator's command the robot procedure took (igtl.brp_session): every one a row


# the names every caller imports
ACCEPTED, REFUSED, SENT = AuditOutcome.ACCEPTED, AuditOutcome.REFUSED, AuditOutcome.SENT
RELEASED, EVICTED, APPROVED = AuditOutcome.RELEASED, AuditOutcome.EVICTED, AuditOutcome.APPROVED
# what a peer can make happen at any rate: logged and stored once a minute per peer host, counted
FLOODABLE = (REFUSED, EVICTED)
# what comes with every image: logged at INFO once a minute per peer, counted (every one stored)
PER_IMAGE = ((AuditAction.CORRECTION, SENT),)


@dataclass(frozen=True)
class AuditEvent:
    """One decision. ``action``: what it was about (`AuditAction`); ``outcome``: accepted, refused,
    sent, released, approved or evicted; ``peer``: ``IP:port`` of the sender (the Slicer panel and
    its user for the panel's commands; the robot's address for a correction); ``identity``: the
    calling AE title or the OpenIGTLink device name; ``reason``: why (a refusal's reason, a
    correction's target source); ``time_unix``: seconds since the epoch."""
    action: AuditAction
    outcome: AuditOutcome
    peer: str
    identity: str
    reason: str
    time_unix: float


def host_text(peer: str) -> str:
    """The host part of a `peer_text` (``10.0.0.5:4000`` -> ``10.0.0.5``, ``[::1]:4000`` -> ``::1``)."""
    host, sep, port = peer.rpartition(":")
    if not sep or not port.isdigit():
        return peer
    return host[1:-1] if host.startswith("[") and host.endswith("]") else host


def peer_text(peer) -> str:
    """A socket peer address, ``("10.0.0.5", 4000)``, as ``10.0.0.5:4000`` (IPv6 in brackets)."""
    if isinstance(peer, tuple) and len(peer) >= 2:
        host, port = str(peer[0]), peer[1]
        return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
    return str(peer)


class AuditTrail:
    """Log, count and pass on `AuditEvent`s. ``sink(event)`` (optional) must not block for long: it
    is called on the I/O and tracker threads (``dicom.audit_store.AuditStore`` queues)."""

    def __init__(self, sink=None):
        self.sink = sink
        self.counts: collections.Counter[tuple[AuditAction, AuditOutcome]] = collections.Counter()  # -> events
        self._lock = threading.Lock()   # the I/O and the tracker thread both record
        self._throttle = LogThrottle()

    def record(self, action: AuditAction, outcome: AuditOutcome, peer, identity: str = "",
               reason: str = "") -> AuditEvent:
        event = AuditEvent(action, outcome, peer_text(peer), identity, reason, time.time())
        with self._lock:
            self.counts[(action, outcome)] += 1
        if (action, outcome) in PER_IMAGE:
            self._throttle.log(log, (event.peer, action, outcome), "audit: %s %s to %s (%s): %s", action, outcome,
                               event.peer, identity or "-", reason or "-")
        elif outcome not in FLOODABLE:
            log.info("audit: %s %s from %s (%s): %s", action, outcome, event.peer, identity or "-", reason or "-")
        else:
            key = (host_text(event.peer), action, outcome)
            if self._throttle.should_log(key):
                log.warning("audit: %s %s from %s (%s): %s (%d from this host so far)", action, outcome, event.peer,
                            identity or "-", reason or "-", self._throttle.count(key))
        if self.sink is not None:
            try:
                self.sink(event)
            except Exception:   # the decision stands; losing its record must not stop the server
                log.exception("audit sink failed on %s %s from %s", action, outcome, event.peer)
        return event

    def count(self, action: AuditAction, outcome: AuditOutcome) -> int:
        """How many `action` / `outcome` events were recorded (their values, plain str, look up the same)."""
        return self.counts[(action, outcome)]
