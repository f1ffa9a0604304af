"""fdm.core.FleetCore stepped in process, without sockets: modes, setpoints, failsafe, radio.

The same behaviour the UDP suite checks end to end (tests/fdm/test_sim.py), here in
milliseconds: a control period is one ``step()``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fdm.core import (
    ALT_HOLD_PITCH_MAX_RAD,
    GENERIC_RULES,
    PX4_RULES,
    ArmInput,
    AttitudeInput,
    FleetCore,
    ModeInput,
    VelocityInput,
)
from fdm.loops import TABLE2_GAINS
from gcs_tools.bench import grid_scenario
from scenarios import fastnp, load_scenario
from scenarios.links import CONTROL_PERIOD_S, MODE_FAILSAFE, MODE_GUIDED, MODE_HOLD

PERIODS_PER_S = round(1.0 / CONTROL_PERIOD_S)


def _core(name: str = "paper_three_drones", **kw: object) -> FleetCore:
    return FleetCore(load_scenario(name), **kw)  # type: ignore[arg-type]


def _wrap_deg(a_rad: float) -> float:
    return abs(math.degrees((a_rad + math.pi) % (2 * math.pi) - math.pi))


def test_starts_in_hold_at_the_scenario_start() -> None:
    core = _core()
    tel = core.snapshot()
    assert core.t_us == 0 and tel.time_boot_ms == 0
    assert (core.control.mode == MODE_HOLD).all() and core.control.armed.all()
    sc = core.scenario
    assert np.allclose(tel.rel_alt_m, sc.start_positions_m()[:, 2])
    assert tel.lat_e7.shape == (core.n,) and tel.vel_cms.shape == (core.n, 3)


def test_step_advances_one_control_period_and_hold_keeps_course_and_altitude() -> None:
    core = _core()
    tel0 = core.snapshot()
    for _ in range(10 * PERIODS_PER_S):
        core.step()
    tel = core.snapshot()
    assert core.t_us == round(10 * 1e6)
    assert tel.time_boot_ms == 10_000
    for i in range(core.n):
        assert _wrap_deg(float(tel.yaw_rad[i] - tel0.yaw_rad[i])) < 2.0
    assert np.abs(tel.rel_alt_m - tel0.rel_alt_m).max() < 2.0


def test_velocity_setpoint_in_guided_turns_to_its_heading() -> None:
    core = _core()
    core.apply([ModeInput(0, MODE_GUIDED)])
    assert int(core.control.mode[0]) == MODE_GUIDED
    cruise = float(core.scenario.cruise_speed_mps)
    east = (0.0, cruise, 0.0)
    for _ in range(30 * PERIODS_PER_S):
        core.snapshot()
        core.apply([VelocityInput(0, east)])
        core.step()
    tel = core.snapshot()
    wind = core.wind_ned_mps
    want = math.atan2(east[1] - wind[1], east[0] - wind[0])
    assert _wrap_deg(float(tel.yaw_rad[0]) - want) < 3.0
    assert abs(float(tel.airspeed_mps[0]) - cruise) < 1.0
    assert int(core.control.mode[1]) == MODE_HOLD  # the others are untouched


def test_setpoints_outside_guided_and_non_finite_ones_are_rejected() -> None:
    core = _core()
    assert not core.set_velocity(1, (18.0, 0.0, 0.0))  # HOLD
    core.request_mode(1, MODE_GUIDED)
    assert not core.set_velocity(1, (math.nan, 0.0, 0.0))
    assert not core.set_attitude(1, (0.0, 0.0, 0.0, 0.0), None)
    assert not core.set_attitude(1, (1.0, 0.0, 0.0, 0.0), math.inf)
    assert int(core.control.rejected_setpoints[1]) == 4
    assert core.set_attitude(1, (1.0, 0.0, 0.0, 0.0), 0.5)
    assert bool(core.control.sp_attitude[1]) and float(core.control.sp_throttle[1]) == 0.5


def test_attitude_setpoint_rolls_to_its_bank() -> None:
    core = _core()
    core.request_mode(2, MODE_GUIDED)
    bank = math.radians(20.0)
    q = (math.cos(bank / 2), math.sin(bank / 2), 0.0, 0.0)
    for _ in range(5 * PERIODS_PER_S):
        core.snapshot()
        core.apply([AttitudeInput(2, q, None)])
        core.step()
    assert abs(math.degrees(float(core.snapshot().roll_rad[2])) - 20.0) < 2.0


def test_failsafe_after_the_timeout_and_recovery_on_the_next_setpoint() -> None:
    core = _core()
    core.request_mode(0, MODE_GUIDED)
    core.set_velocity(0, (18.0, 0.0, 0.0))
    steps = math.ceil(core.fs_timeout_s / CONTROL_PERIOD_S) + 2  # strictly older than it
    for _ in range(steps):
        core.step()
    assert int(core.control.mode[0]) == MODE_FAILSAFE
    texts = [t for _, t in core.events[0]]
    assert any(t.startswith("FAILSAFE on") for t in texts)
    core.request_mode(0, MODE_GUIDED)  # GUIDED during a failsafe: already guided
    assert int(core.control.mode[0]) == MODE_FAILSAFE
    assert core.set_velocity(0, (18.0, 0.0, 0.0))
    assert int(core.control.mode[0]) == MODE_GUIDED
    assert core.events[0][-1][1].startswith("FAILSAFE off")


def test_hold_pitch_is_bounded_and_disarmed_cuts_throttle() -> None:
    core = _core()
    core.control.hold_alt_m[:] += 500.0  # far below the hold altitude: pitch saturates
    assert np.allclose(core._commands().pitch_rad, ALT_HOLD_PITCH_MAX_RAD)
    core.apply([ArmInput(1, False)])
    core.step()
    assert float(core.act.throttle[1]) == 0.0 and float(core.act.throttle[0]) > 0.0
    assert core.events[1][-1][1].startswith("Disarmed")


def test_parameters_write_the_shared_loops() -> None:
    core = _core()
    k = core.params.index_of("YAW_KP")
    assert k is not None
    assert core.params.get(0, k) == pytest.approx(TABLE2_GAINS.yaw.kp)
    assert core.params.set(2, "YAW_KP", 1.5).accepted
    assert core.loops.gains.yaw.kp == 1.5 and core.params.get(0, k) == 1.5
    assert not core.params.set(0, "ASPD_MAX", 1e6).accepted
    assert core.params.set(0, "FS_TIMEOUT_S", 3.0).accepted and core.fs_timeout_s == 3.0


def test_relay_delivers_every_edge_after_the_latency() -> None:
    core = _core(loss=0.0, latency_ms=100.0)
    edges = len(core.radio.edges)
    assert edges > 0
    payloads = {s: s for s in core.sysids}
    assert core.relay(payloads) == []
    core.step()
    assert core.relay(payloads) == []
    core.step()
    out = core.relay(payloads)  # two periods later: the first round
    assert len(out) == edges
    assert sorted((to, src) for to, src in out) == sorted(core.radio.edges)


def test_lockstep_answer_bookkeeping() -> None:
    core = _core()
    assert list(core.silent(0)) == [0, 1, 2]
    core.control.answer_ms[1] = 0
    assert list(core.silent(0)) == [0, 2]


def test_intruders_due_at_the_adsb_rate() -> None:
    core = _core("intruder")
    first = core.intruders_due()
    assert first is not None and len(first.icao) >= 1
    assert core.intruders_due() is None  # same tick: not again
    due = 0
    for _ in range(2 * PERIODS_PER_S):
        core.step()
        due += core.intruders_due() is not None
    assert due == 4  # 2 Hz over 2 s
    assert _core().intruders_due() is None  # no moving obstacle


def test_two_cores_step_identically() -> None:
    a, b = _core(), _core()
    for core in (a, b):
        core.request_mode(0, MODE_GUIDED)
        for _ in range(3 * PERIODS_PER_S):
            core.snapshot()
            core.set_velocity(0, (15.0, 5.0, -0.5))
            core.step()
    assert np.array_equal(a.state.pos_ned_m, b.state.pos_ned_m)


def test_set_velocities_of_some_aircraft_is_set_velocity_bit_for_bit() -> None:
    """Rows of many aircraft at once (fdm/inbox.py: the setpoints of one read), against one
    set_velocity each: every value they set, to the bit, over many random setpoints (float32
    values as on the wire), some vertical-only, some not finite, some aircraft outside GUIDED."""
    sc = grid_scenario(600, 10.0)  # past fastnp.hypot's one-by-one size
    rng = np.random.default_rng(11)
    for rules in (GENERIC_RULES, PX4_RULES):
        a, b = FleetCore(sc, rules=rules), FleetCore(sc, rules=rules)
        for core in (a, b):
            core.wind_ned_mps = np.array([1.25, -3.5, 0.1])
            for i in range(core.n):
                core.set_velocity(i, (18.0, 0.0, 0.0))
                core.request_mode(i, MODE_GUIDED)
            core.set_mode(7, MODE_HOLD, "test")
        for _ in range(40):
            index = rng.choice(a.n, size=int(rng.integers(1, a.n)), replace=False)
            v = rng.normal(0.0, 10.0 ** rng.integers(-3, 3), (index.size, 3))
            v = v.astype(np.float32).astype(np.float64)
            v[::17, :2] = 0.0
            v[::29, 2] = np.nan
            a.set_velocities(v, index)
            for k, i in enumerate(index.tolist()):
                b.set_velocity(i, tuple(float(x) for x in v[k]))
            for name in ("sp_airspeed_mps", "sp_heading_rad", "sp_pitch_rad", "sp_time_s",
                         "sp_seen_s", "rejected_setpoints", "sp_attitude", "mode"):
                np.testing.assert_array_equal(getattr(a.control, name),
                                              getattr(b.control, name), err_msg=name)
        assert [a._kept_input(i) for i in range(a.n)] == [b._kept_input(i) for i in range(b.n)]


def test_fastnp_hypot_is_math_hypot() -> None:
    rng = np.random.default_rng(5)
    for scale in (1e-310, 1e-200, 1e-3, 1.0, 30.0, 1e5, 1e200):
        for size in (3, 600, 20000):  # math.hypot itself below 512 rows, the algorithm above
            x, y = rng.normal(0.0, scale, size), rng.normal(0.0, scale, size)
            x[::5], y[::7], y[::11] = 0.0, 0.0, x[::11]
            ref = [math.hypot(p, q) for p, q in zip(x.tolist(), y.tolist(), strict=True)]
            assert fastnp.hypot(x, y).tolist() == ref


def test_set_velocities_is_set_velocity_for_every_aircraft() -> None:
    # the vectorized setter (batch/stack.py) against one set_velocity per aircraft, in
    # GUIDED under the generic rules and under PX4's (where the kept setpoint is replayed on
    # re-entering OFFBOARD); and the slow path: one aircraft not in GUIDED
    sc = load_scenario("dense_ten")
    rng = np.random.default_rng(4)
    for rules in (GENERIC_RULES, PX4_RULES):
        a, b = FleetCore(sc, rules=rules), FleetCore(sc, rules=rules)
        for core in (a, b):
            for i in range(core.n):
                core.set_velocity(i, (18.0, 0.0, 0.0))
                core.request_mode(i, MODE_GUIDED)
        for _ in range(5):
            v = rng.normal(0.0, 10.0, (a.n, 3))
            v[0, :2] = 0.0  # no horizontal part: the heading is kept
            a.set_velocities(v)
            for i in range(b.n):
                b.set_velocity(i, tuple(float(x) for x in v[i]))
            for name in ("sp_airspeed_mps", "sp_heading_rad", "sp_pitch_rad", "sp_time_s",
                         "sp_seen_s", "rejected_setpoints"):  # bit for bit
                np.testing.assert_array_equal(getattr(a.control, name),
                                              getattr(b.control, name), err_msg=name)
            a.step()
            b.step()
        for core in (a, b):
            core.set_mode(2, MODE_HOLD, "test")
            core.request_mode(2, MODE_GUIDED)  # PX4: flies the kept setpoint at once
        assert a.control.sp_heading_rad[2] == pytest.approx(b.control.sp_heading_rad[2])
        v = np.full((a.n, 3), 15.0)
        a.set_mode(1, MODE_HOLD, "test")
        a.set_velocities(v)  # aircraft 1 outside GUIDED: rejected or kept, as set_velocity
        assert a.control.sp_airspeed_mps[0] == pytest.approx(np.sqrt(3) * 15.0)
        expect_rejected = 0 if rules.offboard_window_s is not None else 1
        assert a.control.rejected_setpoints[1] - b.control.rejected_setpoints[1] == \
            expect_rejected


def _snapshot_numpy(core: FleetCore) -> dict[str, np.ndarray]:
    """The snapshot's derived fields as numpy computed them before its kernel (the oracle)."""
    from fdm import telemetry as tm
    from fdm.airframe import GRAVITY_MPS2
    from scenarios import frames

    s, loops = core.state, core.loops
    lla = frames.ned_to_geodetic(s.pos_ned_m, core.home)
    vel = s.velocity_ned_mps(core.wind_ned_mps)
    rel_alt = -s.pos_ned_m[:, 2]
    surfaces = np.empty((core.n, 3))
    surfaces[:, 0], surfaces[:, 1], surfaces[:, 2] = (core.act.aileron, core.act.elevator,
                                                      s.throttle)
    surfaces = fastnp.clip(surfaces, np.array([-1.0, -1.0, 0.0]), 1.0)
    servo = np.array([1500.0, 1500.0, 1000.0]) + np.array([500.0, 500.0, 1000.0]) * surfaces
    pf = tm.position_fields(lla[:, 0], lla[:, 1], lla[:, 2], rel_alt, vel, s.heading_rad)
    return {
        "rel_alt_m": rel_alt, "lat_e7": pf.lat_e7, "lon_e7": pf.lon_e7,
        "alt_msl_mm": pf.alt_msl_mm, "rel_alt_mm": pf.rel_alt_mm, "vel_ned_mps": vel,
        "vel_cms": pf.vel_cms, "hdg_cdeg": pf.hdg_cdeg,
        "yawspeed_rps": GRAVITY_MPS2 * np.tan(s.roll_rad) / np.maximum(s.airspeed_mps, 1.0),
        "groundspeed_mps": np.hypot(vel[:, 0], vel[:, 1]), "climb_mps": -vel[:, 2],
        "heading_deg": tm.wrap_deg_int(s.heading_rad),
        "cog_cdeg": tm.wrap_deg_int(np.arctan2(vel[:, 1], vel[:, 0]), 100.0),
        "throttle_pct": np.round(surfaces[:, 2] * 100.0).astype(np.int64),
        "nav_roll_deg": np.degrees(loops.last_roll_cmd_rad),
        "nav_pitch_deg": np.degrees(loops.last_pitch_cmd_rad),
        "nav_bearing_deg": tm.wrap_deg_int(loops.last_heading_cmd_rad),
        "aspd_error_mps": loops.last_airspeed_cmd_mps - s.airspeed_mps,
        "servo_us": np.round(servo).astype(np.int64),
        "energy_hj": np.round(s.energy_j / 100.0).astype(np.int64),
    }


@pytest.mark.parametrize("wind", [False, True])
def test_snapshot_kernel_is_the_numpy_formula_bit_for_bit(wind: bool) -> None:
    from fdm.model import Actuators, FleetState

    core = FleetCore(grid_scenario(400, 10.0))
    rng = np.random.default_rng(7)
    n = core.n
    for trial in range(6):
        def draw(lo: float, hi: float) -> np.ndarray:
            v = rng.uniform(lo, hi, n)
            v[rng.random(n) < 0.05] = -0.0  # signed zeros and the clips' ties
            v[rng.random(n) < 0.05] = 0.0
            v[rng.random(n) < 0.05] = hi
            return v

        core.state = FleetState(rng.normal(0.0, 3000.0, (n, 3)), draw(0.0, 40.0),
                                draw(-0.5, 0.5), draw(-4.0, 4.0), draw(-1.0, 1.0),
                                draw(-2.0, 2.0), draw(-0.5, 0.5), draw(-1.0, 1.0),
                                draw(-0.2, 1.2), draw(0.0, 1e6))
        core.act = Actuators(draw(-1.5, 1.5), draw(-1.5, 1.5), draw(-0.2, 1.2))
        loops = core.loops
        loops.last_roll_cmd_rad, loops.last_pitch_cmd_rad = draw(-1.0, 1.0), draw(-1.0, 1.0)
        loops.last_heading_cmd_rad, loops.last_airspeed_cmd_mps = draw(-7, 7), draw(0, 40)
        if wind:
            core.wind_ned_mps = rng.normal(0.0, 5.0, 3)
        tel = core.snapshot()
        for name, expected in _snapshot_numpy(core).items():
            got = np.asarray(getattr(tel, name))
            assert got.dtype == expected.dtype and got.shape == expected.shape, name
            assert np.array_equal(got.view(np.int64), expected.view(np.int64)), (trial, name)


def test_commands_kernel_is_the_numpy_formula_bit_for_bit() -> None:
    """_commands against the numpy formula it replaced (hold law, setpoints, NaN throttle),
    over random modes and a go-to on some aircraft."""
    from fdm.core import ALT_HOLD_KD, ALT_HOLD_KP
    from fdm.goto import goto_course

    core = FleetCore(grid_scenario(300, 10.0))
    rng = np.random.default_rng(5)
    n = core.n
    c, s, af = core.control, core.state, core.airframe
    for trial in range(4):
        c.mode[:] = rng.choice([MODE_GUIDED, MODE_HOLD, MODE_FAILSAFE], n)
        c.sp_attitude[:] = rng.random(n) < 0.3
        for a in (c.sp_airspeed_mps, c.sp_pitch_rad, c.sp_heading_rad, c.sp_roll_rad,
                  c.hold_alt_m, c.hold_heading_rad):
            a[:] = rng.normal(0.0, 50.0, n)
        c.sp_throttle[:] = np.where(rng.random(n) < 0.5, np.nan, rng.random(n))
        c.goto_active[:] = rng.random(n) < (0.0 if trial < 2 else 0.3)
        c.goto_speed_mps[:] = np.where(rng.random(n) < 0.5, np.nan, rng.uniform(5, 40, n))
        s.flight_path_rad[:] = rng.normal(0.0, 0.3, n)
        s.pos_ned_m[:] = rng.normal(0.0, 300.0, (n, 3))
        guided = c.mode == MODE_GUIDED
        hold_pitch = fastnp.clip(ALT_HOLD_KP * (c.hold_alt_m - -s.pos_ned_m[:, 2])
                                 - ALT_HOLD_KD * (s.airspeed_mps * np.sin(s.flight_path_rad)),
                                 -ALT_HOLD_PITCH_MAX_RAD, ALT_HOLD_PITCH_MAX_RAD)
        going = c.goto_active & ~guided
        heading, airspeed = c.hold_heading_rad, np.full(n, af.airspeed_cruise_mps)
        if going.any():
            heading = np.where(going, goto_course(s.pos_ned_m[:, :2], c.goto_ne_m,
                                                  c.goto_radius_m), heading)
            speed = fastnp.clip(c.goto_speed_mps, af.airspeed_min_mps, af.airspeed_max_mps)
            airspeed = np.where(going & ~np.isnan(speed), speed, af.airspeed_cruise_mps)
        cmd = core._commands()
        want = {"attitude_mode": guided & c.sp_attitude,
                "airspeed_mps": np.where(guided, c.sp_airspeed_mps, airspeed),
                "pitch_rad": np.where(guided, c.sp_pitch_rad, hold_pitch),
                "heading_rad": np.where(guided, c.sp_heading_rad, heading),
                "roll_rad": np.where(guided, c.sp_roll_rad, 0.0),
                "throttle": np.where(np.isnan(c.sp_throttle), s.throttle, c.sp_throttle)}
        for name, expected in want.items():
            got = getattr(cmd, name)
            assert got.dtype == expected.dtype
            assert np.array_equal(got.view(np.uint8), expected.view(np.uint8)), (trial, name)
