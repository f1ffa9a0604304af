"""fdm.airframe / fdm.model: trim, coordinated turn, limits, wind, energy, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fdm.airframe import DEFAULT_AIRFRAME, Airframe, stall_speed_mps, thrust_n
from fdm.model import Actuators, FleetState, initial_state, step, trim_throttle

AF = DEFAULT_AIRFRAME
DT = 0.01


def fly(state: FleetState, act: Actuators, seconds: float, wind: object = (0, 0, 0)) -> FleetState:
    for _ in range(round(seconds / DT)):
        state = step(state, act, AF, DT, wind)  # type: ignore[arg-type]
    return state


def test_airframe_numbers_are_consistent() -> None:
    vs = stall_speed_mps(AF)
    assert 8.0 < vs < 12.0
    assert AF.airspeed_min_mps >= 1.3 * vs
    assert AF.collision_radius_m < 1.0 and 2 * AF.collision_radius_m >= AF.span_m
    assert AF.span_m < 2.0  # fits the article's 2 m minimum distance
    assert stall_speed_mps(AF, 2.0) == pytest.approx(vs * math.sqrt(2.0))
    with pytest.raises(ValueError, match="mass_kg"):
        Airframe(mass_kg=-1.0)


def test_thrust_vectorized_and_falls_with_airspeed() -> None:
    t = thrust_n(np.array([1.0, 1.0, 0.5, 2.0]), np.array([0.0, 20.0, 0.0, 0.0]), AF)
    assert t.shape == (4,)
    assert t[0] == pytest.approx(AF.thrust_max_n)
    assert t[1] < t[0]
    assert t[2] == pytest.approx(0.5 * t[0])
    assert t[3] == pytest.approx(t[0])  # throttle clipped to 1
    assert thrust_n(1.0, 100.0, AF) == 0.0


def test_trim_holds_altitude_and_speed_for_60_s() -> None:
    speeds = np.array([14.0, 18.0, 22.0])
    s0 = initial_state(np.array([[0, 0, -100.0], [0, 50, -100.0], [0, 100, -100.0]]),
                       0.3, speeds, AF)
    act = Actuators.neutral(3, trim_throttle(speeds, AF))
    s = fly(s0, act, 60.0)
    assert np.max(np.abs(s.pos_ned_m[:, 2] + 100.0)) < 0.1
    assert np.max(np.abs(s.airspeed_mps - speeds)) < 0.01
    travelled = np.linalg.norm(s.pos_ned_m[:, :2] - s0.pos_ned_m[:, :2], axis=1)
    assert travelled == pytest.approx(60.0 * speeds, rel=1e-3)
    assert np.allclose(s.heading_rad, 0.3)


def test_turn_rate_matches_coordinated_turn() -> None:
    bank = math.radians(30.0)
    s = initial_state(np.zeros((1, 3)), 0.0, 18.0, AF)
    s.roll_rad[:] = bank
    act = Actuators.neutral(1, trim_throttle(18.0, AF) * 1.2)
    s1 = fly(s, act, 1.0)
    s2 = fly(s1, act, 1.0)
    rate = float(np.angle(np.exp(1j * (s2.heading_rad - s1.heading_rad)))[0]) / 1.0
    v = 0.5 * float(s1.airspeed_mps[0] + s2.airspeed_mps[0])
    assert s2.roll_rad[0] == pytest.approx(bank)
    assert rate == pytest.approx(AF.gravity_mps2 * math.tan(bank) / v, rel=0.01)


def test_bank_pitch_throttle_saturate() -> None:
    s = initial_state(np.zeros((2, 3)), 0.0, 18.0, AF)
    act = Actuators(aileron=np.array([5.0, -5.0]), elevator=np.array([5.0, -5.0]),
                    throttle=np.array([3.0, -1.0]))
    s = fly(s, act, 3.0)
    assert s.roll_rad[0] == pytest.approx(AF.roll_limit_rad)
    assert s.roll_rad[1] == pytest.approx(-AF.roll_limit_rad)
    assert s.pitch_rad[0] == pytest.approx(AF.pitch_limit_rad)
    assert s.pitch_rad[1] == pytest.approx(-AF.pitch_limit_rad)
    assert s.throttle[0] == pytest.approx(AF.throttle_max)
    assert s.throttle[1] == pytest.approx(AF.throttle_min)
    assert np.all(np.isfinite(s.airspeed_mps))


def test_full_throttle_level_speed_is_bounded_and_idle_descends() -> None:
    s = initial_state(np.zeros((2, 3)), 0.0, 18.0, AF)
    act = Actuators.neutral(2, np.array([1.0, 0.0]))
    s = fly(s, act, 60.0)
    # Full throttle in level flight: thrust = drag a little above airspeed_max.
    assert AF.airspeed_max_mps < s.airspeed_mps[0] < AF.airspeed_max_mps + 3.0
    # Idle, pitch held level: the aircraft decelerates into the stall and sinks.
    assert s.airspeed_mps[1] < stall_speed_mps(AF)
    assert s.pos_ned_m[1, 2] > 1.0


def test_roll_rate_reaches_design_value() -> None:
    s = initial_state(np.zeros((1, 3)), 0.0, AF.airspeed_cruise_mps, AF)
    act = Actuators(aileron=np.array([1.0]), elevator=np.zeros(1),
                    throttle=trim_throttle(AF.airspeed_cruise_mps, AF))
    s = fly(s, act, 0.3)  # 2 time constants, bank still inside the limit
    assert s.roll_rad[0] < AF.roll_limit_rad
    assert s.roll_rate_rps[0] == pytest.approx(
        AF.roll_rate_max_rps * (1 - math.exp(-0.3 / AF.roll_rate_tau_s)), rel=0.05)


def test_wind_adds_to_ground_velocity() -> None:
    wind = np.array([0.0, 5.0, 0.0])
    s0 = initial_state(np.zeros((1, 3)), 0.0, 18.0, AF)
    v = s0.velocity_ned_mps(wind)
    assert v[0] == pytest.approx([18.0, 5.0, 0.0])
    s = fly(s0, Actuators.neutral(1, s0.throttle), 10.0, wind)
    assert s.pos_ned_m[0, 1] == pytest.approx(50.0, rel=1e-6)
    assert s.airspeed_mps[0] == pytest.approx(18.0, abs=0.01)


def test_energy_integrates_thrust_times_airspeed() -> None:
    s0 = initial_state(np.zeros((1, 3)), 0.0, 18.0, AF)
    s = fly(s0, Actuators.neutral(1, s0.throttle), 10.0)
    expected = float(thrust_n(s0.throttle, 18.0, AF)[0]) * 18.0 * 10.0
    assert s.energy_j[0] == pytest.approx(expected, rel=1e-3)


def test_step_is_deterministic_vectorized_and_pure() -> None:
    rng = np.random.default_rng(3)
    n = 5
    s0 = initial_state(rng.normal(size=(n, 3)) * 10, rng.uniform(-3, 3, n),
                       rng.uniform(14, 22, n), AF)
    acts = [Actuators(rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.uniform(0, 1, n))
            for _ in range(50)]

    def run(state: FleetState) -> FleetState:
        for a in acts:
            state = step(state, a, AF, DT, (1.0, -2.0, 0.0))
        return state

    before = s0.copy()
    a, b = run(s0), run(s0.copy())
    assert np.array_equal(s0.pos_ned_m, before.pos_ned_m)  # input untouched
    for name in ("pos_ned_m", "airspeed_mps", "heading_rad", "roll_rad", "energy_j"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    # Aircraft do not interact: flying aircraft 2 alone gives the same numbers.
    one = initial_state(s0.pos_ned_m[2:3], s0.heading_rad[2:3], s0.airspeed_mps[2:3], AF)
    for act in acts:
        one = step(one, Actuators(act.aileron[2:3], act.elevator[2:3], act.throttle[2:3]),
                   AF, DT, (1.0, -2.0, 0.0))
    assert np.allclose(one.pos_ned_m[0], a.pos_ned_m[2], rtol=0, atol=1e-9)


def test_bad_inputs_raise_clear_errors() -> None:
    with pytest.raises(ValueError, match="pos_ned_m"):
        initial_state(np.zeros((2, 2)), 0.0, 18.0, AF)
    with pytest.raises(ValueError, match="airspeed"):
        initial_state(np.zeros((1, 3)), 0.0, 0.0, AF)
    s = initial_state(np.zeros((1, 3)), 0.0, 18.0, AF)
    with pytest.raises(ValueError, match="dt_s"):
        step(s, Actuators.neutral(1), AF, 0.0)
