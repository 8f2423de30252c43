"""The audit trail: every decision about who steers the robot, logged, counted and handed to a sink.

What is recorded (README "Security"): every TargetToScanner taken or refused and every
RELEASE_TARGET, every correction (plain) or pose (BRP NPOS) sent to a robot with the peer whose
target it was computed from, every operator command (approved or refused, with the phase, the
target and the pose in use), every OpenIGTLink connection and DICOM association refused. Each is an
`AuditEvent`; `AuditTrail.record` logs it (INFO when accepted or sent, WARNING when refused),
counts it by (action, outcome) and passes it to the sink -- `dicom-serve`, and `serve --db`, write
it to the tracking database's ``audit`` table (``dicom.audit_store``). Without a sink the log is the
whole record.
"""
from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass

log = logging.getLogger(__name__)

# outcomes: what happened to the request
ACCEPTED, REFUSED, SENT, RELEASED = "accepted", "refused", "sent", "released"
APPROVED = "approved"   # an operator's command the robot procedure took (igtl.brp_session)


@dataclass(frozen=True)
class AuditEvent:
    """One decision. ``action``: association, connection, target, release, correction or operator;
    ``outcome``: accepted, refused, sent, released or approved; ``peer``: ``IP:port`` of the sender (the
    robot's address for a correction); ``identity``: the calling AE title or the OpenIGTLink
    device name; ``reason``: why (a refusal's reason, a correction's target source); ``time_unix``:
    seconds since the epoch."""
    action: str
    outcome: str
    peer: str
    identity: str
    reason: str
    time_unix: float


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
        self.counts: collections.Counter = collections.Counter()   # (action, outcome) -> events
        self._lock = threading.Lock()   # the I/O and the tracker thread both record

    def record(self, action: str, outcome: str, peer, identity: str = "", reason: str = "") -> AuditEvent:
        event = AuditEvent(action, outcome, peer_text(peer), identity, reason, time.time())
        with self._lock:
            self.counts[(action, outcome)] += 1
        level = logging.WARNING if outcome == REFUSED else logging.INFO
        log.log(level, "audit: %s %s from %s (%s): %s", action, outcome, event.peer, identity or "-", reason or "-")
        if self.sink is not None:
            try:
                self.sink(event)
            except Exception:   # the decision stands; losing its record must not stop the server
                log.exception("audit sink failed on %s %s from %s", action, outcome, event.peer)
        return event

    def count(self, action: str, outcome: str) -> int:
        return self.counts[(action, outcome)]
