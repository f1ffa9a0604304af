"""The wind as the agent's own vehicle shows it: ground velocity minus air velocity.

A companion that closes the speed and heading loops itself (``--output attitude``) on a
real autopilot commands an airspeed (the pitot's, VFR_HUD) and a heading (ATTITUDE's yaw),
while the formation's guidance asks for a velocity over the ground. The difference is the
wind (and whatever separates the reported airspeed from the true one: on ArduPlane's SITL
plane 18 m/s indicated flew 18.9 m/s over the ground in still air, its EAS-to-TAS ratio
about 500 m up). Flown as if it were an airspeed, a slot follower's speed command settles
where its slot error pays for that difference: 0.9 m/s at the slot gain 0.12/s is 7.6 m
behind or ahead of its slot, as measured against ArduPlane before this estimate.

The estimate: w = v_ground - V_air (cos psi, sin psi) horizontally, low-passed over
``TAU_S`` (turns and gusts average out; the formation's wind changes slowly). It is never
read from the scenario: a real drone is not told the wind.

Interface: ``WindEstimate()`` ``.update(vel_ned_mps, airspeed_mps, yaw_rad, dt_s)``,
``.ned_mps`` ((3,), vertical 0), ``.ready`` (seen for at least ``TAU_S``).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

TAU_S = 5.0
MIN_AIRSPEED_MPS = 3.0  # below it (on the ground) the pitot says nothing of the air


class WindEstimate:
    def __init__(self) -> None:
        self.ned_mps: NDArray[np.float64] = np.zeros(3)
        self.seen_s = 0.0

    @property
    def ready(self) -> bool:
        return self.seen_s >= TAU_S

    def update(self, vel_ned_mps: NDArray[np.float64], airspeed_mps: float, yaw_rad: float,
               dt_s: float) -> None:
        if airspeed_mps < MIN_AIRSPEED_MPS or dt_s <= 0.0:
            return
        measured = np.array([float(vel_ned_mps[0]) - airspeed_mps * math.cos(yaw_rad),
                             float(vel_ned_mps[1]) - airspeed_mps * math.sin(yaw_rad), 0.0])
        # the first samples are the estimate itself; then a first-order filter over TAU_S
        weight = max(min(dt_s / TAU_S, 1.0), dt_s / max(self.seen_s + dt_s, 1e-9))
        self.ned_mps += (measured - self.ned_mps) * weight
        self.seen_s += dt_s
