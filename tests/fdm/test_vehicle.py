"""MAVLink protocol of the fdm vehicles, end to end over loopback UDP (fdm in a subprocess)."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from scenarios import frames, load_scenario
from scenarios.autopilots import VEL_SP_PARAM
from scenarios.links import MODE_GUIDED, MODE_HOLD, PARAM_NAMES

from .conftest import FdmHandle, guided_agent, mode_of, set_guided, velocity_setpoint

M = mavlink2
Start = Callable[..., FdmHandle]


@pytest.mark.parametrize("autopilot", ["fsitl", "generic"])
def test_heartbeat_per_vehicle(fdm: Start, autopilot: str) -> None:
    h = fdm("paper_three_drones", *(["--autopilot", autopilot] if autopilot != "fsitl" else []))
    seen: dict[int, object] = {}
    while len(seen) < 3:
        msg = h.gcs.wait_type("HEARTBEAT")
        seen[msg.get_srcSystem()] = msg
        assert msg.get_srcComponent() == 1
        assert msg.type == M.MAV_TYPE_FIXED_WING
        if autopilot == "fsitl":  # the default: PX4's AUTO / LOITER (main 4, sub 3)
            assert msg.autopilot == M.MAV_AUTOPILOT_PX4
            assert msg.custom_mode == (3 << 24) | (4 << 16)
            assert msg.base_mode & M.MAV_MODE_FLAG_AUTO_ENABLED
        else:  # today's identity, unchanged
            assert msg.autopilot == M.MAV_AUTOPILOT_GENERIC
            assert msg.custom_mode == MODE_HOLD
            assert not msg.base_mode & M.MAV_MODE_FLAG_GUIDED_ENABLED
        assert mode_of(msg) == MODE_HOLD
        assert msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        assert msg.system_status == M.MAV_STATE_ACTIVE
    assert sorted(seen) == [1, 2, 3]
    # the agent link streams too, to agent base + s - 1
    assert h.agents[2].wait_type("HEARTBEAT").get_srcSystem() == 2


def test_start_positions_from_global_position_int(fdm: Start) -> None:
    h = fdm()
    home = load_scenario("paper_three_drones").home
    first: dict[int, np.ndarray] = {}
    while len(first) < 3:
        msg = h.gcs.wait_type("GLOBAL_POSITION_INT")
        if msg.time_boot_ms == 0 and msg.get_srcSystem() not in first:
            lla = np.array([msg.lat / 1e7, msg.lon / 1e7, msg.alt / 1e3])
            first[msg.get_srcSystem()] = frames.geodetic_to_ned(lla, home)
            assert abs(msg.relative_alt / 1e3 + first[msg.get_srcSystem()][2]) < 0.01
    d = {
        (i, j): float(np.linalg.norm(first[i] - first[j])) for i, j in ((1, 2), (1, 3), (2, 3))
    }
    assert round(d[1, 2], 2) == 2.80
    assert round(d[1, 3], 2) == 2.80
    assert round(d[2, 3], 2) == 1.98


def test_nav_controller_output_shows_hold_commands_from_t0(fdm: Start) -> None:
    """In HOLD from the first tick: the commanded heading is the start heading (45 deg on the
    paper route), speed error 0 at cruise, wings level; never the loops' zero placeholders."""
    h = fdm()
    first: dict[int, tuple[float, object]] = {}
    later: list[object] = []
    while len(later) < 15:
        msg = h.gcs.wait_type("NAV_CONTROLLER_OUTPUT")
        sysid = msg.get_srcSystem()
        if sysid not in first:
            first[sysid] = (h.gcs.sim_time_s, msg)
        else:
            later.append(msg)
    assert sorted(first) == [1, 2, 3]
    assert [t_s for t_s, _ in first.values()] == [0.0] * 3  # first tick: loops not yet run
    for msg in [m for _, m in first.values()] + later:
        assert msg.nav_bearing == 45 and msg.target_bearing == 45  # type: ignore[attr-defined]
        assert abs(msg.aspd_error) < 0.5  # type: ignore[attr-defined]
        assert abs(msg.nav_roll) < 1.0 and abs(msg.nav_pitch) < 2.0  # type: ignore[attr-defined]


def test_param_list_read_set_round_trip(fdm: Start) -> None:
    h = fdm()
    gcs = h.gcs
    gcs.wait_type("HEARTBEAT", 1)
    gcs.send(M.MAVLink_param_request_list_message(1, 1), 1)
    got: dict[str, float] = {}
    names = {*PARAM_NAMES, VEL_SP_PARAM}  # the profile's read-only FSITL_VEL_SP last
    while len(got) < len(names):
        msg = gcs.wait_type("PARAM_VALUE", 1)
        assert msg.param_type == M.MAV_PARAM_TYPE_REAL32
        assert msg.param_count == len(names)
        got[msg.param_id] = msg.param_value
    assert set(got) == names
    assert math.isclose(got["SPD_KP"], 1.5, rel_tol=1e-6)  # Table 2
    assert math.isclose(got["ASPD_MAX"], 25.0, rel_tol=1e-6)

    gcs.send(M.MAVLink_param_request_read_message(1, 1, b"YAW_KP", -1), 1)
    assert math.isclose(gcs.wait_type("PARAM_VALUE", 1).param_value, 1.2, rel_tol=1e-6)
    k = PARAM_NAMES.index("FS_TIMEOUT_S")
    gcs.send(M.MAVLink_param_request_read_message(1, 1, b"", k), 1)
    msg = gcs.wait_type("PARAM_VALUE", 1)
    assert (msg.param_id, msg.param_index) == ("FS_TIMEOUT_S", k)

    gcs.send(M.MAVLink_param_set_message(1, 1, b"SPD_KP", 2.25, M.MAV_PARAM_TYPE_REAL32), 1)
    msg = gcs.wait_type("PARAM_VALUE", 1)
    assert msg.param_id == "SPD_KP" and math.isclose(msg.param_value, 2.25, rel_tol=1e-6)
    gcs.send(M.MAVLink_param_request_read_message(1, 1, b"SPD_KP", -1), 1)
    assert math.isclose(gcs.wait_type("PARAM_VALUE", 1).param_value, 2.25, rel_tol=1e-6)
    # the change is announced on the vehicle's other link too: its agent flies the new gain
    on_agent_link = h.agents[1].wait(lambda m: m.get_type() == "PARAM_VALUE", 10.0,
                                     "the announced SPD_KP")
    assert on_agent_link.param_id == "SPD_KP"
    assert math.isclose(on_agent_link.param_value, 2.25, rel_tol=1e-6)
    # the fleet shares its gains: vehicle 2's value changed as well, and it says so
    other = h.agents[2].wait(lambda m: m.get_type() == "PARAM_VALUE", 10.0,
                             "vehicle 2's announced SPD_KP")
    assert (other.get_srcSystem(), other.param_id) == (2, "SPD_KP")
    assert math.isclose(other.param_value, 2.25, rel_tol=1e-6)

    # out of range: rejected, the unchanged value comes back with a STATUSTEXT warning
    gcs.send(M.MAVLink_param_set_message(1, 1, b"ASPD_MAX", 500.0, M.MAV_PARAM_TYPE_REAL32), 1)
    msg = gcs.wait_type("PARAM_VALUE", 1)
    assert math.isclose(msg.param_value, 25.0, rel_tol=1e-6)
    warn = gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and "ASPD_MAX" in m.text, 10.0)
    assert warn.severity == M.MAV_SEVERITY_WARNING
    # nothing changed, so nothing is announced: the next PARAM_VALUE the agent link hears is
    # the next accepted change (the link keeps the vehicle's send order)
    gcs.send(M.MAVLink_param_set_message(1, 1, b"YAW_KP", 1.1, M.MAV_PARAM_TYPE_REAL32), 1)
    next_value = h.agents[1].wait(lambda m: m.get_type() == "PARAM_VALUE", 10.0,
                                  "the announced YAW_KP")
    assert next_value.param_id == "YAW_KP"


def test_commands_ack_modes_and_requests(fdm: Start) -> None:
    h = fdm()
    gcs = h.gcs
    gcs.wait_type("HEARTBEAT", 2)
    set_guided(gcs, 2)
    gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and "GUIDED" in m.text, 10.0)
    hb = gcs.wait(
        lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 2
        and mode_of(m) == MODE_GUIDED, 10.0, "guided heartbeat",
    )  # fmt: skip
    assert hb.custom_mode == 6 << 16  # PX4 OFFBOARD
    assert hb.base_mode & M.MAV_MODE_FLAG_GUIDED_ENABLED
    # SET_MODE without GUIDED_ENABLED -> HOLD, answered like a DO_SET_MODE
    gcs.send(M.MAVLink_set_mode_message(2, M.MAV_MODE_FLAG_STABILIZE_ENABLED, 0), 2)
    ack = gcs.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.get_srcSystem() == 2, 10.0)
    assert (ack.command, ack.result) == (M.MAV_CMD_DO_SET_MODE, M.MAV_RESULT_ACCEPTED)
    gcs.wait(
        lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 2
        and mode_of(m) == MODE_HOLD, 10.0, "hold heartbeat",
    )  # fmt: skip
    ack = gcs.command(2, M.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    hb = gcs.wait(
        lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 2
        and not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, 10.0, "disarmed heartbeat",
    )  # fmt: skip
    assert hb.system_status == M.MAV_STATE_STANDBY

    ack = gcs.command(2, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    home = gcs.wait_type("HOME_POSITION", 2)
    assert home.latitude == 300000000 or abs(home.latitude) > 0
    ack = gcs.command(2, M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    ver = gcs.wait_type("AUTOPILOT_VERSION", 2)
    assert ver.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert ver.capabilities & M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    # PX4's layout: major.minor.patch.type in the bytes of flight_sw_version, type official
    assert ver.flight_sw_version >> 24 == 1 and ver.flight_sw_version & 0xFF == 255
    assert gcs.command(2, M.MAV_CMD_NAV_TAKEOFF).result == M.MAV_RESULT_UNSUPPORTED


def _rate_hz(h: FdmHandle, mtype: str, sysid: int, sim_s: float) -> float:
    """Messages per simulated second of one type from one vehicle on the GCS link."""
    stamps: list[int] = []
    msg = h.gcs.wait_type(mtype, sysid)
    t0 = msg.time_boot_ms
    while msg.time_boot_ms - t0 < sim_s * 1000:
        stamps.append(msg.time_boot_ms)
        msg = h.gcs.wait_type(mtype, sysid)
    return len(stamps) / sim_s


def test_set_message_interval_changes_rate(fdm: Start) -> None:
    h = fdm()
    assert 9.0 <= _rate_hz(h, "ATTITUDE", 1, 2.0) <= 11.0
    ack = h.gcs.command(1, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 500_000)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    assert 1.5 <= _rate_hz(h, "ATTITUDE", 1, 4.0) <= 2.5
    h.gcs.command(1, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 0)  # default
    assert 9.0 <= _rate_hz(h, "ATTITUDE", 1, 2.0) <= 11.0
    ack = h.gcs.command(1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 100_000)
    assert ack.result == M.MAV_RESULT_DENIED


def test_foreign_messages_ignored_and_counted(fdm: Start) -> None:
    h = fdm()
    agent = guided_agent(h, 1)
    for _ in range(5):
        agent.send(velocity_setpoint(7, 0, 0.0, 0.0, 0.0), 1)  # addressed to sysid 7
    agent.send(M.MAVLink_command_long_message(9, 1, M.MAV_CMD_COMPONENT_ARM_DISARM,
                                              0, 0, 0, 0, 0, 0, 0, 0), 1)
    status = h.gcs.wait(
        lambda m: m.get_type() == "SYS_STATUS" and m.get_srcSystem() == 1
        and m.errors_count1 >= 6, 20.0, "SYS_STATUS counting foreign messages",
    )  # fmt: skip
    assert status.errors_count1 == 6
    hb = h.gcs.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1, 10.0)
    assert hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED  # the foreign disarm did nothing


def test_garbage_does_not_crash(fdm: Start) -> None:
    h = fdm()
    agent = h.agents[3]
    agent.wait_type("HEARTBEAT", 3)
    rng = np.random.default_rng(1)
    for k in range(200):
        blob = rng.integers(0, 256, size=int(rng.integers(1, 300)), dtype=np.uint8).tobytes()
        if k % 3 == 0:
            blob = b"\xfd" + blob  # looks like a MAVLink 2 start
        agent.send_raw(blob, 3)
    # a truncated real packet and a NaN setpoint
    agent.send_raw(bytes(velocity_setpoint(3, 0, 1, 1, 1).pack(agent.encoder))[:10], 3)
    set_guided(agent, 3)
    agent.send(velocity_setpoint(3, 0, math.nan, 0.0, 0.0), 3)
    status = h.gcs.wait(
        lambda m: m.get_type() == "SYS_STATUS" and m.get_srcSystem() == 3
        and m.errors_count3 >= 1, 20.0, "SYS_STATUS after garbage",
    )  # fmt: skip
    assert status.errors_count2 > 0  # parse errors counted
    assert status.errors_count3 == 1  # the NaN setpoint rejected
    assert h.proc.poll() is None
    gcs_param = h.gcs
    gcs_param.send(M.MAVLink_param_request_read_message(3, 1, b"SPD_KD", -1), 3)
    assert gcs_param.wait_type("PARAM_VALUE", 3).param_id == "SPD_KD"


def test_bad_scenario_exits_2(tmp_path: object, fdm: Start) -> None:
    import subprocess
    import sys
    from pathlib import Path

    bad = Path(str(tmp_path)) / "bad.yaml"
    bad.write_text("name: x\nduration_s: -1\nhome: {lat_deg: 100, lon_deg: 0}\n")
    res = subprocess.run([sys.executable, "-m", "fdm", str(bad)], capture_output=True,
                         text=True, timeout=30)
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) >= 3 and all("bad.yaml" in ln for ln in lines)
    assert "Traceback" not in res.stderr
    res = subprocess.run([sys.executable, "-m", "fdm", "--speedup", "-3"], capture_output=True,
                         text=True, timeout=30)
    assert res.returncode == 2 and "Traceback" not in res.stderr


def test_moving_intruder_as_adsb_vehicle(fdm: Start) -> None:
    h = fdm("intruder")
    sc = load_scenario("intruder")
    a = h.gcs.wait_type("ADSB_VEHICLE", 1)
    b = h.gcs.wait_type("ADSB_VEHICLE", 1)
    assert a.ICAO_address == 0xF00000  # obstacle index 0
    assert a.callsign == "intruder"  # the id, cut to ADSB's 8 characters
    assert a.flags & M.ADSB_FLAGS_VALID_COORDS
    assert abs(a.hor_velocity - 2500) <= 1 and abs(a.heading - 22500) <= 1
    lla = np.array([a.lat / 1e7, a.lon / 1e7, a.altitude / 1e3])
    ned = frames.geodetic_to_ned(lla, sc.home)
    c0 = frames.local_to_ned(sc.obstacle_center_at(0.0))[0]
    assert np.linalg.norm(ned[:2] - c0[:2]) < 25.0 * 30  # where the scenario puts it
    assert (b.lat, b.lon) != (a.lat, a.lon)  # and it moves
