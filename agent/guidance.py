"""Guidance: the formation's navigation velocity, and velocity -> (V, heading, pitch) commands.

Interface
---------
- ``FormationGuidance(scenario, row, own_id)``: one agent's guidance with its state;
  ``velocity(own, nbrs, t_s, limits, heading_tau_s) -> (3,)`` (the avoidance method turns
  it into the commanded velocity: ``Method.velocity``) and ``set_route(route)`` for a new mission.
- ``commands_from_velocity(v_ned, limits) -> Commands(airspeed_mps, heading_rad, pitch_rad)``,
  ``max_turn_rate_radps(airspeed, limits)`` (it and ``Limits`` live in ``agent.limits``).
- The article's consensus pieces, kept for ``guidance: consensus``: ``consensus_velocity``,
  ``rejoin_velocity``, ``route_velocity`` (the closest-leg carrot, flown by a consensus
  leader; ``route_velocities`` for M leaders at once) and the stateless ``navigation_velocity``.

Roles. The leader flies its mission in order (``agent.mission.RouteTracker``) at a turn rate
the formation can follow (``agent.slots.max_formation_turn_rate``). Followers, by the
scenario's ``guidance``:
- ``slots``: keep their slot in the leader's frame (``agent.slots.SlotFollower``): offsets
  rotate with the leader's course, altitude offsets stay vertical, the leader's velocity and
  turn rate are the feed-forward. A formation without slots flies consensus until every pair
  it hears is within 5 % for 3 s, or until the leader starts turning, then freezes the shape
  it reached as its slot.
- ``consensus``: the a_ij-weighted mean of the fresh neighbours' velocities (the article's
  formation motion), plus ``rejoin_velocity`` for a follower pushed beyond r_max.
A follower that does not hear the leader falls back to consensus.

Commands: V = |v|, heading = atan2(v_east, v_north), pitch = atan2(v_up, |v_horizontal|). The
article's arctan(Vy/Vx) is wrong for Vx <= 0 (it folds a southbound velocity onto the
northbound half-plane and divides by zero at Vx = 0); atan2 covers all four quadrants.
A fixed-wing cannot stop: V below ASPD_MIN (the airframe's stall-margin speed) is clamped up
to it, keeping the direction, and a zero velocity keeps the fallback heading.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from agent.limits import Limits
from agent.limits import max_turn_rate_radps as max_turn_rate_radps  # re-exported
from agent.methods import NeighbourStates, OwnState
from agent.mission import RouteTracker, TrackerConfig
from agent.slots import (
    SlotConfig,
    SlotFollower,
    envelope_offsets_frd,
    max_formation_turn_rate,
    slot_offsets_frd,
)
from agent.topology_row import TopologyRow
from scenarios import Scenario
from scenarios.frames import local_to_ned
from scenarios.kernels import PAIRWISE_BLOCK, clip_keep, clip_to_bound, jit, maximum, numpy_sum
from scenarios.route import Route

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class GuidanceConfig:
    lookahead_m: float = 60.0  # ~3 s at cruise: gentle return to the line
    altitude_gain_per_s: float = 0.3  # v_up per metre of route altitude error
    max_climb_mps: float = 3.0
    slot_gain_per_s: float = 0.0  # off: the field's desired distances give the shape
    max_slot_speed_mps: float = 3.0
    # Rejoin: the pair field is zero beyond r_max, so a follower pushed out of range (an
    # obstacle split the formation) would fly on parallel forever. Pull it back into range.
    rejoin_gain_per_s: float = 0.2
    max_rejoin_speed_mps: float = 4.0


class Commands(NamedTuple):
    airspeed_mps: float
    heading_rad: float
    pitch_rad: float


def commands_from_velocity(
    v_ned: ArrayLike, limits: Limits, fallback_heading_rad: float = 0.0
) -> Commands:
    """Desired NED velocity -> saturated (airspeed, heading in (-pi, pi], pitch)."""
    north, east, down = np.asarray(v_ned, dtype=np.float64).reshape(3).tolist()
    up = -down
    horizontal = math.hypot(north, east)
    heading = math.atan2(east, north) if horizontal > 1e-9 else fallback_heading_rad
    pitch = math.atan2(up, horizontal) if math.hypot(horizontal, up) > 1e-9 else 0.0
    pitch = min(max(pitch, -limits.pitch_limit_rad), limits.pitch_limit_rad)
    speed = math.sqrt(north * north + east * east + up * up)
    speed = min(max(speed, limits.airspeed_min_mps), limits.airspeed_max_mps)
    return Commands(speed, heading, pitch)


def _unit(v: FloatArray) -> FloatArray | None:
    n = float(np.linalg.norm(v))
    return None if n < 1e-9 else v / n


def route_velocity(
    pos_ned_m: ArrayLike, route_ned_m: ArrayLike, cruise_speed_mps: float, cfg: GuidanceConfig
) -> FloatArray:
    """Leader velocity along the route polyline (P >= 2 points, NED), see module doc: the
    closest leg's foot, a carrot ``lookahead_m`` further along it (the last leg extended),
    the route's altitude there."""
    p = np.asarray(pos_ned_m, dtype=np.float64).reshape(1, 3)
    result: FloatArray = route_velocities(p, np.asarray(route_ned_m, dtype=np.float64),
                                          cruise_speed_mps, cfg)[0]
    return result


def route_velocities(
    pos_ned_m: FloatArray, route_ned_m: FloatArray, cruise_speed_mps: float, cfg: GuidanceConfig
) -> FloatArray:
    """``route_velocity`` for M positions (M, 3) -> (M, 3), the same arithmetic row by row
    (a compiled kernel; tests/agent/test_guidance.py checks it against the numpy formula it
    replaced, bit for bit); for many leaders at once."""
    p = np.ascontiguousarray(pos_ned_m, dtype=np.float64).reshape(-1, 3)
    route = np.ascontiguousarray(route_ned_m, dtype=np.float64).reshape(-1, 3)
    out = np.empty((p.shape[0], 3))
    _route_velocities_kernel(p, route, cfg.lookahead_m,
                             cfg.altitude_gain_per_s,
                             min(cfg.max_climb_mps, 0.5 * cruise_speed_mps),
                             cruise_speed_mps**2, out)
    return out


@jit
def _interp(x: float, xp: FloatArray, fp: FloatArray) -> float:
    """np.interp(x, xp, fp) for one x (numpy's compiled loop: its branches, its formula)."""
    n = xp.shape[0]
    if x != x:
        return x
    if x < xp[0]:
        return float(fp[0])
    if x > xp[n - 1]:
        return float(fp[n - 1])
    j = np.searchsorted(xp, x, side="right") - 1  # xp[j] <= x < xp[j + 1]
    if j == n - 1 or xp[j] == x:
        return float(fp[j])
    slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
    y = float(slope * (x - xp[j]) + fp[j])
    if y != y:
        y = float(slope * (x - xp[j + 1]) + fp[j + 1])
        if y != y and fp[j] == fp[j + 1]:
            y = float(fp[j])
    return y


@jit
def _route_velocities_kernel(p: FloatArray, route: FloatArray,
                             lookahead_m: float, altitude_gain_per_s: float, climb_max: float,
                             cruise2: float, out: FloatArray) -> None:
    """route_velocity of each row of p (see its doc): the closest leg's foot (ties: the
    later leg), the carrot lookahead_m further along the polyline (its ends extended), the
    route's altitude at the foot."""
    n_legs = route.shape[0] - 1
    seg = np.empty((n_legs, 2))
    length = np.empty(n_legs)
    cum = np.empty(n_legs + 1)
    cum[0] = 0.0
    for j in range(n_legs):
        seg[j, 0] = route[j + 1, 0] - route[j, 0]
        seg[j, 1] = route[j + 1, 1] - route[j, 1]
        length[j] = maximum(math.sqrt(seg[j, 0] * seg[j, 0] + seg[j, 1] * seg[j, 1]), 1e-9)
        cum[j + 1] = cum[j] + length[j]
    alt = np.empty(n_legs + 1)
    for j in range(n_legs + 1):
        alt[j] = -route[j, 2]
    t = np.empty(n_legs)
    for i in range(p.shape[0]):
        px, py, pz = p[i, 0], p[i, 1], p[i, 2]
        best, leg = math.inf, 0
        for j in range(n_legs):
            tj = ((px - route[j, 0]) * seg[j, 0] + (py - route[j, 1]) * seg[j, 1]) / (
                length[j] * length[j])
            lo = -math.inf if j == 0 else 0.0
            hi = math.inf if j == n_legs - 1 else 1.0
            tj = clip_to_bound(tj, lo, hi)
            t[j] = tj
            fx = (route[j, 0] + tj * seg[j, 0]) - px
            fy = (route[j, 1] + tj * seg[j, 1]) - py
            dist = math.sqrt(fx * fx + fy * fy)
            if dist <= best:  # argmin over the reversed legs: the last of equal minima
                best, leg = dist, j
        s_closest = cum[leg] + t[leg] * length[leg]
        s_carrot = s_closest + lookahead_m
        k = np.searchsorted(cum, s_carrot, side="right") - 1
        k = min(max(k, 0), n_legs - 1)
        frac = (s_carrot - cum[k]) / length[k]
        tx = (route[k, 0] + frac * seg[k, 0]) - px
        ty = (route[k, 1] + frac * seg[k, 1]) - py
        norm = math.sqrt(tx * tx + ty * ty)
        if norm < 1e-9:
            dx, dy = seg[leg, 0] / length[leg], seg[leg, 1] / length[leg]
        else:
            dx, dy = tx / norm, ty / norm
        alt_route = _interp(s_closest, cum, alt)
        v_up = clip_keep(altitude_gain_per_s * (alt_route + pz), -climb_max, climb_max)
        v_h = math.sqrt(cruise2 - v_up * v_up)
        out[i, 0] = v_h * dx
        out[i, 1] = v_h * dy
        out[i, 2] = -v_up


def consensus_velocity(
    own: OwnState, nbrs: NeighbourStates, row: TopologyRow, fallback_ned_mps: FloatArray
) -> FloatArray:
    """a_ij-weighted mean of the heard neighbours' velocities; own velocity if none heard."""
    idx = row.index_of(nbrs.ids)
    heard = idx >= 0
    w = row.weights[idx[heard]]
    if w.size and float(w.sum()) > 0.0:
        result: FloatArray = (w[:, None] * nbrs.vel_ned_mps[heard]).sum(axis=0) / w.sum()
        return result
    own_vel = np.asarray(own.vel_ned_mps, dtype=np.float64)
    return own_vel if _unit(own_vel) is not None else fallback_ned_mps


@jit
def _consensus_usual(nbr_ids: NDArray[np.int64], row_ids: NDArray[np.int64],
                     weights: FloatArray, nbr_pos: FloatArray, nbr_vel: FloatArray,
                     own_pos: FloatArray, r_max: float, rejoin_gain: float,
                     out: FloatArray) -> bool:
    """consensus_velocity + rejoin_velocity in the usual tick, compiled: a positive weight
    heard and nobody heard beyond r_max (or no rejoin gain), so the pull is +0.0. Then out
    is their sum with numpy's bits (np.sum's pairwise weight sum, the rows' sum in order,
    einsum's (x^2 + z^2) + y^2; tests/agent/test_guidance.py) and True; else False (and the
    numpy formulas answer)."""
    m = nbr_ids.shape[0]
    if m > PAIRWISE_BLOCK:
        return False
    w = np.empty(m)
    heard = np.empty(m, dtype=np.int64)
    k = 0
    for a in range(m):
        j = np.searchsorted(row_ids, nbr_ids[a])
        if j < row_ids.shape[0] and row_ids[j] == nbr_ids[a]:
            w[k] = weights[j]
            heard[k] = a
            k += 1
    if k == 0:
        return False
    w_sum = numpy_sum(w[:k])
    if not w_sum > 0.0:
        return False
    if not rejoin_gain <= 0.0:  # rejoin_velocity's test: a NaN gain pulls
        for b in range(k):
            a = heard[b]
            x = nbr_pos[a, 0] - own_pos[0]
            y = nbr_pos[a, 1] - own_pos[1]
            z = nbr_pos[a, 2] - own_pos[2]
            if not math.sqrt((x * x + z * z) + y * y) <= r_max:
                return False
    for i in range(3):
        total = 0.0
        for b in range(k):
            total += w[b] * nbr_vel[heard[b], i]
        out[i] = total / w_sum + 0.0
    return True


def _slot_term(
    scenario: Scenario, own: OwnState, nbrs: NeighbourStates, cfg: GuidanceConfig
) -> FloatArray:
    """Weak pull to the slot about the leader; slot x is along the leader's track."""
    slots = scenario.formation.slots
    leader = scenario.leader_id
    hit = np.nonzero(nbrs.ids == leader)[0]
    if cfg.slot_gain_per_s <= 0.0 or slots is None or hit.size == 0:
        return np.zeros(3)
    j = int(hit[0])
    offset = local_to_ned(slots[own.id].as_array() - slots[leader].as_array()).reshape(3)
    track = _unit(nbrs.vel_ned_mps[j, :2])
    c, s = (1.0, 0.0) if track is None else (float(track[0]), float(track[1]))
    rotated = np.array([c * offset[0] - s * offset[1], s * offset[0] + c * offset[1], offset[2]])
    error = nbrs.pos_ned_m[j] + rotated - np.asarray(own.pos_ned_m, dtype=np.float64)
    v = cfg.slot_gain_per_s * error
    n = float(np.linalg.norm(v))
    result: FloatArray = v if n <= cfg.max_slot_speed_mps else v * (cfg.max_slot_speed_mps / n)
    return result


def rejoin_velocity(
    own: OwnState, nbrs: NeighbourStates, row: TopologyRow, cfg: GuidanceConfig
) -> FloatArray:
    """Pull toward formation neighbours heard beyond the field's range r_max (else 0).

    Only pairs that want to be within range (d_ij <= r_max) pull; a_ij-weighted mean of
    gain x (r - r_max) along the direction to j, bounded by ``max_rejoin_speed_mps``.
    """
    idx = row.index_of(nbrs.ids)
    heard = idx >= 0
    if cfg.rejoin_gain_per_s <= 0.0 or not heard.any():
        return np.zeros(3)
    r_max = row.pair_params.r_max_m
    to_j = nbrs.pos_ned_m[heard] - np.asarray(own.pos_ned_m, dtype=np.float64)[None, :]
    r = np.sqrt(np.einsum("mi,mi->m", to_j, to_j))
    if (r <= r_max).all():
        # nobody beyond r_max (the usual tick): every pull is +0.0, and so is the formula's
        # answer below, bit for bit (tests/agent/test_guidance.py)
        return np.zeros(3)
    wants = row.desired_distances_m[idx[heard]] <= r_max
    w = row.weights[idx[heard]] * wants
    if float(w.sum()) <= 0.0:
        return np.zeros(3)
    pull = np.where(r > r_max, r - r_max, 0.0) / np.maximum(r, 1e-9)
    v = cfg.rejoin_gain_per_s * (w * pull) @ to_j / float(w.sum())
    n = float(np.linalg.norm(v))
    result: FloatArray = v if n <= cfg.max_rejoin_speed_mps else v * (cfg.max_rejoin_speed_mps / n)
    return result


def navigation_velocity(
    scenario: Scenario,
    own: OwnState,
    nbrs: NeighbourStates,
    row: TopologyRow,
    cfg: GuidanceConfig | None = None,
) -> FloatArray:
    """The article's consensus guidance, stateless (the leader on the closest leg).

    Kept for the tests of the consensus pieces; agents fly ``FormationGuidance``.
    """
    cfg = cfg or GuidanceConfig()
    route = local_to_ned(np.array([pt.as_array() for pt in scenario.route]))
    if row.is_leader:
        return route_velocity(own.pos_ned_m, route, scenario.cruise_speed_mps, cfg)
    return _consensus_follower(scenario, own, nbrs, row, cfg, route)


def _consensus_follower(scenario: Scenario, own: OwnState, nbrs: NeighbourStates,
                        row: TopologyRow, cfg: GuidanceConfig, route_ned: FloatArray
                        ) -> FloatArray:
    v = np.empty(3)
    if not _consensus_usual(nbrs.ids, row.ids, row.weights, nbrs.pos_ned_m,
                            nbrs.vel_ned_mps, np.asarray(own.pos_ned_m, dtype=np.float64),
                            row.pair_params.r_max_m, cfg.rejoin_gain_per_s, v):
        first_leg = _unit(route_ned[1] - route_ned[0])
        assert first_leg is not None  # the schema requires a horizontal first leg
        fallback = scenario.cruise_speed_mps * first_leg
        v = consensus_velocity(own, nbrs, row, fallback) + rejoin_velocity(own, nbrs, row, cfg)
    if cfg.slot_gain_per_s > 0.0:
        v = v + _slot_term(scenario, own, nbrs, cfg)
    return v


class FormationGuidance:
    """One agent's navigation velocity, with the state guidance keeps between periods.

    Leader: the mission (``agent.mission.RouteTracker``), its turn rate limited by the
    formation's rule (``agent.slots.max_formation_turn_rate``). Followers, by the scenario's
    ``guidance``: ``slots`` keep their slot in the leader's frame (``agent.slots``); without
    slots they fly consensus until the shape has converged, then freeze it as their slot.
    ``consensus``: the article's weighted-mean velocity throughout.
    ``set_route`` replaces the leader's mission (e.g. uploaded by a ground station).
    """

    def __init__(self, scenario: Scenario, row: TopologyRow, own_id: int,
                 cfg: GuidanceConfig | None = None, slot_cfg: SlotConfig | None = None,
                 tracker_cfg: TrackerConfig | None = None) -> None:
        self.scenario = scenario
        self.row = row
        self.own_id = own_id
        self.cfg = cfg or GuidanceConfig()
        self.slot_cfg = slot_cfg or SlotConfig()
        self.tracker_cfg = tracker_cfg
        self.set_route(Route.from_scenario(scenario))
        self.offset_frd = slot_offsets_frd(scenario).get(own_id)
        self.follower = SlotFollower(self.slot_cfg)
        if self.offset_frd is not None:
            self.follower.frozen_offset_frd = self.offset_frd
        self._limits: Limits | None = None

    def set_route(self, route: Route) -> None:
        """A new mission for the leader: flown from its first leg."""
        self.route = route
        self._route_ned = local_to_ned(np.asarray(route.points_m)).reshape(-1, 3)
        self.tracker: RouteTracker | None = None  # built at the first step (needs the limits)
        self.turn_rate_limit_radps: float | None = None  # its speeds may differ

    def _turn_limit(self, limits: Limits) -> float:
        if self._limits != limits or self.turn_rate_limit_radps is None:
            speeds = self.route.speeds_mps
            fastest = float(np.nanmax(speeds)) if np.isfinite(speeds).any() else 0.0
            speed = max(self.scenario.cruise_speed_mps, fastest)
            self.turn_rate_limit_radps = max_formation_turn_rate(
                envelope_offsets_frd(self.scenario), speed, limits, self.slot_cfg)
            self._limits = limits
        return self.turn_rate_limit_radps

    def velocity(self, own: OwnState, nbrs: NeighbourStates, t_s: float, limits: Limits,
                 heading_tau_s: float) -> FloatArray:
        if self.row.is_leader:
            rate = self._turn_limit(limits)
            if self.tracker is None:
                self.tracker = RouteTracker(self.route, self.scenario.cruise_speed_mps, rate,
                                            self.tracker_cfg)
            self.tracker.set_max_turn_rate(rate)
            flown = self.tracker.update(own.pos_ned_m, t_s, heading_tau_s,
                                        own.vel_ned_mps).vel_ned_mps
            if self.scenario.guidance == "consensus":
                # The article's guidance whole, leader included (its closest-leg carrot), so
                # the straight-line figures stay reproducible (with the tracker's line law
                # paper_obstacle's formation entered the sphere). The tracker still keeps the
                # leg for MISSION_CURRENT; the carrot skips legs on self-crossing routes.
                return route_velocity(own.pos_ned_m, self._route_ned,
                                      self.scenario.cruise_speed_mps, self.cfg)
            return flown
        consensus = _consensus_follower(self.scenario, own, nbrs, self.row, self.cfg,
                                        self._route_ned)
        if self.scenario.guidance == "consensus":
            return consensus
        hit = np.nonzero(nbrs.ids == self.scenario.leader_id)[0]
        if hit.size == 0:
            return consensus  # the leader unheard: move with whom we hear
        j = int(hit[0])
        leader_pos, leader_vel = nbrs.pos_ned_m[j], nbrs.vel_ned_mps[j]
        if self.follower.frozen_offset_frd is None:
            self.follower.observe_leader(leader_vel, t_s, limits)
            idx = self.row.index_of(nbrs.ids)
            heard = idx >= 0
            desired = self.row.desired_distances_m[idx[heard]]
            formation = desired <= self.row.pair_params.r_max_m
            d = np.linalg.norm(nbrs.pos_ned_m[heard] - own.pos_ned_m[None, :], axis=1)
            errors = (np.abs(d - desired) / desired)[formation]
            if not self.follower.freeze_check(own.pos_ned_m, leader_pos, leader_vel, errors,
                                              t_s):
                return consensus
        offset = self.follower.frozen_offset_frd
        assert offset is not None
        return self.follower.velocity(own.pos_ned_m, leader_pos, leader_vel, t_s, offset,
                                      heading_tau_s, limits)
