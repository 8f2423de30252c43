"""The Z-frame real-image check: the module's Z-frame sample volume registered slice by slice.

Each of slices 5–11 of ``Resources/SampleData/CoverTemplateMasked.nrrd`` (a real MR volume of the
7-rod Z-frame, see docs/design.md) is registered on its own with the ``zframe``
model. Reported: each slice's verdict and residual, the slice-to-slice spread of the accepted
poses (largest distance of the frame origin from the mean, largest rotation from the mean), and
the difference from its baseline transform — what Slicer's ZFrameRegistration test wrote for slices 6–11.
That file is an ITK transform (LPS; ITK stores the from-parent direction), so the frame-to-RAS pose
it means is ``LPS_TO_RAS · inverse(T_itk) · LPS_TO_RAS``.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..core.errors import ImageError
from ..core.image_io import read_image
from ..core.registration import Registrar
from ..core.transforms import LPS_TO_RAS, invert_rigid, log_so3, rigid, rotation_angle_deg

SAMPLE_DIR = Path(__file__).resolve().parents[2] / "Resources" / "SampleData"
ZFRAME_VOLUME = SAMPLE_DIR / "CoverTemplateMasked.nrrd"
ZFRAME_BASELINE = SAMPLE_DIR / "CoverTemplateMasked-ZFrameRegistration-baseline.tfm"


def read_itk_affine(path) -> np.ndarray:
    """The 4x4 of an ITK AffineTransform_double_3_3 text file (with its centre of rotation)."""
    params = fixed = None
    for line in Path(path).read_text().splitlines():
        if line.startswith("Parameters:"):
            params = np.array(line.split(":", 1)[1].split(), float)
        elif line.startswith("FixedParameters:"):
            fixed = np.array(line.split(":", 1)[1].split(), float)
    if params is None or len(params) != 12:
        raise ValueError(f"{path}: not an ITK 3-D affine transform")
    a, t = params[:9].reshape(3, 3), params[9:]
    c = fixed if fixed is not None else np.zeros(3)
    return rigid(a, t + c - a @ c)


def baseline_zframe_to_ras(path) -> np.ndarray:
    return LPS_TO_RAS @ invert_rigid(read_itk_affine(path)) @ LPS_TO_RAS


def zframe_report(volume_path=ZFRAME_VOLUME, baseline_path=ZFRAME_BASELINE, slices=range(5, 12)) -> dict:
    """Each of ``slices`` of ``volume_path`` registered alone, their spread and their difference
    from the ITK baseline transform; ``text`` holds the printed lines."""
    volume_path, baseline_path = Path(volume_path), Path(baseline_path)
    if not volume_path.exists():
        return {"text": f"Z-frame reference: {volume_path} not found, skipped", "slices": []}
    try:
        vol = read_image(volume_path)
    except ImageError as exc:
        return {"text": f"Z-frame reference unreadable: {exc}", "slices": []}
    reg = Registrar("zframe", "model")
    rows: list[dict] = []
    poses: list[np.ndarray] = []
    lines = ["Z-frame, real MR images (CoverTemplateMasked.nrrd), each slice registered on its own"]
    for k in slices:
        r = reg.register(vol.slice(k))
        matrix = None if not r.ok or r.fiducial_to_scanner is None else r.fiducial_to_scanner.tolist()
        rows.append({"slice": k, "ok": r.ok, "reason": r.reason, "spots": r.spots, "rms_residual_mm": r.rms_residual_mm,
                     "matrix": matrix})
        if r.ok:
            assert r.fiducial_to_scanner is not None   # an accepted result has its pose
            poses.append(r.fiducial_to_scanner)
            lines.append(f"  slice {k:2d}: ok, {r.spots} rods, residual {r.rms_residual_mm:.3f} mm RMS")
        else:
            lines.append(f"  slice {k:2d}: refused ({r.spots} rods): {r.reason}")
    out: dict[str, Any] = {"slices": rows}
    if poses:
        origins = np.array([p[:3, 3] for p in poses])
        mean_t = origins.mean(0)
        rots = [p[:3, :3] for p in poses]
        mean_r = np.linalg.svd(sum(rots))[0] @ np.linalg.svd(sum(rots))[2]
        spread_t = float(np.max(np.linalg.norm(origins - mean_t, axis=1)))
        spread_r = float(max(rotation_angle_deg(mean_r.T @ r) for r in rots))
        out.update(spread_mm=spread_t, spread_deg=spread_r)
        lines.append(f"  slice-to-slice spread: {spread_t:.3f} mm, {spread_r:.3f}° "
                     f"(largest from the mean of {len(poses)} slices)")
        if baseline_path.exists():
            base = baseline_zframe_to_ras(baseline_path)
            mean_pose = rigid(mean_r, mean_t)
            diff = invert_rigid(base) @ mean_pose
            out.update(baseline_diff_mm=float(np.linalg.norm(diff[:3, 3])), baseline_diff_deg=rotation_angle_deg(diff),
                       baseline_diff_vector_mm=diff[:3, 3].tolist(), baseline_diff_axis=log_so3(diff[:3, :3]).tolist())
            lines.append("  difference from baseline.tfm (mean pose in the baseline's frame): "
                         f"{np.linalg.norm(diff[:3, 3]):.3f} mm "
                         f"{np.round(diff[:3, 3], 3).tolist()}, {rotation_angle_deg(diff):.3f}°")
            lines.append("  (ZFrameRegistration fits all slices 6-11 at once and takes the rod centroids by its own "
                         "threshold; here every slice is fitted alone with the rod diameter of models/zframe.json, so "
                         "the difference"
                         " mixes per-slice noise with the two methods' centroid definitions)")
    out["text"] = "\n".join(lines)
    return out
