"""Fiducial models as data: tube centrelines (lines and helices) and their plane crossings.

All coordinates are in the fiducial frame F (mm): origin on the model's axis at mid-length, +z
along the axis (docs/design.md §1). A *line* tube runs from ``p0_mm`` to ``p1_mm``; a *helix* tube is
``c(z) = (r cos t(z), r sin t(z), z)`` with ``t(z) = t0 + w z`` (degrees, degrees per mm) for z in
``z_range_mm``; a straight tube parallel to the axis is a helix with ``w = 0``.

JSON format (one object per model; built-ins ``chic`` and ``zframe`` ship in ``models/``)::

    {"name": "chic", "tube_diameter_mm": 3.0, "axis_hint": [0, 0, 1],
     "tubes": [{"name": "R0", "role": "cruciate", "type": "helix", "radius_mm": 12.5,
                "t0_deg": 0, "w_deg_per_mm": 0, "z_range_mm": [-25, 25]},
               {"name": "C1", "role": "rod", "type": "line", "p0_mm": [30, -30, -30],
                "p1_mm": [30, -30, 30]}, ...]}

``axis_hint`` is the F direction whose sign the symmetry hint fixes (docs/design.md §2);
``model_sigma_mm`` (default 0.02) is how far real spots may sit from the nominal centrelines
(manufacturing, distortion, what the spot profile leaves out): it floors each spot's variance.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

import numpy as np
from numba import njit

from .errors import ModelError

MODELS_DIR = Path(__file__).with_name("models")
# A model file is a few kilobytes; past this it is not one, and it is refused on its size before it
# is read: parsing JSON allocates a few tens of times the text (docs/design.md §9, "Input limits").
MAX_MODEL_FILE_BYTES = 1 << 20


class TubeRole(StrEnum):
    """A tube's part in the design (its colour in the views; the thesis method labels and fits by it)."""
    CRUCIATE = "cruciate"   # thesis red: their angles about the axis give the in-plane rotation
    HELIX = "helix"         # thesis blue: their angles, past that rotation, give the depth
    TWIST = "twist"         # thesis green
    ROD = "rod"             # any other tube (the default)


class TubeKind(StrEnum):
    """A tube centreline's shape (the model file's ``type``)."""
    LINE = "line"     # a straight segment p0_mm -> p1_mm
    HELIX = "helix"   # radius_mm about F's z, angle t0_deg + w_deg_per_mm * z over z_range_mm


ROLES = tuple(r.value for r in TubeRole)


@dataclass(frozen=True)
class Tube:
    """One tube centreline. Helix angles in degrees, lengths in mm (fiducial frame)."""
    name: str
    role: TubeRole
    kind: TubeKind
    p0_mm: tuple = (0.0, 0.0, 0.0)
    p1_mm: tuple = (0.0, 0.0, 0.0)
    radius_mm: float = 0.0
    t0_deg: float = 0.0
    w_deg_per_mm: float = 0.0
    z_range_mm: tuple = (0.0, 0.0)

    def as_dict(self) -> dict:
        d: dict[str, object] = {"name": self.name, "role": self.role, "type": self.kind}
        if self.kind == TubeKind.LINE:
            d.update(p0_mm=list(self.p0_mm), p1_mm=list(self.p1_mm))
        else:
            d.update(radius_mm=self.radius_mm, t0_deg=self.t0_deg,
                     w_deg_per_mm=self.w_deg_per_mm, z_range_mm=list(self.z_range_mm))
        return d


@dataclass(frozen=True)
class PlaneCrossing:
    """Where each tube's centreline meets a plane (fiducial frame, mm).

    ``points`` (M,3) crossing points; ``tangents`` (M,3) d(centreline)/d(param) there;
    ``axial_mm`` (M,) the crossing's position along the tube measured as its F z (lines: the z of
    the point); ``inside`` (M,) whether the crossing lies within the tube's extent; ``valid`` (M,)
    whether a crossing was found at all.
    """
    points: np.ndarray
    tangents: np.ndarray
    axial_mm: np.ndarray
    inside: np.ndarray
    valid: np.ndarray


@dataclass
class FiducialModel:
    """A fiducial model: named tubes of one diameter. Construct with ``from_dict``/``load``."""
    name: str
    tubes: list
    tube_diameter_mm: float
    axis_hint: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    description: str = ""
    model_sigma_mm: float = 0.02

    def __post_init__(self):
        if len(self.tubes) < 3:
            raise ModelError(f"model {self.name!r} has {len(self.tubes)} tubes; at least 3 are needed")
        names = [t.name for t in self.tubes]
        if len(set(names)) != len(names):
            raise ModelError(f"model {self.name!r} has duplicate tube names")
        self.axis_hint = np.asarray(self.axis_hint, float)
        for what, value in (("tube_diameter_mm", self.tube_diameter_mm), ("model_sigma_mm", self.model_sigma_mm)):
            if not (np.isfinite(value) and value > 0):
                raise ModelError(f"model {self.name!r}: {what} {value} is not a positive length")
        if self.axis_hint.shape != (3,) or not np.all(np.isfinite(self.axis_hint)) or not np.any(self.axis_hint):
            raise ModelError(f"model {self.name!r}: axis_hint {self.axis_hint.tolist()} is not a direction")
        for t in self.tubes:
            _check_tube(t, self.name)
        m = len(self.tubes)
        kind = np.zeros(m, np.int64)
        p0, d, helix, zlim = np.zeros((m, 3)), np.zeros((m, 3)), np.zeros((m, 3)), np.zeros((m, 2))
        for k, t in enumerate(self.tubes):
            if t.kind == TubeKind.LINE:
                p0[k], d[k] = t.p0_mm, np.subtract(t.p1_mm, t.p0_mm)
                zlim[k] = sorted((t.p0_mm[2], t.p1_mm[2]))
            else:
                kind[k] = 1
                helix[k] = (t.radius_mm, np.radians(t.t0_deg), np.radians(t.w_deg_per_mm))
                zlim[k] = t.z_range_mm
        # Flat arrays for the compiled crossing kernels: kind (0 line, 1 helix), a line's point and
        # direction (p1 − p0), a helix's radius, t0 and w (radians), each tube's F-z extent.
        self.kernel_arrays = (kind, p0, d, helix, zlim)

    # ---------------------------------------------------------------- construction / export
    @classmethod
    def from_dict(cls, data: dict) -> FiducialModel:
        """The model of a parsed JSON object (module docstring). Anything else -- a missing field, a
        field of another type or length, a number that is not finite, a tube without extent -- is
        a ModelError naming the field."""
        top = _Fields(data, "fiducial model")
        tubes = []
        for index, item in enumerate(top.list("tubes")):
            t = _Fields(item, f"tube {index}")
            name = t.text("name")
            t.where = f"tube {name!r}"
            role, kind = t.text("role", "rod"), t.text("type", "helix")
            if role not in ROLES:
                raise ModelError(f"{t.where}: role {role!r} is not one of {ROLES}")
            if kind == TubeKind.LINE:
                tubes.append(Tube(name, TubeRole(role), TubeKind.LINE, t.numbers("p0_mm", 3), t.numbers("p1_mm", 3)))
            elif kind == TubeKind.HELIX:
                tubes.append(Tube(name, TubeRole(role), TubeKind.HELIX, radius_mm=t.number("radius_mm"),
                                  t0_deg=t.number("t0_deg"), w_deg_per_mm=t.number("w_deg_per_mm"),
                                  z_range_mm=t.numbers("z_range_mm", 2)))
            else:
                raise ModelError(f"{t.where}: type {kind!r} is not 'line' or 'helix'")
        return cls(top.text("name"), tubes, top.number("tube_diameter_mm"),
                   np.array(top.numbers("axis_hint", 3, (0.0, 0.0, 1.0))), top.text("description", ""),
                   top.number("model_sigma_mm", 0.02))

    @classmethod
    def load(cls, name_or_path) -> FiducialModel:
        """A built-in model by name (``chic``, ``zframe``) or a JSON file path."""
        if isinstance(name_or_path, FiducialModel):
            return name_or_path
        text = str(name_or_path)
        path = MODELS_DIR / f"{text}.json" if (MODELS_DIR / f"{text}.json").exists() else Path(text)
        if not path.exists():
            raise ModelError(f"no built-in fiducial {text!r} and no such file "
                             f"(built-ins: {', '.join(builtin_models())})")
        if not path.is_file() or path.stat().st_size > MAX_MODEL_FILE_BYTES:
            raise ModelError(f"{path} is not a fiducial model file: a model is a regular file of at most "
                             f"{MAX_MODEL_FILE_BYTES} bytes")
        try:
            data = json.loads(path.read_bytes())
        except (OSError, ValueError, RecursionError) as exc:   # ValueError: not JSON, or not UTF-8
            raise ModelError(f"cannot read fiducial model {path}: {exc}") from None
        return cls.from_dict(data)

    def as_dict(self) -> dict:
        return {"name": self.name, "description": self.description,
                "tube_diameter_mm": self.tube_diameter_mm, "axis_hint": self.axis_hint.tolist(),
                "model_sigma_mm": self.model_sigma_mm,
                "tubes": [t.as_dict() for t in self.tubes]}

    def scaled(self, factor: float) -> FiducialModel:
        """The same layout with every length multiplied by ``factor`` (helix pitch divided)."""
        tubes = []
        for t in self.tubes:
            if t.kind == TubeKind.LINE:
                tubes.append(Tube(t.name, t.role, TubeKind.LINE, tuple(np.multiply(t.p0_mm, factor)),
                                  tuple(np.multiply(t.p1_mm, factor))))
            else:
                tubes.append(Tube(t.name, t.role, TubeKind.HELIX, radius_mm=t.radius_mm * factor, t0_deg=t.t0_deg,
                                  w_deg_per_mm=t.w_deg_per_mm / factor,
                                  z_range_mm=tuple(np.multiply(t.z_range_mm, factor))))
        return FiducialModel(self.name, tubes, self.tube_diameter_mm * factor, self.axis_hint, self.description,
                             self.model_sigma_mm * factor)

    # ---------------------------------------------------------------- geometry
    @property
    def names(self) -> list:
        return [t.name for t in self.tubes]

    @property
    def tube_radius_mm(self) -> float:
        return 0.5 * self.tube_diameter_mm

    def centreline_points(self, n: int = 50) -> list:
        """Each tube's centreline sampled at ``n`` points, list of (n,3) arrays in F (mm)."""
        out = []
        for t in self.tubes:
            if t.kind == TubeKind.LINE:
                s = np.linspace(0, 1, n)[:, None]
                out.append(np.asarray(t.p0_mm) + s * np.subtract(t.p1_mm, t.p0_mm))
            else:
                z = np.linspace(t.z_range_mm[0], t.z_range_mm[1], n)
                a = np.radians(t.t0_deg + t.w_deg_per_mm * z)
                out.append(np.c_[t.radius_mm * np.cos(a), t.radius_mm * np.sin(a), z])
        return out

    def axial_extent_mm(self) -> np.ndarray:
        """(M,2) F-z range covered by each tube."""
        return self.kernel_arrays[4].copy()

    def intersect_plane(self, normal, offset: float) -> PlaneCrossing:
        """Crossings of every centreline with the plane ``normal · x = offset`` (F, mm)."""
        c = self.intersect_planes(np.asarray(normal, float)[None], np.array([offset], float))
        return PlaneCrossing(c.points[0], c.tangents[0], c.axial_mm[0], c.inside[0], c.valid[0])

    def intersect_planes(self, normals, offsets) -> PlaneCrossing:
        """Crossings with P planes ``normals[p] · x = offsets[p]``: every array gains a leading P axis."""
        pts, tan, inside, valid = _intersect_planes(*self.kernel_arrays, np.asarray(normals, float).reshape(-1, 3),
                                                    np.asarray(offsets, float).ravel())
        return PlaneCrossing(pts, tan, pts[..., 2], inside, valid)


class _Fields:
    """Typed access to the fields of one JSON object, each failure a ModelError naming the field."""

    def __init__(self, data, where: str):
        if not isinstance(data, dict):
            raise ModelError(f"{where} is {type(data).__name__} {str(data)[:40]!r}, not a JSON object")
        self.data, self.where = data, where

    def _get(self, key, default):
        if key in self.data:
            return self.data[key]
        if default is None:
            raise ModelError(f"{self.where}: field {key!r} is missing")
        return default

    def text(self, key, default=None) -> str:
        value = self._get(key, default)
        if not isinstance(value, str):
            raise ModelError(f"{self.where}: {key} is {str(value)[:40]!r}, not a string")
        return value

    def list(self, key) -> list:
        value = self._get(key, None)
        if not isinstance(value, list):
            raise ModelError(f"{self.where}: {key} is {str(value)[:40]!r}, not a list")
        return value

    def number(self, key, default=None) -> float:
        return _finite(self._get(key, default), f"{self.where}: {key}")

    def numbers(self, key, count, default=None) -> tuple:
        value = self._get(key, default)
        if not isinstance(value, (list, tuple)) or len(value) != count:
            raise ModelError(f"{self.where}: {key} is {str(value)[:40]!r}, not {count} numbers")
        return tuple(_finite(v, f"{self.where}: {key}") for v in value)


def _finite(value, what) -> float:
    # bool is an int to Python, not a length to anyone
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ModelError(f"{what} is {str(value)[:40]!r}, not a number")
    try:
        number = float(value)
    except OverflowError:
        raise ModelError(f"{what} {str(value)[:40]} is out of range") from None
    if not np.isfinite(number):
        raise ModelError(f"{what} is {number}, not a finite number")
    return number


def _check_tube(t: Tube, model_name: str) -> None:
    """A tube has an extent: a line's ends apart, a helix's radius positive and z range increasing;
    every number finite (the kernels would carry a NaN into every crossing)."""
    where = f"model {model_name!r}, tube {t.name!r}"
    numbers = np.r_[t.p0_mm, t.p1_mm, t.radius_mm, t.t0_deg, t.w_deg_per_mm, t.z_range_mm].astype(float)
    if numbers.shape != (11,) or not np.all(np.isfinite(numbers)):
        raise ModelError(f"{where}: a coordinate is missing or not finite")
    if t.kind == TubeKind.LINE and not np.any(np.subtract(t.p1_mm, t.p0_mm)):
        raise ModelError(f"{where}: p0_mm and p1_mm are the same point")
    if t.kind == TubeKind.HELIX and not (t.radius_mm > 0 and t.z_range_mm[0] < t.z_range_mm[1]):
        raise ModelError(f"{where}: a helix needs radius_mm > 0 and z_range_mm increasing")


@njit(cache=True, nogil=True)
def tube_crossing(kind, p0, d, helix, zlim, k, n0, n1, n2, off):
    """Where tube ``k`` (of the kernel arrays) meets the plane n·x = off, F frame:
    (point, tangent, found, within the tube's extent). Lines in closed form (parallel to the
    plane: not found, the point is p0); helices by Newton on z started where the helix's angle at
    z = 0 would put it (exact for w = 0), which converges in a few steps while the plane is steeper
    than the helix, as for any plane that cuts all tubes (not converged: not found, the point is
    the last iterate)."""
    c = np.zeros(3)
    ct = np.zeros(3)
    if kind[k] == 0:
        nd = n0 * d[k, 0] + n1 * d[k, 1] + n2 * d[k, 2]
        s = (off - (n0 * p0[k, 0] + n1 * p0[k, 1] + n2 * p0[k, 2])) / nd if abs(nd) >= 1e-12 else 0.0
        for i in range(3):
            c[i] = p0[k, i] + s * d[k, i]
            ct[i] = d[k, i]
        found = abs(nd) >= 1e-12
        return c, ct, found, found and 0.0 <= s <= 1.0
    r, t0, w = helix[k, 0], helix[k, 1], helix[k, 2]
    z = (off - r * (n0 * np.cos(t0) + n1 * np.sin(t0))) / (n2 if abs(n2) > 1e-12 else 1e-12)
    for _ in range(7):
        ang = t0 + w * z
        f = r * (n0 * np.cos(ang) + n1 * np.sin(ang)) + n2 * z - off
        if abs(f) < 1e-10:
            break
        fp = r * w * (-n0 * np.sin(ang) + n1 * np.cos(ang)) + n2
        z -= f / (fp if abs(fp) > 1e-12 else 1e-12)
    ang = t0 + w * z
    f = r * (n0 * np.cos(ang) + n1 * np.sin(ang)) + n2 * z - off
    c[0], c[1], c[2] = r * np.cos(ang), r * np.sin(ang), z
    ct[0], ct[1], ct[2] = -r * w * np.sin(ang), r * w * np.cos(ang), 1.0
    found = abs(f) < 1e-7
    return c, ct, found, found and zlim[k, 0] <= z <= zlim[k, 1]


@njit(cache=True, nogil=True)
def _intersect_planes(kind, p0, d, helix, zlim, normals, offsets):
    p_count, m = len(normals), len(kind)
    pts = np.zeros((p_count, m, 3))
    tan = np.zeros((p_count, m, 3))
    inside = np.zeros((p_count, m), np.bool_)
    valid = np.zeros((p_count, m), np.bool_)
    for q in range(p_count):
        for k in range(m):
            c, ct, ok, within = tube_crossing(kind, p0, d, helix, zlim, k, normals[q, 0], normals[q, 1],
                                              normals[q, 2], offsets[q])
            pts[q, k], tan[q, k] = c, ct
            valid[q, k], inside[q, k] = ok, within
    return pts, tan, inside, valid


def builtin_models() -> list:
    return sorted(p.stem for p in MODELS_DIR.glob("*.json"))
