"""``guidance: slots`` for many agents at once: the leaders' route trackers, the followers' slots.

One concern: agent/mission.py's RouteTracker and agent/slots.py's SlotFollower, their state
as arrays (one row per leader, per follower) and their laws as array arithmetic, for
agent/vector.py's VectorAgents (R fleets of one scenario). Written beside the per-agent
classes rather than in place of them: those compute on Python floats (math.*, 2 x 2 matrix
products), and the operations here are chosen to give the same float64 results row by row
(tests/agent/test_vector_slots.py checks it bit for bit against the classes), so the
per-agent path is left untouched. The constant parts (a leg's geometry, its switching
distance, the turn-rate limit) come from the per-agent code itself.

Interface:
    VectorTracker(route, cruise_speed_mps, max_turn_rate_radps, count, cfg=None)
        .update(pos (C, 3), t_s, heading_lag_s, vel (C, 3)) -> (C, 3)  # RouteTracker.update
        .leg, .laps, .loitering                                     # (C,) progress
    VectorSlotFollowers(offsets_frd (C, 3), frozen (C,), limits, heading_tau_s, cfg=None)
        .observe(rows, leader_vel, t_s)                      # SlotFollower.observe_leader
        .freeze(rows, own, leader_pos, leader_vel, max_error, t_s) -> frozen (rows,)
        .velocity(rows, own, leader_pos, leader_vel, t_s) -> (len(rows), 3)
    ``rows``: which followers a call is about (indices into the C rows).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from agent.limits import GRAVITY_MPS2, Limits
from agent.mission import RouteTracker, TrackerConfig
from agent.slots import SlotConfig
from scenarios.frames import wrap_pi
from scenarios.route import Route

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


def _rot(angle_rad: FloatArray) -> FloatArray:
    """(C,) angles -> (C, 2, 2) rotations, agent.slots._rot row by row."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    out: FloatArray = np.stack((np.stack((c, -s), axis=-1), np.stack((s, c), axis=-1)), axis=1)
    return out


def _matvec(m: FloatArray, v: FloatArray) -> FloatArray:
    """(C, 2, 2) @ (C, 2) as numpy's 2 x 2 @ 2 product, row by row (the same rounding: its
    BLAS fuses multiply-adds, so the stacked product, not the sum of products)."""
    result: FloatArray = (m @ v[:, :, None])[:, :, 0]
    return result


def _rot_t_times(angle_rad: FloatArray, v: FloatArray) -> FloatArray:
    """_rot(angle).T @ v row by row: numpy multiplies a transposed 2 x 2 without BLAS,
    as the plain sum of products (cheaper here than the stacked product)."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    result: FloatArray = np.column_stack((c * v[:, 0] + s * v[:, 1],
                                          -s * v[:, 0] + c * v[:, 1]))
    return result


class VectorTracker:
    """``RouteTracker`` for C leaders flying one route, each with its own progress."""

    def __init__(self, route: Route, cruise_speed_mps: float, max_turn_rate_radps: float,
                 count: int, cfg: TrackerConfig | None = None) -> None:
        # The per-agent tracker gives the route's tables and each leg's constants.
        ref = RouteTracker(route, cruise_speed_mps, max_turn_rate_radps, cfg)
        self.cfg = ref.cfg
        self.route = route
        self.max_turn_rate_radps = max_turn_rate_radps
        xy, alt = ref._xy, ref._alt
        k = self._k = len(xy)
        self.loop, self.n_legs = ref.loop, ref.n_legs
        legs = range(k)  # a leg's constants, indexed by leg % k (only loops pass k - 1)
        ends = [ref._ends(leg) for leg in legs]
        self._a_xy = np.array([xy[a] for a, _ in ends])
        self._seg = np.array([xy[b] - xy[a] for a, b in ends])
        self._length = np.array([max(float(np.hypot(s[0], s[1])), 1e-9) for s in self._seg])
        self._speed = np.array([float(ref._speed[a]) for a, _ in ends])
        self._alt_a = np.array([float(alt[a]) for a, _ in ends])
        self._alt_b = np.array([float(alt[b]) for _, b in ends])
        chi = [math.atan2(float(s[1]), float(s[0])) for s in self._seg]
        self._chi = np.array(chi)
        self._sin_chi = np.array([math.sin(c) for c in chi])
        self._cos_chi = np.array([math.cos(c) for c in chi])
        has_next, limit = [], []
        for leg in legs:
            ref.leg = leg
            has_next.append(ref._has_next())
            # where the next leg starts: RouteTracker's "along < length - switch" bound
            limit.append(self._length[leg] - ref._switch_distance_m(float(self._speed[leg])))
        self._has_next = np.array(has_next, dtype=bool)
        self._switch_at = np.array(limit)
        self._centre = xy[-1].copy()
        self._alt_end = float(alt[-1])
        self._climb_max = np.array([min(self.cfg.max_climb_mps, 0.5 * float(s))
                                    for s in self._speed])
        self.leg = np.zeros(count, dtype=np.int64)
        self.laps = np.zeros(count, dtype=np.int64)
        self.loitering = np.zeros(count, dtype=bool)
        self._course = np.full(count, np.nan)  # NaN: not started (RouteTracker's None)
        self._rate = np.zeros(count)
        self._t_s = np.full(count, np.nan)

    def _along(self, p: FloatArray, leg: IntArray) -> FloatArray:
        rel = p[:, :2] - self._a_xy[leg]
        seg = self._seg[leg]
        along: FloatArray = (rel[:, 0] * seg[:, 0] + rel[:, 1] * seg[:, 1]) / self._length[leg]
        return along

    def _turn(self, rows: IntArray, course: FloatArray, error: FloatArray, dt: FloatArray
              ) -> FloatArray:
        """RouteTracker._turn for these rows: their rates advanced, their new courses."""
        w_max = self.max_turn_rate_radps
        accel = w_max / max(self.cfg.turn_rate_ramp_s, 1e-6)
        size = np.abs(error)
        wanted = np.copysign(np.minimum(w_max, np.sqrt(2.0 * accel * size)), error)
        positive = dt > 0.0
        stop = size / np.where(positive, dt, 1.0)
        stopped = np.where(wanted >= 0, np.minimum(wanted, stop), np.maximum(wanted, -stop))
        wanted = np.where(positive, stopped, wanted)
        step = accel * dt
        rate = self._rate[rows] + np.minimum(np.maximum(wanted - self._rate[rows], -step), step)
        self._rate[rows] = rate
        return wrap_pi(course + rate * dt)

    def update(self, pos_ned_m: FloatArray, t_s: float, heading_lag_s: float,
               vel_ned_mps: FloatArray) -> FloatArray:
        """Every leader's velocity at t_s (RouteTracker.update row by row)."""
        p = np.asarray(pos_ned_m, dtype=np.float64).reshape(-1, 3)
        cfg, k = self.cfg, self._k
        leg = self.leg % k
        advance = (~self.loitering & self._has_next[leg]
                   & ~(self._along(p, leg) < self._switch_at[leg]))
        if advance.any():  # one leg per period at most, as there
            self.leg += advance
            if self.loop:
                self.laps += advance & (self.leg % self.n_legs == 0)
            leg = self.leg % k
        along = self._along(p, leg)
        length, speed = self._length[leg], self._speed[leg]
        if self.route.end == "loiter":
            self.loitering |= ~self._has_next[leg] & (along >= length)
        # the line law (every row; loitering rows take the orbit law below)
        rel = p[:, :2] - self._a_xy[leg]
        e_y = -self._sin_chi[leg] * rel[:, 0] + self._cos_chi[leg] * rel[:, 1]
        desired = self._chi[leg] - cfg.course_inf_rad * (2.0 / math.pi) * np.arctan(
            cfg.path_gain_per_m * e_y)
        frac = np.minimum(np.maximum(along / length, 0.0), 1.0)
        alt_a, alt_b = self._alt_a[leg], self._alt_b[leg]
        alt_ref = alt_a + frac * (alt_b - alt_a)
        inside = (along >= 0.0) & (along <= length)
        climb_ff = np.where(inside, (alt_b - alt_a) / length * speed, 0.0)
        if self.loitering.any():
            o = np.flatnonzero(self.loitering)
            rho = np.maximum(self.route.loiter_radius_m,
                             speed[o] / max(self.max_turn_rate_radps, 1e-6))
            rel_c = p[o, :2] - self._centre
            d = np.hypot(rel_c[:, 0], rel_c[:, 1])
            phi = np.arctan2(rel_c[:, 1], rel_c[:, 0])
            desired[o] = phi + math.pi / 2.0 + np.arctan(cfg.orbit_gain * (d - rho) / rho)
            alt_ref[o] = self._alt_end
            climb_ff[o] = 0.0
        # the course: rate-limited toward the desired one; the first from the velocity
        first = np.isnan(self._course)
        course = self._course.copy()
        v = np.asarray(vel_ned_mps, dtype=np.float64).reshape(-1, 3)
        moving = np.hypot(v[:, 0], v[:, 1]) > 1.0
        course[first] = np.where(moving[first], np.arctan2(v[first, 1], v[first, 0]),
                                 desired[first])
        dt = np.where(first, 0.0, np.maximum(t_s - self._t_s, 0.0))
        turn = np.flatnonzero(~first | moving)
        course[turn] = self._turn(turn, course[turn], wrap_pi(desired[turn] - course[turn]),
                                  dt[turn])
        self._course = course
        self._t_s[:] = t_s
        climb_max = self._climb_max[leg]
        v_up = climb_ff + cfg.altitude_gain_per_s * (alt_ref + p[:, 2])
        v_up = np.minimum(np.maximum(v_up, -climb_max), climb_max)
        v_h = np.sqrt(np.maximum(speed * speed - v_up * v_up, 0.0))
        sent = course + self._rate * heading_lag_s
        result: FloatArray = np.column_stack((v_h * np.cos(sent), v_h * np.sin(sent), -v_up))
        return result


class VectorSlotFollowers:
    """``SlotFollower`` for C followers (leaders' rows too, unused: one row per agent)."""

    def __init__(self, offsets_frd: FloatArray, frozen: BoolArray, limits: Limits,
                 heading_tau_s: float, cfg: SlotConfig | None = None) -> None:
        self.cfg = c = cfg or SlotConfig()
        count = len(frozen)
        self.frozen = np.asarray(frozen, dtype=bool).copy()
        self.offset_frd = np.where(self.frozen[:, None], offsets_frd, np.nan)
        self.tau = heading_tau_s
        self.turn_rate = np.zeros(count)  # leader_turn_rate_radps
        self._course = np.full(count, np.nan)  # NaN: None, as SlotFollower's
        self._t_s = np.full(count, np.nan)
        self._within_since = np.full(count, np.nan)
        self._prev_t_s = np.full(count, np.nan)
        self._integral = np.zeros((count, 2))
        self._bank = GRAVITY_MPS2 * math.tan(limits.roll_limit_rad)
        self._gain = min(max(1.0 / (4.0 * heading_tau_s), c.min_gain_per_s), c.max_gain_per_s)

    def observe(self, rows: IntArray, leader_vel: FloatArray, t_s: float) -> None:
        """observe_leader for these rows (once per time: a second call at t_s is a no-op)."""
        speed = np.hypot(leader_vel[:, 0], leader_vel[:, 1])
        before = self._course[rows]
        course = np.where(speed > 1.0, np.arctan2(leader_vel[:, 1], leader_vel[:, 0]),
                          np.where(np.isnan(before), 0.0, before))
        max_rate = self._bank / np.maximum(speed, 1.0)
        prev_t = self._t_s[rows]
        upd = ~np.isnan(before) & (t_s > prev_t)  # NaN > x: False
        if upd.any():
            u = rows[upd]
            dt = t_s - prev_t[upd]
            raw = np.minimum(np.maximum(wrap_pi(course[upd] - before[upd]) / dt,
                                        -max_rate[upd]), max_rate[upd])
            a = dt / (self.cfg.turn_rate_filter_s + dt)
            self.turn_rate[u] += a * (raw - self.turn_rate[u])
        self._course[rows] = course
        self._t_s[rows] = t_s

    def freeze(self, rows: IntArray, own: FloatArray, leader_pos: FloatArray,
               leader_vel: FloatArray, max_error: FloatArray, t_s: float) -> BoolArray:
        """freeze_check for these rows (after ``observe``); ``max_error``: the largest
        |distance - desired| / desired of each one's heard formation pairs, -inf for none."""
        cfg = self.cfg
        done = self.frozen[rows].copy()
        turning = np.abs(self.turn_rate[rows]) > cfg.freeze_turn_rate_radps
        calm = ~done & ~turning
        within = max_error <= cfg.freeze_tolerance  # -inf: no pairs, > tolerance: out
        within &= max_error > -np.inf
        reset = calm & ~within
        self._within_since[rows[reset]] = np.nan
        start = calm & within & np.isnan(self._within_since[rows])
        self._within_since[rows[start]] = t_s
        held = t_s - self._within_since[rows] >= cfg.freeze_hold_s
        now = ~done & (turning | (within & held))
        if now.any():
            f = np.flatnonzero(now)
            v_l = leader_vel[f]
            course = np.arctan2(v_l[:, 1], v_l[:, 0])
            d = own[f] - leader_pos[f]
            fr = _rot_t_times(course, d)
            self.offset_frd[rows[f]] = np.column_stack((fr, d[:, 2]))
            self.frozen[rows[f]] = True
            done[f] = True
        return done

    def velocity(self, rows: IntArray, own: FloatArray, leader_pos: FloatArray,
                 leader_vel: FloatArray, t_s: float) -> FloatArray:
        """SlotFollower.velocity for these rows (after ``observe`` at t_s)."""
        cfg, tau, gain = self.cfg, self.tau, self._gain
        offset = self.offset_frd[rows]
        w = self.turn_rate[rows]
        course = self._course[rows]
        rot = _rot(course)
        o_h = _matvec(rot, np.ascontiguousarray(offset[:, :2]))
        slot = leader_pos.copy()
        slot[:, :2] += o_h
        slot[:, 2] += offset[:, 2]
        lead = _rot(w * tau)
        v_ff = _matvec(lead, leader_vel[:, :2] + w[:, None] * np.column_stack((-o_h[:, 1],
                                                                               o_h[:, 0])))
        err = slot - own
        e_fr = _rot_t_times(course, err)
        prev = self._prev_t_s[rows]
        dt = np.where(np.isnan(prev), 0.0, np.maximum(t_s - prev, 0.0))
        self._prev_t_s[rows] = t_s
        near = np.hypot(e_fr[:, 0], e_fr[:, 1]) < cfg.integrate_within_m
        integral = self._integral[rows]
        if near.any():
            ki = gain / cfg.integral_time_factor
            integral[near] = np.clip(integral[near] + ki * gain * e_fr[near] * dt[near, None],
                                     -cfg.max_integral_mps, cfg.max_integral_mps)
            self._integral[rows] = integral
        dv_f = np.minimum(np.maximum(gain * e_fr[:, 0] + integral[:, 0],
                                     -cfg.max_along_correction_mps), cfg.max_along_correction_mps)
        dv_r = np.minimum(np.maximum(gain * e_fr[:, 1] + integral[:, 1],
                                     -cfg.max_cross_correction_mps), cfg.max_cross_correction_mps)
        v_h = v_ff + _matvec(lead @ rot, np.column_stack((dv_f, dv_r)))
        dv_z = np.minimum(np.maximum(cfg.vertical_gain_per_s * err[:, 2],
                                     -cfg.max_vertical_correction_mps),
                          cfg.max_vertical_correction_mps)
        result: FloatArray = np.column_stack((v_h[:, 0], v_h[:, 1], leader_vel[:, 2] + dv_z))
        return result
