"""The vehicle's mode and go-to commands: MAVLink requests -> FleetCore calls -> MAV_RESULT.

One concern: reading MAV_CMD_DO_SET_MODE, SET_MODE, MAV_CMD_NAV_RETURN_TO_LAUNCH,
MAV_CMD_DO_REPOSITION and ArduPlane's guided-slew commands (from COMMAND_LONG or COMMAND_INT
alike) in the vehicle's autopilot encoding, and answering the result that tells what
happened: ACCEPTED only with the effect, DENIED for what cannot be requested, UNSUPPORTED for
a mode or frame the vehicle does not have, FAILED for a guided-slew command outside GUIDED
(as ArduPlane answers), TEMPORARILY_REJECTED for OFFBOARD without a recent setpoint
(fdm.core ModeRules).
Free of sockets: fdm/vehicle.py calls these with the message's fields and sends the ACK.

Interface:
    set_mode(core, index, encoding, base_mode, custom, sub=0, mission=None) -> MAV_RESULT
    mission_plan(route) -> MissionPlan    # a stored mission as MISSION (AUTO / MISSION) flies it
    CommandArgs(param1..param4, x, y, z, frame, is_int)   # a COMMAND_LONG / COMMAND_INT's
    CommandArgs.of(msg)
    reposition(core, index, args) -> MAV_RESULT
    guided_slew(core, index, cmd, args) -> MAV_RESULT   # ArduPlane's GUIDED_CHANGE_* (43000-2)
    GUIDED_SLEW_COMMANDS, MAV_CMD_GUIDED_CHANGE_SPEED / _ALTITUDE / _HEADING
    return_to_launch(core, index) -> MAV_RESULT  # RTL, as its mode request selects it
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as apm
from pymavlink.dialects.v20 import common as mavlink2

from fdm.airframe import GRAVITY_MPS2
from fdm.core import FleetCore, MissionPlan
from fdm.goto import DEFAULT_LOITER_RADIUS_M
from scenarios import frames
from scenarios.links import MODE_GUIDED, MODE_MISSION, MODE_RTL
from scenarios.modes import Encoding
from scenarios.route import Route

M = mavlink2
# ArduPlane's guided-slew commands (pymavlink's ardupilotmega dialect, as the agent sends them)
MAV_CMD_GUIDED_CHANGE_SPEED = apm.MAV_CMD_GUIDED_CHANGE_SPEED
MAV_CMD_GUIDED_CHANGE_ALTITUDE = apm.MAV_CMD_GUIDED_CHANGE_ALTITUDE
MAV_CMD_GUIDED_CHANGE_HEADING = apm.MAV_CMD_GUIDED_CHANGE_HEADING
GUIDED_SLEW_COMMANDS = (MAV_CMD_GUIDED_CHANGE_SPEED, MAV_CMD_GUIDED_CHANGE_ALTITUDE,
                        MAV_CMD_GUIDED_CHANGE_HEADING)
SPEED_TYPE_AIRSPEED = apm.SPEED_TYPE_AIRSPEED
HEADING_TYPE_COURSE_OVER_GROUND = apm.HEADING_TYPE_COURSE_OVER_GROUND
HEADING_TYPE_HEADING = apm.HEADING_TYPE_HEADING
MIN_HEADING_ACCEL_MPS2 = 0.05  # ArduPlane's floor on CHANGE_HEADING's param3
_AMSL_FRAMES = (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT)
_RELATIVE_FRAMES = (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)


def set_mode(core: FleetCore, index: int, encoding: Encoding, base_mode: int, custom: int,
             sub: int = 0, mission: Route | None = None) -> int:
    """A mode request (DO_SET_MODE param1..3, or SET_MODE's base / custom mode). ``mission``:
    the vehicle's stored mission, flown by MISSION (DENIED without one)."""
    mode = encoding.parse(base_mode, custom, sub)
    if mode is None:
        return int(M.MAV_RESULT_UNSUPPORTED)  # a mode this vehicle does not have
    if mode == MODE_MISSION:
        core.plans[index] = None if mission is None else mission_plan(mission)
    return core.request_mode(index, mode)  # FAILSAFE: DENIED (it cannot be requested)


def guided_slew(core: FleetCore, index: int, cmd: int, args: CommandArgs) -> int:
    """ArduPlane's guided-slew commands (ardupilotmega.xml), answered as ArduPlane 4.x's
    handle_command_int_guided_slew_commands does: FAILED outside GUIDED, DENIED for a bad
    value, else ACCEPTED with the target held until changed (FleetCore.slew_*; flown while
    no attitude target is live).

    CHANGE_HEADING: param1 0 course over ground / 1 heading, param2 degrees in [0, 360),
    param3 the centripetal acceleration allowed, m/s^2: bank limit atan(max(param3, 0.05) /
    g), at most the roll limit (ArduPlane's floor: param3 = 0 barely turns).
    CHANGE_SPEED: param1 0 (airspeed; others DENIED), param2 m/s within [AIRSPEED_MIN, MAX].
    CHANGE_ALTITUDE: z (param7) metres, relative to home (COMMAND_LONG, as ArduPilot
    converts one, or a relative COMMAND_INT frame) or AMSL (a global frame); 0 and -1 DENIED
    as ArduPlane has them; param3 > 0: the climb / descent rate, m/s, else at once."""
    if int(core.control.mode[index]) != MODE_GUIDED:
        return int(M.MAV_RESULT_FAILED)
    if cmd == MAV_CMD_GUIDED_CHANGE_HEADING:
        kind = round(args.param1) if math.isfinite(args.param1) else -1
        if kind not in (HEADING_TYPE_COURSE_OVER_GROUND, HEADING_TYPE_HEADING) or not (
                0.0 <= args.param2 < 360.0):
            return int(M.MAV_RESULT_DENIED)
        accel = max(args.param3 if math.isfinite(args.param3) else 0.0, MIN_HEADING_ACCEL_MPS2)
        bank = min(math.atan(accel / GRAVITY_MPS2), core.airframe.roll_limit_rad)
        return core.slew_heading(index, math.radians(args.param2),
                                 kind == HEADING_TYPE_COURSE_OVER_GROUND, bank)
    if cmd == MAV_CMD_GUIDED_CHANGE_SPEED:
        af = core.airframe
        if args.param1 != SPEED_TYPE_AIRSPEED or not (
                af.airspeed_min_mps <= args.param2 <= af.airspeed_max_mps):
            return int(M.MAV_RESULT_DENIED)
        return core.slew_speed(index, args.param2)
    alt = args.z
    if not math.isfinite(alt) or alt in (0.0, -1.0):
        return int(M.MAV_RESULT_DENIED)
    if args.is_int and args.frame in _AMSL_FRAMES:
        alt -= core.home.alt_m
    elif args.is_int and args.frame not in _RELATIVE_FRAMES:
        return int(M.MAV_RESULT_DENIED)
    rate = abs(args.param3) if math.isfinite(args.param3) else 0.0
    return core.slew_altitude(index, alt, rate)


def return_to_launch(core: FleetCore, index: int) -> int:
    """MAV_CMD_NAV_RETURN_TO_LAUNCH (no parameters): RTL (fdm.core: home at the altitude
    flown, then circle it)."""
    return core.request_mode(index, MODE_RTL)


def mission_plan(route: Route) -> MissionPlan:
    """A stored mission (local route) as MISSION flies it."""
    return MissionPlan(frames.local_to_ned(route.points_m), route.speeds_mps.copy(),
                       loop=route.end == "loop", loiter_radius_m=route.loiter_radius_m)


@dataclass(frozen=True)
class CommandArgs:
    """A command's parameters, the same from COMMAND_LONG (x, y, z = param5..7, lat / lon in
    degrees) and COMMAND_INT (x, y in 1e-7 degrees, with a frame)."""

    param1: float
    param2: float
    param3: float
    param4: float
    x: float
    y: float
    z: float
    frame: int = M.MAV_FRAME_GLOBAL  # COMMAND_LONG's DO_REPOSITION is AMSL (as PX4 reads it)
    is_int: bool = False

    @classmethod
    def of(cls, msg: Any) -> CommandArgs:
        if msg.get_type() == "COMMAND_INT":
            return cls(float(msg.param1), float(msg.param2), float(msg.param3),
                       float(msg.param4), float(msg.x), float(msg.y), float(msg.z),
                       int(msg.frame), True)
        return cls(float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4),
                   float(msg.param5), float(msg.param6), float(msg.param7))

    def lat_lon_deg(self) -> tuple[float, float]:
        if self.is_int:
            # COMMAND_INT's integers have no NaN: INT32_MAX is MAVLink's "unset"
            unset = self.x == 2**31 - 1 or self.y == 2**31 - 1
            return (math.nan, math.nan) if unset else (self.x * 1e-7, self.y * 1e-7)
        return self.x, self.y


def reposition(core: FleetCore, index: int, args: CommandArgs) -> int:
    """MAV_CMD_DO_REPOSITION: fly to (lat, lon, alt) and circle it, in HOLD.

    param1 ground speed (< 0: cruise), param2 MAV_DO_REPOSITION_FLAGS (CHANGE_MODE switches
    to HOLD), param3 loiter radius (> 0 clockwise, < 0 counter-clockwise, 0 / NaN: default),
    NaN lat / lon: here, NaN alt: this altitude.
    """
    if args.frame not in _AMSL_FRAMES + _RELATIVE_FRAMES:
        return int(M.MAV_RESULT_UNSUPPORTED)
    tel = core.telemetry
    lat, lon = args.lat_lon_deg()
    if not (math.isfinite(lat) and math.isfinite(lon)):
        lat, lon = float(tel.lat_deg[index]), float(tel.lon_deg[index])
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        return int(M.MAV_RESULT_DENIED)
    alt = args.z
    if not math.isfinite(alt):
        alt_msl = float(tel.alt_msl_m[index])
    elif args.frame in _RELATIVE_FRAMES:
        alt_msl = core.home.alt_m + alt
    else:
        alt_msl = alt
    ned = frames.geodetic_to_ned(np.array([lat, lon, alt_msl]), core.home).reshape(3)
    radius = args.param3 if math.isfinite(args.param3) and args.param3 != 0.0 else (
        DEFAULT_LOITER_RADIUS_M)
    speed = args.param1 if math.isfinite(args.param1) and args.param1 > 0.0 else None
    change_mode = bool(int(args.param2) & M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE) if (
        math.isfinite(args.param2)) else False
    return core.reposition(index, ned, radius, speed, change_mode)
