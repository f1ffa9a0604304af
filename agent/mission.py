"""The leader's mission: waypoints flown in order, turns a fixed wing can fly, the route's end.

Interface
---------
- ``TrackerConfig``: path gains, turn-anticipation and altitude settings.
- ``RouteTracker(route, cruise_speed_mps, max_turn_rate_radps, cfg)`` with
  ``update(pos_ned_m, t_s) -> LeaderCommand`` (velocity, commanded course, its rate, the leg)
  and ``set_max_turn_rate(rate)`` when the airframe's limits change. ``leg`` and ``laps``
  are the progress it keeps.

Why state: the old leader followed the closest leg, so a route whose third leg crossed its
first skipped the second. Here progress is the active leg, advanced only forward and only
when the leader reaches that leg's switching point, whatever the route's shape.

Path law (Beard & McLain, ch. 10): on leg k the commanded course is the leg's course bent
toward the line by the cross-track error, chi_d = chi_q - chi_inf (2 / pi) atan(k_path e_y).
The course flown is chi_d rate-limited to ``max_turn_rate_radps`` (the formation's rule, see
``agent.slots.max_formation_turn_rate``): the leader never turns faster than its outermost
and innermost slots can follow, and a displaced leader returns to its line without swinging
through its own formation.
Turn anticipation: the next leg starts R tan(dchi / 2) before the waypoint, R = V / omega_max
the radius the rate limit flies, so the rate-limited turn is the fillet tangent to both legs.
For a reversal (dchi near 180 degrees) that distance is capped at R: the leader turns at the
waypoint and the line law brings it onto the return leg.
End: ``hold`` keeps flying the last leg's line; ``loop`` continues with the leg from the last
waypoint back to the first; ``loiter`` circles the last waypoint at ``loiter_radius_m``
(clockwise), with the orbit law chi_d = phi + pi/2 + atan(k_orbit (d - rho) / rho), the
radius raised to what the turn-rate limit can fly.
Altitude: along leg k the reference is interpolated between its waypoints' altitudes by the
along-track progress; v_up = the leg's climb gradient x speed + gain x error, bounded.
Speed: a waypoint's ``speed`` holds from that waypoint on (the cruise speed until one is set).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from scenarios.frames import local_to_ned, wrap_pi
from scenarios.route import Route

FloatArray = NDArray[np.float64]
REVERSAL_RAD = math.radians(150.0)  # beyond this a fillet would start absurdly early


@dataclass(frozen=True)
class TrackerConfig:
    course_inf_rad: float = math.radians(60.0)  # approach angle far from the line
    path_gain_per_m: float = 0.02
    orbit_gain: float = 2.0
    altitude_gain_per_s: float = 0.3
    max_climb_mps: float = 3.0
    # The turn rate itself ramps in and out over this time (a bounded turn acceleration): a
    # follower's loops track a smooth turn entry and exit far better than a step in rate.
    turn_rate_ramp_s: float = 1.5


class LeaderCommand(NamedTuple):
    vel_ned_mps: FloatArray
    course_rad: float  # the rate-limited course commanded
    turn_rate_radps: float  # its rate this period (positive: right turn)
    leg: int


class RouteTracker:
    """Stateful leader guidance over a ``Route`` (see module doc)."""

    def __init__(self, route: Route, cruise_speed_mps: float, max_turn_rate_radps: float,
                 cfg: TrackerConfig | None = None) -> None:
        self.cfg = cfg or TrackerConfig()
        self.route = route
        ned = local_to_ned(np.asarray(route.points_m, dtype=np.float64)).reshape(-1, 3)
        self._xy = ned[:, :2].copy()
        self._courses: dict[int, float] = {}  # _leg_course's, by the leg's first point
        self._alt = -ned[:, 2]
        k = len(self._xy)
        # Speed in force from each waypoint on.
        speeds = np.empty(k)
        current = cruise_speed_mps
        for i, s in enumerate(route.speeds_mps):
            if math.isfinite(float(s)):
                current = float(s)
            speeds[i] = current
        self._speed = speeds
        self.loop = route.end == "loop"
        self.n_legs = k if self.loop else k - 1
        self.max_turn_rate_radps = max_turn_rate_radps
        self.leg = 0
        self.laps = 0
        self.loitering = False
        self._course: float | None = None
        self._rate = 0.0  # rad/s, positive right
        self._t_s: float | None = None

    # -- geometry ---------------------------------------------------------------------------
    def _ends(self, leg: int) -> tuple[int, int]:
        k = len(self._xy)
        return leg % k, (leg + 1) % k

    def _leg_course(self, leg: int) -> float:
        a, b = self._ends(leg)
        course = self._courses.get(a)
        if course is None:  # the route is fixed: once per leg of it
            d = self._xy[b] - self._xy[a]
            course = self._courses[a] = math.atan2(float(d[1]), float(d[0]))
        return course

    def _leg_geometry(self, p: FloatArray
                      ) -> tuple[int, int, FloatArray, float, FloatArray, float, float]:
        """The current leg's ends, vector and length, p from its start, how far along it p
        is, its speed."""
        a, b = self._ends(self.leg)
        seg = self._xy[b] - self._xy[a]
        length = max(float(np.hypot(seg[0], seg[1])), 1e-9)
        rel = p[:2] - self._xy[a]
        along = float(np.dot(rel, seg)) / length
        return a, b, seg, length, rel, along, float(self._speed[a])

    def _has_next(self) -> bool:
        return self.loop or self.leg + 1 < self.n_legs

    def _switch_distance_m(self, speed_mps: float) -> float:
        """How far before the leg's end the next leg starts (turn anticipation)."""
        if not self._has_next():
            return 0.0
        turn = abs(wrap_pi(self._leg_course(self.leg + 1) - self._leg_course(self.leg)))
        radius = speed_mps / max(self.max_turn_rate_radps, 1e-6)
        # The rate ramps in over turn_rate_ramp_s, which delays the turn by half the ramp.
        ramp_m = 0.5 * speed_mps * self.cfg.turn_rate_ramp_s
        if turn > REVERSAL_RAD:
            return radius + ramp_m
        return radius * math.tan(turn / 2.0) + ramp_m

    def _turn(self, error_rad: float, dt_s: float) -> float:
        """Advance the course toward the desired one: rate <= max, |d rate / dt| <= accel,
        and the rate that still stops on the desired course (no overshoot)."""
        assert self._course is not None
        w_max = self.max_turn_rate_radps
        accel = w_max / max(self.cfg.turn_rate_ramp_s, 1e-6)
        wanted = math.copysign(min(w_max, math.sqrt(2.0 * accel * abs(error_rad))), error_rad)
        if dt_s > 0.0:
            wanted = min(wanted, abs(error_rad) / dt_s) if wanted >= 0 else max(
                wanted, -abs(error_rad) / dt_s)
        change = min(max(wanted - self._rate, -accel * dt_s), accel * dt_s)
        self._rate += change
        return wrap_pi(self._course + self._rate * dt_s)

    def set_max_turn_rate(self, rate_radps: float) -> None:
        self.max_turn_rate_radps = rate_radps

    # -- the law ----------------------------------------------------------------------------
    def update(self, pos_ned_m: FloatArray, t_s: float, heading_lag_s: float = 0.0,
               vel_ned_mps: FloatArray | None = None) -> LeaderCommand:
        """``heading_lag_s``: the vehicle's heading-loop lag; the course sent leads the
        rate-limited course by turn rate x lag, so the flown course is not one lag late (which
        would also wind up the vehicle's heading integrator and overshoot the turn's end).
        ``vel_ned_mps``: the leader's velocity; the first course starts from its direction
        (not the desired one), so even the first turn respects the rate limit."""
        p = np.asarray(pos_ned_m, dtype=np.float64).reshape(3)
        cfg = self.cfg
        a, b, seg, length, rel, along, speed = self._leg_geometry(p)
        if not (self.loitering or not self._has_next()
                or along < length - self._switch_distance_m(speed)):
            # the switching point is behind: the next leg (one per period, never two)
            self.leg += 1
            if self.loop and self.leg % self.n_legs == 0:
                self.laps += 1
            a, b, seg, length, rel, along, speed = self._leg_geometry(p)
        if (not self.loitering and self.route.end == "loiter" and not self._has_next()
                and along >= length):
            self.loitering = True

        if self.loitering:
            centre = self._xy[-1]
            rho = max(self.route.loiter_radius_m, speed / max(self.max_turn_rate_radps, 1e-6))
            rel = p[:2] - centre
            d = float(np.hypot(rel[0], rel[1]))
            phi = math.atan2(float(rel[1]), float(rel[0]))
            desired = phi + math.pi / 2.0 + math.atan(cfg.orbit_gain * (d - rho) / rho)
            alt_ref, climb_ff = float(self._alt[-1]), 0.0
        else:
            chi_q = math.atan2(float(seg[1]), float(seg[0]))
            e_y = -math.sin(chi_q) * float(rel[0]) + math.cos(chi_q) * float(rel[1])
            desired = chi_q - cfg.course_inf_rad * (2.0 / math.pi) * math.atan(
                cfg.path_gain_per_m * e_y)
            frac = min(max(along / length, 0.0), 1.0)
            alt_a, alt_b = float(self._alt[a]), float(self._alt[b])
            alt_ref = alt_a + frac * (alt_b - alt_a)
            inside = 0.0 <= along <= length
            climb_ff = (alt_b - alt_a) / length * speed if inside else 0.0

        if self._course is None or self._t_s is None:
            self._course = desired
            if vel_ned_mps is not None and float(np.hypot(vel_ned_mps[0], vel_ned_mps[1])) > 1.0:
                self._course = math.atan2(float(vel_ned_mps[1]), float(vel_ned_mps[0]))
                self._course = self._turn(wrap_pi(desired - self._course), 0.0)
        else:
            self._course = self._turn(wrap_pi(desired - self._course), max(t_s - self._t_s, 0.0))
        self._t_s = t_s
        turn_rate = self._rate

        climb_max = min(cfg.max_climb_mps, 0.5 * speed)
        v_up = climb_ff + cfg.altitude_gain_per_s * (alt_ref + p[2])
        v_up = min(max(v_up, -climb_max), climb_max)
        v_h = math.sqrt(max(speed**2 - v_up**2, 0.0))
        course = self._course + turn_rate * heading_lag_s
        vel = np.array([v_h * math.cos(course), v_h * math.sin(course), -v_up])
        return LeaderCommand(vel, self._course, turn_rate, self.leg)
