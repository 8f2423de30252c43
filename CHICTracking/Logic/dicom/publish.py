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
from ..igtl.robot_reports import RobotSends
from ..tracking.pipeline import TrackingOutput
from .database import CorrectionRecord, TrackingDB

CLIENTS = "igtl-clients"


def corrections_of(output: TrackingOutput, published, robot) -> list[CorrectionRecord]:
    """What ``TrackingServer.publish`` offered for `output` (``published``, its ``Published``),
    as ``corrections`` rows: the broadcast Correction, and what the robot link (``robot``, None
    without one) was sent or refused -- `dicom-serve`'s and `serve --db`'s the same."""
    records = []
    if published.correction is not None:
        records.append(CorrectionRecord(CLIENTS, "Correction", published.correction, True,
                                        f"broadcast to {published.clients} client(s)"))
    verdict = published.robot_verdict
    # an output the tracking gates refused was never meant for the robot: nothing to record
    if verdict is not None and (verdict.ok or output.robot_ok):
        # plain robots get the correction, BRP robots the pose it was computed from (NPOS: the
        # fused or predicted pose when the loop has one, ``TrackingOutput.acting_pose``)
        assert output.correction is not None   # what the robot gates judged
        sent = output.correction.matrix if robot.sends == RobotSends.CORRECTION else output.acting_pose
        host, port = robot.address
        records.append(CorrectionRecord(f"robot {host}:{port} ({robot.protocol})", robot.sends,
                                        orthonormalize(np.asarray(sent, dtype=float)), verdict.ok, verdict.reason))
    return records


class IGTLPublisher:
    """``publish(output, image, result_id)`` for ``TrackingWorker``; ``tracking_server`` is a
    started ``TrackingServer`` (it sends, see ``TrackingServer.publish``; its ``robot`` is the link
    or None)."""

    def __init__(self, tracking_server, db: TrackingDB):
        self.tracking_server = tracking_server
        self.db = db

    def __call__(self, output: TrackingOutput, image, result_id: int):
        """Publish `output` and record what went where; returns the server's `Published`."""
        published = self.tracking_server.publish(output)
        for record in corrections_of(output, published, self.tracking_server.robot):
            self.db.add_correction(result_id, record)
        return published
