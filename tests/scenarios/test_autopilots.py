"""Vehicle profiles without a vehicle: ArduPilot's mode numbers, heartbeats and parameter
names, how the agent tells the profiles apart, and the one-line refusal (scenarios/
autopilots.py, scenarios/modes.py). The flights against ArduPlane itself are
tests/closedloop/test_ardupilot.py."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as apm

from scenarios.autopilots import ARDUPLANE_PARAMS, PROFILES, identify
from scenarios.links import MODE_FAILSAFE, MODE_GUIDED, MODE_HOLD, MODE_MISSION, MODE_RTL
from scenarios.modes import ENCODINGS, decode_heartbeat, mode_name

ARDU = ENCODINGS["ardupilot"]
# what ArduPlane 4.6 answers with plane.parm (read off ../shared/ardupilot's binary)
ARDUPLANE = {"AIRSPEED_MIN": 10.0, "AIRSPEED_MAX": 30.0, "AIRSPEED_CRUISE": 22.0,
             "ROLL_LIMIT_DEG": 65.0, "PTCH_LIM_MAX_DEG": 25.0, "PTCH_LIM_MIN_DEG": -20.0,
             "GUIDED_P": 5000.0, "GUIDED_I": 0.0, "GUIDED_D": 0.0, "THR_MAX": 100.0,
             "THR_MIN": 0.0, "TECS_TIME_CONST": 5.0}


@pytest.mark.parametrize(("mode", "number"), [(MODE_GUIDED, apm.PLANE_MODE_GUIDED),
                                              (MODE_HOLD, apm.PLANE_MODE_LOITER),
                                              (MODE_MISSION, apm.PLANE_MODE_AUTO),
                                              (MODE_RTL, apm.PLANE_MODE_RTL)])
def test_ardupilot_modes_are_plane_mode_numbers(mode: int, number: int) -> None:
    assert ARDU.custom_mode(mode) == number
    assert ARDU.request(mode) == (1.0, float(number), 0.0)  # DO_SET_MODE: param2 the number
    assert ARDU.parse(1, number) == mode
    assert decode_heartbeat(apm.MAV_AUTOPILOT_ARDUPILOTMEGA, ARDU.base_flags(mode), number,
                            apm.MAV_STATE_ACTIVE) == mode


def test_ardupilot_failsafe_is_reported_as_guided_and_other_modes_by_their_names() -> None:
    assert ARDU.custom_mode(MODE_FAILSAFE) == apm.PLANE_MODE_GUIDED
    for number, name in ((apm.PLANE_MODE_TAKEOFF, "TAKEOFF"), (apm.PLANE_MODE_MANUAL, "MANUAL"),
                         (apm.PLANE_MODE_FLY_BY_WIRE_A, "FBWA")):
        assert decode_heartbeat(apm.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, number, 3) is None
        assert mode_name(apm.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, number, 3) == name
    assert mode_name(apm.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 15, 4) == "GUIDED"


def test_the_agent_tells_the_profiles_apart_by_heartbeat_and_fsitl_vel_sp() -> None:
    assert identify(apm.MAV_AUTOPILOT_ARDUPILOTMEGA, None) is PROFILES["ardupilot"]
    assert identify(apm.MAV_AUTOPILOT_PX4, 1.0) is PROFILES["fsitl"]
    assert identify(apm.MAV_AUTOPILOT_PX4, 0.0) is PROFILES["px4"]
    assert identify(apm.MAV_AUTOPILOT_PX4, None) is PROFILES["px4"]  # a real PX4: no answer
    assert identify(apm.MAV_AUTOPILOT_GENERIC, None) is PROFILES["generic"]
    assert identify(apm.MAV_AUTOPILOT_SLUGS, None) is None


def test_what_each_profile_flies() -> None:
    assert PROFILES["fsitl"].accepts("velocity") and PROFILES["generic"].accepts("velocity")
    assert not PROFILES["px4"].accepts("velocity") and PROFILES["px4"].accepts("attitude")
    ardu = PROFILES["ardupilot"]
    assert not ardu.accepts("velocity") and ardu.default_output == "attitude"
    assert ardu.accepts("guided-slew") and ardu.pilot_hands_over and ardu.yaw_is_rudder
    assert ardu.refusal("velocity") == ("--output velocity: a ardupilot vehicle does not fly "
                                        "velocity setpoints; it accepts --output attitude or "
                                        "guided-slew")


def test_arduplane_parameters_in_fsitls_names() -> None:
    ardu = PROFILES["ardupilot"]
    assert set(ardu.params) == set(ARDUPLANE_PARAMS) == set(ARDUPLANE)
    partial = dict(ARDUPLANE)
    del partial["GUIDED_P"]
    assert ardu.translate(partial) is None  # nothing until every one is read
    got = ardu.translate(ARDUPLANE)
    assert got is not None
    assert (got["ASPD_MIN"], got["ASPD_MAX"], got["ASPD_CRUISE"]) == (10.0, 30.0, 22.0)
    assert got["LIM_ROLL_DEG"] == 65.0 and got["LIM_PTCH_DEG"] == 20.0  # the tighter limit
    # GUIDED_P 5000 centidegrees of bank per radian of heading error = 0.873 rad / rad
    assert got["YAW_KP"] == pytest.approx(math.radians(50.0))
    assert got["SPD_KP"] == pytest.approx(1.0 / 20.0)  # full throttle over the 20 m/s envelope
    assert got["SPD_KI"] == pytest.approx(got["SPD_KP"] / 5.0)
