"""Send DICOM-tracked results out over OpenIGTLink: to every client and, through its gates, the robot.

``dicom-serve --igtl-listen HOST:PORT [--robot HOST:PORT --protocol plain|brp]`` runs a
``TrackingServer`` (the `chic-track serve` server: Slicer and other clients connect to it, send
``TargetToScanner`` into the shared ``TrackingPipeline``, and may stream IMAGEs too).  Each image
that came in over DICOM and was tracked by the ``TrackingWorker`` is published here exactly as
`serve` publishes its own (DESIGN §5): ``FiducialToScanner`` when the pose gates passed,
``Correction`` when a target exists too, the robot link's ``offer`` (plain: ``Correction``; BRP:
``NPOS_<id>`` in MOVE_TO_TARGET — its own workphase gate), and ``CHICStatus`` with the verdict,
a refusal by the robot side turning into code 13/14 like in `serve`.  Every TRANSFORM carries the
image's acquisition time.

What went to whom is recorded in ``corrections`` (one row per recipient and result): recipient
``igtl-clients`` for the broadcast, ``robot <host>:<port> (<protocol>)`` for the robot with
``delivered`` 0 and the gate's reason when the robot side refused.  Neither plain OpenIGTLink nor
BRP's NPOS has a per-message acknowledgement, so ``acknowledged`` stays 0 for them.
"""

from __future__ import annotations

import logging

import numpy as np

from CHICTracking.Logic.correction import orthonormalize
from CHICTracking.Logic.igtl_messages import StatusMessage, TransformMessage
from CHICTracking.Logic.tracking_db import TrackingDB
from CHICTracking.Logic.tracking_pipeline import STATUS_MANUAL_MODE, STATUS_NOT_READY, TrackingOutput

log = logging.getLogger(__name__)

CLIENTS = "igtl-clients"


def robot_refusal_code(reason: str) -> int:
    """13 NOT_READY for a robot that is not (yet) accepting, 14 MANUAL_MODE for one halted
    (the codes `serve` uses)."""
    halted = any(word in reason for word in ("STOP", "MANUAL", "EMERGENCY"))
    return STATUS_MANUAL_MODE if halted else STATUS_NOT_READY


class IGTLPublisher:
    """``publish(output, image, result_id)`` for ``TrackingWorker``; ``tracking_server`` is a
    started ``TrackingServer`` (its ``server`` is the IGTLServer, its ``robot`` the link or None)."""

    def __init__(self, tracking_server, db: TrackingDB):
        self.tracking_server = tracking_server
        self.db = db

    def _robot_name(self) -> str:
        robot = self.tracking_server.robot
        host, port = getattr(robot, "address", ("?", 0))
        return f"robot {host}:{port} ({getattr(robot, 'protocol', type(robot).__name__)})"

    def __call__(self, output: TrackingOutput, image, result_id: int) -> None:
        igtl = self.tracking_server.server
        acquired = output.acquired_time
        if output.pose is not None:
            igtl.broadcast(TransformMessage(output.pose, device_name="FiducialToScanner", timestamp=acquired))
        if output.correction is not None:
            matrix = orthonormalize(np.asarray(output.correction.matrix, dtype=float))
            igtl.broadcast(TransformMessage(matrix, device_name="Correction", timestamp=acquired))
            self.db.add_correction(result_id=result_id, recipient=CLIENTS, device_name="Correction",
                                   matrix=matrix, delivered=True,
                                   reason=f"broadcast to {igtl.client_count()} client(s)")
        code, name, text = output.status_code, output.status_name, output.status_text
        robot = self.tracking_server.robot
        if robot is not None and output.pose is not None:
            verdict = robot.offer(output)
            if verdict.ok or output.robot_ok:
                plain = getattr(robot, "protocol", "") == "plain"
                # plain robots get the correction, BRP robots the measured pose (NPOS)
                sent = output.correction.matrix if plain else output.pose
                self.db.add_correction(result_id=result_id, recipient=self._robot_name(),
                                       device_name="Correction" if plain else "NPOS",
                                       matrix=orthonormalize(np.asarray(sent, dtype=float)),
                                       delivered=verdict.ok, reason=verdict.reason)
            if verdict.ok:
                text += "; robot: " + verdict.reason
            elif output.robot_ok:
                code, name = robot_refusal_code(verdict.reason), verdict.name.upper()
                text += f"; robot refused: {verdict.reason}"
                log.info("robot gate refused: %s", verdict.reason)
        igtl.broadcast(StatusMessage(code, 0, name[:20], text, device_name="CHICStatus", timestamp=acquired))
