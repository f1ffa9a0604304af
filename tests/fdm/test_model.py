"""fdm.airframe / fdm.model: trim, coordinated turn, limits, wind, energy, determinism."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from numpy.typing import ArrayLike

from fdm.airframe import DEFAULT_AIRFRAME, Airframe, stall_speed_mps, thrust_n
from fdm.model import (
    Actuators,
    FleetState,
    FloatArray,
    airspeed_rate_mps2,
    drag_n,
    flight_path_gain,
    initial_state,
    pitch_coefficients,
    roll_coefficients,
    step,
    trim_throttle,
)
from scenarios.frames import wrap_pi

AF = DEFAULT_AIRFRAME
DT = 0.01


def _lag(x: FloatArray, a: FloatArray, b_u: FloatArray, dt_s: float) -> FloatArray:
    e = np.exp(-a * dt_s)
    return np.asarray(x * e + b_u / a * (1.0 - e), dtype=np.float64)


def _limit_angle(
    angle: FloatArray, rate: FloatArray, limit_rad: float
) -> tuple[FloatArray, FloatArray]:
    hi = angle >= limit_rad
    lo = angle <= -limit_rad
    rate = np.where((hi & (rate > 0.0)) | (lo & (rate < 0.0)), 0.0, rate)
    return np.clip(angle, -limit_rad, limit_rad), rate


def reference_step(state: FleetState, act: Actuators, af: Airframe, dt_s: float,
                   wind_ned_mps: ArrayLike) -> FleetState:
    """fdm.model.step as the building blocks compose it (the step before it was inlined):
    the fast step must give these bits."""
    g = af.gravity_mps2
    v0 = np.maximum(state.airspeed_mps, 1.0)
    aileron = np.clip(act.aileron, -1.0, 1.0)
    elevator = np.clip(act.elevator, -1.0, 1.0)
    thr_cmd = np.clip(act.throttle, af.throttle_min, af.throttle_max)
    a_p, b_p = roll_coefficients(v0, af)
    a_q, b_q = pitch_coefficients(v0, af)
    p = _lag(state.roll_rate_rps, a_p, b_p * aileron, dt_s)
    q = _lag(state.pitch_rate_rps, a_q, b_q * elevator, dt_s)
    thr = _lag(state.throttle, np.full_like(v0, 1.0 / af.motor_tau_s), thr_cmd / af.motor_tau_s,
               dt_s)
    phi, p = _limit_angle(state.roll_rad + p * dt_s, p, af.roll_limit_rad)
    theta, q = _limit_angle(state.pitch_rad + q * dt_s, q, af.pitch_limit_rad)
    gamma = theta + (state.flight_path_rad - theta) * np.exp(-flight_path_gain(v0, af) * dt_s)
    load = np.cos(gamma) / np.cos(phi)
    v_stall = stall_speed_mps(af) * np.sqrt(np.maximum(load, 1e-6))
    lift_deficit = np.clip(1.0 - (v0 / v_stall) ** 2, 0.0, 1.0)
    gamma = gamma - g * np.cos(gamma) * lift_deficit / v0 * dt_s
    gamma = np.clip(gamma, -np.pi / 2, np.pi / 2)
    v_dot = airspeed_rate_mps2(thr, v0, gamma, phi, af)
    v1 = np.maximum(v0 + v_dot * dt_s, 1.0)
    psi = wrap_pi(state.heading_rad + g * np.tan(phi) / v1 * dt_s)
    new = replace(state, airspeed_mps=v1, flight_path_rad=gamma, heading_rad=psi, roll_rad=phi,
                  roll_rate_rps=p, pitch_rad=theta, pitch_rate_rps=q, throttle=thr)
    new.pos_ned_m = state.pos_ned_m + new.velocity_ned_mps(wind_ned_mps) * dt_s
    new.energy_j = state.energy_j + thrust_n(thr, v1, af) * v1 * dt_s
    return new


FIELDS = ("pos_ned_m", "airspeed_mps", "flight_path_rad", "heading_rad", "roll_rad",
          "roll_rate_rps", "pitch_rad", "pitch_rate_rps", "throttle", "energy_j")


def test_step_gives_the_bits_of_the_building_blocks() -> None:
    # random states with the edge values the branches and clips meet: exact limits, signed
    # zeros, stall, airspeed below the floor, throttle outside its range
    rng = np.random.default_rng(7)
    frames = [AF, replace(AF, airspeed_cruise_mps=20.0, roll_limit_rad=0.5, throttle_max=0.8)]
    for trial in range(300):
        n = 300 if trial % 50 == 0 else int(rng.integers(1, 12))  # 300: stride-0 constants
        af = frames[trial % 2]
        edges = [0.0, -0.0, af.roll_limit_rad, -af.roll_limit_rad, af.pitch_limit_rad, 1.0]

        def draw(lo: float, hi: float, n: int = n, edges: list[float] = edges) -> FloatArray:
            x = rng.uniform(lo, hi, n)
            m = rng.random(n) < 0.15
            x[m] = rng.choice(edges, int(m.sum()))
            return x

        s = FleetState(rng.uniform(-500, 500, (n, 3)), draw(-2, 35), draw(-1.7, 1.7),
                       draw(-4, 4), draw(-1, 1), draw(-4, 4), draw(-0.5, 0.5), draw(-3, 3),
                       draw(-0.2, 1.2), draw(0, 1e5))
        ref = s.copy()
        act = Actuators(draw(-1.5, 1.5), draw(-1.5, 1.5), draw(-0.3, 1.3))
        winds: list[ArrayLike] = [(0.0, 0.0, 0.0), np.array([3.0, -2.0, 0.5]),
                                  rng.uniform(-5, 5, (n, 3))]
        wind = winds[trial % 3]
        dt = [0.01, 0.02, 0.005][trial % 3]
        for _ in range(3):
            s, ref = step(s, act, af, dt, wind), reference_step(ref, act, af, dt, wind)
            for name in FIELDS:
                a, b = getattr(s, name), getattr(ref, name)
                assert a.shape == b.shape and a.tobytes() == b.tobytes(), (trial, name)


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


def test_trim_throttle_kernel_is_the_numpy_formula_bit_for_bit() -> None:
    from scenarios.fastnp import clip

    rng = np.random.default_rng(3)
    v = np.concatenate([rng.uniform(-5.0, 80.0, 50_000),
                        [0.0, -0.0, 1.0, math.nan, math.inf, -math.inf, 18.0,
                         AF.prop_zero_thrust_speed_mps]])
    d = drag_n(v, 1.0, AF)
    full = thrust_n(1.0, v, AF)
    with np.errstate(divide="ignore", invalid="ignore"):
        thr = np.where(full > 0.0, d / np.where(full > 0.0, full, 1.0), AF.throttle_max)
    expected = clip(thr, AF.throttle_min, AF.throttle_max)
    assert np.array_equal(trim_throttle(v, AF).view(np.int64), expected.view(np.int64))
    assert trim_throttle(18.0, AF).shape == ()
