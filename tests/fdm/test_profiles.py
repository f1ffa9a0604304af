"""Vehicle profiles without sockets (fdm --autopilot fsitl | px4 | ardupilot | generic): what
each one's core does with velocity, position and attitude setpoints, ArduPlane's guided hold
and guided-slew commands, and each one's parameter table.

The same over real UDP with pymavlink: test_profiles_udp.py.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from fdm import commands
from fdm.core import AUTOPILOT_RULES, FleetCore
from scenarios import load_scenario
from scenarios.autopilots import ARDUPLANE_PARAMS, PROFILES, VEL_SP_PARAM, _from_arduplane
from scenarios.links import CONTROL_PERIOD_S, MODE_FAILSAFE, MODE_GUIDED, MODE_HOLD

M = mavlink2
PERIODS_PER_S = round(1.0 / CONTROL_PERIOD_S)
ACCEPTED, DENIED, FAILED = M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_DENIED, M.MAV_RESULT_FAILED
TEMP_REJECTED = M.MAV_RESULT_TEMPORARILY_REJECTED
LEVEL = (1.0, 0.0, 0.0, 0.0)


def _core(profile: str) -> FleetCore:
    """A fleet in HOLD (ArduPlane's start is GUIDED, handed over: taken back to LOITER, as
    a vehicle before its hand-over, so every test starts from the same mode)."""
    core = FleetCore(load_scenario("paper_three_drones"), rules=AUTOPILOT_RULES[profile])
    for i in range(core.n):
        core.set_mode(i, MODE_HOLD, "test")
    return core


def test_arduplane_starts_handed_over_in_guided_the_others_in_hold() -> None:
    for profile in AUTOPILOT_RULES:
        core = FleetCore(load_scenario("paper_three_drones"), rules=AUTOPILOT_RULES[profile])
        want = MODE_GUIDED if profile == "ardupilot" else MODE_HOLD
        assert core.control.mode.tolist() == [want] * core.n, profile


def _fly(core: FleetCore, seconds: float) -> None:
    for _ in range(round(seconds * PERIODS_PER_S)):
        _step(core)


def _step(core: FleetCore) -> None:
    core.step()
    core.snapshot()  # what the MAVLink layer does every period


def _roll_q(roll_rad: float) -> tuple[float, float, float, float]:
    return (math.cos(roll_rad / 2), math.sin(roll_rad / 2), 0.0, 0.0)


def _texts(core: FleetCore, i: int = 0) -> list[str]:
    return [text for _, text in core.events[i]]


def test_every_profile_has_rules() -> None:
    assert set(AUTOPILOT_RULES) == set(PROFILES)


# ----- the velocity refusal, all three profiles ---------------------------------------------
def test_fsitl_flies_velocity_setpoints() -> None:
    core = _core("fsitl")
    core.set_velocity(0, (0.0, 18.0, 0.0))
    assert core.request_mode(0, MODE_GUIDED) == ACCEPTED
    for _ in range(8 * PERIODS_PER_S):
        core.set_velocity(0, (0.0, 18.0, 0.0))
        _step(core)
    assert abs(float(core.telemetry.yaw_rad[0]) - math.pi / 2) < math.radians(10)
    assert int(core.control.rejected_setpoints[0]) == 0


def test_px4_refuses_velocity_setpoints_and_rejects_offboard_on_them() -> None:
    core = _core("px4")
    heading0 = float(core.telemetry.yaw_rad[0])
    for _ in range(3):
        assert not core.set_velocity(0, (0.0, 18.0, 0.0))
    assert int(core.control.rejected_setpoints[0]) == 3
    assert core.request_mode(0, MODE_GUIDED) == TEMP_REJECTED  # no offboard setpoint
    refusals = [t for t in _texts(core) if "refused" in t]
    assert len(refusals) == 1  # said once
    # an attitude setpoint is one: OFFBOARD entered; velocity in OFFBOARD still not flown
    assert core.set_attitude(0, LEVEL, 0.6) is False  # kept, HOLD
    assert core.request_mode(0, MODE_GUIDED) == ACCEPTED
    core.set_velocity(0, (0.0, 18.0, 0.0))
    assert bool(core.control.sp_attitude[0])
    # velocity does not keep the stream alive: PX4's offboard drops out
    _fly(core, 1.5)
    assert int(core.control.mode[0]) == MODE_FAILSAFE
    assert abs(float(core.telemetry.yaw_rad[0]) - heading0) < math.radians(10)


def test_ardupilot_ignores_velocity_setpoints() -> None:
    core = _core("ardupilot")
    assert core.request_mode(0, MODE_GUIDED) == ACCEPTED  # GUIDED needs no setpoint
    heading0 = float(core.telemetry.yaw_rad[0])
    for _ in range(5 * PERIODS_PER_S):
        core.set_velocity(0, (0.0, 18.0, 0.0))
        _step(core)
    assert int(core.control.mode[0]) == MODE_GUIDED  # no stream failsafe either
    assert abs(float(core.telemetry.yaw_rad[0]) - heading0) < math.radians(3)
    assert int(core.control.rejected_setpoints[0]) == 5 * PERIODS_PER_S
    assert sum("ignored" in t for t in _texts(core)) == 1


def test_set_velocities_refuses_as_set_velocity_does() -> None:
    core = _core("px4")
    core.set_velocities(np.array([[0.0, 18.0, 0.0], [18.0, 0.0, 0.0]]), np.array([0, 1]))
    assert core.control.rejected_setpoints[:2].tolist() == [1, 1]
    assert core.request_mode(0, MODE_GUIDED) == TEMP_REJECTED


# ----- PX4 position setpoints ---------------------------------------------------------------
def test_px4_position_with_tangent_converges_on_the_line() -> None:
    core = _core("px4")
    pos = core.telemetry.pos_ned_m[0].copy()
    # the line 60 m east of the aircraft, northward at 18 m/s
    target = (float(pos[0]), float(pos[1]) + 60.0, float(pos[2]))
    core.set_position(0, target, (18.0, 0.0, 0.0))
    assert core.request_mode(0, MODE_GUIDED) == ACCEPTED  # a position is an offboard setpoint
    for _ in range(40 * PERIODS_PER_S):
        core.set_position(0, target, (18.0, 0.0, 0.0))
        _step(core)
    east_error = float(core.telemetry.pos_ned_m[0, 1]) - target[1]
    assert abs(east_error) < 5.0
    assert abs(float(core.telemetry.vel_ned_mps[0, 1])) < 1.5  # flying along the tangent
    assert float(core.telemetry.vel_ned_mps[0, 0]) > 15.0


def test_px4_position_without_velocity_flies_to_the_point_and_circles_it() -> None:
    core = _core("px4")
    pos = core.telemetry.pos_ned_m[0].copy()
    target = (float(pos[0]) + 400.0, float(pos[1]) - 300.0, float(pos[2]) - 10.0)
    core.set_position(0, target, None)
    assert core.request_mode(0, MODE_GUIDED) == ACCEPTED
    for _ in range(60 * PERIODS_PER_S):
        core.set_position(0, target, None)
        _step(core)
    p = core.telemetry.pos_ned_m[0]
    assert math.hypot(p[0] - target[0], p[1] - target[1]) < 150.0
    assert abs(p[2] - target[2]) < 3.0


def test_position_setpoints_are_rejected_where_not_flown() -> None:
    core = _core("fsitl")
    assert not core.set_position(0, (0.0, 0.0, -50.0), None)
    assert int(core.control.rejected_setpoints[0]) == 1


# ----- ArduPlane GUIDED ---------------------------------------------------------------------
def test_ardupilot_attitude_target_flown_with_thrust_as_throttle_then_lapses() -> None:
    core = _core("ardupilot")
    assert not core.set_attitude(0, _roll_q(0.4), 0.7)  # outside GUIDED: ignored
    assert int(core.control.rejected_setpoints[0]) == 1
    assert core.request_mode(0, MODE_GUIDED) == ACCEPTED
    for _ in range(2 * PERIODS_PER_S):
        core.set_attitude(0, _roll_q(math.radians(25)), 0.7)
        _step(core)
    assert abs(math.degrees(float(core.telemetry.roll_rad[0])) - 25.0) < 3.0
    assert int(core.telemetry.throttle_pct[0]) == 70
    _fly(core, 2.9)  # still the last target: not lapsed yet
    assert bool(core.control.sp_attitude[0])
    assert abs(math.degrees(float(core.telemetry.roll_rad[0])) - 25.0) < 3.0
    _fly(core, 0.2)
    assert not bool(core.control.sp_attitude[0])  # lapsed after 3 s, still GUIDED
    assert int(core.control.mode[0]) == MODE_GUIDED
    assert any("lapsed" in t for t in _texts(core))
    heading = float(core.control.hold_heading_rad[0])
    _fly(core, 8.0)  # holds the course it had at the lapse, wings level
    assert abs(float(core.telemetry.roll_rad[0])) < math.radians(3)
    assert abs(float(core.telemetry.yaw_rad[0]) - heading) < math.radians(5)


def _slew(core: FleetCore, cmd: int, *params: float, is_int: bool = False,
          frame: int = M.MAV_FRAME_GLOBAL) -> int:
    p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
    args = commands.CommandArgs(p[0], p[1], p[2], p[3], p[4], p[5], p[6], frame, is_int)
    return commands.guided_slew(core, 0, cmd, args)


def test_guided_slew_commands_fail_outside_guided_and_deny_bad_values() -> None:
    core = _core("ardupilot")
    assert int(core.control.mode[0]) == MODE_HOLD
    for cmd in commands.GUIDED_SLEW_COMMANDS:
        assert _slew(core, cmd, 1, 90, 5, 0, 0, 0, 60) == FAILED
    core.request_mode(0, MODE_GUIDED)
    assert _slew(core, commands.MAV_CMD_GUIDED_CHANGE_HEADING, 1, 360.0) == DENIED
    assert _slew(core, commands.MAV_CMD_GUIDED_CHANGE_HEADING, 2, 90.0) == DENIED
    assert _slew(core, commands.MAV_CMD_GUIDED_CHANGE_SPEED, 1, 18.0) == DENIED  # groundspeed
    assert _slew(core, commands.MAV_CMD_GUIDED_CHANGE_SPEED, 0, 40.0) == DENIED  # > max
    assert _slew(core, commands.MAV_CMD_GUIDED_CHANGE_ALTITUDE, 0, 0, 0, 0, 0, 0, 0) == DENIED
    assert _slew(core, commands.MAV_CMD_GUIDED_CHANGE_ALTITUDE, 0, 0, 0, 0, 0, 0, 60,
                 is_int=True, frame=M.MAV_FRAME_LOCAL_NED) == DENIED


def test_guided_slew_heading_turns_within_its_bank_limit() -> None:
    core = _core("ardupilot")
    core.request_mode(0, MODE_GUIDED)
    start = math.degrees(float(core.telemetry.yaw_rad[0])) % 360.0
    target = (start + 90.0) % 360.0
    accel = 3.0  # m/s^2: bank limit atan(3 / g) = 17 deg
    assert _slew(core, commands.MAV_CMD_GUIDED_CHANGE_HEADING, 1, target, accel) == ACCEPTED
    peak = 0.0
    for _ in range(25 * PERIODS_PER_S):
        _step(core)
        peak = max(peak, abs(math.degrees(float(core.telemetry.roll_rad[0]))))
    heading = math.degrees(float(core.telemetry.yaw_rad[0])) % 360.0
    assert abs((heading - target + 180.0) % 360.0 - 180.0) < 5.0
    assert 10.0 < peak < math.degrees(math.atan(accel / 9.80665)) + 5.0


def test_guided_slew_heading_with_no_acceleration_barely_turns() -> None:
    core = _core("ardupilot")
    core.request_mode(0, MODE_GUIDED)
    start = float(core.telemetry.yaw_rad[0])
    target = (math.degrees(start) + 90.0) % 360.0
    assert _slew(core, commands.MAV_CMD_GUIDED_CHANGE_HEADING, 1, target, 0.0) == ACCEPTED
    _fly(core, 10.0)  # max(0, 0.05) m/s^2: about 0.16 deg/s at 18 m/s
    turned = abs(math.degrees(float(core.telemetry.yaw_rad[0]) - start))
    assert 0.5 < turned < 4.0


def test_guided_slew_speed_and_altitude_change_the_flight_and_hold() -> None:
    core = _core("ardupilot")
    core.request_mode(0, MODE_GUIDED)
    alt0 = float(core.telemetry.rel_alt_m[0])
    assert _slew(core, commands.MAV_CMD_GUIDED_CHANGE_SPEED, 0, 22.0) == ACCEPTED
    assert _slew(core, commands.MAV_CMD_GUIDED_CHANGE_ALTITUDE, 0, 0, 1.0, 0, 0, 0,
                 alt0 + 15.0) == ACCEPTED  # COMMAND_LONG: relative to home, 1 m/s
    _fly(core, 5.0)
    assert float(core.telemetry.rel_alt_m[0]) < alt0 + 7.0  # the 1 m/s slew
    _fly(core, 25.0)
    assert abs(float(core.telemetry.airspeed_mps[0]) - 22.0) < 1.0
    assert abs(float(core.telemetry.rel_alt_m[0]) - (alt0 + 15.0)) < 2.0
    # AMSL through COMMAND_INT's global frame
    amsl = core.home.alt_m + alt0
    assert _slew(core, commands.MAV_CMD_GUIDED_CHANGE_ALTITUDE, 0, 0, 0, 0, 0, 0, amsl,
                 is_int=True, frame=M.MAV_FRAME_GLOBAL_INT) == ACCEPTED
    _fly(core, 25.0)
    assert abs(float(core.telemetry.rel_alt_m[0]) - alt0) < 2.0
    # GUIDED entered again clears the targets: cruise
    core.request_mode(0, MODE_HOLD)
    core.request_mode(0, MODE_GUIDED)
    _fly(core, 15.0)
    assert abs(float(core.telemetry.airspeed_mps[0]) - core.airframe.airspeed_cruise_mps) < 1.0


def test_ardupilot_attitude_target_overrides_the_slew_until_it_lapses() -> None:
    core = _core("ardupilot")
    core.request_mode(0, MODE_GUIDED)
    core.set_attitude(0, _roll_q(math.radians(-20)), None)
    _fly(core, 2.0)
    assert abs(math.degrees(float(core.telemetry.roll_rad[0])) + 20.0) < 3.0


# ----- parameter tables ---------------------------------------------------------------------
@pytest.mark.parametrize(("profile", "value"), [("fsitl", 1.0), ("generic", 1.0),
                                                 ("px4", 0.0), ("ardupilot", None)])
def test_fsitl_vel_sp_is_read_only_and_says_the_profile(profile: str,
                                                        value: float | None) -> None:
    p = _core(profile).params
    k = p.index_of(VEL_SP_PARAM)
    if value is None:
        assert k is None
        return
    assert k == p.count - 1  # last: fsitl's other parameters keep their indices
    assert p.get(0, k) == value
    result = p.set(0, VEL_SP_PARAM, 1.0 - value)
    assert not result.accepted and "read-only" in result.reason
    assert p.get(0, k) == value


def test_arduplane_names_carry_fsitl_values_in_arduplanes_units() -> None:
    core = _core("ardupilot")
    p = core.params
    assert p.names[:len(ARDUPLANE_PARAMS)] == ARDUPLANE_PARAMS
    assert p.index_of("YAW_KP") is None and p.index_of("ASPD_MIN") is None
    raw = {name: p.get(0, p.index_of(name) or 0) for name in ARDUPLANE_PARAMS}
    af, gains = core.airframe, core.loops.gains
    assert raw["THR_MAX"] == 100.0 * af.throttle_max
    assert raw["ROLL_LIMIT_DEG"] == pytest.approx(math.degrees(af.roll_limit_rad))
    assert raw["PTCH_LIM_MIN_DEG"] == -raw["PTCH_LIM_MAX_DEG"]
    fsitl = _from_arduplane(raw)  # what the agent makes of them
    assert fsitl["YAW_KP"] == pytest.approx(gains.yaw.kp)
    assert fsitl["YAW_KI"] == pytest.approx(gains.yaw.ki)
    assert fsitl["YAW_KD"] == pytest.approx(gains.yaw.kd)
    assert fsitl["ASPD_CRUISE"] == af.airspeed_cruise_mps
    assert fsitl["LIM_PTCH_DEG"] == pytest.approx(math.degrees(af.pitch_limit_rad))
    # a PARAM_SET under ArduPlane's name changes what fsitl's name carried
    assert p.set(0, "GUIDED_P", 5000.0).accepted
    assert gains.yaw.kp == pytest.approx(0.5 * math.pi / 180.0 * 100.0)
    assert p.set(0, "PTCH_LIM_MIN_DEG", -15.0).accepted
    assert math.degrees(core.airframe.pitch_limit_rad) == pytest.approx(15.0)
    assert p.set(0, "THR_MIN", 10.0).accepted and core.airframe.throttle_min == 0.1
    assert p.set(0, "TECS_TIME_CONST", 5.0).accepted
    assert gains.speed.ki == pytest.approx(gains.speed.kp / 5.0)
    assert not p.set(0, "THR_MIN", 100.0).accepted  # not below THR_MAX: the airframe refuses
