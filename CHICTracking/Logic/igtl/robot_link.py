"""One interface to a robot controller, whatever protocol it speaks (docs/design.md §8).

`RobotLink` is what `TrackingServer`, `dicom-serve` and the Slicer module use: `offer` each tracked
slice and get a `robot_reports.RobotVerdict`; `on_target` for each TargetToScanner; `operator`
for the operator's commands (approve a phase, halt, retract); `phase` (None for a robot without
workphases); `sends`, the device name a gated pose becomes on that link; `protocol`, for the
records; reports go through the
`robot_reports.RobotCallbacks` the link was made with. Two links implement it:
``plain_robot.PlainRobotLink`` (TRANSFORM Correction) and ``brp_session.BRPSession`` (the BRP
procedure, NPOS). `RobotLinkSpec` says which one and where; `open(callbacks)` makes it.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

from ..tracking.robot_accuracy import AccuracyRecorder
from .brp_procedure import Decision, OperatorCommand
from .brp_session import BRPSession, BRPSettings
from .plain_robot import PlainRobotLink
from .robot_reports import RobotCallbacks, RobotProtocol, RobotVerdict, RobotView


@runtime_checkable
class RobotLink(Protocol):
    """A robot link (see the module's docstring)."""
    address: tuple[str, int]
    protocol: RobotProtocol
    sends: str

    @property
    def phase(self) -> str | None: ...

    @property
    def halted(self) -> bool:
        """The robot is in STOP, EMERGENCY or MANUAL (or reports it): nothing is sent until it is
        started again."""

    @property
    def ready(self) -> bool:
        """An offered gated pose would go out now (the link is up, the robot takes it)."""

    @property
    def travelling(self) -> bool:
        """The robot is moving on its own (BRP: to its targeting position or the target), so the
        frame is not still for the loop (``tracking.robot_motion``); False when the link cannot tell."""

    @property
    def invalid_matrices(self) -> int: ...

    accuracy: AccuracyRecorder
    """Requested against reached (``tracking.robot_accuracy``): the link feeds it and its samples go
    to `RobotCallbacks.on_accuracy`; a front end sets its `target_point` (its configured point)."""

    def start(self) -> None: ...

    def stop(self, flush_s: float = 0.0) -> None: ...

    def offer(self, output) -> RobotVerdict: ...

    def on_target(self, target) -> None: ...

    def operator(self, command: OperatorCommand, who: str) -> Decision: ...

    def describe(self) -> str: ...

    def view(self) -> RobotView: ...


@dataclass(frozen=True)
class RobotLinkSpec:
    """Which robot link to make: `protocol`, the controller's `host` and `port` (it is the server),
    and for BRP its `brp` settings (timeouts, pace, ready timeout)."""
    protocol: RobotProtocol
    host: str
    port: int
    brp: BRPSettings = field(default_factory=BRPSettings)

    def __post_init__(self):
        object.__setattr__(self, "protocol", RobotProtocol(self.protocol))

    def open(self, callbacks: RobotCallbacks | None = None, io=None) -> RobotLink:
        """The link, not started, reporting through `callbacks`."""
        if self.protocol is RobotProtocol.PLAIN:
            return PlainRobotLink(self.host, self.port, callbacks, io=io)
        return BRPSession(self.host, self.port, callbacks, self.brp, io=io)

    def __str__(self) -> str:
        pace = f", pace {self.brp.pace}" if self.protocol is RobotProtocol.BRP else ""
        return f"robot {self.host}:{self.port} ({self.protocol}{pace})"
