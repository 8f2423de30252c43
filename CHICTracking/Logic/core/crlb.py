"""Cramér–Rao lower bound of the pose from the image model.

The image model is the slab profile of :mod:`spot_model` for every tube the plane cuts, with
amplitude (signal − background) per tube and a common background; noise Gaussian with the
simulation's σ (Rician noise is Gaussian where the signal is, which is where the information is).
The Fisher information over the six pose parameters (a left perturbation (δθ, δt) of
FiducialToPlane) and the nuisance amplitudes and background is JᵀJ/σ², J the derivative of every
pixel (central differences for the pose, exact for the nuisances); its inverse's pose block is
mapped to the thesis parameters. Bounds are 1-σ: mm and degrees.

Only the spots the image holds carry information: a tube the plane cuts but ``options.missing``
names (no signal, as ``simulate`` renders it) is left out of the image model, pose and amplitude
alike, so the bound is that of the spots actually present, as the fit sees them.

The spot shapes are held at the truth's: a pose perturbation moves each spot's centre, not its
slab profile, so the bound is that of the centres (with the amplitudes and background) -- what the
fit, which takes each spot's shape from the pose and fits only its centre, can reach. Counting the
shape's change with the tube direction made the bound dishonest: the template smears a near-
perpendicular spot by a 0.1 mm floor along the tube's in-plane direction, which swings by 1/tilt
per radian of rotation (the bound on the rotation about the tilt axis fell from 0.21° at 0° tilt to
0.014° at 0.05° while the fit's scatter stayed 0.21°), and it renders a slanted spot's sharp sides
on a 0.1 mm grid, whose aliasing read as information (2x at 15°-30° tilt). Resolved finely
(oversample 25), the shape lowers the bound on one rotation by at most ~15 % at 5°-15° tilt, and
not at all at 0°.
"""
from __future__ import annotations

import numpy as np

from .fiducial_model import FiducialModel
from .pose_model import predict_spots
from .simulate import SimulationOptions
from .spot_model import render_spots
from .thesis_parameters import thesis_standard_errors
from .transforms import invert_rigid, perturb, plane_to_scanner


def pose_crlb(model, fiducial_to_scanner, ijk_to_ras, options: SimulationOptions | None = None) -> dict:
    """1-σ lower bounds (``depth_mm`` … ``twist_deg``, ``axis_deg``) for one simulated slice, from
    the spots present (the tubes cut and not in ``options.missing``)."""
    f2p = invert_rigid(plane_to_scanner(ijk_to_ras)) @ np.asarray(fiducial_to_scanner, float)
    return thesis_standard_errors(f2p, pose_covariance(model, fiducial_to_scanner, ijk_to_ras, options))


def pose_covariance(model, fiducial_to_scanner, ijk_to_ras, options: SimulationOptions | None = None) -> np.ndarray:
    """The 6x6 lower bound of the pose covariance for one simulated slice: over a left perturbation
    (rotation vector rad, translation mm) of FiducialToPlane about the plane origin, from the spots
    present (the tubes cut and not in ``options.missing``)."""
    model = FiducialModel.load(model)
    options = options or SimulationOptions()
    f2p = invert_rigid(plane_to_scanner(ijk_to_ras)) @ np.asarray(fiducial_to_scanner, float)
    spacing = tuple(np.linalg.norm(np.asarray(ijk_to_ras)[:3, :2], axis=0))
    thickness = float(np.linalg.norm(np.asarray(ijk_to_ras)[:3, 2]))
    cut = predict_spots(model, f2p).inside
    present = np.array([name not in options.missing for name in model.names])
    tubes = np.nonzero(cut & present)[0]
    amp = np.array([options.signal * options.tube_gain.get(model.names[k], 1.0) - options.background for k in tubes])
    shapes = predict_spots(model, f2p, tubes).tangents

    def image(pose, amplitudes=amp, background=options.background):
        spots = predict_spots(model, pose, tubes)
        return render_spots(options.shape, spacing, thickness, model.tube_radius_mm, spots.uv_mm, shapes,
                            amplitudes, background)
    cols = []
    for i in range(6):
        h = 1e-4 if i < 3 else 1e-3
        d = np.zeros(6)
        d[i] = h
        cols.append(((image(perturb(f2p, d)) - image(perturb(f2p, -d))) / (2 * h)).ravel())
    for n in range(len(tubes)):
        unit = np.zeros(len(tubes))
        unit[n] = 1.0
        cols.append(image(f2p, unit, 0.0).ravel())
    cols.append(np.ones(int(np.prod(options.shape))))
    jac = np.array(cols).T
    fisher = jac.T @ jac / options.sigma ** 2
    return np.linalg.inv(fisher)[:6, :6]
