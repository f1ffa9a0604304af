"""What the agent's loops do on a real airframe (the ArduPilot profile): the wind from its
own telemetry (agent/wind.py), the angle of attack added to the pitch (agent/attitude.py),
and the guided-slew commands sent only when they change (agent/slew.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as apm

from agent.attitude import PITCH_TRIM_TAU_S, AttitudeController
from agent.slew import RESEND_S, SlewCommands
from agent.wind import TAU_S, WindEstimate

DT = 0.05


def test_wind_is_ground_velocity_less_the_air_velocity_and_settles() -> None:
    wind_ne = np.array([1.5, -4.0])
    est = WindEstimate()
    rng = np.random.default_rng(1)
    for k in range(int(6 * TAU_S / DT)):
        yaw = 0.3 + 0.5 * math.sin(k * DT / 7.0)  # the heading wanders: the wind does not
        air = 18.0 + rng.normal(0.0, 0.2)  # a noisy pitot
        v = np.array([air * math.cos(yaw) + wind_ne[0], air * math.sin(yaw) + wind_ne[1],
                      0.3])
        est.update(v, air, yaw, DT)
    assert est.ready
    assert est.ned_mps[:2] == pytest.approx(wind_ne, abs=0.15)
    assert est.ned_mps[2] == 0.0  # vertical air is not estimated: the pitot cannot tell


def test_wind_ignores_a_vehicle_on_the_ground() -> None:
    est = WindEstimate()
    est.update(np.array([0.5, 0.0, 0.0]), 0.4, 0.0, DT)  # taxiing, pitot near zero
    assert not est.ready and np.all(est.ned_mps == 0.0)


def _attitude(trim: bool) -> AttitudeController:
    ctl = AttitudeController.from_params({"SPD_KP": 0.05, "SPD_KI": 0.01, "SPD_KD": 0.0,
                                          "YAW_KP": 0.87, "YAW_KI": 0.0, "YAW_KD": 0.0},
                                         math.radians(40.0))
    ctl.estimate_pitch_trim = trim
    return ctl


def test_pitch_adds_the_angle_of_attack_flown_when_asked() -> None:
    alpha = math.radians(-2.8)  # ArduPlane's plane holds level at -2.8 deg of pitch
    on, off = _attitude(True), _attitude(False)
    for k in range(int(4 * PITCH_TRIM_TAU_S / DT)):
        args = (18.0, 0.0, 0.0, 18.0, 0.0, 0.5, DT, alpha, 0.0)  # level: flight path 0
        out_on, out_off = on.update(*args), off.update(*args)
        if k == 0:  # bumpless: the first command already carries what it flies
            assert out_on.pitch_rad == pytest.approx(alpha)
    assert out_on.pitch_rad == pytest.approx(alpha, abs=1e-6)
    assert out_off.pitch_rad == 0.0  # fsitl's own vehicles: the flight path as the pitch


def test_guided_slew_sends_a_command_only_when_its_value_moves() -> None:
    slew = SlewCommands(2)
    first = slew.commands(10.0, 18.0, math.radians(45.0), 0.0, 500.0, 8.2)
    kinds = [(m.get_type(), m.command) for m in first]
    assert kinds == [("COMMAND_LONG", apm.MAV_CMD_GUIDED_CHANGE_HEADING),
                     ("COMMAND_LONG", apm.MAV_CMD_GUIDED_CHANGE_SPEED),
                     ("COMMAND_INT", apm.MAV_CMD_GUIDED_CHANGE_ALTITUDE)]
    heading = first[0]
    assert (heading.target_system, heading.param1, heading.param2, heading.param3) == (
        2, apm.HEADING_TYPE_COURSE_OVER_GROUND, 45.0, pytest.approx(8.2))
    assert first[2].frame == apm.MAV_FRAME_GLOBAL and first[2].z == 500.0
    # within a step of what was sent: nothing (each heading change resets ArduPlane's PID)
    assert slew.commands(10.05, 18.05, math.radians(45.3), 0.0, 500.2, 8.2) == []
    moved = slew.commands(10.1, 18.0, math.radians(47.0), 0.0, 500.0, 8.2)
    assert [m.command for m in moved] == [apm.MAV_CMD_GUIDED_CHANGE_HEADING]
    assert moved[0].param2 == 47.0
    # across north: 359 -> 1 deg is a 2 deg change, not 358
    slew.commands(10.2, 18.0, math.radians(359.0), 0.0, 500.0, 8.2)
    assert [m.param2 for m in slew.commands(10.3, 18.0, math.radians(1.0), 0.0, 500.0,
                                           8.2)] == [1.0]
    # a climb: the target is where the flight path leads in the look-ahead
    climb = slew.commands(10.4, 18.0, math.radians(1.0), math.radians(5.0), 500.0, 8.2)
    assert [m.command for m in climb] == [apm.MAV_CMD_GUIDED_CHANGE_ALTITUDE]
    assert climb[0].z == round(500.0 + 18.0 * math.sin(math.radians(5.0)) * 5.0)
    # and everything again after RESEND_S, in case a command was lost
    again = slew.commands(10.4 + RESEND_S, 18.0, math.radians(1.0), math.radians(5.0),
                          500.0, 8.2)
    assert len(again) == 3
