"""Slots in the leader's frame: where a follower should be, how fast the leader may turn.

Interface
---------
- ``slot_offsets_frd(scenario) -> dict[id, (3,)]``: each drone's slot relative to the leader's
  in the leader's frame (forward, right, down). A scenario's slot x is along the track,
  y to the right, alt up; altitude offsets stay vertical whatever the leader's attitude.
- ``envelope_offsets_frd(scenario)``: the offsets the turn rule must respect (the slots, or for
  a formation without slots a ring of its largest desired distance about the leader).
- ``max_formation_turn_rate(offsets, speed, limits, cfg) -> rad/s``: the leader's turn-rate rule.
- ``heading_time_constant_s(yaw_kp, yaw_kd, speed)``: the vehicle's heading-loop lag.
- ``SlotFollower``: per-follower state (the leader's turn rate estimate, a frozen slot) and
  ``velocity(own, leader, t_s, offset, tau) -> (3,)``; ``freeze_check`` for slotless formations.

The turn rule. A formation turning as a rigid body at rate w about the vertical moves a slot
at leader-frame offset (f, r) with velocity (V - w r, w f), speed |v_s|, and needs a lateral
acceleration w |v_s|. The leader's turn rate is the largest w such that, for every slot and
both turn directions,
    ASPD_MIN + margin <= |v_s| <= ASPD_MAX - margin,
    | |v_s| - V | <= max_speed_spread (slot speeds change little: the speed loops lag it),
    w |v_s| <= g tan(bank_fraction x LIM_ROLL)
(the leader itself is the slot (0, 0)). The margins keep authority for the slot feedback and
the avoidance layer on top. w is found on a fine grid (|v_s| is not monotonic in w).

The follower law. Its slot is p_L + R(chi_L) (f, r) (+ the vertical offset), chi_L the
leader's course. Feed-forward: the slot's rigid-body velocity v_L + w_L x R o, rotated by
w_L tau, where w_L is the leader's turn rate estimated from successive states and tau the
follower's own heading-loop lag: the follower commands now the course the slot will have
when its heading gets there, so it does not trail the leader by one loop delay. Feedback:
the slot error in the leader's frame, gain 1 / (4 tau) (critical damping of a position loop
closed around a first-order heading lag tau), bounded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agent.limits import GRAVITY_MPS2, Limits
from scenarios import Scenario
from scenarios.frames import wrap_pi

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class SlotConfig:
    speed_margin_mps: float = 1.5
    # No slot flies more than this faster or slower than the leader in a turn: the slot
    # speeds change when a turn starts and ends, and the speed loops lag that change.
    max_speed_spread_mps: float = 0.6
    bank_fraction: float = 0.6  # of LIM_ROLL: the rest is the followers' authority
    max_along_correction_mps: float = 3.0
    max_cross_correction_mps: float = 4.0
    max_vertical_correction_mps: float = 2.0
    vertical_gain_per_s: float = 0.4
    min_gain_per_s: float = 0.03
    max_gain_per_s: float = 0.4
    turn_rate_filter_s: float = 0.15  # low-pass on the leader's turn-rate estimate
    # Integral action: the vehicle's heading integrator winds up in a turn and leaves a bias
    # that a proportional slot loop would hold as a steady offset afterwards.
    integral_time_factor: float = 4.0  # integral time = factor / gain
    max_integral_mps: float = 1.5
    integrate_within_m: float = 3.0
    # Slotless formations: freeze the shape once every heard pair is this close, this long,
    # or as soon as the leader starts turning (consensus cannot fly a turn; see README).
    freeze_tolerance: float = 0.05
    freeze_hold_s: float = 3.0
    freeze_turn_rate_radps: float = 0.03


def slot_offsets_frd(scenario: Scenario) -> dict[int, FloatArray]:
    slots = scenario.formation.slots
    if slots is None:
        return {}
    lead = slots[scenario.leader_id].as_array()
    out: dict[int, FloatArray] = {}
    for i, s in slots.items():
        d = s.as_array() - lead
        out[i] = np.array([d[0], d[1], -d[2]])
    return out


def envelope_offsets_frd(scenario: Scenario) -> FloatArray:
    offsets = slot_offsets_frd(scenario)
    if offsets:
        return np.array(list(offsets.values()))
    ring = max((d for _, _, d in scenario.formation_pairs()),
               default=scenario.apf.desired_distance_m)
    angles = np.linspace(0.0, 2.0 * math.pi, 16, endpoint=False)
    return np.stack([ring * np.cos(angles), ring * np.sin(angles), np.zeros(16)], axis=1)


def max_formation_turn_rate(offsets_frd: FloatArray, speed_mps: float, limits: Limits,
                            cfg: SlotConfig | None = None) -> float:
    """The leader's turn-rate limit (rad/s), see module doc; at least a gentle 0.02 rad/s."""
    cfg = cfg or SlotConfig()
    o = np.vstack([np.zeros((1, 3)), np.asarray(offsets_frd, dtype=np.float64).reshape(-1, 3)])
    f, r = o[:, 0], o[:, 1]
    bank_rate = GRAVITY_MPS2 * math.tan(cfg.bank_fraction * limits.roll_limit_rad) / speed_mps
    lo = limits.airspeed_min_mps + cfg.speed_margin_mps
    hi = limits.airspeed_max_mps - cfg.speed_margin_mps
    w = np.linspace(0.0, bank_rate, 400)[:, None]
    ok = np.ones(w.shape[0], dtype=bool)
    for sign in (1.0, -1.0):
        ws = sign * w
        vs = np.hypot(speed_mps - ws * r[None, :], ws * f[None, :])
        ok &= np.all((vs >= lo) & (vs <= hi) & (np.abs(vs - speed_mps) <= cfg.max_speed_spread_mps)
                     & (np.abs(ws) * vs
                     <= GRAVITY_MPS2 * math.tan(cfg.bank_fraction * limits.roll_limit_rad)),
                     axis=1)
    bad = np.nonzero(~ok)[0]
    last = (bad[0] - 1) if bad.size else w.shape[0] - 1
    return max(float(w[max(last, 0), 0]), 0.02)


def heading_time_constant_s(yaw_kp: float, yaw_kd: float, speed_mps: float) -> float:
    """Bank = kp e - kd psi_dot and psi_dot = g bank / V give tau = (V + g kd) / (g kp)."""
    return (speed_mps + GRAVITY_MPS2 * yaw_kd) / (GRAVITY_MPS2 * max(yaw_kp, 1e-6))


def _rot(angle_rad: float) -> FloatArray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s], [s, c]])


class SlotFollower:
    """One follower's slot keeping (see module doc)."""

    def __init__(self, cfg: SlotConfig | None = None) -> None:
        self.cfg = cfg or SlotConfig()
        self.frozen_offset_frd: FloatArray | None = None
        self._leader_course: float | None = None
        self._t_s: float | None = None
        self.leader_turn_rate_radps = 0.0
        self._within_since_s: float | None = None
        self._prev_t_s: float | None = None
        self._integral_fr = np.zeros(2)  # m/s of correction, leader frame (forward, right)

    def _update_turn_rate(self, course: float, t_s: float, max_rate: float) -> None:
        if self._leader_course is not None and self._t_s is not None and t_s > self._t_s:
            dt = t_s - self._t_s
            raw = min(max(wrap_pi(course - self._leader_course) / dt, -max_rate), max_rate)
            a = dt / (self.cfg.turn_rate_filter_s + dt)
            self.leader_turn_rate_radps += a * (raw - self.leader_turn_rate_radps)
        self._leader_course, self._t_s = course, t_s

    def observe_leader(self, leader_vel_ned_mps: FloatArray, t_s: float, limits: Limits
                       ) -> float:
        """Update the leader's turn-rate estimate from its velocity (once per time); returns
        its course."""
        v_l = np.asarray(leader_vel_ned_mps, dtype=np.float64)
        speed_l = float(np.hypot(v_l[0], v_l[1]))
        course = math.atan2(float(v_l[1]), float(v_l[0])) if speed_l > 1.0 else (
            self._leader_course if self._leader_course is not None else 0.0)
        bank_rate = GRAVITY_MPS2 * math.tan(limits.roll_limit_rad) / max(speed_l, 1.0)
        self._update_turn_rate(course, t_s, bank_rate)
        return course

    def velocity(self, own_pos_ned_m: FloatArray, leader_pos_ned_m: FloatArray,
                 leader_vel_ned_mps: FloatArray, t_s: float, offset_frd: FloatArray,
                 heading_tau_s: float, limits: Limits) -> FloatArray:
        cfg = self.cfg
        v_l = np.asarray(leader_vel_ned_mps, dtype=np.float64)
        course = self.observe_leader(v_l, t_s, limits)
        w = self.leader_turn_rate_radps

        rot = _rot(course)
        o_h = rot @ offset_frd[:2]
        slot = np.asarray(leader_pos_ned_m, dtype=np.float64).copy()
        slot[:2] += o_h
        slot[2] += offset_frd[2]
        lead = _rot(w * heading_tau_s)
        v_ff = lead @ (v_l[:2] + w * np.array([-o_h[1], o_h[0]]))

        err = slot - np.asarray(own_pos_ned_m, dtype=np.float64)
        e_f, e_r = rot.T @ err[:2]
        gain = min(max(1.0 / (4.0 * heading_tau_s), cfg.min_gain_per_s), cfg.max_gain_per_s)
        dt = 0.0 if self._prev_t_s is None else max(t_s - self._prev_t_s, 0.0)
        self._prev_t_s = t_s
        e_fr = np.array([e_f, e_r])
        if float(np.hypot(e_f, e_r)) < cfg.integrate_within_m:  # no windup in big transients
            ki = gain / cfg.integral_time_factor
            self._integral_fr = np.clip(self._integral_fr + ki * gain * e_fr * dt,
                                        -cfg.max_integral_mps, cfg.max_integral_mps)
        dv_f = min(max(gain * e_f + float(self._integral_fr[0]), -cfg.max_along_correction_mps),
                   cfg.max_along_correction_mps)
        dv_r = min(max(gain * e_r + float(self._integral_fr[1]), -cfg.max_cross_correction_mps),
                   cfg.max_cross_correction_mps)
        v_h = v_ff + (lead @ rot) @ np.array([dv_f, dv_r])
        dv_z = min(max(cfg.vertical_gain_per_s * float(err[2]), -cfg.max_vertical_correction_mps),
                   cfg.max_vertical_correction_mps)
        return np.array([v_h[0], v_h[1], float(v_l[2]) + dv_z])

    def freeze_check(self, own_pos_ned_m: FloatArray, leader_pos_ned_m: FloatArray,
                     leader_vel_ned_mps: FloatArray, pair_errors: FloatArray,
                     t_s: float) -> bool:
        """Slotless formations: once every heard pair has been within the freeze tolerance
        for ``freeze_hold_s``, or once the leader turns (its turn rate, from
        ``observe_leader``, above ``freeze_turn_rate_radps``), keep the present offset from
        the leader as this drone's slot.
        ``pair_errors``: |distance - desired| / desired of each heard formation pair."""
        if self.frozen_offset_frd is not None:
            return True
        turning = abs(self.leader_turn_rate_radps) > self.cfg.freeze_turn_rate_radps
        if not turning:
            if pair_errors.size == 0 or float(np.max(pair_errors)) > self.cfg.freeze_tolerance:
                self._within_since_s = None
                return False
            if self._within_since_s is None:
                self._within_since_s = t_s
            if t_s - self._within_since_s < self.cfg.freeze_hold_s:
                return False
        v_l = np.asarray(leader_vel_ned_mps, dtype=np.float64)
        course = math.atan2(float(v_l[1]), float(v_l[0]))
        d = np.asarray(own_pos_ned_m, dtype=np.float64) - np.asarray(leader_pos_ned_m)
        fr = _rot(course).T @ d[:2]
        self.frozen_offset_frd = np.array([fr[0], fr[1], d[2]])
        return True
