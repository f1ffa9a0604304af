"""Synthetic flights for the gcs_tools tests: known trajectories encoded as a real tlog.

``write_synthetic_tlog(path, home, sysids, n_ticks, state)`` emits, every 0.1 s tick k and
for every sysid, GLOBAL_POSITION_INT, ATTITUDE, SERVO_OUTPUT_RAW, NAV_CONTROLLER_OUTPUT and
VFR_HUD (+ HEARTBEAT every 10th tick), stamped SIM_EPOCH_US + t like ``fsitl run``.
``state(sysid, k)`` returns the ``SynthState`` at t = k / 10.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs_tools.tlog import TlogWriter
from scenarios import frames
from scenarios.links import MODE_GUIDED, sim_time_us

TICK_S = 0.1


@dataclass(frozen=True)
class SynthHome:
    lat_deg: float = 30.0
    lon_deg: float = 120.0
    alt_m: float = 0.0


@dataclass(frozen=True)
class SynthState:
    x_m: float
    y_m: float
    alt_m: float
    airspeed_mps: float = 18.0
    aileron: float = 0.2
    elevator: float = -0.1
    throttle: float = 0.5
    pitch_rad: float = 0.02
    yaw_rad: float = 0.0
    nav_pitch_deg: float = 2.0
    nav_bearing_deg: float = 0.0
    aspd_error_mps: float = 0.5
    custom_mode: int = MODE_GUIDED


def pack(sysid: int, build: Callable[[mavlink.MAVLink], object]) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
    msg = build(mav)
    return bytes(msg.pack(mav))  # type: ignore[attr-defined]


def heartbeat(sysid: int, custom_mode: int = MODE_GUIDED, armed: bool = True) -> bytes:
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
    if armed:
        base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    return pack(
        sysid,
        lambda m: m.heartbeat_encode(
            mavlink.MAV_TYPE_FIXED_WING, mavlink.MAV_AUTOPILOT_GENERIC, base, custom_mode,
            mavlink.MAV_STATE_ACTIVE,
        ),
    )


def tick_packets(sysid: int, k: int, s: SynthState, home: SynthHome) -> list[bytes]:
    t_ms = k * 100
    lat, lon, alt = frames.local_to_geodetic(np.array([s.x_m, s.y_m, s.alt_m]), home)
    out = [
        pack(sysid, lambda m: m.global_position_int_encode(
            t_ms, round(lat * 1e7), round(lon * 1e7), round(alt * 1e3),
            round((s.alt_m - home.alt_m) * 1e3), 1800, 0, 0, 0)),
        pack(sysid, lambda m: m.attitude_encode(t_ms, 0.0, s.pitch_rad, s.yaw_rad, 0, 0, 0)),
        pack(sysid, lambda m: m.servo_output_raw_encode(
            t_ms * 1000, 0, round(1500 + 500 * s.aileron), round(1500 + 500 * s.elevator),
            round(1000 + 1000 * s.throttle), 1500, 0, 0, 0, 0)),
        pack(sysid, lambda m: m.nav_controller_output_encode(
            0.0, s.nav_pitch_deg, round(s.nav_bearing_deg), round(s.nav_bearing_deg), 0, 0.0,
            s.aspd_error_mps, 0.0)),
        pack(sysid, lambda m: m.vfr_hud_encode(
            s.airspeed_mps, s.airspeed_mps, round(math.degrees(s.yaw_rad)) % 360,
            round(s.throttle * 100), s.alt_m, 0.0)),
    ]
    if k % 10 == 0:
        out.append(heartbeat(sysid, s.custom_mode))
    return out


def write_synthetic_tlog(
    path: Path,
    home: SynthHome,
    sysids: Sequence[int],
    n_ticks: int,
    state: Callable[[int, int], SynthState],
) -> None:
    with TlogWriter(path) as w:
        for k in range(n_ticks):
            ts = sim_time_us(k * TICK_S)
            for sysid in sysids:
                for p in tick_packets(sysid, k, state(sysid, k), home):
                    w.write(ts, p)
