"""The airframe limits an agent flies within, as its vehicle's parameters state them.

Interface: ``Limits`` (from ASPD_MIN, ASPD_MAX, LIM_PTCH_DEG, LIM_ROLL_DEG via
``Limits.from_params``), ``GRAVITY_MPS2`` and ``max_turn_rate_radps(airspeed, limits)``
(airspeed a float or an array of them).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import overload

import numpy as np
from numpy.typing import NDArray

GRAVITY_MPS2 = 9.80665


@dataclass(frozen=True)
class Limits:
    """Airframe limits the agent reads from the vehicle's parameters."""

    airspeed_min_mps: float  # ASPD_MIN: stall speed plus margin
    airspeed_max_mps: float  # ASPD_MAX
    pitch_limit_rad: float  # LIM_PTCH_DEG
    roll_limit_rad: float  # LIM_ROLL_DEG

    def __post_init__(self) -> None:
        if not 0.0 < self.airspeed_min_mps < self.airspeed_max_mps:
            raise ValueError(
                f"limits: need 0 < airspeed_min_mps < airspeed_max_mps, got "
                f"{self.airspeed_min_mps}, {self.airspeed_max_mps}"
            )
        if not 0.0 < self.pitch_limit_rad < math.pi / 2:
            raise ValueError(f"limits: pitch_limit_rad must be in (0, pi/2), got "
                             f"{self.pitch_limit_rad}")
        if not 0.0 < self.roll_limit_rad < math.pi / 2:
            raise ValueError(f"limits: roll_limit_rad must be in (0, pi/2), got "
                             f"{self.roll_limit_rad}")

    @classmethod
    def from_params(cls, params: Mapping[str, float]) -> Limits:
        """From the vehicle's parameter table (ASPD_MIN, ASPD_MAX, LIM_PTCH_DEG, LIM_ROLL_DEG)."""
        missing = [n for n in ("ASPD_MIN", "ASPD_MAX", "LIM_PTCH_DEG", "LIM_ROLL_DEG")
                   if n not in params]
        if missing:
            raise ValueError(f"limits: missing parameter(s) {', '.join(missing)}")
        return cls(
            airspeed_min_mps=float(params["ASPD_MIN"]),
            airspeed_max_mps=float(params["ASPD_MAX"]),
            pitch_limit_rad=math.radians(params["LIM_PTCH_DEG"]),
            roll_limit_rad=math.radians(params["LIM_ROLL_DEG"]),
        )


@overload
def max_turn_rate_radps(airspeed_mps: float, limits: Limits) -> float: ...
@overload
def max_turn_rate_radps(airspeed_mps: NDArray[np.float64],
                        limits: Limits) -> NDArray[np.float64]: ...
def max_turn_rate_radps(airspeed_mps: float | NDArray[np.float64],
                        limits: Limits) -> float | NDArray[np.float64]:
    """Coordinated-turn rate at the bank limit: g tan(phi_max) / V."""
    g_tan = GRAVITY_MPS2 * math.tan(limits.roll_limit_rad)
    if isinstance(airspeed_mps, np.ndarray):
        result: NDArray[np.float64] = g_tan / np.maximum(airspeed_mps, 1e-6)
        return result
    return g_tan / max(airspeed_mps, 1e-6)
