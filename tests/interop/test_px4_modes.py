"""Unchanged ground tools fly the fdm as they fly PX4 (issue 14): MAVSDK and MAVProxy.

Each test runs the real client against a real `python -m fdm` (PX4 conventions, the default)
through the recording relay of conftest; the relay's copy of what the fdm sent (HEARTBEAT,
GLOBAL_POSITION_INT, COMMAND_ACK) is the reference the client's view is checked against.
The fdm runs in real time: MAVSDK's offboard stream and its timeouts are wall-clock.
"""

from __future__ import annotations

import math
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from gcs_tools.ports import free_udp_port
from scenarios import frames, load_scenario
from scenarios.links import MODE_FAILSAFE, MODE_GUIDED, MODE_HOLD, MODE_MISSION, MODE_RTL
from scenarios.modes import decode_heartbeat

from .conftest import FdmProcess, GcsRelay, wait_until
from .test_mavproxy import MAVPROXY, start_mavproxy

M = mavlink2
mavsdk = pytest.importorskip("mavsdk")
telemetry_mod = pytest.importorskip("mavsdk.plugins.telemetry")
action_mod = pytest.importorskip("mavsdk.plugins.action")
offboard_mod = pytest.importorskip("mavsdk.plugins.offboard")

pytestmark = [pytest.mark.interop, pytest.mark.timeout(120)]
StartFdm = Callable[..., FdmProcess]
MakeRelay = Callable[..., GcsRelay]
FlightMode = telemetry_mod.FlightMode


def _mode(relay: GcsRelay, sysid: int) -> int | None:
    seen = relay.latest(sysid, "HEARTBEAT")
    if seen is None:
        return None
    hb = seen.msg
    return decode_heartbeat(hb.autopilot, hb.base_mode, hb.custom_mode, hb.system_status)


def _heading_deg(relay: GcsRelay, sysid: int) -> float:
    seen = relay.latest(sysid, "GLOBAL_POSITION_INT")
    assert seen is not None
    return float(seen.msg.hdg) / 100.0


def _angle_deg(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


def _system(sdk: Any, start_fdm: StartFdm, make_relay: MakeRelay,
            sysid: int) -> tuple[FdmProcess, GcsRelay, Any]:
    client_port = free_udp_port()
    assert sdk.add_any_connection(f"udpin://127.0.0.1:{client_port}") == (
        mavsdk.ConnectionResult.SUCCESS)
    gcs_port = free_udp_port()
    relay = make_relay(gcs_port, client_port)
    fdm = start_fdm(gcs_port=gcs_port)

    def found() -> Any:
        return next((s for s in sdk.get_systems() if s.get_system_id() == sysid), None)

    wait_until(lambda: found() is not None, 20, f"MAVSDK to discover vehicle {sysid}", fdm)
    system = found()
    wait_until(system.is_connected, 10, f"vehicle {sysid} connected", fdm)
    return fdm, relay, system


def test_mavsdk_offboard_velocity_east_turns_the_vehicle_to_90_deg(
    sdk: Any, start_fdm: StartFdm, make_relay: MakeRelay
) -> None:
    """Action.arm, Offboard.set_velocity_ned east, start(): OFFBOARD, heading 90 deg within
    25 s; telemetry.flight_mode() reads HOLD before and OFFBOARD after."""
    fdm, relay, system = _system(sdk, start_fdm, make_relay, 2)
    tel = telemetry_mod.Telemetry(system)
    wait_until(lambda: tel.flight_mode() == FlightMode.HOLD, 10, "MAVSDK flight_mode HOLD", fdm)
    assert _mode(relay, 2) == MODE_HOLD
    start_hdg = _heading_deg(relay, 2)
    assert _angle_deg(start_hdg, 90.0) > 30.0, start_hdg  # a real turn is asked for

    action_mod.Action(system).arm()
    offboard = offboard_mod.Offboard(system)
    offboard.set_velocity_ned(offboard_mod.VelocityNedYaw(0.0, 18.0, 0.0, 90.0))
    offboard.start()  # raises unless the vehicle ACKs the mode change ACCEPTED
    t0 = time.monotonic()
    wait_until(lambda: tel.flight_mode() == FlightMode.OFFBOARD, 5, "MAVSDK OFFBOARD", fdm)
    assert _mode(relay, 2) == MODE_GUIDED
    wait_until(lambda: _angle_deg(_heading_deg(relay, 2), 90.0) < 3.0, 25 - (time.monotonic()
               - t0), "heading 90 deg within 25 s of start()", fdm)
    # MAVSDK's own heading agrees with what the fdm sends
    assert _angle_deg(tel.heading().heading_deg, 90.0) < 5.0
    assert _mode(relay, 2) == MODE_GUIDED  # MAVSDK's 20 Hz stream kept it in OFFBOARD
    offboard.stop()  # back to HOLD, as MAVSDK asks PX4 (AUTO / LOITER)
    wait_until(lambda: tel.flight_mode() == FlightMode.HOLD, 5, "HOLD after stop()", fdm)


def test_mavsdk_goto_location_flies_toward_the_point(
    sdk: Any, start_fdm: StartFdm, make_relay: MakeRelay
) -> None:
    """Action.goto_location (COMMAND_INT DO_REPOSITION): accepted, HOLD, and the vehicle
    closes on the point 1 km east of it."""
    fdm, relay, system = _system(sdk, start_fdm, make_relay, 3)
    tel = telemetry_mod.Telemetry(system)
    wait_until(lambda: math.isfinite(tel.position().latitude_deg), 10, "a position", fdm)
    home = load_scenario("paper_three_drones").home
    seen = relay.latest(3, "GLOBAL_POSITION_INT")
    assert seen is not None
    here = frames.geodetic_to_ned(np.array([seen.msg.lat / 1e7, seen.msg.lon / 1e7,
                                            seen.msg.alt / 1e3]), home).reshape(3)
    target = here + np.array([0.0, 1000.0, 0.0])
    lat, lon, alt = frames.ned_to_geodetic(target, home).reshape(3)

    def distance_m() -> float:
        s = relay.latest(3, "GLOBAL_POSITION_INT")
        assert s is not None
        p = frames.geodetic_to_ned(np.array([s.msg.lat / 1e7, s.msg.lon / 1e7,
                                             s.msg.alt / 1e3]), home).reshape(3)
        return float(np.hypot(*(p[:2] - target[:2])))

    d0 = distance_m()
    action_mod.Action(system).goto_location(lat, lon, alt, math.nan)  # raises unless ACCEPTED
    acks = [s.msg for s in relay.recent(3, "COMMAND_ACK")
            if s.msg.command == M.MAV_CMD_DO_REPOSITION]
    assert acks and acks[-1].result == M.MAV_RESULT_ACCEPTED
    wait_until(lambda: tel.flight_mode() == FlightMode.HOLD, 5, "HOLD (PX4's reposition)", fdm)
    # bearing to the point is about east: the vehicle turns onto it and closes on it
    wait_until(lambda: distance_m() < d0 - 150.0, 30, "150 m closer to the point", fdm)
    assert _angle_deg(_heading_deg(relay, 3), 90.0) < 30.0


def test_mavsdk_start_mission_flies_the_stored_mission_in_auto_mission(
    sdk: Any, start_fdm: StartFdm, make_relay: MakeRelay
) -> None:
    """MissionRaw.start_mission (DO_SET_MODE AUTO / MISSION): MISSION in MAVSDK and in the
    heartbeat, and the vehicle flies the mission it holds (the scenario's route, A -> B)."""
    fdm, relay, system = _system(sdk, start_fdm, make_relay, 1)
    tel = telemetry_mod.Telemetry(system)
    wait_until(lambda: tel.flight_mode() == FlightMode.HOLD, 10, "MAVSDK flight_mode HOLD", fdm)
    mission_raw = pytest.importorskip("mavsdk.plugins.mission_raw")
    mission_raw.MissionRaw(system).start_mission()  # raises unless ACCEPTED
    wait_until(lambda: tel.flight_mode() == FlightMode.MISSION, 5, "MAVSDK MISSION", fdm)
    assert _mode(relay, 1) == MODE_MISSION
    # vehicle 1 starts on point A (item 0): it takes it at once and flies to B, item 1, which
    # MISSION_CURRENT names, on the leg's course (the paper route runs north-east, 45 deg)
    def current_seq() -> int | None:
        seen = relay.latest(1, "MISSION_CURRENT")
        return None if seen is None else int(seen.msg.seq)

    wait_until(lambda: current_seq() == 1, 5, "MISSION_CURRENT seq 1 (B)", fdm)
    wait_until(lambda: _angle_deg(_heading_deg(relay, 1), 45.0) < 10.0, 20, "on the leg", fdm)


@pytest.mark.skipif(MAVPROXY is None, reason="mavproxy.py not on PATH")
def test_mavproxy_shows_px4_mode_names_and_long_do_set_mode_works(
    tmp_path: Path, start_fdm: StartFdm, make_relay: MakeRelay,
    stop_process: Callable[[subprocess.Popen[bytes]], None],
) -> None:
    """MAVProxy names the modes (LOITER, OFFBOARD); `long DO_SET_MODE 1 6 0` after a
    `velocity` setpoint enters OFFBOARD; an unknown mode (POSCTL) gets UNSUPPORTED, never
    ACCEPTED; without a stream the vehicle fails safe back to LOITER, and `long DO_SET_MODE
    1 4 3` (AUTO / LOITER) ends the failsafe."""
    mp = start_mavproxy(tmp_path, stop_process, "--target-system=1")
    proc, console, client_port = mp.proc, mp.console, mp.client_port
    gcs_port = free_udp_port()
    relay = make_relay(gcs_port, client_port)
    fdm = start_fdm(gcs_port=gcs_port)
    console.wait_for(r"Detected vehicle 1:1 on link", 30, fdm)
    console.wait_for(r"LOITER>", 15, fdm)  # the prompt shows the mode by its PX4 name

    def acks(result: int) -> int:
        return sum(1 for s in relay.recent(1, "COMMAND_ACK")
                   if s.msg.command == M.MAV_CMD_DO_SET_MODE and s.msg.result == result)

    mark = len(console.text)
    console.send("long DO_SET_MODE 1 3 0")  # POSCTL: a PX4 mode this vehicle does not have
    console.wait_for(r"DO_SET_MODE: UNSUPPORTED", 10, fdm, start=mark)
    assert acks(M.MAV_RESULT_ACCEPTED) == 0 and _mode(relay, 1) == MODE_HOLD

    mark = len(console.text)
    console.send("long DO_SET_MODE 1 6 0")  # OFFBOARD without a setpoint: PX4's rule
    console.wait_for(r"DO_SET_MODE: TEMPORARILY_REJECTED", 10, fdm, start=mark)
    assert acks(M.MAV_RESULT_ACCEPTED) == 0

    mark = len(console.text)
    console.send("velocity 18 0 0")  # one setpoint, forward at 18 m/s (BODY_NED)
    console.send("long DO_SET_MODE 1 6 0")
    console.wait_for(r"DO_SET_MODE: ACCEPTED", 10, fdm, start=mark)
    console.wait_for(r"OFFBOARD>", 10, fdm, start=mark)
    # one setpoint is no stream: FS_TIMEOUT_S later, PX4's failsafe hold (LOITER, CRITICAL)
    wait_until(lambda: _mode(relay, 1) == MODE_FAILSAFE, 10, "the failsafe hold", fdm)
    console.wait_for(r"LOITER>", 10, fdm, start=mark)
    mark = len(console.text)
    console.send("long DO_SET_MODE 1 4 3")
    console.wait_for(r"DO_SET_MODE: ACCEPTED", 10, fdm, start=mark)
    wait_until(lambda: _mode(relay, 1) == MODE_HOLD, 10, "HOLD, failsafe over", fdm)
    proc.stdin.close()  # type: ignore[union-attr]  # EOF: MAVProxy quits


def test_mavsdk_return_to_launch_flies_the_vehicle_home(
    sdk: Any, start_fdm: StartFdm, make_relay: MakeRelay
) -> None:
    """Action.return_to_launch (for PX4, MAVSDK asks DO_SET_MODE AUTO / RTL): ACCEPTED,
    RETURN_TO_LAUNCH in MAVSDK and RTL in the heartbeat, and the vehicle closes on home."""
    fdm, relay, system = _system(sdk, start_fdm, make_relay, 2)
    tel = telemetry_mod.Telemetry(system)
    wait_until(lambda: tel.flight_mode() == FlightMode.HOLD, 10, "MAVSDK flight_mode HOLD", fdm)
    home = load_scenario("paper_three_drones").home

    def home_distance_m() -> float:
        s = relay.latest(2, "GLOBAL_POSITION_INT")
        assert s is not None
        p = frames.geodetic_to_ned(np.array([s.msg.lat / 1e7, s.msg.lon / 1e7,
                                             s.msg.alt / 1e3]), home).reshape(3)
        return float(np.hypot(*p[:2]))

    d0 = home_distance_m()
    assert d0 > 300.0, d0  # far enough for the return to show
    action_mod.Action(system).return_to_launch()  # raises unless ACCEPTED
    acks = [s.msg for s in relay.recent(2, "COMMAND_ACK") if s.msg.command in (
        M.MAV_CMD_DO_SET_MODE, M.MAV_CMD_NAV_RETURN_TO_LAUNCH)]
    assert acks and acks[-1].result == M.MAV_RESULT_ACCEPTED
    wait_until(lambda: tel.flight_mode() == FlightMode.RETURN_TO_LAUNCH, 5,
               "MAVSDK RETURN_TO_LAUNCH", fdm)
    assert _mode(relay, 2) == MODE_RTL
    # the vehicle turns for home (at most 180 deg at the bank limit) and closes on it
    wait_until(lambda: home_distance_m() < d0 - 100.0, 40, "100 m closer to home", fdm)


@pytest.mark.skipif(MAVPROXY is None, reason="mavproxy.py not on PATH")
def test_mavproxy_rtl_command_enters_px4_rtl(
    tmp_path: Path, start_fdm: StartFdm, make_relay: MakeRelay,
    stop_process: Callable[[subprocess.Popen[bytes]], None],
) -> None:
    """MAVProxy's `long DO_SET_MODE 1 4 5` (AUTO / RTL; its `mode RTL` fails on PX4's tuple
    mode map in this MAVProxy, as `mode OFFBOARD` does) and `long NAV_RETURN_TO_LAUNCH` are
    ACCEPTED, and its prompt names the mode RTL."""
    mp = start_mavproxy(tmp_path, stop_process, "--target-system=3")
    console, client_port = mp.console, mp.client_port
    gcs_port = free_udp_port()
    relay = make_relay(gcs_port, client_port)
    fdm = start_fdm(gcs_port=gcs_port)
    console.wait_for(r"Detected vehicle 3:1 on link", 30, fdm)
    console.wait_for(r"LOITER>", 15, fdm)
    mark = len(console.text)
    console.send("long DO_SET_MODE 1 4 5")
    console.wait_for(r"DO_SET_MODE: ACCEPTED", 10, fdm, start=mark)
    console.wait_for(r"RTL>", 10, fdm, start=mark)
    wait_until(lambda: _mode(relay, 3) == MODE_RTL, 10, "RTL in the heartbeat", fdm)
    mark = len(console.text)
    console.send("long DO_SET_MODE 1 4 3")
    console.wait_for(r"LOITER>", 10, fdm, start=mark)
    mark = len(console.text)
    console.send("long NAV_RETURN_TO_LAUNCH")
    console.wait_for(r"NAV_RETURN_TO_LAUNCH: ACCEPTED", 10, fdm, start=mark)
    console.wait_for(r"RTL>", 10, fdm, start=mark)
    mp.proc.stdin.close()  # type: ignore[union-attr]  # EOF: MAVProxy quits
