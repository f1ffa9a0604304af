"""A scripted MAVLink vehicle for the feed tests: one tick of a vehicle as one datagram.

The fdm sends each vehicle's tick as one datagram on the GCS link (HEARTBEAT when due,
GLOBAL_POSITION_INT, LOCAL_POSITION_NED, ATTITUDE, VFR_HUD); this builds the same from a
known local position, so the feed's numbers can be checked against what went in.
"""

from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from scenarios import frames
from scenarios.links import MODE_GUIDED

HOME_LAT_DEG, HOME_LON_DEG, HOME_ALT_M = 30.0, 120.0, 0.0


class _Home:
    lat_deg = HOME_LAT_DEG
    lon_deg = HOME_LON_DEG
    alt_m = HOME_ALT_M


class ScriptedVehicle:
    def __init__(self, sysid: int) -> None:
        self.sysid = sysid
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)

    def _pack(self, msg: mavlink.MAVLink_message) -> bytes:
        buf = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        return buf

    def heartbeat(self, custom_mode: int = MODE_GUIDED, armed: bool = True) -> bytes:
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
            mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        return self._pack(mavlink.MAVLink_heartbeat_message(
            # fsitl's generic numbers (custom_mode = MODE_*): decoded as such by the feed
            mavlink.MAV_TYPE_FIXED_WING, mavlink.MAV_AUTOPILOT_GENERIC, base, custom_mode,
            mavlink.MAV_STATE_ACTIVE, 3))

    def statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_WARNING) -> bytes:
        return self._pack(mavlink.MAVLink_statustext_message(severity, text.encode()))

    def tick(self, t_s: float, local_m: tuple[float, float, float],
             vel_ned_mps: tuple[float, float, float] = (18.0, 0.0, 0.0),
             heartbeat_mode: int | None = None) -> bytes:
        """One tick's datagram at sim time t_s, the vehicle at local (x north, y east, alt)."""
        lat, lon, alt = frames.local_to_geodetic(np.array(local_m), _Home())
        t_ms = round(t_s * 1000)
        frames_ = [] if heartbeat_mode is None else [self.heartbeat(heartbeat_mode)]
        vn, ve, vd = vel_ned_mps
        frames_ += [
            self._pack(mavlink.MAVLink_global_position_int_message(
                t_ms, round(float(lat) * 1e7), round(float(lon) * 1e7), round(float(alt) * 1e3),
                round(local_m[2] * 1e3), round(vn * 100), round(ve * 100), round(vd * 100),
                round(math.degrees(math.atan2(ve, vn)) % 360 * 100))),
            self._pack(mavlink.MAVLink_local_position_ned_message(
                t_ms, local_m[0], local_m[1], -local_m[2], vn, ve, vd)),
            self._pack(mavlink.MAVLink_attitude_message(t_ms, 0.1, 0.05, 0.5, 0.0, 0.0, 0.0)),
            self._pack(mavlink.MAVLink_vfr_hud_message(18.5, 18.0, 28, 50, 100.0, 0.0)),
        ]
        return b"".join(frames_)
