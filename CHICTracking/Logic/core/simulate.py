"""Simulated MR slices of any fiducial model at any pose and scanner plane (docs/design.md §4).

Each voxel (pixel × slab) is supersampled; a sample is bright when it lies within the tube
radius of a centreline (exact closest point on helices, by Newton) and inside the tube's extent,
and not inside an air bubble. Intensity = background + (signal · gain − background) · coverage,
then Rician noise ``|S + σ(n1 + i n2)|``. Only windows around each tube's crossing are rendered,
which keeps a 160×160 slice at 4³ supersampling near 50 ms.

The sub-samples lie on a fixed grid, or with ``jitter`` one at a random place in each cell of that
grid (stratified, drawn from the slice's generator): the coverage is then right on average, and
the rendering's own error is noise that changes from slice to slice instead of a bias that repeats
— at the demo's pose (10° tilt) the mean pose of 200 seeded slices is off by 0.4 of a slice's
standard error in the axis direction with the fixed 4³ grid, by at most 0.16 with jitter. What
fuses many slices of a still frame (``tracking.pose_fusion``, the demo, ``bench-loop``) renders
with it.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from .fiducial_model import FiducialModel, TubeKind
from .images import ImageVolume, SliceImage
from .thesis_parameters import thesis_parameters
from .transforms import invert_rigid, plane_to_scanner


@dataclass
class SimulationOptions:
    """Image model of the standard slice (docs/design.md §4) and the harder conditions.

    Lengths in mm; ``tube_gain`` maps tube names to a signal factor; ``missing`` names tubes with no
    signal; ``bubbles`` air spheres (radius range ``bubble_radius_mm``) are placed inside randomly
    chosen tubes near their crossing; ``blobs`` bright discs are placed at least 4 mm from every spot;
    ``jitter`` places each sub-sample at random in its cell (module docstring).
    """
    shape: tuple = (160, 160)
    signal: float = 1000.0
    background: float = 40.0
    sigma: float = 50.0
    supersample: int = 4
    tube_gain: dict = field(default_factory=dict)
    missing: tuple = ()
    bubbles: int = 0
    bubble_radius_mm: tuple = (0.6, 1.0)
    blobs: int = 0
    blob_radius_mm: tuple = (1.0, 2.5)
    blob_signal: tuple = (800.0, 1500.0)
    jitter: bool = False

    @classmethod
    def harder(cls, model: FiducialModel, rng, **overrides) -> SimulationOptions:
        """docs/design.md §4's harder conditions: σ = 100, per-tube gain 55–100 %, three bubbles, two blobs."""
        gains = rng.uniform(0.55, 1.0, len(model.names))
        opts: dict[str, Any] = dict(sigma=100.0, bubbles=3, blobs=2,
                                    tube_gain={n: float(g) for n, g in zip(model.names, gains, strict=True)})
        opts.update(overrides)
        return cls(**opts)


def standard_geometry(shape=(160, 160), pixel_mm: float = 0.5, slab_mm: float = 2.0, centre_ras=(0.0, 0.0, 0.0),
                      rotation=None) -> np.ndarray:
    """IJKToRAS of a slice centred on ``centre_ras``: by default axial as a DICOM scanner writes it
    (i towards patient left, j towards posterior, normal superior); ``rotation`` (3x3) turns the
    plane about its centre."""
    ei, ej = np.array([-1.0, 0, 0]), np.array([0, -1.0, 0])
    if rotation is not None:
        ei, ej = np.asarray(rotation) @ ei, np.asarray(rotation) @ ej
    n = np.cross(ei, ej)
    rows, cols = shape
    origin = np.asarray(centre_ras, float) - ei * pixel_mm * (cols - 1) / 2 - ej * pixel_mm * (rows - 1) / 2
    return np.column_stack([np.r_[ei * pixel_mm, 0], np.r_[ej * pixel_mm, 0], np.r_[n * slab_mm, 0], np.r_[origin, 1]])


def _closest_on_helix(x, r, t0, w, iterations=4):
    """Parameter z of the point of helix (r, t0, w) nearest to each point x (N,3)."""
    z = x[:, 2].copy()
    if w == 0:
        return z
    for _ in range(iterations):
        a = t0 + w * z
        ca, sa = np.cos(a), np.sin(a)
        cx, cy = r * ca - x[:, 0], r * sa - x[:, 1]
        dx, dy = -r * w * sa, r * w * ca
        g = cx * dx + cy * dy + (z - x[:, 2])
        gp = dx * dx + dy * dy + 1 + cx * (-r * w * w * ca) + cy * (-r * w * w * sa)
        z -= g / gp
    return z


def _inside_tube(model: FiducialModel, k: int, xf):
    """Mask of F points (N,3) within the tube radius of tube k's centreline and its extent."""
    t = model.tubes[k]
    rad = model.tube_radius_mm
    if t.kind == TubeKind.LINE:
        p0, d = np.asarray(t.p0_mm), np.subtract(t.p1_mm, t.p0_mm)
        s = (xf - p0) @ d / (d @ d)
        c = p0 + s[:, None] * d
        return (np.sum((xf - c) ** 2, 1) <= rad * rad) & (s >= 0) & (s <= 1)
    r, t0, w = t.radius_mm, np.radians(t.t0_deg), np.radians(t.w_deg_per_mm)
    z = _closest_on_helix(xf, r, t0, w)
    a = t0 + w * z
    c = np.c_[r * np.cos(a), r * np.sin(a), z]
    return (np.sum((xf - c) ** 2, 1) <= rad * rad) & (z >= t.z_range_mm[0]) & (z <= t.z_range_mm[1])


def spot_truth(model: FiducialModel, fiducial_to_scanner, ijk_to_ras) -> dict:
    """Each tube's mid-slab crossing as pixel coordinates (i, j), or None when not cut."""
    f2p = invert_rigid(plane_to_scanner(ijk_to_ras)) @ fiducial_to_scanner
    cross = model.intersect_plane(f2p[2, :3], -f2p[2, 3])
    sp = np.linalg.norm(ijk_to_ras[:3, :2], axis=0)
    out: dict[str, list[float] | None] = {}
    for k, name in enumerate(model.names):
        if cross.inside[k]:
            p = f2p[:3, :3] @ cross.points[k] + f2p[:3, 3]
            out[name] = [float(p[0] / sp[0]), float(p[1] / sp[1])]
        else:
            out[name] = None
    return out


def render_slice(model, fiducial_to_scanner, ijk_to_ras, options: SimulationOptions | None = None,
                 rng=None) -> np.ndarray:
    """The noise-free slice (rows j, columns i) of ``model`` at ``fiducial_to_scanner``."""
    model = FiducialModel.load(model)
    options = options or SimulationOptions()
    rng = rng if rng is not None else np.random.default_rng(0)
    rows, cols = options.shape
    m = np.asarray(ijk_to_ras, float)
    sp_i, sp_j = np.linalg.norm(m[:3, 0]), np.linalg.norm(m[:3, 1])
    slab = np.linalg.norm(m[:3, 2])
    f2p = invert_rigid(plane_to_scanner(m)) @ np.asarray(fiducial_to_scanner, float)
    p2f = invert_rigid(f2p)
    cross = model.intersect_plane(f2p[2, :3], -f2p[2, 3])
    img = np.full((rows, cols), float(options.background))
    ss = int(options.supersample)
    sub = (np.arange(ss) + 0.5) / ss - 0.5
    rad = model.tube_radius_mm
    spots_uv = []
    bubbles_in = np.bincount(rng.integers(0, len(model.tubes), options.bubbles), minlength=len(model.tubes))
    for k, tube in enumerate(model.tubes):
        if not cross.valid[k]:
            continue
        p = f2p[:3, :3] @ cross.points[k] + f2p[:3, 3]
        g = f2p[:3, :3] @ cross.tangents[k]
        g /= np.linalg.norm(g)
        cos_t = max(abs(g[2]), 0.2)
        extent = rad / cos_t + 0.5 * slab * np.sqrt(1 - cos_t ** 2) / cos_t + 1.0
        spots_uv.append(p[:2])
        if tube.name in options.missing:
            continue
        i0, i1 = int(np.floor((p[0] - extent) / sp_i)), int(np.ceil((p[0] + extent) / sp_i)) + 1
        j0, j1 = int(np.floor((p[1] - extent) / sp_j)), int(np.ceil((p[1] + extent) / sp_j)) + 1
        i0, j0, i1, j1 = max(i0, 0), max(j0, 0), min(i1, cols), min(j1, rows)
        if i1 <= i0 or j1 <= j0:
            continue
        jj, ii, a, b, c = np.meshgrid(np.arange(j0, j1), np.arange(i0, i1), sub, sub, sub * slab, indexing="ij")
        if options.jitter:
            # each sub-sample anywhere in its cell of the grid, not at the cell's centre
            a = a + rng.uniform(-0.5, 0.5, a.shape) / ss
            b = b + rng.uniform(-0.5, 0.5, b.shape) / ss
            c = c + rng.uniform(-0.5, 0.5, c.shape) * slab / ss
        pts_p = np.c_[((ii + a) * sp_i).ravel(), ((jj + b) * sp_j).ravel(), c.ravel()]
        xf = pts_p @ p2f[:3, :3].T + p2f[:3, 3]
        inside = _inside_tube(model, k, xf)
        for _ in range(bubbles_in[k]):
            br = rng.uniform(*options.bubble_radius_mm)
            along = cross.tangents[k] / np.linalg.norm(cross.tangents[k])
            off = rng.normal(size=3)
            off -= (off @ along) * along
            off *= rng.uniform(0, max(rad - br, 0)) / max(np.linalg.norm(off), 1e-12)
            centre = cross.points[k] + along * rng.uniform(-0.8, 0.8) + off
            inside &= np.sum((xf - centre) ** 2, 1) > br * br
        cover = inside.reshape(j1 - j0, i1 - i0, -1).mean(axis=2)
        gain = float(options.tube_gain.get(tube.name, 1.0))
        region = img[j0:j1, i0:i1]
        img[j0:j1, i0:i1] = np.maximum(region,
                                       options.background + (options.signal * gain - options.background) * cover)
    if options.blobs:
        uv = np.array(spots_uv).reshape(-1, 2)
        jj, ii = np.mgrid[0:rows, 0:cols]
        placed = 0
        for _ in range(200 * options.blobs):
            if placed == options.blobs:
                break
            c = np.array([rng.uniform(0, cols * sp_i), rng.uniform(0, rows * sp_j)])
            br = rng.uniform(*options.blob_radius_mm)
            if len(uv) and np.min(np.linalg.norm(uv - c, axis=1)) < br + rad + 4.0:
                continue
            d = np.hypot((ii * sp_i - c[0]), (jj * sp_j - c[1]))
            cover = np.clip((br - d) / sp_i + 0.5, 0, 1)
            img = np.maximum(img, options.background + (rng.uniform(*options.blob_signal) - options.background) * cover)
            placed += 1
    return img


def add_rician_noise(pixels, sigma: float, rng) -> np.ndarray:
    """Magnitude of the signal plus complex Gaussian noise of standard deviation ``sigma``."""
    if sigma <= 0:
        return np.array(pixels, float)
    return np.hypot(pixels + rng.normal(0, sigma, pixels.shape), rng.normal(0, sigma, pixels.shape))


def simulate_slice(model, fiducial_to_scanner, ijk_to_ras, options: SimulationOptions | None = None, rng=None,
                   source: str = "simulated") -> SliceImage:
    """A noisy simulated slice (see :func:`render_slice`) as a :class:`SliceImage`."""
    options = options or SimulationOptions()
    rng = rng if rng is not None else np.random.default_rng()
    clean = render_slice(model, fiducial_to_scanner, ijk_to_ras, options, rng)
    return SliceImage(add_rician_noise(clean, options.sigma, rng), np.asarray(ijk_to_ras, float), source)


SERIES_DESCRIPTION_CHARS = 64   # DICOM LO


def series_description(fiducial: str, elevation_deg: float, direction_deg: float, twist_deg: float,
                       depth_mm: float = 0.0, notes=()) -> str:
    """The DICOM SeriesDescription of a simulated series, from what it was simulated at: the
    fiducial's name and the thesis parameters (degrees; the depth in mm when not 0), then `notes`
    (words for other options that differ from the standard slice), e.g. ``CHIC sim el 20 dir 30 tw
    10``. So two series simulated differently are told apart wherever their series are listed."""
    words = [fiducial.upper(), "sim", f"el {elevation_deg:g}", f"dir {direction_deg:g}", f"tw {twist_deg:g}"]
    if depth_mm:
        words.append(f"depth {depth_mm:g}")
    return " ".join(words + list(notes))[:SERIES_DESCRIPTION_CHARS]


def truth_record(model, fiducial_to_scanner, ijk_to_ras, options: SimulationOptions) -> dict:
    """The truth JSON written beside a simulated image: pose, thesis parameters, spots, options."""
    model = FiducialModel.load(model)
    opts = asdict(options)
    opts["shape"] = list(options.shape)
    return {"fiducial": model.name, "matrix": np.asarray(fiducial_to_scanner).tolist(),
            "ijk_to_ras": np.asarray(ijk_to_ras).tolist(),
            "thesis": thesis_parameters(fiducial_to_scanner, ijk_to_ras).as_dict(),
            "spots_ij": spot_truth(model, fiducial_to_scanner, ijk_to_ras), "options": opts}


def reslice(volume: ImageVolume, ijk_to_ras, shape, slab_samples: int = 5) -> SliceImage:
    """Resample ``volume`` on the slice ``ijk_to_ras``/``shape`` (trilinear, averaged through the
    slab with ``slab_samples`` planes): the thesis's reconstructed-MR-image test."""
    from scipy.ndimage import map_coordinates
    m = np.asarray(ijk_to_ras, float)
    rows, cols = shape
    jj, ii = np.mgrid[0:rows, 0:cols]
    ras_to_vol = np.linalg.inv(volume.ijk_to_ras)
    acc = np.zeros((rows, cols))
    n = np.cross(m[:3, 0], m[:3, 1])
    n /= np.linalg.norm(n)
    slab = np.linalg.norm(m[:3, 2])
    for w in (np.arange(slab_samples) + 0.5) / slab_samples - 0.5:
        ras = m[:3, 0, None, None] * ii + m[:3, 1, None, None] * jj + (m[:3, 3] + n * w * slab)[:, None, None]
        ijk = np.tensordot(ras_to_vol[:3, :3], ras, 1) + ras_to_vol[:3, 3, None, None]
        acc += map_coordinates(volume.voxels, [ijk[2], ijk[1], ijk[0]], order=1, mode="nearest")
    return SliceImage(acc / slab_samples, m, f"reslice of {volume.source}")
