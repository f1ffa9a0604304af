"""ORCA in 3-D (RVO2-3D through the ``rvo23d`` module), bounded to what a fixed wing can fly.

Interface
---------
- ``OrcaConfig``: time horizon, time step, radii margins.
- ``orca_velocity(pref, own_vel, rel_pos, nbr_vel, nbr_radii, own_radius, max_speed, cfg)``:
  the velocity ORCA picks for a drone at the origin (NED, m/s) among neighbours at
  ``rel_pos`` flying ``nbr_vel``.
- ``orca_velocities(...)``: the same for M drones, each with its rows of neighbours.
- ``bound_to_fixed_wing(v, own_vel, limits, horizon_s)`` ((3,) or (M, 3)): speed into
  [ASPD_MIN, ASPD_MAX] and heading within omega_max(V) x horizon of the current course.

How it is used (``agent.methods.OrcaMethod``): each control period the agent sets up a small
RVO2-3D simulator (one per neighbour count, kept and reused: ``_simulator``) with itself at
the origin, the neighbours it hears and the obstacles, its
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
import threading
from dataclasses import dataclass
from itertools import pairwise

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
    m = int(np.asarray(rel_pos_ned_m).shape[0])
    out: FloatArray = orca_velocities(
        np.asarray(pref_ned_mps, dtype=np.float64)[None, :],
        np.asarray(own_vel_ned_mps, dtype=np.float64)[None, :],
        np.asarray(rel_pos_ned_m, dtype=np.float64).reshape(-1, 3),
        np.asarray(nbr_vel_ned_mps, dtype=np.float64).reshape(-1, 3),
        np.asarray(nbr_radii_m, dtype=np.float64), np.array([0, m]), own_radius_m,
        max_speed_mps, cfg)[0]
    return out


def orca_velocities(pref_ned_mps: FloatArray, own_vel_ned_mps: FloatArray,
                    rel_pos_ned_m: FloatArray, nbr_vel_ned_mps: FloatArray,
                    nbr_radii_m: FloatArray, bounds: NDArray[np.int64], own_radius_m: float,
                    max_speed_mps: float, cfg: OrcaConfig) -> FloatArray:
    """``orca_velocity`` of M drones (pref, own_vel: (M, 3)), drone a's neighbours the rows
    ``bounds[a]:bounds[a + 1]`` of rel_pos, nbr_vel, nbr_radii. One RVO2 solve per drone
    (the library's); the array work around it is done once for all."""
    pref = np.asarray(pref_ned_mps, dtype=np.float64)
    rel = np.asarray(rel_pos_ned_m, dtype=np.float64)
    nbr_vel = np.asarray(nbr_vel_ned_mps, dtype=np.float64)
    dist = np.sqrt(np.einsum("ki,ki->k", rel, rel)).tolist()
    speeds = np.maximum(np.sqrt(np.einsum("ki,ki->k", nbr_vel, nbr_vel)),
                        max_speed_mps).tolist()
    pref_speed = np.sqrt(np.einsum("ki,ki->k", pref, pref))
    # what RVO2 does with no neighbour: the preferred velocity within max speed
    out: FloatArray = pref * np.minimum(1.0, max_speed_mps
                                        / np.maximum(pref_speed, 1e-300))[:, None]
    rel_l, vel_l = rel.tolist(), nbr_vel.tolist()
    radii_l = np.asarray(nbr_radii_m, dtype=np.float64).tolist()
    own_vel_l, pref_l = np.asarray(own_vel_ned_mps, dtype=np.float64).tolist(), pref.tolist()
    for a, (lo, hi) in enumerate(pairwise(np.asarray(bounds).tolist())):
        if lo == hi:
            continue
        m = hi - lo
        sim = _simulator(m, cfg)
        # Every parameter an agent's answer depends on is set, so a reused simulator answers
        # as a new one would (doStep rebuilds its neighbour tree from these each time).
        sim.setAgentNeighborDist(0, max(dist[lo:hi]) + 1.0)
        sim.setAgentPosition(0, (0.0, 0.0, 0.0))
        sim.setAgentVelocity(0, tuple(own_vel_l[a]))
        sim.setAgentPrefVelocity(0, tuple(pref_l[a]))
        sim.setAgentRadius(0, own_radius_m)
        sim.setAgentMaxSpeed(0, max_speed_mps)
        # The neighbours search no neighbours of their own (distance 0, none): doStep solves
        # every agent's ORCA and only ours is used; ours depends on their position, velocity
        # and radius alone, so it is the same as with full neighbours, at a tenth of the
        # cost in a ten-drone neighbourhood.
        for j, k in enumerate(range(lo, hi), start=1):
            vel = tuple(vel_l[k])
            sim.setAgentPosition(j, tuple(rel_l[k]))
            sim.setAgentVelocity(j, vel)
            sim.setAgentPrefVelocity(j, vel)  # their intent is unknown: assume they hold it
            sim.setAgentRadius(j, radii_l[k])
            sim.setAgentMaxSpeed(j, speeds[k])
        sim.doStep()
        out[a] = sim.getAgentVelocity(0)
    return out


_POOL = threading.local()  # this thread's simulators by neighbour count (an agent host's
# agents may run in threads; one simulator must not be stepped by two at once)


def _simulator(m: int, cfg: OrcaConfig) -> rvo23d.PyRVOSimulator:
    """This thread's RVO2-3D simulator of one own agent and ``m`` others, made once: the
    library does not free a simulator's memory (about 1.2 kB lost per simulator made), and
    a sweep makes one per agent per control period."""
    pool: dict[tuple[int, float, float], rvo23d.PyRVOSimulator] | None = getattr(
        _POOL, "sims", None)
    if pool is None:
        pool = _POOL.sims = {}
    key = (m, cfg.time_step_s, cfg.time_horizon_s)
    sim = pool.get(key)
    if sim is None:
        sim = pool[key] = rvo23d.PyRVOSimulator(cfg.time_step_s, 0.0, m, cfg.time_horizon_s,
                                                1.0, 1.0, (0.0, 0.0, 0.0))
        sim.addAgent((0.0, 0.0, 0.0))
        for _ in range(m):
            sim.addAgent((0.0, 0.0, 0.0), 0.0, 0, cfg.time_horizon_s, 1.0, 1.0,
                         (0.0, 0.0, 0.0))
    return sim


def bound_to_fixed_wing(v_ned_mps: FloatArray, own_vel_ned_mps: FloatArray, limits: Limits,
                        horizon_s: float) -> FloatArray:
    """``v`` with its speed in [ASPD_MIN, ASPD_MAX] and its heading at most
    omega_max(V) x ``horizon_s`` from the current course (climb angle kept); ``v`` and
    ``own_vel`` (3,) or one row per drone (M, 3)."""
    one = np.ndim(v_ned_mps) == 1
    v = np.atleast_2d(np.asarray(v_ned_mps, dtype=np.float64))
    cur = np.atleast_2d(np.asarray(own_vel_ned_mps, dtype=np.float64))
    speed = np.sqrt(np.einsum("ki,ki->k", v, v))
    bounded = np.clip(speed, limits.airspeed_min_mps, limits.airspeed_max_mps)
    still = speed < 1e-9
    # no direction asked: keep the current one at the slowest flyable speed
    n = np.sqrt(np.einsum("ki,ki->k", cur, cur))
    direction = np.where((n > 1e-9)[:, None], cur / np.where(n > 1e-9, n, 1.0)[:, None],
                         np.array([1.0, 0.0, 0.0]))
    v = np.where(still[:, None], direction * bounded[:, None],
                 v * (bounded / np.where(still, 1.0, speed))[:, None])
    course = np.arctan2(cur[:, 1], cur[:, 0])
    horizontal = np.hypot(v[:, 0], v[:, 1])
    free = still | (horizontal < 1e-9) | (np.hypot(cur[:, 0], cur[:, 1]) < 1e-9)
    heading = np.arctan2(v[:, 1], v[:, 0])
    turn = heading - course
    turn = turn - math.tau * np.round(turn / math.tau)  # into [-pi, pi], as math.remainder
    max_turn = max_turn_rate_radps(bounded, limits) * horizon_s
    free |= np.abs(turn) <= max_turn
    heading = course + np.copysign(max_turn, turn)
    out: FloatArray = np.where(free[:, None], v, np.column_stack(
        (horizontal * np.cos(heading), horizontal * np.sin(heading), v[:, 2])))
    result: FloatArray = out[0] if one else out
    return result
