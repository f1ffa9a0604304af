"""Simulation clock of the fdm: real time, speedup K, or lockstep.

Interface: ``Clock(mode="realtime"|"speedup"|"lockstep", speedup=1.0)`` with ``sim_time_s``,
``sim_time_us``, ``advance(dt_s)``, ``sleep_until_next(dt_s) -> float`` (seconds slept),
``lag_s()``, ``set_speedup(k)``.

Simulation time is an integer count of microseconds, so it never drifts with float sums and
``scenarios.links.sim_time_us`` stamps are exact. Pacing (realtime / speedup): the wall-clock
target of simulation time t is wall_anchor + t / K, an absolute schedule, so per-step sleep
errors never accumulate. If the process falls more than ``max_lag_s`` behind (suspended,
overloaded) the schedule is re-anchored instead of racing to catch up. Lockstep never sleeps:
the fdm advances only when every agent has answered, so sim time is independent of wall time.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from enum import Enum


class ClockMode(Enum):
    REALTIME = "realtime"
    SPEEDUP = "speedup"
    LOCKSTEP = "lockstep"


class Clock:
    def __init__(
        self,
        mode: ClockMode | str = ClockMode.REALTIME,
        speedup: float = 1.0,
        max_lag_s: float = 1.0,
        wall: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        try:
            self.mode = ClockMode(mode)
        except ValueError:
            names = ", ".join(m.value for m in ClockMode)
            raise ValueError(f"clock mode must be one of {names}, got {mode!r}") from None
        if self.mode is ClockMode.REALTIME:
            speedup = 1.0
        if not speedup > 0.0:
            raise ValueError(f"speedup must be > 0, got {speedup}")
        self.speedup = float(speedup)
        self.max_lag_s = max_lag_s
        self._wall = wall
        self._sleep = sleep
        self._sim_us = 0
        self._anchor_wall_s = wall()
        self._anchor_sim_us = 0

    @property
    def lockstep(self) -> bool:
        return self.mode is ClockMode.LOCKSTEP

    @property
    def sim_time_us(self) -> int:
        return self._sim_us

    @property
    def sim_time_s(self) -> float:
        return self._sim_us / 1e6

    def advance(self, dt_s: float) -> None:
        """Move simulation time forward by dt_s (rounded to the microsecond)."""
        if not dt_s > 0.0:
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        self._sim_us += round(dt_s * 1e6)

    def _wall_target_s(self, sim_us: int) -> float:
        return self._anchor_wall_s + (sim_us - self._anchor_sim_us) / 1e6 / self.speedup

    def lag_s(self) -> float:
        """How far wall time is past the target of the current simulation time (0 in lockstep)."""
        if self.lockstep:
            return 0.0
        return self._wall() - self._wall_target_s(self._sim_us)

    def restart(self) -> None:
        """Anchor the pacing schedule at the current wall time and simulation time."""
        self._anchor_wall_s = self._wall()
        self._anchor_sim_us = self._sim_us

    def set_speedup(self, speedup: float) -> None:
        if not speedup > 0.0:
            raise ValueError(f"speedup must be > 0, got {speedup}")
        self.restart()
        self.speedup = float(speedup)

    def sleep_until_next(self, dt_s: float) -> float:
        """Block until the wall moment of simulation time sim_time_s + dt_s; returns the sleep.

        Call before computing the step that ends at that time, then ``advance(dt_s)``.
        """
        if self.lockstep:
            return 0.0
        target_us = self._sim_us + round(dt_s * 1e6)
        remaining = self._wall_target_s(target_us) - self._wall()
        if remaining < -self.max_lag_s:
            self._anchor_wall_s = self._wall()
            self._anchor_sim_us = target_us
            return 0.0
        if remaining <= 0.0:
            return 0.0
        self._sleep(remaining)
        return remaining
