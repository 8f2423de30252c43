"""Fuzz target 4b: a fiducial model JSON file (`--fiducial FILE`, `FiducialModel.load`).

Allowed outcomes: a model, or a `ModelError`. A model must be usable as the registration uses it:
every number finite, a positive tube diameter and model sigma, a unit-length-able axis hint, each
tube with an extent (a line's ends apart, a helix's radius positive and z range increasing); its
plane crossings computed without error; and `as_dict()` must be JSON without NaN that loads back
to the same model. Loading may allocate at most `MEMORY.bytes_factor` x the file's bytes (+ slack,
`memory.py`): parsed JSON holds a Python object for every number and string of the text.

`mutate` replaces, removes or adds one value anywhere in the parsed JSON (numbers, strings, null,
lists, objects, NaN and infinities, deep nesting), the bytes being left to libFuzzer's own
mutations on the other turns.
"""
from __future__ import annotations

import atexit
import json
import os
import random
import shutil
import tempfile
from pathlib import Path

import numpy as np
from memory import Bound, bounded

from CHICTracking.Logic.core.errors import ModelError
from CHICTracking.Logic.core.fiducial_model import FiducialModel

MEMORY = Bound(bytes_factor=64, pixel_factor=0)

_ROOT = Path(tempfile.mkdtemp(prefix="chic-fuzz-model-", dir="/dev/shm" if os.path.isdir("/dev/shm") else None))
atexit.register(shutil.rmtree, _ROOT, True)
_FILE = _ROOT / "model.json"


def check(data: bytes) -> None:
    _FILE.write_bytes(data)
    model = bounded(_load, MEMORY.bytes(len(data), 0), f"model of {len(data)} bytes")
    if model is None:
        return
    assert np.isfinite(model.tube_diameter_mm) and model.tube_diameter_mm > 0, "tube diameter"
    assert np.isfinite(model.model_sigma_mm) and model.model_sigma_mm > 0, "model sigma"
    assert (model.axis_hint.shape == (3,) and np.all(np.isfinite(model.axis_hint))
            and np.any(model.axis_hint)), "axis hint"
    for array in model.kernel_arrays:
        assert np.all(np.isfinite(array)), "a tube number is not finite"
    for t in model.tubes:
        if t.kind == "line":
            assert np.any(np.subtract(t.p1_mm, t.p0_mm)), "a line tube of zero length"
        else:
            assert t.radius_mm > 0 and t.z_range_mm[0] < t.z_range_mm[1], "a helix tube without extent"
    model.intersect_plane([0.0, 0.0, 1.0], 0.0)
    exported = json.dumps(model.as_dict(), allow_nan=False)
    assert FiducialModel.from_dict(json.loads(exported)).as_dict() == model.as_dict(), "as_dict does not load back"


def _load():
    try:
        return FiducialModel.load(_FILE)
    except ModelError:
        return None


# ----------------------------------------------------------------------------------------- seeds
def seeds() -> dict:
    """The built-in models as `as_dict` writes them, one scaled, and a small model of each tube kind."""
    small = {"name": "three", "tube_diameter_mm": 2.0, "axis_hint": [0, 0, 1], "model_sigma_mm": 0.05,
             "tubes": [{"name": "L", "role": "rod", "type": "line", "p0_mm": [10, 0, -10], "p1_mm": [10, 0, 10]},
                       {"name": "H", "role": "helix", "type": "helix", "radius_mm": 8, "t0_deg": 90,
                        "w_deg_per_mm": 3, "z_range_mm": [-10, 10]},
                       {"name": "S", "role": "cruciate", "radius_mm": 8, "t0_deg": 200, "w_deg_per_mm": 0,
                        "z_range_mm": [-10, 10]}]}
    models = {"chic": FiducialModel.load("chic").as_dict(), "zframe": FiducialModel.load("zframe").as_dict(),
              "chic_scaled": FiducialModel.load("chic").scaled(0.5).as_dict(),
              "three_tubes": FiducialModel.from_dict(small).as_dict()}
    return {name: json.dumps(d, separators=(",", ":")).encode() for name, d in models.items()}


# --------------------------------------------------------------------------------------- mutator
_REPLACEMENTS = [0, -1, 1e308, -1e308, 1e-320, float("nan"), float("inf"), "", "x", "1.5", None, True, [], {},
                 [1], [1, 2], [1, 2, 3, 4], [[1]], {"a": 1}, "line", "helix", "rod", "cruciate", 2 ** 70]


def _places(node, path=()):
    yield path, node
    children = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for key, child in children:
        yield from _places(child, path + (key,))


def mutate(data: bytes, max_size: int, seed: int) -> bytes:
    import atheris

    rng = random.Random(seed)
    try:
        document = json.loads(data)
    except (ValueError, RecursionError):
        document = None
    if document is None or rng.random() < 0.4:
        return atheris.Mutate(data, max_size)
    places = [p for p, _ in _places(document) if p]
    if not places:
        return atheris.Mutate(data, max_size)
    path = rng.choice(places)
    parent = document
    for key in path[:-1]:
        parent = parent[key]
    choice = rng.randrange(4)
    if choice == 0:
        parent[path[-1]] = rng.choice(_REPLACEMENTS)
    elif choice == 1:
        del parent[path[-1]]
    elif choice == 2:
        parent[path[-1]] = [[[[[[[[parent[path[-1]]]]]]]]]]
    else:
        parent[path[-1]] = {"tubes": parent[path[-1]]} if rng.random() < 0.5 else str(parent[path[-1]])
    out = json.dumps(document, separators=(",", ":")).encode()   # NaN and Infinity as JavaScript writes them
    return out[:max_size]
