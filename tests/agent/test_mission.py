"""RouteTracker flown by a kinematic fixed wing: legs in order, turn anticipation, route ends.

The vehicle model: a unicycle at the commanded horizontal speed whose course follows the
commanded course through a first-order lag tau (the heading loop, ``heading_time_constant_s``
of the tuned gains) with its turn rate bounded by the bank limit; altitude integrates the
commanded climb. Stepped at 0.05 s, the tracker told the lag (``heading_lag_s = tau``).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import pytest
from numpy.typing import NDArray

from agent.limits import GRAVITY_MPS2
from agent.mission import RouteTracker, TrackerConfig
from agent.slots import heading_time_constant_s
from scenarios.frames import wrap_pi
from scenarios.route import Route

FloatArray = NDArray[np.float64]
DT_S = 0.05
CRUISE_MPS = 18.0
MAX_RATE = 0.15  # rad/s: the tracker's limit (R = 120 m at cruise)
ROLL_LIMIT_RAD = math.radians(45.0)
TAU_S = heading_time_constant_s(1.6, 0.1, CRUISE_MPS)  # the tuned yaw gains: ~1.2 s
ALT_M = 100.0


@dataclass(frozen=True)
class Flight:
    t_s: FloatArray  # (n,)
    pos_ned_m: FloatArray  # (n, 3) after each step
    psi_rad: FloatArray  # flown course
    psi_dot_radps: FloatArray  # flown turn rate
    vel_cmd_ned_mps: FloatArray  # (n, 3) commanded
    course_cmd_rad: FloatArray
    rate_cmd_radps: FloatArray
    leg: NDArray[np.int64]
    laps: NDArray[np.int64]
    loitering: NDArray[np.bool_]


def route(points_local: list[tuple[float, float, float]], end: str = "hold",
          speeds: list[float] | None = None, loiter_radius_m: float = 80.0) -> Route:
    pts = np.array(points_local, dtype=np.float64)
    spd = np.full(len(pts), np.nan) if speeds is None else np.array(speeds, dtype=np.float64)
    return Route(pts, spd, end, loiter_radius_m)  # type: ignore[arg-type]


def fly(r: Route, duration_s: float, start_ned_m: tuple[float, float, float],
        psi0_rad: float, cruise_mps: float = CRUISE_MPS, max_rate: float = MAX_RATE,
        cfg: TrackerConfig | None = None) -> tuple[RouteTracker, Flight]:
    tracker = RouteTracker(r, cruise_mps, max_rate, cfg)
    p = np.array(start_ned_m, dtype=np.float64)
    psi = psi0_rad
    rows: list[tuple[float, FloatArray, float, float, FloatArray, float, float, int, int,
                     bool]] = []
    for k in range(round(duration_s / DT_S)):
        t = k * DT_S
        own_vel = cruise_mps * np.array([math.cos(psi), math.sin(psi), 0.0])
        cmd = tracker.update(p, t, TAU_S, own_vel)
        v = cmd.vel_ned_mps
        v_h = math.hypot(float(v[0]), float(v[1]))
        chi_c = math.atan2(float(v[1]), float(v[0]))
        bank_rate = GRAVITY_MPS2 * math.tan(ROLL_LIMIT_RAD) / max(v_h, 1.0)
        psi_dot = min(max(wrap_pi(chi_c - psi) / TAU_S, -bank_rate), bank_rate)
        psi = wrap_pi(psi + psi_dot * DT_S)
        p = p + DT_S * np.array([v_h * math.cos(psi), v_h * math.sin(psi), float(v[2])])
        rows.append((t, p.copy(), psi, psi_dot, v.copy(), cmd.course_rad, cmd.turn_rate_radps,
                     cmd.leg, tracker.laps, tracker.loitering))
    cols = list(zip(*rows, strict=True))
    flight = Flight(
        np.array(cols[0]), np.array(cols[1]), np.array(cols[2]), np.array(cols[3]),
        np.array(cols[4]), np.array(cols[5]), np.array(cols[6]),
        np.array(cols[7], dtype=np.int64), np.array(cols[8], dtype=np.int64),
        np.array(cols[9], dtype=np.bool_))
    return tracker, flight


def distinct(values: NDArray[np.int64]) -> list[int]:
    return [int(k) for k, _ in itertools.groupby(values.tolist())]


def assert_turns_within_limit(f: Flight, max_rate: float = MAX_RATE,
                              ramp_s: float = TrackerConfig().turn_rate_ramp_s) -> None:
    """The command's rate within the limit, its rate of change within limit / ramp, and the
    commanded course moving no faster than its rate (after the first, initialising, call)."""
    assert np.max(np.abs(f.rate_cmd_radps)) <= max_rate + 1e-12
    accel = np.abs(np.diff(f.rate_cmd_radps)) / DT_S
    assert float(np.max(accel)) <= max_rate / ramp_s * (1.0 + 1e-9)
    assert float(np.max(accel)) > 0.5 * max_rate / ramp_s  # the ramp was actually exercised
    steps = np.abs(wrap_pi(np.diff(f.course_cmd_rad)))
    assert float(np.max(steps)) <= max_rate * DT_S * (1.0 + 1e-9)


def fillet_gap_m(turn_rad: float, speed_mps: float = CRUISE_MPS,
                 max_rate: float = MAX_RATE) -> float:
    """How far a fillet of radius R = V / w_max, tangent to both legs, passes from the corner:
    R (sec(dchi / 2) - 1), below the anticipation distance R tan(dchi / 2)."""
    radius = speed_mps / max_rate
    return radius * (1.0 / math.cos(abs(turn_rad) / 2.0) - 1.0)


def course_of(a: FloatArray, b: FloatArray) -> float:
    return math.atan2(float(b[1] - a[1]), float(b[0] - a[0]))


def distance_to_points(f: Flight, point_ned: FloatArray) -> float:
    return float(np.min(np.hypot(f.pos_ned_m[:, 0] - point_ned[0],
                                 f.pos_ned_m[:, 1] - point_ned[1])))


# A bow tie: leg 3 (W3 -> W4) passes exactly through W1, so a closest-leg leader would jump
# from leg 3 back to leg 0/1. Local (x north, y east, alt up) = NED with alt flipped.
BOW_TIE = [(0.0, 0.0, ALT_M), (500.0, 0.0, ALT_M), (1000.0, 500.0, ALT_M),
           (1000.0, -500.0, ALT_M), (0.0, 500.0, ALT_M)]


@lru_cache(maxsize=1)
def bow_tie_flight() -> tuple[RouteTracker, Flight]:
    return fly(route(BOW_TIE), 270.0, (0.0, 0.0, -ALT_M), 0.0)


def test_bow_tie_route_is_flown_leg_by_leg() -> None:
    pts = np.array(BOW_TIE)
    # W1 lies on leg 3: the crossing geometry the old closest-leg law got wrong.
    w3, w4 = pts[3, :2], pts[4, :2]
    u = (w4 - w3) / np.linalg.norm(w4 - w3)
    rel = pts[1, :2] - w3
    assert abs(float(u[0] * rel[1] - u[1] * rel[0])) < 1e-9
    tracker, f = bow_tie_flight()
    assert distinct(f.leg) == [0, 1, 2, 3]
    assert tracker.leg == 3 and tracker.laps == 0
    assert not f.loitering.any()
    # Each waypoint is passed within the fillet's corner gap (plus lag margin).
    courses = [course_of(pts[i], pts[i + 1]) for i in range(len(pts) - 1)]
    for i in range(1, len(pts) - 1):
        turn = wrap_pi(courses[i] - courses[i - 1])
        gap = distance_to_points(f, pts[i])
        assert gap <= fillet_gap_m(turn) + 15.0, (i, gap)
    for i in (0, len(pts) - 1):
        assert distance_to_points(f, pts[i]) < 2.0
    # Corners are cut (anticipation works): the 135-degree corner W2 is not overflown.
    assert distance_to_points(f, pts[2]) > 0.5 * fillet_gap_m(math.radians(135.0))
    # The crossing at W1 on leg 3: the leader is still on leg 3 there.
    after_leg_1 = np.arange(len(f.t_s)) > int(np.argmax(f.leg == 2))
    near_w1_late = after_leg_1 & (np.hypot(f.pos_ned_m[:, 0] - 500.0,
                                           f.pos_ned_m[:, 1]) < 20.0)
    assert near_w1_late.any()
    assert np.all(f.leg[near_w1_late] == 3)


def test_bow_tie_turns_are_rate_limited_and_ramped() -> None:
    _, f = bow_tie_flight()
    assert_turns_within_limit(f)
    # The vehicle, told the lag, flies the command's rate (within the step's discretisation),
    # and does reach the limit in the 135-degree turns.
    assert float(np.max(np.abs(f.psi_dot_radps))) <= 1.05 * MAX_RATE
    assert float(np.max(np.abs(f.psi_dot_radps))) >= 0.95 * MAX_RATE


def test_hold_keeps_the_last_legs_course_past_the_end() -> None:
    _, f = bow_tie_flight()
    pts = np.array(BOW_TIE)
    chi_last = course_of(pts[3], pts[4])
    u = np.array([math.cos(chi_last), math.sin(chi_last)])
    along_past_end = (f.pos_ned_m[:, :2] - pts[4, :2]) @ u
    past = along_past_end > 100.0
    assert int(past.sum()) > 200  # flown well past W4 (> 10 s)
    assert np.all(f.leg[past] == 3)
    assert float(np.max(np.abs(wrap_pi(f.course_cmd_rad[past] - chi_last)))) < 1e-3
    assert float(np.max(np.abs(wrap_pi(f.psi_rad[past] - chi_last)))) < 1e-2
    cross = (f.pos_ned_m[past, :2] - pts[4, :2]) @ np.array([-u[1], u[0]])
    assert float(np.max(np.abs(cross))) < 1.0


RACETRACK = [(0.0, 0.0, ALT_M), (600.0, 0.0, ALT_M), (600.0, 400.0, ALT_M),
             (0.0, 400.0, ALT_M)]


def distance_to_polygon(p: FloatArray, poly: FloatArray) -> FloatArray:
    d = np.full(len(p), np.inf)
    for a, b in zip(poly, np.roll(poly, -1, axis=0), strict=True):
        s = b - a
        t = np.clip(((p - a) @ s) / float(s @ s), 0.0, 1.0)
        d = np.minimum(d, np.linalg.norm(a + t[:, None] * s - p, axis=1))
    return d


def test_loop_flies_the_closing_leg_and_counts_laps() -> None:
    pts = np.array(RACETRACK)
    lap_s = 2000.0 / CRUISE_MPS
    tracker, f = fly(route(RACETRACK, end="loop"), 2.3 * lap_s, (0.0, 0.0, -ALT_M), 0.0)
    legs = distinct(f.leg)
    assert legs == list(range(len(legs)))  # one leg after the other, none skipped
    assert legs[-1] >= 8  # into the third lap
    assert tracker.laps == legs[-1] // 4
    np.testing.assert_array_equal(f.laps, f.leg // 4)  # a lap counted on entering leg 0
    # The closing leg W3 -> W0 is flown (westward course), then leg 0 northward again.
    on_closing = f.leg % 4 == 3
    assert np.all(np.abs(wrap_pi(f.course_cmd_rad[on_closing] + math.pi / 2)) < math.pi)
    mid_closing = on_closing & (np.abs(f.pos_ned_m[:, 1] - 200.0) < 50.0)
    assert mid_closing.any()
    np.testing.assert_allclose(f.course_cmd_rad[mid_closing], -math.pi / 2, atol=math.radians(15))
    mid_first = (f.leg % 4 == 0) & (f.leg > 0) & (np.abs(f.pos_ned_m[:, 0] - 350.0) < 50.0)
    assert mid_first.any()  # leg 0 again, northward, settled on its line
    np.testing.assert_allclose(f.course_cmd_rad[mid_first], 0.0, atol=0.02)
    np.testing.assert_allclose(f.pos_ned_m[mid_first, 1], 0.0, atol=1.0)
    # The track stays on the racetrack: within the 90-degree fillet gap of its sides.
    d = distance_to_polygon(f.pos_ned_m[:, :2], pts[:, :2])
    assert float(np.max(d)) <= fillet_gap_m(math.pi / 2) + 10.0
    for i in range(4):  # every corner is passed on every lap, not skipped
        assert distance_to_points(f, pts[i]) <= fillet_gap_m(math.pi / 2) + 10.0
    assert_turns_within_limit(f)


@pytest.mark.parametrize(("radius_m", "expected_m"), [
    (150.0, 150.0),
    (80.0, CRUISE_MPS / MAX_RATE),  # 80 m needs 0.225 rad/s: raised to V / w_max = 120 m
])
def test_loiter_circles_the_last_waypoint_clockwise(radius_m: float, expected_m: float) -> None:
    centre = np.array([800.0, 0.0])
    r = route([(0.0, 0.0, ALT_M), (800.0, 0.0, ALT_M)], end="loiter", loiter_radius_m=radius_m)
    tracker, f = fly(r, 200.0, (0.0, 0.0, -ALT_M), 0.0)
    assert tracker.loitering
    first = int(np.argmax(f.loitering))
    # Loitering starts on reaching the last waypoint, not before.
    assert float(f.pos_ned_m[first, 0]) >= 800.0 - CRUISE_MPS * DT_S
    assert not f.loitering[:first].any() and f.loitering[first:].all()
    rel = f.pos_ned_m[:, :2] - centre
    d = np.hypot(rel[:, 0], rel[:, 1])
    settled = f.t_s > 120.0
    # The tracker's rate shaping lags a steady turn a little: the orbit settles a few metres
    # outside the radius (about 4-6 m here), never inside it.
    assert float(np.max(np.abs(d[settled] - expected_m))) < 6.0
    assert float(np.max(d[settled]) - np.min(d[settled])) < 0.5  # a circle, not a spiral
    # Clockwise seen from above (north up, east right): the bearing from the centre grows.
    phi = np.unwrap(np.arctan2(rel[settled, 1], rel[settled, 0]))
    assert np.all(np.diff(phi) > 0.0)
    assert float(phi[-1] - phi[0]) > 2.0 * math.pi * 0.9  # at least most of a full circle
    assert np.all(f.rate_cmd_radps[settled] > 0.0)  # a steady right turn
    assert_turns_within_limit(f)


def test_waypoint_speed_holds_from_its_leg_on() -> None:
    pts = [(0.0, 0.0, ALT_M), (500.0, 0.0, ALT_M), (500.0, 500.0, ALT_M),
           (1000.0, 500.0, ALT_M), (1000.0, 1000.0, ALT_M)]
    speeds = [math.nan, 22.0, math.nan, 15.0, math.nan]
    expected_by_leg = [CRUISE_MPS, 22.0, 22.0, 15.0]
    _, f = fly(route(pts, speeds=speeds), 140.0, (0.0, 0.0, -ALT_M), 0.0)
    assert distinct(f.leg) == [0, 1, 2, 3]
    speed = np.linalg.norm(f.vel_cmd_ned_mps, axis=1)
    np.testing.assert_allclose(speed, np.array(expected_by_leg)[f.leg], rtol=1e-12)
    assert_turns_within_limit(f)


def test_altitude_follows_the_waypoints_with_bounded_climb() -> None:
    cfg = TrackerConfig()
    pts = [(0.0, 0.0, 100.0), (1200.0, 0.0, 150.0),  # gentle: 0.75 m/s at cruise
           (1200.0, 400.0, 250.0),  # steep: 4.5 m/s needed, more than max_climb_mps
           (1200.0, 1600.0, 250.0)]
    _, f = fly(route(pts), 150.0, (0.0, 0.0, -100.0), 0.0, cfg=cfg)
    assert distinct(f.leg) == [0, 1, 2]
    climb = -f.vel_cmd_ned_mps[:, 2]
    assert float(np.max(np.abs(climb))) <= cfg.max_climb_mps + 1e-12
    alt = -f.pos_ned_m[:, 2]
    # Leg 0, clear of its ends: on the interpolated altitude, climbing at the leg's gradient.
    mid0 = (f.leg == 0) & (f.pos_ned_m[:, 0] > 200.0) & (f.pos_ned_m[:, 0] < 1000.0)
    ref0 = 100.0 + 50.0 * f.pos_ned_m[mid0, 0] / 1200.0
    assert float(np.max(np.abs(alt[mid0] - ref0))) < 1.0
    np.testing.assert_allclose(climb[mid0], 50.0 / 1200.0 * CRUISE_MPS, atol=0.3)
    # The steep leg: climb saturates at the bound, the aircraft falls behind the reference.
    assert float(np.max(climb[f.leg == 1])) == pytest.approx(cfg.max_climb_mps)
    # Finally level at the last altitude.
    late = f.t_s > 130.0
    assert float(np.max(np.abs(alt[late] - 250.0))) < 0.5
    assert float(np.max(np.abs(climb[late]))) < 0.2


@pytest.mark.parametrize("ramp_s", [
    0.05,
    TrackerConfig().turn_rate_ramp_s,  # anticipation includes the ramp's delay
])
def test_turn_ends_on_the_next_leg(ramp_s: float) -> None:
    pts = [(0.0, 0.0, ALT_M), (600.0, 0.0, ALT_M), (600.0, 800.0, ALT_M)]
    _, f = fly(route(pts), 80.0, (0.0, 0.0, -ALT_M), 0.0,
               cfg=TrackerConfig(turn_rate_ramp_s=ramp_s))
    on_next = f.leg == 1
    assert on_next.any() and float(f.pos_ned_m[-1, 1]) > 300.0
    assert float(np.max(f.pos_ned_m[on_next, 0])) - 600.0 < 3.0  # no swing outside the leg
    assert float(np.max(f.course_cmd_rad[on_next])) < math.radians(93.0)  # no course overshoot


STRAIGHT = [(0.0, 0.0, ALT_M), (3000.0, 0.0, ALT_M)]
OFFSET_M = 22.0


def test_displaced_leader_returns_to_its_line_within_the_turn_limit() -> None:
    # The tracker's course after its first call is rate-limited: the return to the line is
    # flown at most at the formation's rate, and does not overshoot through the line.
    for max_rate in (MAX_RATE, 0.05):
        _, f = fly(route(STRAIGHT), 90.0, (100.0, OFFSET_M, -ALT_M), 0.0, max_rate=max_rate)
        assert np.all(np.abs(f.rate_cmd_radps) <= max_rate + 1e-12)
        steps = np.abs(wrap_pi(np.diff(f.course_cmd_rad)))
        assert float(np.max(steps)) <= max_rate * DT_S * (1.0 + 1e-9)
        east = f.pos_ned_m[:, 1]
        assert float(np.min(east)) > -1.0  # no swing through the line (into the formation)
        assert float(np.max(east)) <= OFFSET_M + 0.5  # turned toward it, not away
        assert abs(float(east[-1])) < 1.0
        assert np.all(f.leg == 0)


def test_displaced_leader_flies_no_faster_than_the_limit_from_the_start() -> None:
    _, f = fly(route(STRAIGHT), 30.0, (100.0, OFFSET_M, -ALT_M), 0.0)
    assert float(np.max(np.abs(f.psi_dot_radps))) <= 1.05 * MAX_RATE
