"""Formation generators: a few scenario lines for thousands of drones.

One concern: expanding ``formation: {generate: {...}}`` into the ``drones`` list and
``formation.slots`` before the schema validates them, so a generated scenario is an ordinary
one afterwards (and its dump, e.g. a run's scenario.yaml, lists every drone).

    formation:
      generate: {shape: grid, count: 10000, spacing_m: 4.0, start_jitter_m: 0.3}

- ``shape``: ``grid`` (rows across the track, ceil(sqrt(N)) wide, the leader at the front
  row's left end), ``vee`` (the leader at the apex, arms 45 degrees back, alternately left and
  right, neighbours on an arm ``spacing_m`` apart) or ``line`` (abreast, alternately right and
  left of the leader).
- Drone 1 is the leader, 2..N followers. Slots are offsets in the leader's frame (x forward,
  y right, alt up: agent/slots.py's convention).
- Starts: the route's first point plus each slot turned to the first leg's heading, plus a
  uniform draw in [-start_jitter_m, start_jitter_m] per axis from numpy's default_rng(seed)
  (``seed`` defaults to the scenario's).

Interface: ``expand_generated(data) -> data`` (a mapping from YAML; other values pass).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import numpy.typing as npt

SHAPES = ("grid", "vee", "line")
_KEYS = {"shape", "count", "spacing_m", "start_jitter_m", "seed"}
FloatArray = npt.NDArray[np.float64]


class GenerateError(ValueError):
    """A formation generator that cannot be expanded; the message names the field."""


def slot_offsets(shape: str, count: int, spacing_m: float) -> FloatArray:
    """(count, 3) slot offsets (forward, right, up) of drones 1..count, the leader's zero."""
    k = np.arange(count, dtype=np.float64)
    if shape == "grid":
        cols = math.ceil(math.sqrt(count))
        fwd = -np.floor(k / cols) * spacing_m
        right = np.mod(k, cols) * spacing_m
    elif shape == "vee":
        rank = np.ceil(k / 2.0)
        side = np.where(np.mod(k, 2) == 1, -1.0, 1.0)  # odd left, even right
        step = spacing_m / math.sqrt(2.0)
        fwd, right = -rank * step, side * rank * step
    else:
        rank = np.ceil(k / 2.0)
        side = np.where(np.mod(k, 2) == 1, 1.0, -1.0)
        fwd, right = np.zeros(count), side * rank * spacing_m
    return np.stack((fwd, right, np.zeros(count)), axis=1)


def _number(spec: Mapping[str, Any], key: str, default: float | None, lo: float,
            strict: bool) -> float:
    value = spec.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise GenerateError(f"formation.generate.{key}: must be a number, got {value!r}")
    if not math.isfinite(value) or value < lo or (strict and value == lo):
        raise GenerateError(f"formation.generate.{key}: must be {'>' if strict else '>='} "
                            f"{lo:g}, got {value!r}")
    return float(value)


def expand_generated(data: Any) -> Any:
    if not isinstance(data, Mapping):
        return data
    formation = data.get("formation")
    if not isinstance(formation, Mapping) or "generate" not in formation:
        return data
    spec = formation["generate"]
    if not isinstance(spec, Mapping):
        raise GenerateError("formation.generate: must be a mapping (shape, count, spacing_m, "
                            "start_jitter_m, seed)")
    unknown = sorted(set(spec) - _KEYS)
    if unknown:
        raise GenerateError(f"formation.generate: unknown key(s) {', '.join(unknown)}")
    if "drones" in data:
        raise GenerateError("formation.generate: give either drones or a generator, not both")
    if formation.get("slots") is not None:
        raise GenerateError("formation.generate: the generator makes the slots; drop "
                            "formation.slots")
    shape = spec.get("shape")
    if shape not in SHAPES:
        raise GenerateError(f"formation.generate.shape: one of {', '.join(SHAPES)}, "
                            f"got {shape!r}")
    count = spec.get("count")
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise GenerateError(f"formation.generate.count: a positive integer, got {count!r}")
    spacing = _number(spec, "spacing_m", None, 0.0, strict=True)
    jitter = _number(spec, "start_jitter_m", 0.0, 0.0, strict=False)
    seed = spec.get("seed", data.get("seed", 0))
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise GenerateError(f"formation.generate.seed: an integer, got {seed!r}")
    route = data.get("route")
    try:
        p0, p1 = route[0], route[1]  # type: ignore[index]
        origin = np.array([p0["x_m"], p0["y_m"], p0["alt_m"]], dtype=np.float64)
        heading = math.atan2(float(p1["y_m"]) - origin[1], float(p1["x_m"]) - origin[0])
    except (TypeError, KeyError, IndexError):
        raise GenerateError("formation.generate: needs a route of at least two points "
                            "(x_m, y_m, alt_m) to place the formation") from None
    slots = slot_offsets(shape, count, spacing)
    slots -= slots[0]  # the leader's own slot is zero
    c, s = math.cos(heading), math.sin(heading)
    north = origin[0] + slots[:, 0] * c - slots[:, 1] * s
    east = origin[1] + slots[:, 0] * s + slots[:, 1] * c
    up = origin[2] + slots[:, 2]
    starts = np.stack((north, east, up), axis=1)
    if jitter > 0.0:
        starts += np.random.default_rng(seed).uniform(-jitter, jitter, size=starts.shape)
    out = dict(data)
    rest = {k: v for k, v in formation.items() if k != "generate"}
    rest["slots"] = {k + 1: {"x_m": float(slots[k, 0]), "y_m": float(slots[k, 1]),
                             "alt_m": float(slots[k, 2])} for k in range(count)}
    out["formation"] = rest
    out["drones"] = [
        {"id": k + 1, "role": "leader" if k == 0 else "follower",
         "start": {"x_m": float(starts[k, 0]), "y_m": float(starts[k, 1]),
                   "alt_m": float(starts[k, 2])}}
        for k in range(count)
    ]
    return out
