"""ORCA in 3-D (RVO2-3D through the ``rvo23d`` module), bounded to what a fixed wing can fly.

Interface
---------
- ``OrcaConfig``: time horizon, time step, radii margins.
- ``orca_velocity(pref, own_vel, rel_pos, nbr_vel, nbr_radii, own_radius, max_speed, cfg)``:
  the velocity ORCA picks for a drone at the origin (NED, m/s) among neighbours at
  ``rel_pos`` flying ``nbr_vel``.
- ``bound_to_fixed_wing(v, own_vel, limits, horizon_s)``: speed into [ASPD_MIN, ASPD_MAX] and
  heading within omega_max(V) x horizon of the current course.

How it is used (``agent.methods.OrcaMethod``): each control period the agent builds a small
RVO2-3D simulator with itself at the origin, the neighbours it hears and the obstacles, its
preferred velocity the navigation velocity (guidance incl. slot keeping), the others' their
current velocity, and takes its own new velocity after one ``doStep``. Positions are relative
to the agent: RVO2-3D computes in float32, which would round absolute NED metres.

What ORCA assumes and a fixed wing breaks (the bound makes this explicit):
- ORCA may pick any speed in [0, max_speed], including stopping; a fixed wing cannot fly
  below ASPD_MIN. The answer's speed is clamped up, so it can leave the ORCA half-spaces:
  ORCA's collision-free guarantee is lost whenever the clamp acts (slowing down is the cheap
  ORCA answer to a head-on conflict, so this is common there; the sidestep part survives).
- ORCA assumes the chosen velocity is taken at once; a fixed wing turns at most
  g tan(phi_max) / V. The heading is bounded to the turn the heading loop makes in its time
  constant at that rate, so a velocity ORCA wants behind the drone is replaced by the
  steepest turn toward it, again outside ORCA's half-spaces.
- Reciprocity: ORCA gives each of a pair half the avoidance. An obstacle (or a drone that does
  not hear us) does not take its half, so against it only half the needed change is made per
  period; the next period asks again, which closes the gap, but later than for a pair.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import rvo23d
from numpy.typing import NDArray

from agent.limits import Limits, max_turn_rate_radps
from scenarios.links import CONTROL_PERIOD_S

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class OrcaConfig:
    # 5 s: a head-on pair closing at 2 x 18 m/s reacts from about 180 m, enough for the
    # heading loop's lag; longer would let distant traffic bend the formation's course.
    time_horizon_s: float = 5.0
    time_step_s: float = CONTROL_PERIOD_S  # ORCA's step is the agent's control period


def orca_velocity(pref_ned_mps: FloatArray, own_vel_ned_mps: FloatArray,
                  rel_pos_ned_m: FloatArray, nbr_vel_ned_mps: FloatArray,
                  nbr_radii_m: FloatArray, own_radius_m: float, max_speed_mps: float,
                  cfg: OrcaConfig) -> FloatArray:
    """ORCA's new velocity for the drone at the origin (see the module doc)."""
    m = int(rel_pos_ned_m.shape[0])
    pref = np.asarray(pref_ned_mps, dtype=np.float64)
    if m == 0:
        n = float(np.linalg.norm(pref))
        # what RVO2 does with no neighbour: the preferred velocity within max speed
        return pref if n <= max_speed_mps else pref * (max_speed_mps / n)
    reach = float(np.max(np.linalg.norm(rel_pos_ned_m, axis=1))) + 1.0
    sim = rvo23d.PyRVOSimulator(cfg.time_step_s, reach, m, cfg.time_horizon_s, own_radius_m,
                                max_speed_mps, (0.0, 0.0, 0.0))
    own = sim.addAgent((0.0, 0.0, 0.0))
    sim.setAgentVelocity(own, tuple(map(float, own_vel_ned_mps)))
    sim.setAgentPrefVelocity(own, tuple(map(float, pref)))
    for k in range(m):
        vel = tuple(map(float, nbr_vel_ned_mps[k]))
        speed = max(float(np.linalg.norm(nbr_vel_ned_mps[k])), max_speed_mps)
        j = sim.addAgent(tuple(map(float, rel_pos_ned_m[k])), reach, m, cfg.time_horizon_s,
                         float(nbr_radii_m[k]), speed, vel)
        sim.setAgentPrefVelocity(j, vel)  # their intent is unknown: assume they hold it
    sim.doStep()
    return np.array(sim.getAgentVelocity(own), dtype=np.float64)


def bound_to_fixed_wing(v_ned_mps: FloatArray, own_vel_ned_mps: FloatArray, limits: Limits,
                        horizon_s: float) -> FloatArray:
    """``v`` with its speed in [ASPD_MIN, ASPD_MAX] and its heading at most
    omega_max(V) x ``horizon_s`` from the current course (climb angle kept)."""
    v = np.asarray(v_ned_mps, dtype=np.float64)
    speed = float(np.linalg.norm(v))
    bounded = min(max(speed, limits.airspeed_min_mps), limits.airspeed_max_mps)
    if speed < 1e-9:
        # no direction asked: keep the current one at the slowest flyable speed
        cur = np.asarray(own_vel_ned_mps, dtype=np.float64)
        n = float(np.linalg.norm(cur))
        direction = cur / n if n > 1e-9 else np.array([1.0, 0.0, 0.0])
        out: FloatArray = direction * bounded
        return out
    v = v * (bounded / speed)
    course = math.atan2(float(own_vel_ned_mps[1]), float(own_vel_ned_mps[0]))
    horizontal = math.hypot(float(v[0]), float(v[1]))
    if horizontal < 1e-9 or math.hypot(float(own_vel_ned_mps[0]),
                                       float(own_vel_ned_mps[1])) < 1e-9:
        return v
    heading = math.atan2(float(v[1]), float(v[0]))
    turn = math.remainder(heading - course, math.tau)
    max_turn = max_turn_rate_radps(bounded, limits) * horizon_s
    if abs(turn) <= max_turn:
        return v
    heading = course + math.copysign(max_turn, turn)
    return np.array([horizontal * math.cos(heading), horizontal * math.sin(heading), v[2]])
