"""Fleet telemetry: one vectorized snapshot of every aircraft, and the MAVLink messages of it.

One concern: turning simulation arrays into MAVLink field values (units, scaling, clamping)
once per control tick for the whole fleet, so building a packet for vehicle i is only an
index lookup. Which message goes where and when is fdm/vehicle.py's concern.

Interface:
    FleetTelemetry                     # arrays over aircraft, MAVLink units
    IntruderTelemetry                  # moving obstacles, for ADSB_VEHICLE
    STREAMED                           # (msgid, default rate Hz) streamed per link
    ON_REQUEST                         # msgids sent only on request
    build(msgid, tel, i, status) -> MAVLink_message | None
    VECTOR_STREAMED, fleet_payloads(msgid, tel, idx, out)   # build()'s fields over aircraft
    position_payloads(time_boot_ms, fields, idx, out)       # GLOBAL_POSITION_INT's
    position_fields(lat_deg, lon_deg, alt_msl_m, rel_alt_m, vel_ned_mps, heading_rad)
        -> PositionFields                # the one unit conversion of GLOBAL_POSITION_INT
    global_position_int(time_boot_ms, fields, i)   # the one GLOBAL_POSITION_INT builder
    VehicleStatus(mode, armed, errors...)   # the non-array part a HEARTBEAT / SYS_STATUS needs
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol, TypeAlias

import numpy as np
import numpy.typing as npt
from pymavlink.dialects.v20 import common as mavlink2

from scenarios.links import MODE_FAILSAFE
from scenarios.modes import ENCODINGS, Encoding

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]
StructArray = npt.NDArray[np.void]  # a payload array of scenarios/wire.py's FrameKind layout
Message: TypeAlias = Any  # pymavlink is untyped: a mavlink2.MAVLink_message

M = mavlink2
# default telemetry rates per link (docs/architecture.md)
STREAMED: tuple[tuple[int, float], ...] = (
    (M.MAVLINK_MSG_ID_HEARTBEAT, 1.0),
    (M.MAVLINK_MSG_ID_SYS_STATUS, 1.0),
    (M.MAVLINK_MSG_ID_SYSTEM_TIME, 1.0),
    (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10.0),
    (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 10.0),
    (M.MAVLINK_MSG_ID_ATTITUDE, 10.0),
    (M.MAVLINK_MSG_ID_VFR_HUD, 4.0),
    (M.MAVLINK_MSG_ID_GPS_RAW_INT, 5.0),
    (M.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT, 10.0),
    (M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, 10.0),
    (M.MAVLINK_MSG_ID_BATTERY_STATUS, 1.0),
    (M.MAVLINK_MSG_ID_MISSION_CURRENT, 1.0),  # built by fdm/mission.py, not from telemetry
    (M.MAVLINK_MSG_ID_HOME_POSITION, 0.0),  # off by default; can be requested or streamed
    (M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0.0),
)
ON_REQUEST = (M.MAVLINK_MSG_ID_HOME_POSITION, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
ADSB_RATE_HZ = 2.0

# Sensors a SITL vehicle honestly has: IMU, mag, baro, pitot, GPS, AHRS all present and healthy.
SENSORS = (
    M.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | M.MAV_SYS_STATUS_SENSOR_3D_MAG
    | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | M.MAV_SYS_STATUS_SENSOR_DIFFERENTIAL_PRESSURE
    | M.MAV_SYS_STATUS_SENSOR_GPS
    | M.MAV_SYS_STATUS_AHRS
)
CONTROL_SENSORS = (
    M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
)
# What the vehicle serves, and no more: QGroundControl sends its go-to as COMMAND_INT because
# of COMMAND_INT, and uses MISSION_ITEM_INT because of MISSION_INT.
CAPABILITIES = (
    M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
)
# AUTOPILOT_VERSION.flight_sw_version as PX4 packs it: major << 24 | minor << 16 | patch << 8
# | FIRMWARE_VERSION_TYPE. QGroundControl's PX4 plugin reads it as the PX4 release the vehicle
# behaves like (mode set, offboard rules): v1.15.0, "official".
PX4_FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | M.FIRMWARE_VERSION_TYPE_OFFICIAL
GENERIC_FLIGHT_SW_VERSION = 0x00010000 | 0xFF  # fsitl's own 0.1.0, as before


class HasPositionFields(Protocol):
    """GLOBAL_POSITION_INT's integer fields over aircraft (FleetTelemetry has them too)."""

    @property
    def lat_e7(self) -> IntArray: ...
    @property
    def lon_e7(self) -> IntArray: ...
    @property
    def alt_msl_mm(self) -> IntArray: ...
    @property
    def rel_alt_mm(self) -> IntArray: ...
    @property
    def vel_cms(self) -> IntArray: ...
    @property
    def hdg_cdeg(self) -> IntArray: ...


@dataclass(frozen=True)
class PositionFields:
    lat_e7: IntArray
    lon_e7: IntArray
    alt_msl_mm: IntArray
    rel_alt_mm: IntArray
    vel_cms: IntArray  # (N, 3), int16-clamped
    hdg_cdeg: IntArray  # 0..35999 (UINT16_MAX, unknown, is never sent)


def position_fields(
    lat_deg: FloatArray,
    lon_deg: FloatArray,
    alt_msl_m: FloatArray,
    rel_alt_m: FloatArray,
    vel_ned_mps: FloatArray,
    heading_rad: FloatArray,
) -> PositionFields:
    """GLOBAL_POSITION_INT's unit conversion, vectorized over aircraft."""
    return PositionFields(
        lat_e7=np.round(lat_deg * 1e7).astype(np.int64),
        lon_e7=np.round(lon_deg * 1e7).astype(np.int64),
        alt_msl_mm=np.round(alt_msl_m * 1e3).astype(np.int64),
        rel_alt_mm=np.round(rel_alt_m * 1e3).astype(np.int64),
        vel_cms=np.clip(np.round(vel_ned_mps * 100.0), -32768, 32767).astype(np.int64),
        hdg_cdeg=wrap_deg_int(heading_rad, 100.0),
    )


def global_position_int(time_boot_ms: int, f: HasPositionFields, i: int) -> Message:
    """GLOBAL_POSITION_INT of aircraft i: streamed on the links and relayed by the radio."""
    v = f.vel_cms[i]
    return M.MAVLink_global_position_int_message(
        time_boot_ms, int(f.lat_e7[i]), int(f.lon_e7[i]), int(f.alt_msl_mm[i]),
        int(f.rel_alt_mm[i]), int(v[0]), int(v[1]), int(v[2]), int(f.hdg_cdeg[i]),
    )  # fmt: skip


@dataclass
class FleetTelemetry:
    """Every aircraft's state at one simulation time, already in MAVLink units."""

    time_boot_ms: int
    time_usec: int  # SIM_EPOCH_US + t
    lat_deg: FloatArray
    lon_deg: FloatArray
    alt_msl_m: FloatArray
    rel_alt_m: FloatArray
    lat_e7: IntArray
    lon_e7: IntArray
    alt_msl_mm: IntArray
    rel_alt_mm: IntArray
    pos_ned_m: FloatArray  # (N, 3)
    vel_ned_mps: FloatArray  # (N, 3)
    vel_cms: IntArray  # (N, 3), int16-clamped
    roll_rad: FloatArray
    pitch_rad: FloatArray
    yaw_rad: FloatArray
    rollspeed_rps: FloatArray
    pitchspeed_rps: FloatArray
    yawspeed_rps: FloatArray
    airspeed_mps: FloatArray
    groundspeed_mps: FloatArray
    climb_mps: FloatArray
    heading_deg: IntArray  # 0..359
    hdg_cdeg: IntArray  # 0..35999
    cog_cdeg: IntArray
    throttle_pct: IntArray
    nav_roll_deg: FloatArray
    nav_pitch_deg: FloatArray
    nav_bearing_deg: IntArray
    aspd_error_mps: FloatArray
    servo_us: IntArray  # (N, 3): aileron, elevator, throttle
    energy_hj: IntArray
    home_lat_e7: int
    home_lon_e7: int
    home_alt_mm: int


@dataclass
class IntruderTelemetry:
    """Moving obstacles (intruders) at the same time, for ADSB_VEHICLE."""

    icao: IntArray
    callsign: tuple[bytes, ...]
    lat_e7: IntArray
    lon_e7: IntArray
    alt_mm: IntArray
    heading_cdeg: IntArray
    hor_velocity_cms: IntArray
    ver_velocity_cms: IntArray  # up positive, as ADSB_VEHICLE defines it


@dataclass
class VehicleStatus:
    """The per-vehicle discrete state a HEARTBEAT / SYS_STATUS reports."""

    sysid: int
    mode: int
    armed: bool
    foreign_count: int  # messages addressed to another system (SYS_STATUS errors_count1)
    parse_errors: int  # undecodable bytes (errors_count2)
    rejected_setpoints: int  # NaN / inf / type_mask / wrong mode (errors_count3)
    rejected_missions: int = 0  # uploads refused or cancelled (errors_count4)
    rejected_signatures: int = 0  # refused by MAVLink 2 signing (errors_comm; fdm/auth.py)
    encoding: Encoding = ENCODINGS["generic"]  # the autopilot convention it reports in


def base_mode(mode: int, armed: bool, encoding: Encoding = ENCODINGS["generic"]) -> int:
    flags = encoding.base_flags(mode)
    if armed:
        flags |= M.MAV_MODE_FLAG_SAFETY_ARMED
    return int(flags)


def system_status(mode: int, armed: bool) -> int:
    if not armed:
        return int(M.MAV_STATE_STANDBY)
    if mode == MODE_FAILSAFE:
        return int(M.MAV_STATE_CRITICAL)
    return int(M.MAV_STATE_ACTIVE)


def _u16(x: int) -> int:
    return max(0, min(65535, x))


def build(msgid: int, tel: FleetTelemetry, i: int, st: VehicleStatus) -> Message | None:
    """The message `msgid` for aircraft index i, or None when it is not a telemetry message."""
    t_ms = tel.time_boot_ms & 0xFFFFFFFF
    if msgid == M.MAVLINK_MSG_ID_HEARTBEAT:
        enc = st.encoding
        return M.MAVLink_heartbeat_message(
            M.MAV_TYPE_FIXED_WING,
            enc.mav_autopilot,
            base_mode(st.mode, st.armed, enc),
            enc.custom_mode(st.mode),
            system_status(st.mode, st.armed),
            3,
        )
    if msgid == M.MAVLINK_MSG_ID_SYS_STATUS:
        return M.MAVLink_sys_status_message(
            SENSORS | CONTROL_SENSORS,
            SENSORS | CONTROL_SENSORS,
            SENSORS | CONTROL_SENSORS,
            0, 12600, -1, -1, 0,
            min(st.rejected_signatures, 65535),
            min(st.foreign_count, 65535),
            min(st.parse_errors, 65535),
            min(st.rejected_setpoints, 65535),
            min(st.rejected_missions, 65535),
            0, 0, 0,
        )  # fmt: skip
    if msgid == M.MAVLINK_MSG_ID_SYSTEM_TIME:
        return M.MAVLink_system_time_message(tel.time_usec, t_ms)
    if msgid == M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
        return global_position_int(t_ms, tel, i)
    if msgid == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
        p = tel.pos_ned_m[i]
        u = tel.vel_ned_mps[i]
        return M.MAVLink_local_position_ned_message(
            t_ms, float(p[0]), float(p[1]), float(p[2]), float(u[0]), float(u[1]), float(u[2])
        )
    if msgid == M.MAVLINK_MSG_ID_ATTITUDE:
        return M.MAVLink_attitude_message(
            t_ms, float(tel.roll_rad[i]), float(tel.pitch_rad[i]), float(tel.yaw_rad[i]),
            float(tel.rollspeed_rps[i]), float(tel.pitchspeed_rps[i]),
            float(tel.yawspeed_rps[i]),
        )  # fmt: skip
    if msgid == M.MAVLINK_MSG_ID_VFR_HUD:
        return M.MAVLink_vfr_hud_message(
            float(tel.airspeed_mps[i]), float(tel.groundspeed_mps[i]), int(tel.heading_deg[i]),
            int(tel.throttle_pct[i]), float(tel.alt_msl_m[i]), float(tel.climb_mps[i]),
        )  # fmt: skip
    if msgid == M.MAVLINK_MSG_ID_GPS_RAW_INT:
        return M.MAVLink_gps_raw_int_message(
            tel.time_usec, M.GPS_FIX_TYPE_3D_FIX, int(tel.lat_e7[i]), int(tel.lon_e7[i]),
            int(tel.alt_msl_mm[i]), 80, 120, _u16(round(tel.groundspeed_mps[i] * 100.0)),
            int(tel.cog_cdeg[i]), 12,
        )  # fmt: skip
    if msgid == M.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT:
        return M.MAVLink_nav_controller_output_message(
            float(tel.nav_roll_deg[i]), float(tel.nav_pitch_deg[i]),
            int(tel.nav_bearing_deg[i]), int(tel.nav_bearing_deg[i]), 0, 0.0,
            float(tel.aspd_error_mps[i]), 0.0,
        )  # fmt: skip
    if msgid == M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW:
        s = tel.servo_us[i]
        time_usec = (tel.time_boot_ms * 1000) & 0xFFFFFFFF  # uint32 field: wraps after 71 min
        return M.MAVLink_servo_output_raw_message(
            time_usec, 0, int(s[0]), int(s[1]), int(s[2]), 0, 0, 0, 0, 0
        )
    if msgid == M.MAVLINK_MSG_ID_BATTERY_STATUS:
        return M.MAVLink_battery_status_message(
            0, M.MAV_BATTERY_FUNCTION_ALL, M.MAV_BATTERY_TYPE_LIPO, 32767,
            [12600] + [65535] * 9, -1, -1, int(min(tel.energy_hj[i], 2**31 - 1)), -1,
            0, 0, [0, 0, 0, 0], 0, 0,
        )  # fmt: skip
    if msgid == M.MAVLINK_MSG_ID_HOME_POSITION:
        return M.MAVLink_home_position_message(
            tel.home_lat_e7, tel.home_lon_e7, tel.home_alt_mm, 0.0, 0.0, 0.0,
            [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, tel.time_usec,
        )  # fmt: skip
    if msgid == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
        version = PX4_FLIGHT_SW_VERSION if st.encoding.px4 else GENERIC_FLIGHT_SW_VERSION
        # uid: the sysid, so every vehicle of the fleet reports a distinct one
        return M.MAVLink_autopilot_version_message(
            CAPABILITIES, version, 0, 0, 0,
            [0] * 8, [0] * 8, [0] * 8, 0, 0, st.sysid, [0] * 18,
        )  # fmt: skip
    return None


# The streamed messages whose payloads fleet_payloads() builds from the arrays; the others
# (HEARTBEAT, SYS_STATUS, MISSION_CURRENT, ...) need per-vehicle state and go through build().
VECTOR_STREAMED = (
    M.MAVLINK_MSG_ID_SYSTEM_TIME, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_VFR_HUD,
    M.MAVLINK_MSG_ID_GPS_RAW_INT, M.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT,
    M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, M.MAVLINK_MSG_ID_BATTERY_STATUS,
)  # fmt: skip


def fleet_payloads(msgid: int, tel: FleetTelemetry, idx: IntArray, out: StructArray) -> None:
    """Fill ``out`` (a zeroed payload array of msgid's wire layout, one row per aircraft of
    ``idx``) with what build() gives those aircraft: the same fields, as one array operation
    per field. Only for VECTOR_STREAMED; fields build() leaves at 0 stay 0."""
    t_ms = tel.time_boot_ms & 0xFFFFFFFF
    if msgid == M.MAVLINK_MSG_ID_SYSTEM_TIME:
        out["time_unix_usec"] = tel.time_usec
        out["time_boot_ms"] = t_ms
    elif msgid == M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
        position_payloads(t_ms, tel, idx, out)
    elif msgid == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
        p = tel.pos_ned_m[idx]
        u = tel.vel_ned_mps[idx]
        out["time_boot_ms"] = t_ms
        for k, (a, b) in enumerate((("x", "vx"), ("y", "vy"), ("z", "vz"))):
            out[a] = p[:, k]
            out[b] = u[:, k]
    elif msgid == M.MAVLINK_MSG_ID_ATTITUDE:
        out["time_boot_ms"] = t_ms
        out["roll"] = tel.roll_rad[idx]
        out["pitch"] = tel.pitch_rad[idx]
        out["yaw"] = tel.yaw_rad[idx]
        out["rollspeed"] = tel.rollspeed_rps[idx]
        out["pitchspeed"] = tel.pitchspeed_rps[idx]
        out["yawspeed"] = tel.yawspeed_rps[idx]
    elif msgid == M.MAVLINK_MSG_ID_VFR_HUD:
        out["airspeed"] = tel.airspeed_mps[idx]
        out["groundspeed"] = tel.groundspeed_mps[idx]
        out["heading"] = tel.heading_deg[idx]
        out["throttle"] = tel.throttle_pct[idx]
        out["alt"] = tel.alt_msl_m[idx]
        out["climb"] = tel.climb_mps[idx]
    elif msgid == M.MAVLINK_MSG_ID_GPS_RAW_INT:
        out["time_usec"] = tel.time_usec
        out["fix_type"] = M.GPS_FIX_TYPE_3D_FIX
        out["lat"] = tel.lat_e7[idx]
        out["lon"] = tel.lon_e7[idx]
        out["alt"] = tel.alt_msl_mm[idx]
        out["eph"] = 80
        out["epv"] = 120
        # build()'s _u16(round(x)): numpy rounds half to even, as round() does
        out["vel"] = np.clip(np.round(tel.groundspeed_mps[idx] * 100.0), 0, 65535)
        out["cog"] = tel.cog_cdeg[idx]
        out["satellites_visible"] = 12
    elif msgid == M.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT:
        out["nav_roll"] = tel.nav_roll_deg[idx]
        out["nav_pitch"] = tel.nav_pitch_deg[idx]
        out["nav_bearing"] = tel.nav_bearing_deg[idx]
        out["target_bearing"] = tel.nav_bearing_deg[idx]
        out["aspd_error"] = tel.aspd_error_mps[idx]
    elif msgid == M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW:
        s = tel.servo_us[idx]
        out["time_usec"] = (tel.time_boot_ms * 1000) & 0xFFFFFFFF
        out["servo1_raw"] = s[:, 0]
        out["servo2_raw"] = s[:, 1]
        out["servo3_raw"] = s[:, 2]
    elif msgid == M.MAVLINK_MSG_ID_BATTERY_STATUS:
        out["battery_function"] = M.MAV_BATTERY_FUNCTION_ALL
        out["type"] = M.MAV_BATTERY_TYPE_LIPO
        out["temperature"] = 32767
        out["voltages"] = [12600] + [65535] * 9
        out["current_battery"] = -1
        out["current_consumed"] = -1
        out["energy_consumed"] = np.minimum(tel.energy_hj[idx], 2**31 - 1)
        out["battery_remaining"] = -1
    else:
        raise ValueError(f"no fleet payload for message {msgid}")


def position_payloads(time_boot_ms: int, f: HasPositionFields, idx: IntArray,
                      out: StructArray) -> None:
    """GLOBAL_POSITION_INT payloads of aircraft idx: global_position_int()'s fields."""
    v = f.vel_cms[idx]
    out["time_boot_ms"] = time_boot_ms
    out["lat"] = f.lat_e7[idx]
    out["lon"] = f.lon_e7[idx]
    out["alt"] = f.alt_msl_mm[idx]
    out["relative_alt"] = f.rel_alt_mm[idx]
    out["vx"] = v[:, 0]
    out["vy"] = v[:, 1]
    out["vz"] = v[:, 2]
    out["hdg"] = f.hdg_cdeg[idx]


def build_adsb(intr: IntruderTelemetry, k: int) -> Message:
    flags = (
        M.ADSB_FLAGS_VALID_COORDS
        | M.ADSB_FLAGS_VALID_ALTITUDE
        | M.ADSB_FLAGS_VALID_HEADING
        | M.ADSB_FLAGS_VALID_VELOCITY
        | M.ADSB_FLAGS_VALID_CALLSIGN
        | M.ADSB_FLAGS_SIMULATED
    )
    return M.MAVLink_adsb_vehicle_message(
        int(intr.icao[k]), int(intr.lat_e7[k]), int(intr.lon_e7[k]),
        M.ADSB_ALTITUDE_TYPE_GEOMETRIC, int(intr.alt_mm[k]), int(intr.heading_cdeg[k]),
        int(intr.hor_velocity_cms[k]), int(intr.ver_velocity_cms[k]), intr.callsign[k],
        M.ADSB_EMITTER_TYPE_UAV, 0, flags, 0,
    )  # fmt: skip


def wrap_deg_int(rad: FloatArray, scale: float = 1.0) -> IntArray:
    """Angles to non-negative integer degrees (times scale), in [0, 360 * scale)."""
    full = round(360.0 * scale)
    out: IntArray = np.mod(np.round(np.degrees(np.mod(rad, 2.0 * math.pi)) * scale), full)
    return out.astype(np.int64)
