"""The per-slice pipeline: detection → classification → pose → verdict (FiducialToScanner).

``Registrar(fiducial, method).register(slice)`` returns a :class:`RegistrationResult`. A result is
``ok`` only when every check passed; otherwise ``reason`` says which failed and no matrix is
given. Checks (both methods unless said):

* enough spots: all tubes but at most one matched (the thesis method needs all nine);
* the fit converged; (model) the weighted residual χ² is below the 1 − 10⁻⁴ quantile of χ²(2K − 6),
  each centre's variance being its fit covariance plus the model's ``model_sigma_mm``²; the RMS residual is at
  most ``max_rms_mm``;
* (model) no tilt-sign ambiguity: the fit started from the other tilt sign is worse by Δχ² ≥ 9
  or lands on the same pose;
* the plane is inside the measurement range: every matched tube is cut with the whole slab
  inside the tube's extent;
* something outside the slice decides between the model's self-symmetric poses (``core.continuity``):
  the previous pose of the same stream when exactly one candidate is continuous with it (``hint``
  "continuity"), else F's axis hint must point along the image normal (or the given direction)
  with a margin; a previous pose that could not decide is named in ``reacquired``;
* the pose is precise enough (:func:`precision_verdict`): its standard errors (from the fit's
  Jacobian and the spots' covariances) are within ``MAX_SE`` (axis direction and spin about it 0.6°,
  depth and centre 0.3 mm), so that an error of 2° or 1 mm would be a 3σ event; where a target point
  is known (``register``'s ``target``), the predicted 1σ error at that point (``core.target_error``)
  must be at most ``max_target_error_mm`` instead of the axis and spin standard errors.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from functools import cache
from typing import Any

import numpy as np
from scipy.stats import chi2 as chi2_dist

from .classification import classify_general, classify_thesis
from .continuity import ContinuityLimits, choose_continuous
from .correction import Gate, GateVerdict
from .errors import ConfigurationError, ImageError, Refusal
from .fiducial_check import find_symmetries
from .fiducial_model import FiducialModel
from .images import SliceImage
from .pose_covariance import fiducial_frame_covariance
from .pose_model import PoseFit, predict_spots, refine_pose, spot_jacobian, start_pose, tilt_sign_partner
from .pose_thesis import thesis_pose
from .spot_detection import centroids_gaussian, centroids_otsu, detect_spots
from .spot_model import fit_spots
from .stage_timer import StageTimer
from .target_error import PointError, TargetPoint, point_error
from .thesis_parameters import ThesisParameters, thesis_parameters_in_plane, thesis_standard_errors
from .transforms import invert_rigid, orthonormalize, plane_to_scanner


class RegistrationMethod(StrEnum):
    """How a slice's pose is found (``Registrar``; its value is what ``--method``, ``register --json``
    and the database say)."""
    MODEL = "model"     # the fiducial model's spots fitted by weighted least squares (core.pose_model)
    THESIS = "thesis"   # the thesis's closed form from the nine labelled centroids (core.pose_thesis)


class Centroid(StrEnum):
    """How the thesis method takes a spot's centre (core.spot_detection)."""
    GAUSSIAN = "gaussian"   # a Gaussian fitted to the spot (thesis §5.1.1)
    OTSU = "otsu"           # the intensity-weighted centre of the peak's component above Otsu's threshold


METHODS = tuple(m.value for m in RegistrationMethod)
CHI2_P_REFUSE = 1e-4
AMBIGUITY_DCHI2 = 9.0
HINT_MARGIN = 0.05
# A pose is only as good as its standard errors: 2° and 1 mm are at least 3.3 σ away.
MAX_SE = {"axis_deg": 0.6, "spin_deg": 0.6, "depth_mm": 0.3, "centre_x_mm": 0.3, "centre_y_mm": 0.3}
# Where the target point is known, its predicted error replaces the angles' standard errors: an
# angle matters only through its lever arm to the point.
ANGLE_SE = ("axis_deg", "spin_deg")
# The tolerance at the target (mm) that is to be a 3σ event: the default precision at the point.
TARGET_TOLERANCE_MM = 2.0
MAX_TARGET_ERROR_MM = round(TARGET_TOLERANCE_MM / 3, 2)


class SymmetryHint(StrEnum):
    """What chose among the model's symmetric poses (``RegistrationResult.hint``; its value is what
    ``register --json``, the database and the STATUS text say)."""
    NONE_NEEDED = "none needed"           # the model has no self-symmetry
    CONTINUITY = "continuity"             # the stream's previous pose (core.continuity)
    IMAGE_NORMAL = "image normal"         # F's axis hint along the image normal
    GIVEN_DIRECTION = "given direction"   # ... along the given RAS direction (--hint-ras)


@dataclass(frozen=True)
class RegistrationResult:
    """Outcome of one slice, never changed once returned (a changed copy is ``dataclasses.replace``).
    Poses map F → scanner RAS (mm); ``standard_errors`` are 1-σ of the thesis parameters (mm,
    degrees) and ``axis_deg`` of the axis direction; ``covariance`` is the fit's 6x6 pose
    covariance they come from, over a right perturbation in the fiducial frame (rad, mm;
    ``core.pose_covariance``), and ``target_error`` the predicted error at the target point the
    precision was judged at (None without one); both are set once the pose is known, also when it
    is refused as too imprecise."""
    ok: bool
    reason: str = ""
    fiducial_to_scanner: np.ndarray | None = None
    spots: int = 0
    spot_positions_ras: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    spot_tubes: list = field(default_factory=list)
    rms_residual_mm: float | None = None
    thesis: ThesisParameters | None = None
    standard_errors: dict | None = None
    covariance: np.ndarray | None = None
    target_error: PointError | None = None
    chi2: float | None = None
    dof: int | None = None
    hint: SymmetryHint | None = None   # None: refused before a pose was chosen
    reacquired: str = ""
    method: RegistrationMethod = RegistrationMethod.MODEL
    fiducial: str = "chic"
    candidates: int = 0
    timings_ms: dict = field(default_factory=dict)

    def as_dict(self, source: str | None = "", slice_index=None) -> dict:
        """One line of ``chic-track register --json`` (docs/design.md §6)."""
        if not self.ok:
            return {"source": source, "slice": slice_index, "ok": False, "error": self.reason,
                    "method": self.method, "fiducial": self.fiducial}
        t = self.thesis
        assert t is not None and self.rms_residual_mm is not None   # an accepted result has both
        return {"source": source, "slice": slice_index, "ok": True,
                "matrix": orthonormalize(self.fiducial_to_scanner).tolist(), "spots": self.spots,
                "rms_residual_mm": round(self.rms_residual_mm, 4), "depth_mm": t.depth_mm,
                "centre_mm": list(t.centre_mm), "elevation_deg": t.elevation_deg,
                "direction_deg": t.direction_deg, "twist_deg": t.twist_deg, "method": self.method,
                "fiducial": self.fiducial, "standard_errors": self.standard_errors, "hint": self.hint,
                "reacquired": self.reacquired or None,
                **(self.target_error.as_dict() if self.target_error is not None else {})}


@dataclass(frozen=True)
class PoseCandidate:
    """One labelling's pose fit: ``fit`` the better pose, ``rival`` the fit from the mirrored tilt
    (None for the thesis method), ``tubes`` (K,) the matched tube indices, ``uv_mm`` (K,2) their
    spot centres in the image plane."""
    fit: PoseFit
    rival: PoseFit | None
    tubes: np.ndarray
    uv_mm: np.ndarray


@dataclass(frozen=True)
class SymmetryChoice:
    """The pose chosen among the model's symmetric ones (``Registrar._apply_hint``):
    ``fiducial_to_plane`` (4x4, mm), ``tubes`` (K,) the spots' tube indices relabelled to it, what
    decided (``hint``) and, when a previous pose was given but could not decide, why (``reacquired``)."""
    fiducial_to_plane: np.ndarray
    tubes: np.ndarray
    hint: SymmetryHint
    reacquired: str = ""


@dataclass(frozen=True)
class ConfirmedSpots:
    """The spots a profile fit confirmed as tubes: ``tubes`` (K,) the tube indices, ``uv_mm``
    (K,2) the fitted centres in the image plane and ``cov_mm2`` (K,2,2) their covariances."""
    tubes: np.ndarray
    uv_mm: np.ndarray
    cov_mm2: np.ndarray


def _better_first(fit: PoseFit, rival: PoseFit, spots: ConfirmedSpots) -> PoseCandidate:
    """The candidate of two fits to the same ``spots``: the lower χ² is the pose, the other its rival."""
    if rival.chi2 < fit.chi2:
        fit, rival = rival, fit
    return PoseCandidate(fit, rival, spots.tubes, spots.uv_mm)


@cache
def chi2_limit(dof: int) -> float:
    """The χ² a fit with ``dof`` degrees of freedom may reach before it is refused."""
    return float(chi2_dist.isf(CHI2_P_REFUSE, max(int(dof), 1)))


class Registrar:
    """Registers slices against one fiducial model with one method (``model`` or ``thesis``).

    ``roi`` = the ``PixelBox`` to search (None: the whole image); ``centroid`` for the
    thesis method: ``gaussian`` (thesis §5.1.1) or ``otsu``; ``hint_ras``: a fixed RAS direction
    for the symmetry hint instead of the image normal; ``continuity``: the motion bound within
    which a previous pose decides the symmetry (`ContinuityLimits`; its age bound is the caller's);
    ``max_target_error_mm``: the precision required at a target point (1σ, mm), when one is given.
    """

    def __init__(self, fiducial="chic", method: str = RegistrationMethod.MODEL, roi=None,
                 centroid: str = Centroid.GAUSSIAN, max_rms_mm: float = 0.5, hint_ras=None,
                 continuity: ContinuityLimits | None = None,
                 max_target_error_mm: float = MAX_TARGET_ERROR_MM):
        if method not in METHODS:
            raise ConfigurationError(f"method {method!r} is not one of {METHODS}")
        self.model = FiducialModel.load(fiducial)
        self.method = RegistrationMethod(method)
        self.roi = roi
        self.centroid = Centroid(centroid)
        self.max_rms_mm = max_rms_mm
        self.hint_ras = None if hint_ras is None else np.asarray(hint_ras, float)
        self.continuity = continuity or ContinuityLimits()
        if not max_target_error_mm > 0:
            raise ConfigurationError(f"max_target_error_mm {max_target_error_mm!r} is not a positive length (mm)")
        self.max_target_error_mm = float(max_target_error_mm)
        self.symmetries = find_symmetries(self.model)

    # ------------------------------------------------------------------ public
    def warm_up(self) -> None:
        """Register one simulated slice of this model, alone and then tracked, so the compiled
        kernels are loaded (or compiled, the first time on a machine) before live images arrive."""
        from .simulate import SimulationOptions, simulate_slice, standard_geometry
        from .thesis_parameters import pose_from_thesis_parameters
        geom = standard_geometry((256, 256))
        pose = pose_from_thesis_parameters(0.0, 10.0, 30.0, 0.0, (64.0, 64.0), geom)
        image = simulate_slice(self.model, pose, geom, SimulationOptions(shape=(256, 256)), np.random.default_rng(0))
        first = self.register(image)
        self.register(image, previous=first.fiducial_to_scanner)   # the tracking path

    def register(self, image: SliceImage, previous=None, target: TargetPoint | None = None) -> RegistrationResult:
        """Register one slice. ``previous``: the last accepted FiducialToScanner (4x4, RAS mm) of
        the same stream, recent enough to count as evidence, or None for a lone slice. It is the
        fit's start and, when continuous with the result, decides the symmetry; otherwise the
        result is exactly what the slice alone gives. ``target``: the point whose predicted error
        decides the precision (a tool's tip in F, a target in RAS), or None for the standard
        errors alone."""
        timer = StageTimer()
        found: dict[str, Any] = {}   # the result's fields as each step gives them: a refusal keeps what came before it
        try:
            with timer.stage("detection"):
                pixels = self._validate(image)
                cands = detect_spots(pixels, image.spacing_mm, self.model.tube_diameter_mm, self.roi)
            found["candidates"] = len(cands)
            p2s = plane_to_scanner(image.ijk_to_ras)
            f2p_prev = None if previous is None else invert_rigid(p2s) @ np.asarray(previous, float)
            if self.method is RegistrationMethod.MODEL:
                candidate = self._model_pose(image, pixels, cands, f2p_prev, timer)
            else:
                candidate = self._thesis_pose(image, pixels, cands, timer)
            fit, tubes, uv = candidate.fit, candidate.tubes, candidate.uv_mm
            found.update(spots=len(tubes), rms_residual_mm=fit.rms_mm, chi2=fit.chi2, dof=fit.dof)
            choice = self._apply_hint(fit.fiducial_to_plane, tubes, p2s, previous)
            f2p, tubes = choice.fiducial_to_plane, choice.tubes
            found.update(hint=choice.hint, reacquired=choice.reacquired)
            found["spot_tubes"] = [self.model.names[k] for k in tubes]
            found["spot_positions_ras"] = np.c_[uv, np.zeros(len(uv)), np.ones(len(uv))] @ p2s.T[:, :3]
            self._verdict(fit, candidate.rival, image, f2p, tubes)
            f2s = orthonormalize(p2s @ f2p)
            covariance = fiducial_frame_covariance(f2p, fit.covariance)
            found.update(thesis=thesis_parameters_in_plane(invert_rigid(p2s) @ f2s),
                         standard_errors=thesis_standard_errors(f2p, fit.covariance), covariance=covariance,
                         target_error=None if target is None else point_error(f2s, covariance, target))
            precision = precision_verdict(found["standard_errors"], found["target_error"], self.max_target_error_mm)
            if not precision.ok:
                raise Refusal(precision.reason)
            ok, reason = True, ""
            found["fiducial_to_scanner"] = f2s
        except (Refusal, ImageError) as exc:
            ok, reason = False, str(exc)
        return RegistrationResult(ok, reason, method=self.method, fiducial=self.model.name,
                                  timings_ms=timer.total(), **found)

    # ------------------------------------------------------------------ steps
    def _validate(self, image: SliceImage) -> np.ndarray:
        px = np.asarray(image.pixels)
        if px.ndim != 2:
            raise ImageError(f"{px.ndim}-D pixel array; a slice is 2-D")
        bad = int(np.count_nonzero(~np.isfinite(px)))
        if bad:
            raise ImageError(f"{bad} of the slice's {px.size} pixels are NaN or infinite")
        if float(np.ptp(px)) <= 0:
            raise Refusal("the image is uniform: no fiducial")
        return np.ascontiguousarray(px, dtype=float)

    def _min_spots(self) -> int:
        return max(len(self.model.tubes) - 1, 6)

    def _model_pose(self, image, pixels, cands, f2p_prev, timer: StageTimer):
        model = self.model
        spacing = np.array(image.spacing_mm)
        uv_all = cands.ij * spacing

        def acceptable(found):
            return (found is not None and found.fit.chi2 <= chi2_limit(found.fit.dof)
                    and found.fit.rms_mm <= self.max_rms_mm)
        best = None
        # Hypotheses are judged by their full fits: that time is pose time, the rest labelling.
        with timer.stage("classification"):
            if len(uv_all) < self._min_spots():
                raise Refusal(f"{len(uv_all)} spots found; {model.name} needs at least {self._min_spots()} "
                              f"of its {len(model.tubes)}")
            if f2p_prev is not None:
                assoc = self._associate(f2p_prev, uv_all, gate_mm=3.0)
                if assoc is not None:
                    with timer.stage("pose"):
                        best = self._fit_tracked(image, pixels, uv_all, assoc[0], assoc[1], f2p_prev)
            if not acceptable(best):
                # Hypotheses level by level, best linear fit first; the first whose full fit the
                # noise explains wins.
                tried: list[tuple[np.ndarray, np.ndarray]] = []
                for level in classify_general(model, uv_all, keep=6):
                    for hyp in level:
                        if any(self._symmetric_labels(hyp, s) for s in tried):
                            continue
                        tried.append((hyp.spots, hyp.tubes))
                        start = start_pose(model, hyp.tubes, uv_all[hyp.spots], hyp.plane_map)
                        with timer.stage("pose"):
                            found = self._fit_hypothesis(image, pixels, uv_all, hyp.spots, hyp.tubes, start)
                        if found is not None and (best is None or acceptable(found) or
                                                  (not acceptable(best) and found.fit.chi2 < best.fit.chi2)):
                            best = found
                        if acceptable(best):
                            break
                    if acceptable(best):
                        break
        if best is None:
            raise Refusal(f"fewer than {self._min_spots()} spots are confirmed by the spot-profile fit")
        with timer.stage("pose"):
            # A tube left out by the classification (a weak spot, an extra dropped in its place) is
            # taken back when a candidate sits where the fitted pose puts it.
            assoc = (self._associate(best.fit.fiducial_to_plane, uv_all, gate_mm=1.0)
                     if len(best.tubes) < len(model.tubes) else None)
            if assoc is not None and len(assoc[1]) > len(best.tubes):
                best = (self._fit_hypothesis(image, pixels, uv_all, assoc[0], assoc[1], best.fit.fiducial_to_plane)
                        or best)
        return best

    def _symmetric_labels(self, hyp, tried) -> bool:
        spots, tubes = tried
        if set(hyp.spots.tolist()) != set(spots.tolist()):
            return False
        mine = dict(zip(hyp.spots.tolist(), hyp.tubes.tolist(), strict=True))
        theirs = dict(zip(spots.tolist(), tubes.tolist(), strict=True))
        return mine == theirs or any(all(s.permutation[theirs[k]] == v for k, v in mine.items())
                                     for s in self.symmetries)

    def _fit_tracked(self, image, pixels, uv_all, spots, tubes, previous):
        """The fit while tracking: the previous pose (``previous``, FiducialToPlane) already gives
        each tube's direction, so the spot profile is fitted once, at the candidates (which may sit
        a pixel off), and the pose refined from the previous one and, as its rival, from the
        result's tilt-sign partner. Returns the :class:`PoseCandidate`, or None when too few spots
        are confirmed."""
        model, sigma = self.model, self.model.model_sigma_mm
        tubes = np.asarray(tubes)
        tangents = predict_spots(model, previous, tubes).tangents
        confirmed = self._confirmed_spots(image, pixels, tubes, uv_all[spots], tangents, iterations=4, drift_px=1)
        if confirmed is None:
            return None
        fit = refine_pose(model, confirmed.tubes, confirmed.uv_mm, confirmed.cov_mm2, previous, sigma_model=sigma)
        rival = refine_pose(model, confirmed.tubes, confirmed.uv_mm, confirmed.cov_mm2,
                            tilt_sign_partner(fit.fiducial_to_plane), sigma_model=sigma)
        return _better_first(fit, rival, confirmed)

    def _fit_hypothesis(self, image, pixels, uv_all, spots, tubes, start):
        """The fit of one labelling from its linear ``start`` (FiducialToPlane): the spot profile at
        the candidates with the start's tube directions, the pose fit from the start and from its
        tilt-sign partner; then the profile fitted again where the better pose puts each spot and
        with its tube directions (the template must match the spot: a few degrees off in a helix's
        direction bias its centre), and both poses refined. Returns the :class:`PoseCandidate`, or
        None when too few spots are confirmed."""
        model, sigma = self.model, self.model.model_sigma_mm
        tubes = np.asarray(tubes)
        predicted = predict_spots(model, start, tubes)
        if not predicted.valid.all():
            return None
        sf = fit_spots(pixels, image.spacing_mm, image.thickness_mm, model.tube_radius_mm, uv_all[spots],
                       predicted.tangents, iterations=3, mask_neighbours=False)
        good = _tube_like(sf, loose=True) & (np.linalg.norm(sf.uv_mm - uv_all[spots], axis=1) < 1.5)
        if good.sum() < self._min_spots():
            return None
        tubes, uv, cov = tubes[good], sf.uv_mm[good], sf.cov_mm2[good]
        fits = [refine_pose(model, tubes, uv, cov, s, sigma_model=sigma, iterations=8)
                for s in (start, tilt_sign_partner(start))]
        best = min(fits, key=lambda f: f.chi2)
        predicted = predict_spots(model, best.fiducial_to_plane, tubes)
        if not predicted.valid.all():
            return None
        confirmed = self._confirmed_spots(image, pixels, tubes, predicted.uv_mm, predicted.tangents, iterations=2,
                                       drift_px=0)
        if confirmed is None:
            return None
        fit = refine_pose(model, confirmed.tubes, confirmed.uv_mm, confirmed.cov_mm2, best.fiducial_to_plane,
                          sigma_model=sigma)
        rival = max(fits, key=lambda f: f.chi2)
        # The mirrored tilt is refined again only if it was anywhere near: its χ² can only
        # fall by about what the better centres change, far less than this margin.
        if rival.chi2 - best.chi2 < 10 * AMBIGUITY_DCHI2:
            rival = refine_pose(model, confirmed.tubes, confirmed.uv_mm, confirmed.cov_mm2, rival.fiducial_to_plane,
                                sigma_model=sigma)
        return _better_first(fit, rival, confirmed)

    def _confirmed_spots(self, image, pixels, tubes, uv_mm, tangents, iterations, drift_px):
        """The slab profile fitted at ``uv_mm`` (K,2) with the tubes' ``tangents`` (K,3) and the spots
        that look like tubes (:func:`_tube_like`, strict); None when fewer than the model needs."""
        sf = fit_spots(pixels, image.spacing_mm, image.thickness_mm, self.model.tube_radius_mm, uv_mm, tangents,
                       iterations=iterations, drift_px=drift_px)
        tube_like = _tube_like(sf, loose=False)
        if tube_like.sum() < self._min_spots():
            return None
        return ConfirmedSpots(tubes[tube_like], sf.uv_mm[tube_like], sf.cov_mm2[tube_like])

    def _thesis_pose(self, image, pixels, cands, timer: StageTimer):
        model = self.model
        spacing = np.array(image.spacing_mm)
        half = int(np.ceil(2.5 * model.tube_radius_mm / min(spacing)))
        with timer.stage("detection"):     # centroids belong to detection
            ij = (centroids_gaussian if self.centroid is Centroid.GAUSSIAN else centroids_otsu)(pixels, cands, half)
        uv_all = ij * spacing
        with timer.stage("classification"):
            labels = classify_thesis(model, uv_all)
        with timer.stage("pose"):
            tp = thesis_pose(model, labels, uv_all)
            tubes = np.array([model.names.index(n) for n in labels])
            spots = np.array(list(labels.values()))
            uv = uv_all[spots]
            predicted = predict_spots(model, tp.fiducial_to_plane, tubes)
            r = predicted.uv_mm - uv
            # The closed form carries no spot covariances: its precision is judged from the scatter
            # of its own residuals (floored at the model's sigma).
            dof = 2 * len(tubes) - 6
            s2 = max(float(np.sum(r ** 2)) / max(dof, 1), model.model_sigma_mm ** 2)
            j = spot_jacobian(predicted.points_mm, predicted.tangents)
            fit = PoseFit(tp.fiducial_to_plane, r, float(np.sum(r ** 2) / s2), dof,
                          np.linalg.pinv(np.einsum("kai,kaj->ij", j, j)) * s2, bool(np.all(predicted.valid)))
        if np.ptp(tp.helix_depths_mm) > 3.0:
            raise Refusal(f"the helix depths disagree by {np.ptp(tp.helix_depths_mm):.2f} mm")
        return PoseCandidate(fit, None, tubes, uv)

    def _associate(self, f2p, uv_all, gate_mm):
        """Tube → nearest candidate (unique, within ``gate_mm``) under pose ``f2p``; None if too few."""
        predicted = predict_spots(self.model, f2p)
        d = np.linalg.norm(predicted.uv_mm[:, None] - uv_all[None], axis=-1)
        d[~predicted.valid] = np.inf
        spots, tubes, used = [], [], set()
        for k in np.argsort(d.min(axis=1)):
            s = int(np.argmin(d[k]))
            if d[k, s] <= gate_mm and s not in used:
                used.add(s)
                spots.append(s)
                tubes.append(int(k))
        if len(tubes) < self._min_spots():
            return None
        order = np.argsort(tubes)
        return np.array(spots)[order], np.array(tubes)[order]

    def _apply_hint(self, f2p, tubes, p2s, previous) -> SymmetryChoice:
        """Choose among the model's symmetric poses: by continuity with ``previous`` (scanner) when
        it decides, else by the default hint."""
        if not self.symmetries:
            return SymmetryChoice(f2p, tubes, SymmetryHint.NONE_NEEDED)
        options = [(f2p, tubes)]
        for s in self.symmetries:
            # Pose·S⁻¹ predicts the same spots with tube k relabelled as perm[k].
            perm = np.asarray(s.permutation)
            options.append((f2p @ invert_rigid(s.matrix), perm[tubes]))
        reacquired = ""
        if previous is not None:
            choice = choose_continuous([p2s @ o[0] for o in options], np.asarray(previous, float), self.continuity)
            if choice.index is not None:
                f2p, tubes = options[choice.index]
                return SymmetryChoice(f2p, np.asarray(tubes), SymmetryHint.CONTINUITY)
            reacquired = choice.reason
        if self.hint_ras is not None:
            direction, hint = invert_rigid(p2s)[:3, :3] @ self.hint_ras, SymmetryHint.GIVEN_DIRECTION
        else:
            direction, hint = np.array([0, 0, 1.0]), SymmetryHint.IMAGE_NORMAL
        scores = [float((o[0][:3, :3] @ self.model.axis_hint) @ direction) for o in options]
        order = np.argsort(scores)[::-1]
        if len(order) > 1 and scores[order[0]] - scores[order[1]] < HINT_MARGIN:
            raise Refusal(f"symmetric poses not resolved: the {hint} is nearly perpendicular to the fiducial axis"
                          + (f", and the {reacquired}" if reacquired else ""))
        f2p, tubes = options[order[0]]
        return SymmetryChoice(f2p, np.asarray(tubes), hint, reacquired)

    def _verdict(self, fit: PoseFit, rival, image, f2p, tubes):
        model = self.model
        if len(tubes) < (len(model.tubes) if self.method is RegistrationMethod.THESIS else self._min_spots()):
            raise Refusal(f"{len(tubes)} spots matched; {model.name} needs {self._min_spots()}")
        if not fit.converged:
            raise Refusal("the pose fit did not converge")
        if self.method is RegistrationMethod.MODEL and fit.dof > 0:
            limit = chi2_limit(fit.dof)
            if fit.chi2 > limit:
                raise Refusal(f"residual {fit.rms_mm:.3f} mm RMS is more than the noise explains "
                              f"(chi2 {fit.chi2:.1f} > {limit:.1f} for {fit.dof} dof)")
        if fit.rms_mm > self.max_rms_mm:
            raise Refusal(f"residual {fit.rms_mm:.3f} mm RMS exceeds {self.max_rms_mm} mm")
        if rival is not None and rival.chi2 - fit.chi2 < AMBIGUITY_DCHI2:
            r_ax = rival.fiducial_to_plane[:3, 2]
            f_ax = fit.fiducial_to_plane[:3, 2]
            if np.degrees(np.arccos(np.clip(r_ax @ f_ax, -1, 1))) > 0.5:
                raise Refusal("tilt sign ambiguous: the mirrored tilt fits almost as well "
                              f"(dchi2 {rival.chi2 - fit.chi2:.1f})")
        # Whole slab inside every matched tube: its centreline extent ± the slab's reach along it
        # (half the slab over the tube's slope to the plane, projected on F's z).
        cross = model.intersect_plane(f2p[2, :3], -f2p[2, 3])
        ftan, axial, valid = cross.tangents[tubes], cross.axial_mm[tubes], cross.valid[tubes]
        across = np.maximum(np.abs(ftan @ f2p[2, :3]), 1e-3 * np.linalg.norm(ftan, axis=1))
        reach = 0.5 * image.thickness_mm * np.abs(ftan[:, 2]) / across
        ext = model.axial_extent_mm()[tubes]
        out = ~valid | (axial - reach < ext[:, 0]) | (axial + reach > ext[:, 1])
        if out.any():
            names = ", ".join(model.names[k] for k in np.asarray(tubes)[out])
            raise Refusal(f"plane outside the measurement range: tube(s) {names} cut at or beyond their ends")


def precision_verdict(standard_errors: dict, target_error: PointError | None,
                      max_target_error_mm: float = MAX_TARGET_ERROR_MM) -> GateVerdict:
    """Check 6, the ``precision`` verdict on a pose: every standard error (mm, degrees) within
    ``MAX_SE``, except that with a ``target_error`` the predicted 1σ error at its point must be at
    most ``max_target_error_mm`` (mm) in place of the axis and spin standard errors."""
    checked = MAX_SE if target_error is None else {k: v for k, v in MAX_SE.items() if k not in ANGLE_SE}
    loose = [f"{k} {standard_errors[k]:.2f}" for k, v in checked.items() if standard_errors[k] > v]
    if loose:
        return GateVerdict(Gate.PRECISION, False, "pose too imprecise to use: standard error " + ", ".join(loose))
    # not "<=": an infinite or NaN prediction must fail
    if target_error is not None and not target_error.rms_mm <= max_target_error_mm:
        return GateVerdict(Gate.PRECISION, False, f"pose too imprecise to use: predicted error at the target "
                                               f"{target_error.rms_mm:.2f} mm > {max_target_error_mm:g} mm")
    return GateVerdict(Gate.PRECISION, True)


def _tube_like(sf, loose: bool) -> np.ndarray:
    """Which fitted spots look like tubes: as bright as the others. Once the template matches each
    tube (``loose`` False: fitted where the pose puts the tube, with its direction), also a centre
    no less certain than 9x the others' variance (a spot taken where nothing is gets a huge
    covariance, which would otherwise hide it from the χ² test) and a fit no worse than twice the
    others' residual (a blob taken for a tube)."""
    ok = sf.amplitude > 0.3 * np.median(sf.amplitude)
    if not loose:
        var = np.trace(sf.cov_mm2, axis1=1, axis2=2)
        ok &= (var < 9 * np.median(var)) & (sf.rms < 2.0 * np.median(sf.rms))
    return ok
