"""The closed loop over real sockets: robot-sim, `serve`'s TrackingServer with its robot link, an
operator client and scanner-sim imaging the fiducial where the robot put it."""
from CHICTracking.Logic.core.simulate import standard_geometry
from CHICTracking.Logic.igtl.brp_procedure import Pace
from CHICTracking.Logic.igtl.brp_session import BRPSettings
from CHICTracking.Logic.igtl.messages import TransformMessage
from CHICTracking.Logic.igtl.robot_link import RobotLinkSpec
from CHICTracking.Logic.igtl.tracking_server import TrackingServer
from CHICTracking.Logic.igtl.transport import IGTLClient
from CHICTracking.Logic.sim.demo import demo_poses
from CHICTracking.Logic.sim.robot_sim import RobotSim, RobotSimConfig
from CHICTracking.Logic.sim.scanner_sim import ScannerSim
from CHICTracking.Logic.tracking.pipeline import PipelineConfig, TrackingPipeline

from .waiting import WAIT_S, wait_for

GEOMETRY = standard_geometry()
_POSES = demo_poses(GEOMETRY)
TARGET, START = _POSES.target, _POSES.start
# no deadband: every slice's pose that shows the last one's effect goes to the robot (NPOS tests)
EVERY_POSE = PipelineConfig(deadband_sigma=0.0, min_step_mm=0.0, min_step_deg=0.0)
PHASES = ("START_UP", "CALIBRATION", "PLANNING", "TARGETING", "MOVE_TO_TARGET", "STOP", "EMERGENCY", "MANUAL")


class Loop:
    """robot-sim + serve (+ robot link) + operator client + scanner-sim following the robot."""

    def __init__(self, protocol, robot_config=None, pipeline_config=None, link_kwargs=None, roles=None, audit=None):
        self.robot = RobotSim(START, port=0, config=robot_config or RobotSimConfig(protocol=protocol))
        self.robot.start()
        # a test is a simulation: the BRP phases are paced automatically unless the test says otherwise
        settings = BRPSettings(**{"pace": Pace.AUTO, **(link_kwargs or {})})
        self.server = TrackingServer(TrackingPipeline(pipeline_config), port=0, roles=roles, audit=audit,
                                     robot=RobotLinkSpec(protocol, "127.0.0.1", self.robot.port, settings))
        self.link = self.server.robot
        self.server.start()
        self.operator = IGTLClient(queue_size=4096)
        self.operator.connect("127.0.0.1", self.server.port)
        self.scanner = ScannerSim("127.0.0.1", self.server.port, rate_hz=20.0,
                                  follow=("127.0.0.1", self.robot.port), geometry=GEOMETRY)
        self.scanner.connect()
        self.messages = []

    def target(self, target=TARGET):
        self.operator.send(TransformMessage(target, device_name="TargetToScanner"))
        assert wait_for(lambda: self.server.pipeline.target is not None)

    def frames(self, n):
        """Send `n` more slices and wait until the operator has heard each one's verdict (the server
        answers every IMAGE with one CHICStatus: tracked, refused or skipped)."""
        answered = len(self.received("CHICStatus")) + n
        self.scanner.run(frames=self.scanner.sent + n)
        assert wait_for(lambda: len(self.received("CHICStatus")) >= answered, WAIT_S), self.server.stats

    def frames_until(self, condition, frames=4, timeout=2 * WAIT_S) -> bool:
        """Slices keep coming, `frames` at a time, each answered, until `condition()` holds (True)
        or `timeout` s pass (False). How many slices an event takes depends on the machine: the
        server skips the slices that arrive while it tracks one, and the robot ignores a correction
        measured before its last move ended."""
        return wait_for(lambda: self.frames(frames) or condition(), timeout, interval=0.0)

    def received(self, name=None):
        while True:
            r = self.operator.receive(timeout=0)
            if r is None:
                break
            self.messages.append(r.message)
        return [m for m in self.messages if name is None or m.device_name == name]

    def close(self):
        self.scanner.close()
        self.operator.close()
        self.server.stop()
        self.robot.stop()


def moving(loop) -> bool:
    """The BRP session has seen MOVE_TO_TARGET completed: NPOS may flow."""
    return "MOVE_TO_TARGET" in loop.link.protocol_state.completed
