"""What an agent knows of its neighbours: the latest state heard of each, and its age.

Interface: ``NeighbourTable`` with ``update(sysid, t_s, pos, vel)`` (a state older than the one
held is ignored) and ``fresh(now_s, timeout_s, allowed) -> NeighbourStates``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from agent.methods import NeighbourStates


@dataclass
class NeighbourTable:
    """Latest state heard of each neighbour, stamped with its own simulation time."""

    t_s: dict[int, float] = field(default_factory=dict)
    pos_ned_m: dict[int, NDArray[np.float64]] = field(default_factory=dict)
    vel_ned_mps: dict[int, NDArray[np.float64]] = field(default_factory=dict)

    def update(self, sysid: int, t_s: float, pos: NDArray[np.float64],
               vel: NDArray[np.float64]) -> None:
        if t_s >= self.t_s.get(sysid, -math.inf):
            self.t_s[sysid], self.pos_ned_m[sysid], self.vel_ned_mps[sysid] = t_s, pos, vel

    def fresh(self, now_s: float, timeout_s: float, allowed: set[int]) -> NeighbourStates:
        ids = sorted(i for i, t in self.t_s.items() if i in allowed and now_s - t <= timeout_s)
        if not ids:
            return NeighbourStates.empty()
        return NeighbourStates(
            np.array(ids, dtype=np.int64),
            np.array([self.pos_ned_m[i] for i in ids]),
            np.array([self.vel_ned_mps[i] for i in ids]),
        )
