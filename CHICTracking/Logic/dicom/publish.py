"""Send DICOM-tracked results out over OpenIGTLink: to every client and, through its gates, the robot.

``dicom-serve --igtl-listen HOST:PORT [--robot HOST:PORT --protocol plain|brp]`` runs a
``TrackingServer`` (the `chic-track serve` server: Slicer and other clients connect to it, send
``TargetToScanner`` into the shared ``TrackingPipeline``, and may stream IMAGEs too).  Each image
that came in over DICOM and was tracked by the ``TrackingWorker`` goes out through
``TrackingServer.publish``, exactly as `serve` publishes its own (docs/design.md §5):
``FiducialToScanner`` when the pose gates passed, ``Correction`` when a target exists too, the
robot link's ``offer`` (plain: ``Correction``; BRP: ``NPOS_<id>`` in MOVE_TO_TARGET — its own
workphase gate), and ``CHICStatus`` with the verdict, a refusal by the robot side turning into
code 13/14 like in `serve`.  Every TRANSFORM carries the image's acquisition time.

What went to whom is recorded in ``corrections`` (one row per recipient and result): recipient
``igtl-clients`` for the broadcast, ``robot <host>:<port> (<protocol>)`` for the robot with
``delivered`` 0 and the gate's reason when the robot side refused.  Neither plain OpenIGTLink nor
BRP's NPOS has a per-message acknowledgement, so ``acknowledged`` stays 0 for them.
"""

from __future__ import annotations

import numpy as np

from ..core.transforms import orthonormalize
from ..tracking.pipeline import TrackingOutput
from .database import TrackingDB

CLIENTS = "igtl-clients"


class IGTLPublisher:
    """``publish(output, image, result_id)`` for ``TrackingWorker``; ``tracking_server`` is a
    started ``TrackingServer`` (it sends, see ``TrackingServer.publish``; its ``robot`` is the link
    or None)."""

    def __init__(self, tracking_server, db: TrackingDB):
        self.tracking_server = tracking_server
        self.db = db

    def _robot_name(self) -> str:
        robot = self.tracking_server.robot
        host, port = robot.address
        return f"robot {host}:{port} ({robot.protocol})"

    def __call__(self, output: TrackingOutput, image, result_id: int):
        """Publish `output` and record what went where; returns the server's `Published`."""
        published = self.tracking_server.publish(output)
        if published.correction is not None:
            self.db.add_correction(result_id=result_id, recipient=CLIENTS, device_name="Correction",
                                   matrix=published.correction, delivered=True,
                                   reason=f"broadcast to {published.clients} client(s)")
        verdict = published.robot_verdict
        # an output the tracking gates refused was never meant for the robot: nothing to record
        if verdict is not None and (verdict.ok or output.robot_ok):
            sends = self.tracking_server.robot.sends
            # plain robots get the correction, BRP robots the pose it was computed from (NPOS)
            sent = output.correction.matrix if sends == "Correction" else output.acting_pose
            self.db.add_correction(result_id=result_id, recipient=self._robot_name(), device_name=sends,
                                   matrix=orthonormalize(np.asarray(sent, dtype=float)),
                                   delivered=verdict.ok, reason=verdict.reason)
        return published
