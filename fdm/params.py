"""The MAVLink parameter table: names from scenarios.links bound to live gains and limits.

One concern: which parameters exist, their bounds, and reading / writing them through
accessors that touch the running simulation (so PARAM_SET of SPD_KP changes the speed loop at
its next update). The MAVLink side (PARAM_VALUE packing) lives in fdm/vehicle.py.

Interface:
    ParamSpec(name, min_value, max_value, get, set)  # get(index); set(index, value) may raise
                                                     # ValueError to refuse a value
    ParamTable(specs, names=PARAM_NAMES)             # the table in ``names``' order
        .count; .names; .index_of(name) -> int | None
        .get(vehicle_index, param_index) -> float
        .set(vehicle_index, name, value) -> SetResult(accepted, value, reason)
        .changes                                     # accepted sets so far: a vehicle that
                                                     # saw another count announces its values
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from scenarios.links import PARAM_NAMES

Getter = Callable[[int], float]
Setter = Callable[[int, float], None]


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: its bounds and the accessors into the running simulation."""

    name: str
    min_value: float
    max_value: float
    get: Getter
    set: Setter


@dataclass(frozen=True)
class SetResult:
    accepted: bool
    value: float  # the value now in force (unchanged when rejected)
    reason: str  # why it was rejected; "" when accepted


class ParamTable:
    """Parameters in ``names``' order (default fsitl's PARAM_NAMES); PARAM_VALUE index =
    position in that order."""

    def __init__(self, specs: Sequence[ParamSpec], names: Sequence[str] | None = None) -> None:
        by_name = {s.name: s for s in specs}
        order = PARAM_NAMES if names is None else tuple(names)
        missing = [n for n in order if n not in by_name]
        extra = [s.name for s in specs if s.name not in order]
        if missing or extra:
            raise ValueError(f"parameter table mismatch: missing {missing}, unknown {extra}")
        self._specs = tuple(by_name[n] for n in order)
        self._index = {s.name: k for k, s in enumerate(self._specs)}
        self.changes = 0

    @property
    def count(self) -> int:
        return len(self._specs)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self._specs)

    def index_of(self, name: str) -> int | None:
        return self._index.get(name)

    def spec(self, param_index: int) -> ParamSpec:
        return self._specs[param_index]

    def get(self, vehicle_index: int, param_index: int) -> float:
        return float(self._specs[param_index].get(vehicle_index))

    def set(self, vehicle_index: int, name: str, value: float) -> SetResult:
        k = self._index.get(name)
        if k is None:
            return SetResult(False, math.nan, f"unknown parameter {name!r}")
        spec = self._specs[k]
        current = float(spec.get(vehicle_index))
        if not math.isfinite(value):
            return SetResult(False, current, f"{name}: value {value} is not finite")
        if not spec.min_value <= value <= spec.max_value:
            return SetResult(
                False,
                current,
                f"{name}: {value:g} outside [{spec.min_value:g}, {spec.max_value:g}]",
            )
        try:
            spec.set(vehicle_index, float(value))
        except ValueError as exc:  # e.g. ASPD_MIN above ASPD_CRUISE: the airframe refuses it
            return SetResult(False, current, f"{name}: {exc}")
        self.changes += 1
        return SetResult(True, float(spec.get(vehicle_index)), "")
