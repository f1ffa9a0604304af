"""The leader's mission as plain arrays: what the agent flies and the mission protocol carries.

Interface: ``Route(points_m, speeds_mps, end, loiter_radius_m)`` with ``Route.from_scenario``.
``points_m`` is (K, 3) local metres (x north, y east, alt up) about the scenario's home;
``speeds_mps`` is (K,) with NaN where a waypoint sets no speed (the speed set before it, or the
cruise speed, holds). A scenario's route and a mission uploaded by a ground station both become
a ``Route``, so guidance has one input whatever the source.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

from scenarios.schema import Scenario

FloatArray = npt.NDArray[np.float64]
RouteEnd = Literal["hold", "loop", "loiter"]
ROUTE_ENDS: tuple[RouteEnd, ...] = ("hold", "loop", "loiter")


@dataclass(frozen=True)
class Route:
    points_m: FloatArray
    speeds_mps: FloatArray
    end: RouteEnd = "hold"
    loiter_radius_m: float = 80.0

    def __post_init__(self) -> None:
        pts = np.asarray(self.points_m, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 2:
            raise ValueError(f"route: need at least 2 points of (x, y, alt), got shape {pts.shape}")
        if not np.all(np.isfinite(pts)):
            raise ValueError("route: every coordinate must be finite")
        if self.speeds_mps.shape != (pts.shape[0],):
            raise ValueError("route: one speed entry (NaN for none) per point")
        if self.end not in ROUTE_ENDS:
            raise ValueError(f"route: end must be one of {', '.join(ROUTE_ENDS)}")
        if not self.loiter_radius_m > 0:
            raise ValueError("route: loiter_radius_m must be positive")

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> Route:
        pts = np.array([p.as_array() for p in scenario.route], dtype=np.float64)
        speeds = np.array([np.nan if p.speed_mps is None else p.speed_mps
                           for p in scenario.route], dtype=np.float64)
        return cls(pts, speeds, scenario.mission.end, float(scenario.mission.loiter_radius_m))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Route):
            return NotImplemented
        return (np.array_equal(self.points_m, other.points_m)
                and np.array_equal(self.speeds_mps, other.speeds_mps, equal_nan=True)
                and self.end == other.end and self.loiter_radius_m == other.loiter_radius_m)

    __hash__ = None  # type: ignore[assignment]
