"""PX4 mode conventions without sockets: the encodings, FleetCore's PX4 rules, the go-to.

What the vehicle does with a mode request or a reposition is decided by fdm.core (rules) and
fdm.commands (MAVLink fields -> result); the UDP suite (test_vehicle.py, test_sim.py) and the
interop tests check the same end to end with real clients.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from fdm import commands
from fdm.core import GENERIC_RULES, PX4_RULES, FleetCore, VelocityInput
from fdm.goto import goto_course
from scenarios import frames, load_scenario
from scenarios.links import (
    CONTROL_PERIOD_S,
    MODE_FAILSAFE,
    MODE_GUIDED,
    MODE_HOLD,
    MODE_MISSION,
    MODE_RTL,
)
from scenarios.modes import (
    ENCODINGS,
    MAV_AUTOPILOT_GENERIC,
    MAV_AUTOPILOT_PX4,
    decode_heartbeat,
    mode_name,
)
from scenarios.route import Route

M = mavlink2
PX4 = ENCODINGS["px4"]
GENERIC = ENCODINGS["generic"]
PERIODS_PER_S = round(1.0 / CONTROL_PERIOD_S)
ACCEPTED, DENIED = M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_DENIED
UNSUPPORTED, TEMP_REJECTED = M.MAV_RESULT_UNSUPPORTED, M.MAV_RESULT_TEMPORARILY_REJECTED


def _core(px4: bool = True) -> FleetCore:
    return FleetCore(load_scenario("paper_three_drones"),
                     rules=PX4_RULES if px4 else GENERIC_RULES)


# ----- encodings --------------------------------------------------------------------------
def test_px4_encoding_is_px4_custom_mode_layout() -> None:
    # main mode in bits 16-23, sub mode in bits 24-31 (px4_custom_mode.h)
    assert PX4.custom_mode(MODE_HOLD) == (3 << 24) | (4 << 16)  # AUTO / LOITER
    assert PX4.custom_mode(MODE_GUIDED) == 6 << 16  # OFFBOARD
    assert PX4.custom_mode(MODE_FAILSAFE) == PX4.custom_mode(MODE_HOLD)  # PX4's failsafe hold
    assert GENERIC.custom_mode(MODE_FAILSAFE) == 3


@pytest.mark.parametrize("mode", [MODE_HOLD, MODE_GUIDED, MODE_MISSION, MODE_RTL])
@pytest.mark.parametrize("enc", [PX4, GENERIC])
def test_request_parse_and_heartbeat_decode_round_trip(enc: object, mode: int) -> None:
    assert enc is PX4 or enc is GENERIC
    p1, p2, p3 = enc.request(mode)
    assert enc.parse(int(p1), int(p2), int(p3)) == mode
    # SET_MODE carries the whole custom_mode: the same mode
    assert enc.parse(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, enc.custom_mode(mode)) == mode
    hb = (enc.mav_autopilot, enc.base_flags(mode), enc.custom_mode(mode), M.MAV_STATE_ACTIVE)
    assert decode_heartbeat(*hb) == mode


def test_generic_request_selects_guided_on_both_and_unknown_modes_are_none() -> None:
    for enc in (PX4, GENERIC):
        assert enc.parse(M.MAV_MODE_FLAG_GUIDED_ENABLED, 0) == MODE_GUIDED
        assert enc.parse(M.MAV_MODE_FLAG_STABILIZE_ENABLED, 0) == MODE_HOLD
    flag = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert PX4.parse(flag, 3, 0) is None  # POSCTL
    assert PX4.parse(flag, 4, 4) == MODE_MISSION  # AUTO / MISSION
    assert PX4.parse(flag, 4, 5) == MODE_RTL  # AUTO / RTL
    assert PX4.parse(flag, 4, 6) is None  # AUTO / LAND
    assert PX4.parse(flag, 4, 0) is None
    assert PX4.parse(flag, 2) is None  # fsitl's old GUIDED number is PX4's ALTCTL
    assert GENERIC.parse(flag, 15) is None  # ArduPlane's GUIDED (MAVProxy's `mode GUIDED`)


def test_heartbeat_decode_tells_failsafe_by_critical_and_names_modes() -> None:
    hold = PX4.custom_mode(MODE_HOLD)
    assert decode_heartbeat(MAV_AUTOPILOT_PX4, 0, hold, M.MAV_STATE_CRITICAL) == MODE_FAILSAFE
    assert decode_heartbeat(MAV_AUTOPILOT_PX4, 0, 7 << 16, M.MAV_STATE_ACTIVE) is None
    assert decode_heartbeat(M.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 2, 4) is None
    assert mode_name(MAV_AUTOPILOT_PX4, 0, 6 << 16, M.MAV_STATE_ACTIVE) == "GUIDED"
    assert mode_name(MAV_AUTOPILOT_GENERIC, 0, 3, M.MAV_STATE_CRITICAL) == "FAILSAFE"


# ----- PX4 rules in the core --------------------------------------------------------------
def test_offboard_needs_a_setpoint_within_half_a_second_and_flies_it_at_once() -> None:
    core = _core()
    assert core.request_mode(0, MODE_GUIDED) == TEMP_REJECTED  # no setpoint ever
    assert int(core.control.mode[0]) == MODE_HOLD
    east = (0.0, 20.0, 0.0)
    assert not core.set_velocity(0, east)  # kept, not flown in HOLD, and not an error
    assert int(core.control.rejected_setpoints[0]) == 0
    for _ in range(11):  # 0.55 s: older than the window
        core.step()
    assert core.request_mode(0, MODE_GUIDED) == TEMP_REJECTED
    core.set_velocity(0, east)
    for _ in range(10):  # 0.5 s: still inside it
        core.step()
    assert core.request_mode(0, MODE_GUIDED) == ACCEPTED
    assert int(core.control.mode[0]) == MODE_GUIDED
    assert math.isclose(float(core.control.sp_heading_rad[0]), math.pi / 2)  # flown at once
    assert math.isclose(float(core.control.sp_airspeed_mps[0]), 20.0, rel_tol=1e-6)
    assert core.request_mode(0, MODE_FAILSAFE) == DENIED


def test_setpoint_then_request_flies_as_generic_request_then_setpoint() -> None:
    """The agent's two orders (PX4: setpoint first; generic: request first) fly the same."""
    a, b = _core(px4=True), _core(px4=False)
    for k in range(3 * PERIODS_PER_S):
        v = (15.0, 8.0 + 0.1 * k, -0.5)
        a.set_velocity(1, v)
        if k == 0:
            assert a.request_mode(1, MODE_GUIDED) == ACCEPTED
            assert b.request_mode(1, MODE_GUIDED) == ACCEPTED
        b.set_velocity(1, v)
        a.step()
        b.step()
    assert np.array_equal(a.state.pos_ned_m, b.state.pos_ned_m)
    assert np.array_equal(a.state.heading_rad, b.state.heading_rad)


def test_px4_failsafe_holds_until_offboard_is_requested_again() -> None:
    core = _core()
    core.set_velocity(0, (18.0, 0.0, 0.0))
    assert core.request_mode(0, MODE_GUIDED) == ACCEPTED
    for _ in range(math.ceil(core.fs_timeout_s / CONTROL_PERIOD_S) + 2):
        core.step()
    assert int(core.control.mode[0]) == MODE_FAILSAFE
    assert not core.set_velocity(0, (18.0, 0.0, 0.0))  # the stream alone does not end it
    core.step()
    assert int(core.control.mode[0]) == MODE_FAILSAFE
    assert core.request_mode(0, MODE_GUIDED) == ACCEPTED  # the stream is back: OFFBOARD
    assert int(core.control.mode[0]) == MODE_GUIDED
    assert core.events[0][-1][1].startswith("FAILSAFE off")


def test_generic_rules_keep_todays_behaviour() -> None:
    core = _core(px4=False)
    assert core.request_mode(0, MODE_GUIDED) == ACCEPTED  # no setpoint needed
    assert not core.set_velocity(1, (18.0, 0.0, 0.0))  # HOLD: rejected and counted
    assert int(core.control.rejected_setpoints[1]) == 1
    for _ in range(math.ceil(core.fs_timeout_s / CONTROL_PERIOD_S) + 2):
        core.step()
    assert int(core.control.mode[0]) == MODE_FAILSAFE
    assert core.set_velocity(0, (18.0, 0.0, 0.0))  # the next setpoint resumes
    assert int(core.control.mode[0]) == MODE_GUIDED


# ----- the go-to (DO_REPOSITION) ----------------------------------------------------------
def test_goto_course_points_at_the_centre_far_away_and_along_the_circle_on_it() -> None:
    centre = np.zeros((4, 2))
    pos = np.array([[1000.0, 0.0], [80.0, 0.0], [0.0, 80.0], [80.0, 0.0]])
    radius = np.array([80.0, 80.0, 80.0, -80.0])
    course = np.degrees(goto_course(pos, centre, radius)) % 360.0
    assert abs(course[0] - 180.0) < 3.0  # 1 km north: fly south, towards it
    assert abs(course[1] - 90.0) < 1e-6  # on the circle, north of it, clockwise: east
    assert abs(course[2] - 180.0) < 1e-6  # east of it, clockwise: south
    assert abs(course[3] - 270.0) < 1e-6  # counter-clockwise: west


def _reposition_args(core: FleetCore, i: int, north_m: float, east_m: float,
                     flags: int) -> commands.CommandArgs:
    pos = core.snapshot().pos_ned_m[i]
    lat, lon, alt = frames.ned_to_geodetic(
        np.array([pos[0] + north_m, pos[1] + east_m, pos[2]]), core.home).reshape(3)
    return commands.CommandArgs(-1.0, float(flags), 0.0, math.nan, round(lat * 1e7),
                                round(lon * 1e7), alt, M.MAV_FRAME_GLOBAL_INT, True)


def test_reposition_flies_to_the_point_then_circles_it() -> None:
    core = _core()
    core.set_velocity(2, (18.0, 0.0, 0.0))
    core.request_mode(2, MODE_GUIDED)
    args = _reposition_args(core, 2, 0.0, 900.0, 0)
    assert commands.reposition(core, 2, args) == DENIED  # in OFFBOARD, no CHANGE_MODE: no effect
    assert int(core.control.mode[2]) == MODE_GUIDED
    args = _reposition_args(core, 2, 0.0, 900.0, M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE)
    assert commands.reposition(core, 2, args) == ACCEPTED
    assert int(core.control.mode[2]) == MODE_HOLD
    target = core.control.goto_ne_m[2].copy()
    alt0 = float(core.snapshot().rel_alt_m[2])
    dist = []
    for _ in range(150 * PERIODS_PER_S):
        core.step()
        dist.append(float(np.hypot(*(core.state.pos_ned_m[2, :2] - target))))
    assert dist[30 * PERIODS_PER_S] < dist[0] - 300.0  # flies towards it at about cruise
    last = np.array(dist[-40 * PERIODS_PER_S:])
    assert last.min() > 50.0 and last.max() < 120.0, (last.min(), last.max())  # circles ~80 m
    assert abs(float(core.snapshot().rel_alt_m[2]) - alt0) < 3.0
    assert commands.reposition(core, 2, _reposition_args(core, 2, 0, 0, 0)) == ACCEPTED  # in HOLD


def test_reposition_frames_and_set_mode_results() -> None:
    core = _core()
    bad = commands.CommandArgs(-1.0, 1.0, 0.0, math.nan, 0, 0, 0, M.MAV_FRAME_LOCAL_NED, True)
    assert commands.reposition(core, 0, bad) == UNSUPPORTED
    flag = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert commands.set_mode(core, 0, PX4, flag, 3, 0) == UNSUPPORTED  # POSCTL
    assert commands.set_mode(core, 0, PX4, flag, 6, 0) == TEMP_REJECTED  # OFFBOARD, no setpoint
    assert commands.set_mode(core, 0, PX4, flag, 4, 3) == ACCEPTED  # AUTO / LOITER (held)
    assert commands.set_mode(core, 0, GENERIC, flag, 3) == DENIED  # FAILSAFE: not requestable
    assert commands.set_mode(core, 0, GENERIC, flag, 15) == UNSUPPORTED
    core.apply([VelocityInput(0, (18.0, 0.0, 0.0))])
    assert commands.set_mode(core, 0, PX4, flag, 6, 0) == ACCEPTED


@pytest.mark.parametrize("how", ["command", "px4 mode", "generic mode"])
def test_rtl_flies_home_at_its_altitude_then_circles_it(how: str) -> None:
    """MAV_CMD_NAV_RETURN_TO_LAUNCH, or the mode AUTO / RTL (PX4, 0x05040000) / 5
    (generic): out of OFFBOARD, home reached at the altitude flown, circled at 80 m; setpoints
    no longer fly it; OFFBOARD may be asked for again."""
    core = _core(px4=how != "generic mode")
    core.set_velocity(0, (0.0, 18.0, 0.0))  # east, away from home
    assert core.request_mode(0, MODE_GUIDED) == ACCEPTED
    for _ in range(40 * PERIODS_PER_S):
        core.set_velocity(0, (0.0, 18.0, 0.0))
        core.step()
    flag = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if how == "command":
        result = commands.return_to_launch(core, 0)
    elif how == "px4 mode":
        result = commands.set_mode(core, 0, PX4, flag, 4, 5)
    else:
        result = commands.set_mode(core, 0, GENERIC, flag, 5)
    assert result == ACCEPTED and int(core.control.mode[0]) == MODE_RTL
    assert core.events[0][-1] == (M.MAV_SEVERITY_INFO, "Mode RTL (request)")
    alt0 = float(core.snapshot().rel_alt_m[0])
    d0 = float(np.hypot(*core.state.pos_ned_m[0, :2]))
    assert d0 > 700.0
    dist = []
    # all the way home and round it once by command; by mode request, the way home begun
    flown_s = round(d0 / 18.0 + 120.0) if how == "command" else 60
    for _ in range(flown_s * PERIODS_PER_S):
        core.set_velocity(0, (0.0, 18.0, 0.0))  # an agent still streaming: not flown
        core.step()
        dist.append(float(np.hypot(*core.state.pos_ned_m[0, :2])))
    assert int(core.control.mode[0]) == MODE_RTL  # no failsafe, no setpoint took it back
    assert dist[40 * PERIODS_PER_S] < d0 - 500.0  # on its way home at about cruise
    if how == "command":
        last = np.array(dist[-40 * PERIODS_PER_S:])
        assert last.min() > 50.0 and last.max() < 120.0, (last.min(), last.max())  # ~80 m
    assert abs(float(core.snapshot().rel_alt_m[0]) - alt0) < 3.0
    assert core.request_mode(0, MODE_GUIDED) == ACCEPTED  # the pilot hands it back


def test_mission_flies_the_stored_mission_point_by_point_then_circles_the_last() -> None:
    core = _core()
    flag = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert commands.set_mode(core, 1, PX4, flag, 4, 4, mission=None) == DENIED  # no mission
    start = core.scenario.start_positions_m()[1]
    pts = start + np.array([[400.0, 0.0, 0.0], [400.0, 400.0, 20.0], [0.0, 400.0, 20.0]])
    route = Route(pts, np.full(3, np.nan), "hold", 100.0)
    assert commands.set_mode(core, 1, PX4, flag, 4, 4, mission=route) == ACCEPTED
    assert int(core.control.mode[1]) == MODE_MISSION
    seen = []
    for _ in range(150 * PERIODS_PER_S):
        core.step()
        k = core.mission_index(1)
        if not seen or seen[-1] != k:
            seen.append(k)
    assert seen == [0, 1, 2]  # every point in order, none skipped
    last_ne = frames.local_to_ned(pts)[2, :2]
    d = float(np.hypot(*(core.state.pos_ned_m[1, :2] - last_ne)))
    assert 60.0 < d < 140.0, d  # circling the last point at its loiter radius
    assert abs(float(core.snapshot().rel_alt_m[1]) - pts[2, 2]) < 3.0
    assert core.request_mode(1, MODE_HOLD) == ACCEPTED and core.mission_index(1) is None
