"""The verdict on one slice the Slicer module tracked: the pipeline's output and the slice's origin.

Frames: `matrix` is FiducialToScanner in world RAS (Slicer's world = scanner patient RAS), mm.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..tracking.pipeline import TrackingOutput
from ..tracking.status import VERDICT_CODES, Verdict


@dataclass
class TrackingResult:
    """The verdict on one slice: the pipeline's `TrackingOutput` and where the slice came from.

    `ok` is True only when the pipeline published the pose (registration and pose gates passed)
    and it was written to the output transform; then `matrix` is that FiducialToScanner (world
    RAS, orthonormalized), otherwise None and `reason` says why. `spots`, `rms_residual_mm`,
    `thesis`, `spot_positions_ras`/`spot_tubes`, `standard_errors` (1-sigma, mm and degrees) and
    `hint` describe the registration even when the gates refused it. `status_name`/`status_code`/
    `status_text` are the CHICStatus. `time_s` is the image's acquisition time in seconds since
    the epoch; `error` says why no slice could be taken from the volume (no `output` then).
    """
    output: TrackingOutput | None
    frame: int | None = None
    source: str = ""
    time_s: float = 0.0
    fiducial: str = ""
    method: str = ""
    error: str = ""
    error_status: Verdict = Verdict.BAD_IMAGE

    @property
    def _registration(self):
        return None if self.output is None else self.output.result

    @property
    def ok(self) -> bool:
        return self.output is not None and self.output.pose is not None

    @property
    def matrix(self) -> np.ndarray | None:
        # the pose exactly when `ok`: the pipeline publishes one only when its gates passed
        return None if self.output is None else self.output.pose

    @property
    def reason(self) -> str:
        if self.output is None:
            return self.error
        if self.ok:
            return ""
        failed = next((v for v in self.output.verdicts if not v.ok), None)
        if self.output.status_name is Verdict.QUALITY and failed is not None:
            return f"pose refused: {failed.reason}"
        if self.output.status_name is Verdict.NOT_FOUND and failed is not None:
            return failed.reason
        return self.output.status_text

    @property
    def status_name(self) -> Verdict:
        return self.error_status if self.output is None else Verdict(self.output.status_name)

    @property
    def status_code(self) -> int:
        return int(VERDICT_CODES[self.status_name])

    @property
    def status_text(self) -> str:
        return f"not tracked: {self.error}" if self.output is None else self.output.status_text

    @property
    def processing_ms(self) -> float:
        return 0.0 if self.output is None else self.output.processing_ms

    def _field(self, name, default=None):
        registration = self._registration
        return default if registration is None else getattr(registration, name)

    spots = property(lambda self: int(self._field("spots", 0)))
    thesis = property(lambda self: self._field("thesis"))
    timings_ms = property(lambda self: dict(self._field("timings_ms", None) or {}))
    spot_positions_ras = property(lambda self: self._field("spot_positions_ras"))
    spot_tubes = property(lambda self: list(self._field("spot_tubes", None) or []))
    standard_errors = property(lambda self: self._field("standard_errors"))
    covariance = property(lambda self: self._field("covariance"))
    hint = property(lambda self: self._field("hint", ""))

    @property
    def rms_residual_mm(self) -> float:
        rms = self._field("rms_residual_mm")
        return float("nan") if rms is None else float(rms)

    @property
    def qualityText(self) -> str:
        return f"{self.spots} spots, RMS {self.rms_residual_mm:.3f} mm, {self.processing_ms:.0f} ms"

    @property
    def fused_thesis(self):
        """The fused pose's thesis parameters of an accepted result (None: not fused)."""
        loop = None if self.output is None else self.output.loop
        return None if loop is None or loop.fused is None else loop.thesis
