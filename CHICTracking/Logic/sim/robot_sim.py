"""`chic-track robot-sim`: a robot controller that speaks OpenIGTLink (plain or BRP) and moves a
simulated end effector carrying the fiducial.

The robot is the server. Its state is the true FiducialToScanner of the fiducial on its end
effector (scanner RAS, mm); every TRANSFORM `CURRENT_POSITION` it reports goes to every
connection, so a scanner simulator connected beside the navigation images the fiducial where the
robot really put it (closing the loop). A STRING whose device name is `CURRENT_POSITION` is a poll:
the poller alone gets a TRANSFORM `CURRENT_POSITION` at once (either protocol; BRP adds STRING
`IS_IN_TARGETING_POS` and `HAS_REACHED_TARGET`, "1" or "0", as the later robots do). The robot's
state (phase, calibration, target, position) belongs to the robot, not to a connection: a
navigation that reconnects finds it as it left it.

Motion model (`MotionModel`): a commanded relative motion C (4x4 in the fiducial frame) is
executed as C with its translation scaled by (1 + `gain_error`), followed by a random error of
`noise_mm` (per axis, 1 sigma) and `noise_deg` (rotation vector, 1 sigma). In BRP mode, the
move to the target at MOVE_TO_TARGET also has a fixed calibration error of `calibration_error_mm`
along x and `calibration_error_deg` about z -- what image feedback (NPOS) then removes.

Plain protocol: TRANSFORM `Correction` = inv(FiducialToScanner) @ TargetToScanner; applied as
pose <- pose @ C. A `CURRENT_POSITION` goes to each client when it connects.

BRP protocol, as the public reference robot (ProstateBRP/CommunicationTest `RobotTestSimulator`,
docs/design.md §8) and the later NPOS extension. Nothing is sent on connect. STRING `CMD_<id>` =
a phase is answered, `ack_delay_s` later, by STRING `ACK_<id>` = the phase and STATUS
`CURRENT_STATUS` (code 1, error name = the phase, status ""), then:

- START_UP: `completion_delay_s` later STATUS `START_UP` 1 (13 NOT_READY with `start_up_not_ready`);
  the robot starts uncalibrated, without a target. Every START_UP is counted (`start_ups`): on a
  real robot it initialises the hardware.
- PLANNING, CALIBRATION: nothing more (the reference sends no completion for them).
- TARGETING: `completion_delay_s` later STATUS `TARGETING` 1, or 13 when not calibrated.
- MOVE_TO_TARGET: without a target STATUS `MOVE_TO_TARGET` 13 and a `CURRENT_POSITION`. With one:
  - `travel_s` 0 (the reference robot): the robot moves to it through its (imperfect) calibration
    in `move_s`, reporting `CURRENT_POSITION` every `report_period_s`, then STATUS
    `MOVE_TO_TARGET` 1 and a last `CURRENT_POSITION`;
  - `travel_s` > 0 (robots that travel, as the later prostate robots): the move through the
    calibration happened after the target was taken -- the robot *travels* to its targeting
    position in `travel_s`, reporting `CURRENT_POSITION` as it goes -- and MOVE_TO_TARGET before it
    is there is answered STATUS `MOVE_TO_TARGET` 13 NOT_READY -- the robot is in MOVE_TO_TARGET
    all the same, and, as the robots measured, travels only while in TARGETING: it stands still
    until TARGETING is commanded again; once there, MOVE_TO_TARGET is the insertion: `move_s` with
    `CURRENT_POSITION` reports (the frame on the end effector stays put), then STATUS
    `MOVE_TO_TARGET` 1 and a last `CURRENT_POSITION`.
- STOP, EMERGENCY, MANUAL: any motion stops the moment the command arrives (before its ACK, unlike
  the reference robot, which reads nothing while it moves), the target is forgotten (a new
  MOVE_TO_TARGET needs a new TARGETING), then ACK, `CURRENT_STATUS`, and `completion_delay_s` later
  STATUS `<phase>` 1. `halt(phase)` does the same on the robot's own initiative, announced by
  STATUS `CURRENT_STATUS` (code 1, error name = the phase) to every connection.
- An unknown phase gets no reply (as the reference), only a log line.
- STRING `CURRENT_STATUS` (a query): STATUS named after the current phase, code 1 (IDLE before
  the first START_UP). STRING `RETRACT_NEEDLE`: STATUS `RETRACT_NEEDLE` 1 once MOVE_TO_TARGET
  completed (the needle is out again: `HAS_REACHED_TARGET` "0"), else 13.

TRANSFORM `CLB_<id>` (the calibration, ZFrameToScanner, in CALIBRATION) and `TGT_<id>` (the
target, a FiducialToScanner, in TARGETING once calibrated) are echoed `ack_delay_s` later as
TRANSFORM `ACK_<id>`; `completion_delay_s` after that STATUS `CALIBRATION` / `TARGET` says 1, or
10 CONFIG_ERROR for a matrix that is not rigid (`core.transforms.require_rigid`) or a target whose
origin is more than `workspace_mm` from the calibrated base, or 13 in the wrong phase. An accepted
target is sent back as TRANSFORM `TARGET` (`reachable_name`: the later robots say
`REACHABLE_TARGET`) after its STATUS. Commands and transfers are handled one at a time, in order of
arrival; a halt goes before whatever waits.

TRANSFORM `NPOS_<id>` (the measured pose M, stamped with its image's acquisition time) in
MOVE_TO_TARGET, with a target and not halted, is echoed at once as TRANSFORM `ACK_<id>` (a share
`npos_ack_loss` of these ACKs is dropped, drawn from the seeded generator); the robot then moves by
inv(M) @ target at once and reports `CURRENT_POSITION`.

Either protocol: a correction or NPOS measured on an image acquired before the robot's last move
ended + `settle_s` (or while it moves) is ignored as stale: it describes where the robot was.

Faults to test the navigation with: `ack=False` ignores every command and transfer (no ACK),
`disconnect_after_moves=N` drops every connection once, right after its N-th move (the move to the
target counts as one; mid-move for the tracker); `refuse` names completions answered with 10
CONFIG_ERROR "refused (fault injection)".
"""
from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from ..core.errors import ConfigurationError, PoseError
from ..core.transforms import exp_so3, invert_rigid, log_so3, orthonormalize, require_rigid, rigid
from ..igtl.brp_protocol import REACHABLE_NAMES, Phase, Transfer
from ..igtl.messages import StatusMessage, StringMessage, TransformMessage
from ..igtl.transport import IGTLServer
from ..tracking.status import HALT_PHASES, StatusCode

log = logging.getLogger(__name__)

IDLE = "IDLE"   # the robot's state before its first command: no workphase
POLL = "CURRENT_POSITION"
QUERIES = ("CURRENT_STATUS", "RETRACT_NEEDLE")


@dataclass(frozen=True)
class MotionModel:
    """Execution error of the simulated robot: fraction, mm (1 sigma), degrees (1 sigma)."""
    gain_error: float = 0.05
    noise_mm: float = 0.05
    noise_deg: float = 0.05
    calibration_error_mm: float = 1.5
    calibration_error_deg: float = 1.0

    def execute(self, motion, rng) -> np.ndarray:
        m = np.array(motion, dtype=float)
        m[:3, 3] *= 1.0 + self.gain_error
        err = np.eye(4)
        err[:3, :3] = exp_so3(np.radians(rng.normal(0.0, self.noise_deg, 3)))
        err[:3, 3] = rng.normal(0.0, self.noise_mm, 3)
        return m @ err

    def calibration_error(self) -> np.ndarray:
        err = np.eye(4)
        err[:3, :3] = exp_so3(np.radians([0.0, 0.0, self.calibration_error_deg]))
        err[:3, 3] = [self.calibration_error_mm, 0.0, 0.0]
        return err


@dataclass
class RobotEvent:
    time: float
    kind: str
    detail: str


@dataclass
class RobotSimConfig:
    """Seconds for delays and periods, mm for the workspace, a fraction for `npos_ack_loss`.
    Every field but `protocol`, `motion`, `disconnect_after_moves`, `settle_s` and `seed` is BRP."""
    protocol: str = "plain"
    motion: MotionModel = field(default_factory=MotionModel)
    ack: bool = True
    disconnect_after_moves: int | None = None
    ack_delay_s: float = 0.2
    completion_delay_s: float = 0.3
    start_up_not_ready: bool = False
    npos_ack_loss: float = 0.0
    refuse: tuple = ()   # completions (START_UP, CALIBRATION, TARGETING, TARGET, MOVE_TO_TARGET) answered 10
    travel_s: float = 2.0
    reachable_name: str = "TARGET"
    workspace_mm: float = 200.0
    move_s: float = 1.0
    report_period_s: float = 0.1
    settle_s: float = 0.05
    seed: int = 0

    def __post_init__(self):
        if self.protocol not in ("plain", "brp"):
            raise ConfigurationError(f"unknown protocol {self.protocol!r}")
        if not 0.0 <= self.npos_ack_loss <= 1.0:
            raise ConfigurationError(f"npos_ack_loss {self.npos_ack_loss} is not a fraction in [0, 1]")
        if self.reachable_name not in REACHABLE_NAMES:
            raise ConfigurationError(f"reachable_name {self.reachable_name!r} is not TARGET or REACHABLE_TARGET")
        if min(self.ack_delay_s, self.completion_delay_s, self.move_s, self.settle_s, self.travel_s) < 0 \
                or self.report_period_s <= 0:
            raise ConfigurationError("delays must be >= 0 s and the report period > 0 s")


class RobotSim:
    """Simulated robot controller. `pose` is the true FiducialToScanner; `events` logs what it got
    and did (kinds: connect, recv, poll, query, phase, refuse, not-ready, unknown, no-ack, move,
    travel, stopped, stale, npos-ack, npos-ack-lost, halt, retract, disconnect). `start_ups` counts
    the START_UPs it was sent; `in_position` says it reached its targeting position (BRP)."""

    def __init__(self, initial_pose, host="127.0.0.1", port=18945, config: RobotSimConfig | None = None):
        self.config = config or RobotSimConfig()
        self._lock = threading.Lock()
        self.pose = orthonormalize(np.asarray(initial_pose, dtype=float))
        self.phase: Phase | str = IDLE
        self.calibration: np.ndarray | None = None   # CLB_<id>: ZFrameToScanner
        self.target: np.ndarray | None = None
        self.moving = False
        self.in_position = False     # at the targeting position of the current target
        self.reached_target = False  # MOVE_TO_TARGET completed, needle not retracted
        self.start_ups = 0
        self.moves = 0
        self.last_move_time = 0.0
        self.events: list[RobotEvent] = []
        self._rng = np.random.default_rng(self.config.seed)
        # its own stream, so that losing ACKs does not change a seeded run's motion noise
        self._loss_rng = np.random.default_rng((self.config.seed, 1))
        self._jobs: collections.deque = collections.deque()
        self._wake = threading.Condition()
        self._abort = threading.Event()   # a halt: the job in hand stops at its next wait
        self._travel_abort = threading.Event()   # a halt or a new target: the travel stops
        self._travel: threading.Thread | None = None
        self._stopping = False
        self._worker = threading.Thread(target=self._work, name="robot-sim", daemon=True)
        self.server = IGTLServer(host, port, on_message=self._received, on_connect=self._connected)

    @property
    def port(self) -> int:
        return self.server.port

    def start(self) -> int:
        port = self.server.start()
        self._worker.start()
        return port

    def stop(self) -> None:
        with self._wake:
            self._stopping = True
            self._abort.set()
            self._travel_abort.set()
            self._wake.notify()
        if self._worker.is_alive():
            self._worker.join(timeout=5.0)
        if self._travel is not None:
            self._travel.join(timeout=5.0)
        self.server.stop()

    def _log(self, kind, detail=""):
        self.events.append(RobotEvent(time.time(), kind, detail))
        log.info("robot-sim %s %s", kind, detail)

    def events_of(self, kind):
        return [e for e in self.events if e.kind == kind]

    def _connected(self, conn):
        self._log("connect", str(conn.peer))
        if self.config.protocol == "plain":
            self.server.send(conn, TransformMessage(self.pose, device_name="CURRENT_POSITION"))

    def _report_position(self):
        with self._lock:
            pose = self.pose.copy()
        self.server.broadcast(TransformMessage(pose, device_name="CURRENT_POSITION"))

    # -- the worker: commands and transfers one at a time, a halt first -------------------------
    def _work(self):
        while True:
            with self._wake:
                while not self._jobs and not self._stopping:
                    self._wake.wait()
                if self._stopping:
                    return
                job, preempts = self._jobs.popleft()
            if preempts:
                self._abort.clear()
            try:
                job()
            except Exception:
                log.exception("robot-sim job failed")

    def _queue(self, job, preempts=False):
        with self._wake:
            if preempts:
                self._abort.set()
                self._jobs.appendleft((job, True))
            else:
                self._jobs.append((job, False))
            self._wake.notify()

    def _wait(self, seconds) -> bool:
        """Sleep `seconds`; False when a halt (or stop) came meanwhile: the job is to end."""
        return not self._abort.wait(seconds)

    # -- motion ------------------------------------------------------------------------------
    def _move_by(self, motion, why):
        with self._lock:
            self.pose = orthonormalize(self.pose @ self.config.motion.execute(motion, self._rng))
        self._moved(why)
        self._report_position()
        self._disconnect_check()

    def _moved(self, why):
        with self._lock:
            self.moves += 1
            self.last_move_time = time.time()
            self.moving = False
        self._log("move", why)

    def _disconnect_check(self):
        n = self.config.disconnect_after_moves
        if n is not None and self.moves == n:
            self._log("disconnect", f"after {self.moves} moves")
            self.server.io.call(self._drop_all)

    def _drop_all(self):
        for conn in list(self.server.connections.values()):
            conn.close("robot-sim disconnects (fault injection)")

    def _fresh(self, message) -> bool:
        with self._lock:
            stale = self.moving or message.timestamp <= self.last_move_time + self.config.settle_s
        if stale:
            self._log("stale", f"{message.device_name} measured before the last move ended, ignored")
        return not stale

    def _move_to_target(self, conn):
        """The open-loop move through the imperfect calibration, in steps of `report_period_s`;
        a halt leaves the robot where the last step put it."""
        with self._lock:
            start = self.pose.copy()
            motion = self.config.motion.execute(
                invert_rigid(start) @ self.target @ self.config.motion.calibration_error(), self._rng)
            self.moving = True
        rotation, translation = log_so3(motion[:3, :3]), motion[:3, 3]
        steps = max(1, int(np.ceil(self.config.move_s / self.config.report_period_s)))
        for k in range(1, steps + 1):
            if not self._wait(self.config.report_period_s):
                with self._lock:
                    self.moving = False
                    self.last_move_time = time.time()
                self._log("stopped", f"MOVE_TO_TARGET after {k - 1} of {steps} steps")
                return
            with self._lock:
                self.pose = orthonormalize(start @ rigid(exp_so3(rotation * k / steps), translation * k / steps))
            self._report_position()
        self._moved("MOVE_TO_TARGET")
        self.server.send(conn, StatusMessage(StatusCode.OK, 0, "", "", device_name=Phase.MOVE_TO_TARGET))
        self._report_position()
        self._disconnect_check()

    # -- travel (BRP robots that travel to a targeting position) ---------------------------------
    def _targeting_position(self) -> np.ndarray:
        """Where the open-loop move through the (imperfect) calibration puts the frame (lock held)."""
        return self.target @ self.config.motion.calibration_error()

    def _ready_to_insert(self) -> bool:
        """In position for MOVE_TO_TARGET (lock held): at the targeting position once travelled, or,
        for a robot that does not travel, as soon as it has a target."""
        if self.target is None:
            return False
        return self.in_position if self.config.travel_s > 0 else not self.moving

    def _start_travel(self) -> None:
        if self._travel is not None:
            self._travel_abort.set()
            self._travel.join(timeout=5.0)
        self._travel_abort.clear()
        self._travel = threading.Thread(target=self._travel_to_position, name="robot-sim-travel", daemon=True)
        self._travel.start()

    def _travel_to_position(self) -> None:
        """The open-loop move to the targeting position in `travel_s`, a CURRENT_POSITION every
        `report_period_s`; a halt (or a new target) leaves the robot where the last step put it."""
        with self._lock:
            start = self.pose.copy()
            motion = self.config.motion.execute(invert_rigid(start) @ self._targeting_position(), self._rng)
            self.moving = True
        self._log("travel", f"to the targeting position in {self.config.travel_s:g} s")
        rotation, translation = log_so3(motion[:3, :3]), motion[:3, 3]
        steps = max(1, int(np.ceil(self.config.travel_s / self.config.report_period_s)))
        k = 0
        while k < steps:
            if self._travel_abort.wait(self.config.report_period_s):
                with self._lock:
                    self.moving = False
                    self.last_move_time = time.time()
                self._log("stopped", f"travel after {k} of {steps} steps")
                return
            with self._lock:
                if self.phase is not Phase.TARGETING:   # the motors run in TARGETING only
                    continue
                k += 1
                self.pose = orthonormalize(start @ rigid(exp_so3(rotation * k / steps), translation * k / steps))
            self._report_position()
        # the arrival is reported before `in_position` says so: whoever learns it (a poll, a test)
        # has every report of the travel queued ahead of what it asks next
        self._report_position()
        with self._lock:
            self.in_position = True
        self._moved("travel to the targeting position")
        self._disconnect_check()

    def _insert(self, conn):
        """MOVE_TO_TARGET at the targeting position: the needle goes in over `move_s` (the frame on
        the end effector stays put), a CURRENT_POSITION every `report_period_s`."""
        steps = max(1, int(np.ceil(self.config.move_s / self.config.report_period_s)))
        for k in range(1, steps + 1):
            if not self._wait(self.config.report_period_s):
                self._log("stopped", f"insertion after {k - 1} of {steps} steps")
                return
            self._report_position()
        with self._lock:
            self.reached_target = True
        self._log("phase", "MOVE_TO_TARGET reached the target")
        self.server.send(conn, StatusMessage(StatusCode.OK, 0, "", "", device_name=Phase.MOVE_TO_TARGET))
        self._report_position()

    # -- queries ----------------------------------------------------------------------------------
    def _query(self, conn, name):
        with self._lock:
            phase, reached = self.phase, self.reached_target
        self._log("query", f"{name} in {phase}")
        if name == "CURRENT_STATUS":
            self.server.send(conn, StatusMessage(StatusCode.OK, 0, "", "", device_name=phase))
            return
        if reached and phase is Phase.MOVE_TO_TARGET:   # RETRACT_NEEDLE
            with self._lock:
                self.reached_target = False
            self._log("retract", "needle retracted")
            self.server.send(conn, StatusMessage(StatusCode.OK, 0, "", "", device_name="RETRACT_NEEDLE"))
        else:
            self.server.send(conn, StatusMessage(StatusCode.NOT_READY, 0, "", "no needle inserted",
                                                 device_name="RETRACT_NEEDLE"))

    # -- protocol --------------------------------------------------------------------------------
    def _received(self, conn, received):
        m = received.message
        if m.message_type == "STRING" and m.device_name == POLL:
            self._log("poll", str(conn.peer))
            with self._lock:
                pose, in_position, reached = self.pose.copy(), self._ready_to_insert(), self.reached_target
            self.server.send(conn, TransformMessage(pose, device_name="CURRENT_POSITION"))
            if self.config.protocol == "brp":
                self.server.send(conn, StringMessage(str(int(in_position)), device_name="IS_IN_TARGETING_POS"))
                self.server.send(conn, StringMessage(str(int(reached)), device_name="HAS_REACHED_TARGET"))
            return
        if self.config.protocol == "brp" and m.message_type == "STRING" and m.device_name in QUERIES:
            self._query(conn, m.device_name)
            return
        self._log("recv", f"{m.message_type} {m.device_name}")
        if self.config.protocol == "plain":
            if m.message_type == "TRANSFORM" and m.device_name == "Correction" and self._fresh(m):
                self._move_by(m.matrix, "Correction")
                self.server.send(conn, StatusMessage(StatusCode.OK, 0, "MOVED", "correction applied",
                                                     device_name="CURRENT_STATUS"))
            return
        prefix = m.device_name[:m.device_name.find("_") + 1]
        if (m.message_type, prefix) not in (("STRING", "CMD_"), ("TRANSFORM", "CLB_"), ("TRANSFORM", "TGT_"),
                                            ("TRANSFORM", "NPOS_")):
            return
        if not self.config.ack:
            self._log("no-ack", f"{m.device_name} ignored")
            return
        ident = m.device_name[len(prefix):]
        if prefix == "CMD_":
            self._command(conn, ident, m.string)
        elif prefix == "NPOS_":
            self._npos(conn, ident, m)
        else:
            matrix = np.asarray(m.matrix, dtype=float)
            kind = Transfer(prefix[:3])
            self._queue(lambda: self._transfer(conn, kind, ident, matrix))

    def _command(self, conn, ident: str, name: str) -> None:
        phase = Phase.parse(name)
        if phase is None:
            self._log("unknown", f"CMD_{ident} {name!r}: not a phase, no reply")
            log.warning("robot-sim: CMD_%s asks for unknown phase %r; not answered", ident, name)
            return
        if phase.is_halt:
            self._halt_now(phase)
            self._log("halt", f"{phase} (commanded)")
            self._queue(lambda: self._phase(conn, ident, phase), preempts=True)
        else:
            self._queue(lambda: self._phase(conn, ident, phase))

    def _halt_now(self, phase: Phase) -> None:
        self._travel_abort.set()
        with self._lock:
            self.phase = phase
            self.target = None
            self.in_position = False

    def halt(self, name: Phase | str) -> None:
        """Go to STOP, EMERGENCY or MANUAL on the robot's own initiative (its operator, a hardware
        fault): motion stops at once, the target is forgotten, NPOS are no longer acknowledged, and
        every connection gets STATUS `CURRENT_STATUS` (code 1, error name = the phase)."""
        phase = Phase.parse(name)
        if phase is None or not phase.is_halt:
            raise ConfigurationError(f"{str(name)!r} is not a halt phase ({', '.join(HALT_PHASES)})")
        self._halt_now(phase)
        self._log("halt", f"{phase} (the robot's own)")

        def announce():
            self._halt_now(phase)   # again: a job past its last wait when the halt came may have set them
            self.server.broadcast(StatusMessage(StatusCode.OK, 0, phase, "", device_name="CURRENT_STATUS"))
        self._queue(announce, preempts=True)

    def _complete(self, conn, phase, code=StatusCode.OK, reason=""):
        if code == StatusCode.OK and phase in self.config.refuse:
            code, reason = StatusCode.CONFIG_ERROR, "refused (fault injection)"
        if code != StatusCode.OK:
            self._log("refuse", f"{phase} {int(code)}: {reason}")
        self.server.send(conn, StatusMessage(code, 0, "", reason, device_name=phase))

    def _phase(self, conn, ident: str, phase: Phase) -> None:
        if not self._wait(self.config.ack_delay_s):
            return
        self.server.send(conn, StringMessage(phase, device_name=f"ACK_{ident}"))
        with self._lock:
            # again for a halt: a job past its last wait when the halt arrived may have set them
            self.phase = phase
            if phase is Phase.START_UP:
                self.start_ups += 1
                self.calibration = self.target = None
            elif phase.is_halt:
                self.target = None
            if phase is Phase.START_UP or phase.is_halt:
                self.in_position = self.reached_target = False
            calibrated, has_target = self.calibration is not None, self.target is not None
            ready = self._ready_to_insert()
        self.server.send(conn, StatusMessage(StatusCode.OK, 0, phase, "", device_name="CURRENT_STATUS"))
        self._log("phase", phase)
        if not phase.completes_itself:
            return
        if phase is Phase.MOVE_TO_TARGET:
            if not has_target:
                self._complete(conn, phase, StatusCode.NOT_READY, "no target: TARGETING first")
                self._report_position()
            elif not ready:
                with self._lock:
                    to_go = float(np.linalg.norm(self.pose[:3, 3] - self._targeting_position()[:3, 3]))
                self._log("not-ready", f"MOVE_TO_TARGET {to_go:.1f} mm from the targeting position")
                self._complete(conn, phase, StatusCode.NOT_READY,
                               f"not in the targeting position yet ({to_go:.1f} mm to go)")
            elif phase in self.config.refuse:
                self._complete(conn, phase)   # `_complete` makes it the injected refusal
                self._report_position()
            elif self.config.travel_s > 0:
                self._insert(conn)
            else:
                self._move_to_target(conn)
            return
        if not self._wait(self.config.completion_delay_s):
            return
        if phase is Phase.START_UP and self.config.start_up_not_ready:
            self._complete(conn, phase, StatusCode.NOT_READY, "device not ready")
        elif phase is Phase.TARGETING and not calibrated:
            self._complete(conn, phase, StatusCode.NOT_READY, "not calibrated: CALIBRATION first")
        else:
            self._complete(conn, phase)

    def _transfer(self, conn, kind: Transfer, ident: str, matrix: np.ndarray) -> None:
        if not self._wait(self.config.ack_delay_s):
            return
        self.server.send(conn, TransformMessage(matrix, device_name=f"ACK_{ident}"))
        if not self._wait(self.config.completion_delay_s):
            return
        if kind is Transfer.CLB:
            self._calibrate(conn, matrix)
        else:
            self._set_target(conn, matrix)

    def _calibrate(self, conn, matrix):
        with self._lock:
            phase = self.phase
        done = Transfer.CLB.completion   # the STATUS that completes a CLB
        if phase is not Phase.CALIBRATION:
            self._complete(conn, done, StatusCode.NOT_READY, f"in {phase}, not CALIBRATION")
            return
        try:
            calibration = require_rigid(matrix, "calibration")
        except PoseError as exc:
            with self._lock:
                self.calibration = None
            self._complete(conn, done, StatusCode.CONFIG_ERROR, str(exc))
            return
        if done in self.config.refuse:
            self._complete(conn, done)   # refused by fault injection: not calibrated
            return
        with self._lock:
            self.calibration = calibration
        self._complete(conn, done)

    def _set_target(self, conn, matrix):
        with self._lock:
            phase, calibration = self.phase, self.calibration
        done = Transfer.TGT.completion   # the STATUS that completes a TGT
        if phase is not Phase.TARGETING or calibration is None:
            why = f"in {phase}, not TARGETING" if phase is not Phase.TARGETING else "not calibrated"
            self._complete(conn, done, StatusCode.NOT_READY, why)
            return
        try:
            target = require_rigid(matrix, "target")
        except PoseError as exc:
            self._complete(conn, done, StatusCode.CONFIG_ERROR, str(exc))
            return
        reach_mm = float(np.linalg.norm((invert_rigid(calibration) @ target)[:3, 3]))
        if reach_mm > self.config.workspace_mm:
            self._complete(conn, done, StatusCode.CONFIG_ERROR,
                           f"target {reach_mm:.0f} mm from the base, workspace {self.config.workspace_mm:.0f} mm")
            return
        if done in self.config.refuse:
            self._complete(conn, done)   # refused by fault injection: the target is not taken
            return
        with self._lock:
            # the same target again (a navigation that reconnected): a robot already there stays
            travel = not (self.in_position and self.target is not None and np.allclose(self.target, target, atol=1e-4))
            self.target = target
            if travel:
                self.in_position = self.reached_target = False
        self._complete(conn, done)
        self.server.send(conn, TransformMessage(target, device_name=self.config.reachable_name))
        if self.config.travel_s > 0 and travel:
            self._start_travel()

    def _npos(self, conn, ident, m):
        with self._lock:
            target = self.target if self.phase is Phase.MOVE_TO_TARGET else None
        if target is None:
            self._log("refuse", f"NPOS_{ident}: not moving to a target (in {self.phase}), not acknowledged")
            return
        if self._loss_rng.random() < self.config.npos_ack_loss:
            self._log("npos-ack-lost", f"ACK_{ident}")
        else:
            self.server.send(conn, TransformMessage(m.matrix, device_name=f"ACK_{ident}"))
            self._log("npos-ack", f"ACK_{ident}")
        try:
            measured = require_rigid(m.matrix, f"NPOS_{ident}")
        except PoseError as exc:
            self._log("refuse", str(exc))
            return
        if self._fresh(m):
            self._move_by(invert_rigid(measured) @ target, f"NPOS_{ident}")
