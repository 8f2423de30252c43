"""Fiducial models as data: tube centrelines (lines and helices) and their plane crossings.

All coordinates are in the fiducial frame F (mm): origin on the model's axis at mid-length, +z
along the axis (DESIGN §1). A *line* tube runs from ``p0_mm`` to ``p1_mm``; a *helix* tube is
``c(z) = (r cos t(z), r sin t(z), z)`` with ``t(z) = t0 + w z`` (degrees, degrees per mm) for z in
``z_range_mm``; a straight tube parallel to the axis is a helix with ``w = 0``.

JSON format (one object per model; built-ins ``chic`` and ``zframe`` ship in ``models/``)::

    {"name": "chic", "tube_diameter_mm": 3.0, "axis_hint": [0, 0, 1],
     "tubes": [{"name": "R0", "role": "cruciate", "type": "helix", "radius_mm": 12.5,
                "t0_deg": 0, "w_deg_per_mm": 0, "z_range_mm": [-25, 25]},
               {"name": "C1", "role": "rod", "type": "line", "p0_mm": [30, -30, -30],
                "p1_mm": [30, -30, 30]}, ...]}

``axis_hint`` is the F direction whose sign the symmetry hint fixes (DESIGN §2);
``model_sigma_mm`` (default 0.02) is how far real spots may sit from the nominal centrelines
(manufacturing, distortion, what the spot profile leaves out): it floors each spot's variance.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

MODELS_DIR = Path(__file__).with_name("models")
ROLES = ("cruciate", "helix", "twist", "rod")


@dataclass(frozen=True)
class Tube:
    """One tube centreline. Helix angles in degrees, lengths in mm (fiducial frame)."""
    name: str
    role: str
    kind: str                      # "line" or "helix"
    p0_mm: tuple = (0.0, 0.0, 0.0)
    p1_mm: tuple = (0.0, 0.0, 0.0)
    radius_mm: float = 0.0
    t0_deg: float = 0.0
    w_deg_per_mm: float = 0.0
    z_range_mm: tuple = (0.0, 0.0)

    def to_json(self) -> dict:
        d = {"name": self.name, "role": self.role, "type": self.kind}
        if self.kind == "line":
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


class ModelError(ValueError):
    """A fiducial model file that cannot be used (one-line reason)."""


@dataclass
class FiducialModel:
    """A fiducial model: named tubes of one diameter. Construct with ``from_json``/``load``."""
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
        lines = [t for t in self.tubes if t.kind == "line"]
        helices = [t for t in self.tubes if t.kind == "helix"]
        self._line_idx = np.array([i for i, t in enumerate(self.tubes) if t.kind == "line"], int)
        self._helix_idx = np.array([i for i, t in enumerate(self.tubes) if t.kind == "helix"], int)
        self._p0 = np.array([t.p0_mm for t in lines], float).reshape(-1, 3)
        self._d = np.array([np.subtract(t.p1_mm, t.p0_mm) for t in lines], float).reshape(-1, 3)
        self._r = np.array([t.radius_mm for t in helices], float)
        self._t0 = np.radians([t.t0_deg for t in helices]).astype(float)
        self._w = np.radians([t.w_deg_per_mm for t in helices]).astype(float)
        self._zlim = np.array([t.z_range_mm for t in helices], float).reshape(-1, 2)

    # ---------------------------------------------------------------- construction / export
    @classmethod
    def from_json(cls, data: dict) -> "FiducialModel":
        try:
            tubes = []
            for t in data["tubes"]:
                kind = t.get("type", "helix")
                role = t.get("role", "rod")
                if role not in ROLES:
                    raise ModelError(f"tube {t.get('name')!r}: role {role!r} is not one of {ROLES}")
                if kind == "line":
                    tubes.append(Tube(str(t["name"]), role, "line", tuple(map(float, t["p0_mm"])),
                                      tuple(map(float, t["p1_mm"]))))
                elif kind == "helix":
                    tubes.append(Tube(str(t["name"]), role, "helix", radius_mm=float(t["radius_mm"]),
                                      t0_deg=float(t["t0_deg"]), w_deg_per_mm=float(t["w_deg_per_mm"]),
                                      z_range_mm=tuple(map(float, t["z_range_mm"]))))
                else:
                    raise ModelError(f"tube {t.get('name')!r}: type {kind!r} is not 'line' or 'helix'")
            return cls(str(data["name"]), tubes, float(data["tube_diameter_mm"]),
                       np.array(data.get("axis_hint", [0, 0, 1]), float), data.get("description", ""),
                       float(data.get("model_sigma_mm", 0.02)))
        except (KeyError, TypeError) as exc:
            raise ModelError(f"fiducial model JSON is missing or mistyped field {exc}") from None

    @classmethod
    def load(cls, name_or_path) -> "FiducialModel":
        """A built-in model by name (``chic``, ``zframe``) or a JSON file path."""
        if isinstance(name_or_path, FiducialModel):
            return name_or_path
        text = str(name_or_path)
        path = MODELS_DIR / f"{text}.json" if (MODELS_DIR / f"{text}.json").exists() else Path(text)
        if not path.exists():
            raise ModelError(f"no built-in fiducial {text!r} and no such file "
                             f"(built-ins: {', '.join(builtin_models())})")
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ModelError(f"cannot read fiducial model {path}: {exc}") from None
        return cls.from_json(data)

    def to_json(self) -> dict:
        return {"name": self.name, "description": self.description,
                "tube_diameter_mm": self.tube_diameter_mm, "axis_hint": self.axis_hint.tolist(),
                "model_sigma_mm": self.model_sigma_mm,
                "tubes": [t.to_json() for t in self.tubes]}

    def scaled(self, factor: float) -> "FiducialModel":
        """The same layout with every length multiplied by ``factor`` (helix pitch divided)."""
        tubes = []
        for t in self.tubes:
            if t.kind == "line":
                tubes.append(Tube(t.name, t.role, "line", tuple(np.multiply(t.p0_mm, factor)),
                                  tuple(np.multiply(t.p1_mm, factor))))
            else:
                tubes.append(Tube(t.name, t.role, "helix", radius_mm=t.radius_mm * factor, t0_deg=t.t0_deg,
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
            if t.kind == "line":
                s = np.linspace(0, 1, n)[:, None]
                out.append(np.asarray(t.p0_mm) + s * np.subtract(t.p1_mm, t.p0_mm))
            else:
                z = np.linspace(*t.z_range_mm, n)
                a = np.radians(t.t0_deg + t.w_deg_per_mm * z)
                out.append(np.c_[t.radius_mm * np.cos(a), t.radius_mm * np.sin(a), z])
        return out

    def axial_extent_mm(self) -> np.ndarray:
        """(M,2) F-z range covered by each tube."""
        ext = np.zeros((len(self.tubes), 2))
        if len(self._line_idx):
            z0, z1 = self._p0[:, 2], self._p0[:, 2] + self._d[:, 2]
            ext[self._line_idx] = np.c_[np.minimum(z0, z1), np.maximum(z0, z1)]
        if len(self._helix_idx):
            ext[self._helix_idx] = self._zlim
        return ext

    def intersect_plane(self, normal, offset: float) -> PlaneCrossing:
        """Crossings of every centreline with the plane ``normal · x = offset`` (F, mm)."""
        c = self.intersect_planes(np.asarray(normal, float)[None], np.array([offset], float))
        return PlaneCrossing(c.points[0], c.tangents[0], c.axial_mm[0], c.inside[0], c.valid[0])

    def intersect_planes(self, normals, offsets, newton_iterations: int = 6) -> PlaneCrossing:
        """Crossings with P planes ``normals[p] · x = offsets[p]``: every array gains a leading P axis.

        Lines in closed form; helices by Newton on z started at the axis crossing (it converges in a
        few steps while the plane is steeper than the helix, as for any plane that cuts all tubes).
        """
        n = np.asarray(normals, float)
        off = np.asarray(offsets, float)[:, None]
        p_count, m = len(n), len(self.tubes)
        pts = np.zeros((p_count, m, 3))
        tan = np.zeros((p_count, m, 3))
        inside = np.zeros((p_count, m), bool)
        valid = np.zeros((p_count, m), bool)
        if len(self._line_idx):
            nd = n @ self._d.T
            ok = np.abs(nd) > 1e-12
            s = np.where(ok, (off - n @ self._p0.T) / np.where(ok, nd, 1.0), 0.0)
            i = self._line_idx
            pts[:, i] = self._p0[None] + s[..., None] * self._d[None]
            tan[:, i] = self._d[None]
            valid[:, i] = ok
            inside[:, i] = ok & (s >= 0) & (s <= 1)
        if len(self._helix_idx):
            r, t0, w = self._r[None], self._t0[None], self._w[None]
            nx, ny, nz = n[:, 0, None], n[:, 1, None], n[:, 2, None]
            nz_safe = np.where(np.abs(nz) > 1e-12, nz, 1e-12)
            # Start every helix where its angle at z = 0 would put it: exact for straight tubes
            # (w = 0), so Newton only has the true helices' slow turn to follow.
            z = (off - r * (nx * np.cos(t0) + ny * np.sin(t0))) / nz_safe
            for it in range(newton_iterations + 1):
                a = t0 + w * z
                ca, sa = np.cos(a), np.sin(a)
                f = r * (nx * ca + ny * sa) + nz * z - off
                if it == newton_iterations or np.max(np.abs(f)) < 1e-10:
                    break
                fp = r * w * (-nx * sa + ny * ca) + nz
                z = z - f / np.where(np.abs(fp) > 1e-12, fp, 1e-12)
            i = self._helix_idx
            pts[:, i] = np.stack([r * ca, r * sa, z], axis=-1)
            tan[:, i] = np.stack([-r * w * sa, r * w * ca, np.ones_like(z)], axis=-1)
            ok = np.abs(f) < 1e-7
            valid[:, i] = ok
            inside[:, i] = ok & (z >= self._zlim[None, :, 0]) & (z <= self._zlim[None, :, 1])
        return PlaneCrossing(pts, tan, pts[..., 2], inside, valid)


def builtin_models() -> list:
    return sorted(p.stem for p in MODELS_DIR.glob("*.json"))


def load_model(name_or_path) -> FiducialModel:
    """Shorthand for :meth:`FiducialModel.load`."""
    return FiducialModel.load(name_or_path)
