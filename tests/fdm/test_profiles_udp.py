"""Vehicle profiles end to end over loopback UDP with pymavlink (fdm --autopilot NAME in a
subprocess): heartbeat, mode and parameter encodings per profile, the velocity refusal on all
three profiles, and ArduPlane's attitude targets and guided-slew commands.

The profiles' core behaviour in detail, without sockets: test_profiles.py.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from fdm import commands
from scenarios.autopilots import ARDUPLANE_PARAMS, VEL_SP_PARAM
from scenarios.links import MODE_GUIDED, MODE_HOLD, PARAM_NAMES
from scenarios.modes import ENCODINGS, PLANE_GUIDED

from .conftest import FdmHandle, MavClient, Message, mode_of, velocity_setpoint

M = mavlink2
Start = Callable[..., FdmHandle]
ARDU = ENCODINGS["ardupilot"]
PX4 = ENCODINGS["px4"]
EAST = (0.0, 18.0, 0.0)


def _start(fdm: Start, profile: str) -> FdmHandle:
    return fdm("paper_three_drones", "--autopilot", profile)


def _read(client: MavClient, name: str, sysid: int = 1) -> None:
    client.send(M.MAVLink_param_request_read_message(sysid, 1, name.encode(), -1), sysid)


def _param(client: MavClient, name: str, sysid: int = 1) -> Message:
    return client.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name
                       and m.get_srcSystem() == sysid, 10.0, f"PARAM_VALUE {name}")


def _heading_deg(client: MavClient, sysid: int = 1) -> float:
    return float(client.wait_type("VFR_HUD", sysid).heading)


def _fly_for(client: MavClient, seconds: float, each: Callable[[int], None] | None = None,
             sysid: int = 1) -> Message:
    """Wait ``seconds`` of simulated time (GLOBAL_POSITION_INT's clock), calling ``each``
    with the vehicle's time_boot_ms at every position report; the last report."""
    gpi = client.wait_type("GLOBAL_POSITION_INT", sysid)
    until = gpi.time_boot_ms + seconds * 1000.0
    while gpi.time_boot_ms < until:
        if each is not None:
            each(gpi.time_boot_ms)
        gpi = client.wait_type("GLOBAL_POSITION_INT", sysid)
    return gpi


def _turn(a_deg: float, b_deg: float) -> float:
    return abs((b_deg - a_deg + 180.0) % 360.0 - 180.0)


def _velocity(client: MavClient, t_ms: int) -> None:
    client.send(velocity_setpoint(1, t_ms, *EAST), 1)


@pytest.mark.parametrize("profile", ["fsitl", "px4", "ardupilot", "generic"])
def test_heartbeat_modes_and_parameters_per_profile(fdm: Start, profile: str) -> None:
    h = _start(fdm, profile)
    gcs = h.gcs
    hb = gcs.wait_type("HEARTBEAT", 1)
    assert hb.type == M.MAV_TYPE_FIXED_WING
    assert hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    # ArduPlane's start handed over (GUIDED), as after a pilot's take-off; the others HOLD
    assert mode_of(hb) == (MODE_GUIDED if profile == "ardupilot" else MODE_HOLD)
    if profile == "ardupilot":
        assert hb.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
        assert hb.custom_mode == PLANE_GUIDED
    elif profile == "generic":
        assert (hb.autopilot, hb.custom_mode) == (M.MAV_AUTOPILOT_GENERIC, MODE_HOLD)
    else:
        assert hb.autopilot == M.MAV_AUTOPILOT_PX4
        assert hb.custom_mode == PX4.custom_mode(MODE_HOLD)

    gcs.send(M.MAVLink_param_request_list_message(1, 1), 1)
    expected = (set(ARDUPLANE_PARAMS) if profile == "ardupilot"
                else {*PARAM_NAMES, VEL_SP_PARAM})
    got: dict[str, float] = {}
    count = -1
    while len(got) != count:  # the whole table
        msg = gcs.wait_type("PARAM_VALUE", 1)
        got[msg.param_id] = msg.param_value
        count = msg.param_count
    assert expected <= set(got)
    if profile == "ardupilot":
        assert not {"ASPD_MIN", "LIM_ROLL_DEG", "YAW_KP", VEL_SP_PARAM} & set(got)
        assert math.isclose(got["AIRSPEED_MAX"], 25.0, rel_tol=1e-6)
        assert math.isclose(got["THR_MAX"], 100.0, rel_tol=1e-6)  # percent
        # unknown to ArduPlane: no answer. The read after it is answered: the vehicle
        # answers in order, so nothing came for FSITL_VEL_SP
        _read(gcs, VEL_SP_PARAM)
        _read(gcs, "GUIDED_P")
        assert gcs.wait_type("PARAM_VALUE", 1).param_id == "GUIDED_P"
        # a PARAM_SET under ArduPlane's name changes the airframe's roll limit
        gcs.send(M.MAVLink_param_set_message(1, 1, b"ROLL_LIMIT_DEG", 35.0,
                                             M.MAV_PARAM_TYPE_REAL32), 1)
        assert math.isclose(_param(gcs, "ROLL_LIMIT_DEG").param_value, 35.0, rel_tol=1e-6)
        # GUIDED by ArduPlane's number, SET_MODE as well as DO_SET_MODE
        gcs.send(M.MAVLink_set_mode_message(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                            PLANE_GUIDED), 1)
        ack = gcs.wait(lambda m: m.get_type() == "COMMAND_ACK", 10.0, "SET_MODE's ack")
        assert ack.result == M.MAV_RESULT_ACCEPTED
        hb = gcs.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1
                      and m.custom_mode == PLANE_GUIDED, 10.0, "GUIDED heartbeat")
        assert mode_of(hb) == MODE_GUIDED
        return
    value = 0.0 if profile == "px4" else 1.0
    assert got[VEL_SP_PARAM] == value
    # read-only: the set is refused, with the value in force and a STATUSTEXT
    gcs.send(M.MAVLink_param_set_message(1, 1, VEL_SP_PARAM.encode(), 1.0 - value,
                                         M.MAV_PARAM_TYPE_REAL32), 1)
    assert _param(gcs, VEL_SP_PARAM).param_value == value
    warn = gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and VEL_SP_PARAM in m.text, 10.0)
    assert "read-only" in warn.text


def test_fsitl_flies_velocity_setpoints(fdm: Start) -> None:
    agent = _start(fdm, "fsitl").agents[1]
    start = _heading_deg(agent)
    gpi = agent.wait_type("GLOBAL_POSITION_INT", 1)
    _velocity(agent, gpi.time_boot_ms)
    ack = agent.command(1, M.MAV_CMD_DO_SET_MODE, *PX4.request(MODE_GUIDED))
    assert ack.result == M.MAV_RESULT_ACCEPTED
    _fly_for(agent, 8.0, lambda t: _velocity(agent, t))
    assert _turn(_heading_deg(agent), 90.0) < 10.0
    assert _turn(start, 90.0) > 30.0  # it did turn east


def test_px4_refuses_velocity_setpoints_and_offboard_on_them(fdm: Start) -> None:
    agent = _start(fdm, "px4").agents[1]
    start = _heading_deg(agent)
    _velocity(agent, agent.wait_type("GLOBAL_POSITION_INT", 1).time_boot_ms)
    said = agent.wait(lambda m: m.get_type() == "STATUSTEXT" and "refused" in m.text, 10.0,
                      "the refusal")
    assert "Velocity-only" in said.text
    gpi = _fly_for(agent, 1.0, lambda t: _velocity(agent, t))
    _velocity(agent, gpi.time_boot_ms)
    ack = agent.command(1, M.MAV_CMD_DO_SET_MODE, *PX4.request(MODE_GUIDED))
    assert ack.result == M.MAV_RESULT_TEMPORARILY_REJECTED
    status = agent.wait(lambda m: m.get_type() == "SYS_STATUS" and m.errors_count3 >= 5,
                        10.0, "the rejections counted")
    assert status.errors_count3 >= 5
    assert _turn(_heading_deg(agent), start) < 5.0
    # an attitude setpoint is an offboard one: OFFBOARD entered
    gpi = agent.wait_type("GLOBAL_POSITION_INT", 1)
    agent.send(M.MAVLink_set_attitude_target_message(
        gpi.time_boot_ms, 1, 1, 0b0000_0111, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, 0.6), 1)
    ack = agent.command(1, M.MAV_CMD_DO_SET_MODE, *PX4.request(MODE_GUIDED))
    assert ack.result == M.MAV_RESULT_ACCEPTED


def test_px4_flies_position_setpoints_with_the_velocity_as_tangent(fdm: Start) -> None:
    agent = _start(fdm, "px4").agents[1]
    gpi = agent.wait_type("GLOBAL_POSITION_INT", 1)
    hb = agent.wait_type("LOCAL_POSITION_NED", 1)
    # the eastward line 100 m north of the aircraft: position + velocity (no ignore bits)
    north, east, down = hb.x + 100.0, hb.y, hb.z
    mask = 0b0000_1100_0000_0000 | (7 << 6)  # ignore acceleration, yaw, yaw rate

    def target(t_ms: int) -> None:
        agent.send(M.MAVLink_set_position_target_local_ned_message(
            t_ms, 1, 1, M.MAV_FRAME_LOCAL_NED, mask, north, east, down, 0.0, 18.0, 0.0,
            0, 0, 0, 0, 0), 1)

    target(gpi.time_boot_ms)
    ack = agent.command(1, M.MAV_CMD_DO_SET_MODE, *PX4.request(MODE_GUIDED))
    assert ack.result == M.MAV_RESULT_ACCEPTED
    _fly_for(agent, 40.0, target)
    local = agent.wait_type("LOCAL_POSITION_NED", 1)
    assert abs(local.x - north) < 8.0
    assert _turn(_heading_deg(agent), 90.0) < 10.0


def test_ardupilot_ignores_velocity_and_obeys_attitude_targets(fdm: Start) -> None:
    agent = _start(fdm, "ardupilot").agents[1]
    agent.wait_type("HEARTBEAT", 1)
    # GUIDED needs no setpoint on ArduPlane
    ack = agent.command(1, M.MAV_CMD_DO_SET_MODE, *ARDU.request(MODE_GUIDED))
    assert ack.result == M.MAV_RESULT_ACCEPTED
    start = _heading_deg(agent)
    _fly_for(agent, 5.0, lambda t: _velocity(agent, t))  # 5 s of "18 m/s east"
    assert _turn(_heading_deg(agent), start) < 5.0  # did not turn east
    status = agent.wait(lambda m: m.get_type() == "SYS_STATUS" and m.errors_count3 >= 10,
                        10.0, "the ignored setpoints counted")
    assert status.errors_count3 >= 10
    assert mode_of(agent.wait_type("HEARTBEAT", 1)) == MODE_GUIDED

    # a 25 deg roll target, thrust 0.7 the throttle, yaw in the quaternion ignored
    roll, yaw = math.radians(25.0), math.radians(70.0)
    cr, sr, cy, sy = math.cos(roll / 2), math.sin(roll / 2), math.cos(yaw / 2), math.sin(yaw / 2)
    q = [cr * cy, sr * cy, sr * sy, cr * sy]  # roll 25, pitch 0, yaw 70 (ZYX)

    def attitude(t_ms: int) -> None:
        agent.send(M.MAVLink_set_attitude_target_message(
            t_ms, 1, 1, 0b0000_0111, q, 0, 0, 0, 0.7), 1)

    before = _heading_deg(agent)
    _fly_for(agent, 6.0, attitude)
    att = agent.wait_type("ATTITUDE", 1)
    assert abs(math.degrees(att.roll) - 25.0) < 4.0
    assert agent.wait_type("VFR_HUD", 1).throttle == 70
    assert _turn(before, _heading_deg(agent)) > 20.0  # it turned
    # no new target for 3 s: it lapses, still GUIDED, wings level on the course flown
    said = agent.wait(lambda m: m.get_type() == "STATUSTEXT" and "lapsed" in m.text, 20.0,
                      "the lapse")
    assert said.severity == M.MAV_SEVERITY_INFO
    _fly_for(agent, 6.0)
    assert abs(math.degrees(agent.wait_type("ATTITUDE", 1).roll)) < 4.0
    assert mode_of(agent.wait_type("HEARTBEAT", 1)) == MODE_GUIDED


def test_ardupilot_guided_slew_commands(fdm: Start) -> None:
    h = _start(fdm, "ardupilot")
    gcs = h.gcs
    gcs.wait_type("HEARTBEAT", 1)
    heading = commands.MAV_CMD_GUIDED_CHANGE_HEADING
    speed = commands.MAV_CMD_GUIDED_CHANGE_SPEED
    altitude = commands.MAV_CMD_GUIDED_CHANGE_ALTITUDE
    # outside GUIDED (LOITER): FAILED, as ArduPlane answers
    assert gcs.command(1, M.MAV_CMD_DO_SET_MODE,
                       *ARDU.request(MODE_HOLD)).result == M.MAV_RESULT_ACCEPTED
    assert gcs.command(1, heading, 1, 90.0, 5.0).result == M.MAV_RESULT_FAILED
    assert gcs.command(1, M.MAV_CMD_DO_SET_MODE,
                       *ARDU.request(MODE_GUIDED)).result == M.MAV_RESULT_ACCEPTED
    assert gcs.command(1, heading, 1, 400.0, 5.0).result == M.MAV_RESULT_DENIED
    start = _heading_deg(gcs)
    target = (start + 120.0) % 360.0
    alt0 = gcs.wait_type("GLOBAL_POSITION_INT", 1).relative_alt / 1000.0
    assert gcs.command(1, heading, 1, target, 5.0).result == M.MAV_RESULT_ACCEPTED
    assert gcs.command(1, speed, 0, 22.0).result == M.MAV_RESULT_ACCEPTED
    # the altitude as COMMAND_INT, relative frame
    gcs.send(M.MAVLink_command_int_message(
        1, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, altitude, 0, 0, 0, 0, 0, 0, 0, 0,
        alt0 + 20.0), 1)
    ack = gcs.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == altitude, 10.0,
                   "CHANGE_ALTITUDE's ack")
    assert ack.result == M.MAV_RESULT_ACCEPTED
    last = _fly_for(gcs, 30.0)  # held until changed: no stream needed
    assert _turn(_heading_deg(gcs), target) < 8.0
    assert abs(gcs.wait_type("VFR_HUD", 1).airspeed - 22.0) < 1.5
    assert abs(last.relative_alt / 1000.0 - (alt0 + 20.0)) < 3.0
    assert mode_of(gcs.wait_type("HEARTBEAT", 1)) == MODE_GUIDED
