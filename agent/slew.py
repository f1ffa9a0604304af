"""``--output guided-slew``: ArduPlane's guided-slew commands instead of a setpoint stream.

ArduPlane in GUIDED takes MAV_CMD_GUIDED_CHANGE_HEADING / CHANGE_SPEED / CHANGE_ALTITUDE
(ardupilotmega.xml) and flies them with its own loops: the guided heading PID (GUIDED_P /
I / D) banks toward the heading within the centripetal acceleration the command allows,
TECS holds the airspeed and the altitude. Each command holds until the next, and each
CHANGE_HEADING resets the heading PID's integrator, so a command is sent only when its
value changes by a step (``HEADING_STEP_DEG``, ...), plus a resend every ``RESEND_S`` of
vehicle time in case a command was lost (UDP): a changed value is never held back.

The altitude: the agent's command is a flight-path angle; the autopilot wants a target
altitude, so the target is where that path leads in ``ALT_LOOKAHEAD_S`` (TECS's time
constant, about), rounded to ``ALT_STEP_M``.

Interface: ``SlewCommands(sysid)`` ``.commands(t_s, airspeed, heading, pitch, alt_amsl,
max_accel) -> [COMMAND_LONG / COMMAND_INT messages]`` (empty when nothing changed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as apm

from scenarios.links import VEHICLE_COMPID

HEADING_STEP_DEG = 1.0
SPEED_STEP_MPS = 0.2
ALT_STEP_M = 1.0
ALT_LOOKAHEAD_S = 5.0
RESEND_S = 2.0


@dataclass
class _Sent:
    value: float = math.nan
    at_s: float = -math.inf


class SlewCommands:
    def __init__(self, sysid: int) -> None:
        self.sysid = sysid
        self._mav = apm.MAVLink(None, srcSystem=sysid)  # an encoder only: the link frames
        self._heading, self._speed, self._alt = _Sent(), _Sent(), _Sent()

    def _due(self, last: _Sent, value: float, step: float, t_s: float,
             wrap: bool = False) -> bool:
        change = value - last.value
        if wrap:
            change = (change + 180.0) % 360.0 - 180.0
        return not abs(change) < step or t_s - last.at_s >= RESEND_S

    def commands(self, t_s: float, airspeed_mps: float, heading_rad: float, pitch_rad: float,
                 alt_amsl_m: float, max_accel_mps2: float) -> list[apm.MAVLink_message]:
        out: list[apm.MAVLink_message] = []
        heading_deg = round(math.degrees(heading_rad) % 360.0 / HEADING_STEP_DEG) \
            * HEADING_STEP_DEG % 360.0
        if self._due(self._heading, heading_deg, HEADING_STEP_DEG, t_s, wrap=True):
            out.append(self._mav.command_long_encode(
                self.sysid, VEHICLE_COMPID, apm.MAV_CMD_GUIDED_CHANGE_HEADING, 0,
                apm.HEADING_TYPE_COURSE_OVER_GROUND, heading_deg, max_accel_mps2, 0, 0, 0, 0))
            self._heading = _Sent(heading_deg, t_s)
        speed = round(airspeed_mps / SPEED_STEP_MPS) * SPEED_STEP_MPS
        if self._due(self._speed, speed, SPEED_STEP_MPS, t_s):
            out.append(self._mav.command_long_encode(
                self.sysid, VEHICLE_COMPID, apm.MAV_CMD_GUIDED_CHANGE_SPEED, 0,
                apm.SPEED_TYPE_AIRSPEED, speed, 0, 0, 0, 0, 0))
            self._speed = _Sent(speed, t_s)
        climb = airspeed_mps * math.sin(pitch_rad) * ALT_LOOKAHEAD_S
        alt = round((alt_amsl_m + climb) / ALT_STEP_M) * ALT_STEP_M
        if self._due(self._alt, alt, ALT_STEP_M, t_s):
            # COMMAND_INT: its frame says the altitude is above mean sea level
            out.append(self._mav.command_int_encode(
                self.sysid, VEHICLE_COMPID, apm.MAV_FRAME_GLOBAL,
                apm.MAV_CMD_GUIDED_CHANGE_ALTITUDE, 0, 0, 0, 0, 0, 0, 0, 0, alt))
            self._alt = _Sent(alt, t_s)
        return out
