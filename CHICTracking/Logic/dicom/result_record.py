"""A tracked slice as the tracking database stores it: the ``register --json`` line, the crop, the STATUS.

`result_record(output, source, slice_index, published)` turns one ``TrackingOutput`` into the
``results`` row's parts, the same for `dicom-serve`'s worker and `serve --db`: ``line`` is the
``RegistrationResult.as_dict`` line (its standard errors, symmetry hint and re-acquisition included;
``centre_mm`` from the full image's origin even when a crop was tracked), or the STATUS text as
its error when the registration raised; ``crop`` the tracking area's pixel bounds (None: the full
image); ``status`` the CHICStatus -- as sent, the robot's answer included, when ``published`` (an
``igtl.tracking_server.Published``) is given, else the pipeline's -- with whether the pose was
published, whether every robot gate passed, each gate's verdict and the processing time (ms).
"""
from __future__ import annotations

from dataclasses import dataclass

from ..tracking.pipeline import TrackingOutput


@dataclass(frozen=True)
class ResultRecord:
    """What ``TrackingDB.add_result`` stores of one tracked slice (see the module docstring)."""
    line: dict
    crop: list | None   # PixelBox.as_bounds: [i0, i1, j0, j1]
    status: dict


def result_record(output: TrackingOutput, source: str | None, slice_index: int | None,
                  published=None) -> ResultRecord:
    if output.result is not None:
        line = output.result.as_dict(source, slice_index)
    else:
        line = {"source": source, "slice": slice_index, "ok": False, "error": output.status_text}
    code, name, text = output.status_code, output.status_name, output.status_text
    if published is not None and published.status_name:
        code, name, text = published.status_code, published.status_name, published.status_text
    status = {"code": int(code), "name": name, "text": text, "published": output.pose is not None,
              "robot_ok": output.robot_ok,
              "verdicts": [{"name": v.name, "ok": v.ok, "reason": v.reason} for v in output.verdicts],
              "processing_ms": output.processing_ms}
    bounds = output.crop_bounds.as_bounds() if output.crop_bounds is not None else None
    return ResultRecord(line, bounds, status)
