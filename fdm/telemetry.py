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
        (the streamed messages' fields are one table, _FIELDS: build() reads it for one
        aircraft, fleet_payloads() and position_payloads() for many)
    position_fields(lat_deg, lon_deg, alt_msl_m, rel_alt_m, vel_ned_mps, heading_rad)
        -> PositionFields                # the one unit conversion of GLOBAL_POSITION_INT
    position_fields_kernel, wrap_deg_element, RAD2DEG   # its compiled parts, for other
                                         # kernels (FleetCore.snapshot's)
    global_position_int(time_boot_ms, fields, i)   # the one GLOBAL_POSITION_INT builder
    VehicleStatus(mode, armed, errors...)   # the non-array part a HEARTBEAT / SYS_STATUS needs
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, TypeAlias

import numpy as np
import numpy.typing as npt
from pymavlink.dialects.v20 import common as mavlink2

from scenarios.kernels import clip_keep, jit
from scenarios.links import MODE_FAILSAFE
from scenarios.modes import ENCODINGS, Encoding

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]
_TWO_PI = 2.0 * math.pi
RAD2DEG = 180.0 / math.pi  # np.degrees' factor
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
    """GLOBAL_POSITION_INT's unit conversion over aircraft, one compiled pass: round(lat and
    lon x 1e7, altitudes x 1e3, velocity x 100 clamped to int16), the heading as
    ``wrap_deg_int(heading, 100)``; numpy's rounding (half to even) and bits
    (tests/fdm/test_wire.py)."""
    n = len(lat_deg)
    ints = np.empty((4, n), dtype=np.int64)
    vel_cms = np.empty((n, 3), dtype=np.int64)
    hdg = np.empty(n, dtype=np.int64)
    position_fields_kernel(lat_deg, lon_deg, alt_msl_m, rel_alt_m,
                           np.asarray(vel_ned_mps, dtype=np.float64).reshape(n, 3),
                           heading_rad, ints, vel_cms, hdg)
    return PositionFields(lat_e7=ints[0], lon_e7=ints[1], alt_msl_mm=ints[2],
                          rel_alt_mm=ints[3], vel_cms=vel_cms, hdg_cdeg=hdg)


@jit
def position_fields_kernel(lat: FloatArray, lon: FloatArray, alt: FloatArray,
                           rel_alt: FloatArray, vel: FloatArray, heading: FloatArray,
                           ints: IntArray, vel_cms: IntArray, hdg: IntArray) -> None:
    for i in range(lat.shape[0]):
        ints[0, i] = int(np.rint(lat[i] * 1e7))
        ints[1, i] = int(np.rint(lon[i] * 1e7))
        ints[2, i] = int(np.rint(alt[i] * 1e3))
        ints[3, i] = int(np.rint(rel_alt[i] * 1e3))
        for a in range(3):
            vel_cms[i, a] = int(clip_keep(np.rint(vel[i, a] * 100.0), -32768.0, 32767.0))
        hdg[i] = int(wrap_deg_element(heading[i], 100.0, 36000.0))


def global_position_int(time_boot_ms: int, f: HasPositionFields, i: int) -> Message:
    """GLOBAL_POSITION_INT of aircraft i: streamed on the links and relayed by the radio."""
    return _message(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, f, i, time_boot_ms)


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
    if msgid in _FIELDS:
        return _message(msgid, tel, i, t_ms)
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


# Each streamed message's fields, once, for build() (one aircraft, i an int) and for
# fleet_payloads() (i an index array): name -> value of (telemetry, i, time_boot_ms as
# uint32). Fields not listed are 0. An expression gives numpy's value for an int i and the
# same values, elementwise, for an array: build() makes Python numbers of them (int fields
# truncate as numpy's cast into the payload array does; numpy rounds half to even, as
# round() does), so the per-vehicle and the column-wise frames are the same bytes
# (tests/fdm/test_wire.py).
_Field = tuple[str, Callable[[Any, Any, int], Any]]
_POSITION: tuple[_Field, ...] = (
    ("time_boot_ms", lambda f, i, t: t),
    ("lat", lambda f, i, t: f.lat_e7[i]),
    ("lon", lambda f, i, t: f.lon_e7[i]),
    ("alt", lambda f, i, t: f.alt_msl_mm[i]),
    ("relative_alt", lambda f, i, t: f.rel_alt_mm[i]),
    ("vx", lambda f, i, t: f.vel_cms[i, 0]),
    ("vy", lambda f, i, t: f.vel_cms[i, 1]),
    ("vz", lambda f, i, t: f.vel_cms[i, 2]),
    ("hdg", lambda f, i, t: f.hdg_cdeg[i]),
)
_FIELDS: dict[int, tuple[_Field, ...]] = {
    M.MAVLINK_MSG_ID_SYSTEM_TIME: (
        ("time_unix_usec", lambda f, i, t: f.time_usec),
        ("time_boot_ms", lambda f, i, t: t),
    ),
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: _POSITION,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: (
        ("time_boot_ms", lambda f, i, t: t),
        ("x", lambda f, i, t: f.pos_ned_m[i, 0]),
        ("y", lambda f, i, t: f.pos_ned_m[i, 1]),
        ("z", lambda f, i, t: f.pos_ned_m[i, 2]),
        ("vx", lambda f, i, t: f.vel_ned_mps[i, 0]),
        ("vy", lambda f, i, t: f.vel_ned_mps[i, 1]),
        ("vz", lambda f, i, t: f.vel_ned_mps[i, 2]),
    ),
    M.MAVLINK_MSG_ID_ATTITUDE: (
        ("time_boot_ms", lambda f, i, t: t),
        ("roll", lambda f, i, t: f.roll_rad[i]),
        ("pitch", lambda f, i, t: f.pitch_rad[i]),
        ("yaw", lambda f, i, t: f.yaw_rad[i]),
        ("rollspeed", lambda f, i, t: f.rollspeed_rps[i]),
        ("pitchspeed", lambda f, i, t: f.pitchspeed_rps[i]),
        ("yawspeed", lambda f, i, t: f.yawspeed_rps[i]),
    ),
    M.MAVLINK_MSG_ID_VFR_HUD: (
        ("airspeed", lambda f, i, t: f.airspeed_mps[i]),
        ("groundspeed", lambda f, i, t: f.groundspeed_mps[i]),
        ("heading", lambda f, i, t: f.heading_deg[i]),
        ("throttle", lambda f, i, t: f.throttle_pct[i]),
        ("alt", lambda f, i, t: f.alt_msl_m[i]),
        ("climb", lambda f, i, t: f.climb_mps[i]),
    ),
    M.MAVLINK_MSG_ID_GPS_RAW_INT: (
        ("time_usec", lambda f, i, t: f.time_usec),
        ("fix_type", lambda f, i, t: M.GPS_FIX_TYPE_3D_FIX),
        ("lat", lambda f, i, t: f.lat_e7[i]),
        ("lon", lambda f, i, t: f.lon_e7[i]),
        ("alt", lambda f, i, t: f.alt_msl_mm[i]),
        ("eph", lambda f, i, t: 80),
        ("epv", lambda f, i, t: 120),
        ("vel", lambda f, i, t: np.clip(np.round(f.groundspeed_mps[i] * 100.0), 0, 65535)),
        ("cog", lambda f, i, t: f.cog_cdeg[i]),
        ("satellites_visible", lambda f, i, t: 12),
    ),
    M.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT: (
        ("nav_roll", lambda f, i, t: f.nav_roll_deg[i]),
        ("nav_pitch", lambda f, i, t: f.nav_pitch_deg[i]),
        ("nav_bearing", lambda f, i, t: f.nav_bearing_deg[i]),
        ("target_bearing", lambda f, i, t: f.nav_bearing_deg[i]),
        ("aspd_error", lambda f, i, t: f.aspd_error_mps[i]),
    ),
    M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: (
        # uint32 field: wraps after 71 min
        ("time_usec", lambda f, i, t: (f.time_boot_ms * 1000) & 0xFFFFFFFF),
        ("servo1_raw", lambda f, i, t: f.servo_us[i, 0]),
        ("servo2_raw", lambda f, i, t: f.servo_us[i, 1]),
        ("servo3_raw", lambda f, i, t: f.servo_us[i, 2]),
    ),
    M.MAVLINK_MSG_ID_BATTERY_STATUS: (
        ("battery_function", lambda f, i, t: M.MAV_BATTERY_FUNCTION_ALL),
        ("type", lambda f, i, t: M.MAV_BATTERY_TYPE_LIPO),
        ("temperature", lambda f, i, t: 32767),
        ("voltages", lambda f, i, t: [12600] + [65535] * 9),
        ("current_battery", lambda f, i, t: -1),
        ("current_consumed", lambda f, i, t: -1),
        ("energy_consumed", lambda f, i, t: np.minimum(f.energy_hj[i], 2**31 - 1)),
        ("battery_remaining", lambda f, i, t: -1),
    ),
}
# The streamed messages whose payloads fleet_payloads() builds from the arrays; the others
# (HEARTBEAT, SYS_STATUS, MISSION_CURRENT, ...) need per-vehicle state and go through build().
VECTOR_STREAMED = tuple(_FIELDS)


def _python(value: Any, fieldtype: str, length: int) -> Any:
    """A table value as the pymavlink constructor takes it."""
    if length:
        return [int(v) for v in value]
    return float(value) if fieldtype in ("float", "double") else int(value)


@functools.cache
def _layout(msgid: int) -> tuple[Any, tuple[tuple[str, str, int], ...]]:
    """msgid's pymavlink class and its constructor's fields: (name, type, array length)."""
    cls = M.mavlink_map[msgid]
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    return cls, tuple((name, ftype, lengths[name])
                      for name, ftype in zip(cls.fieldnames, cls.fieldtypes, strict=True))


def _message(msgid: int, f: Any, i: int, t_ms: int) -> Message:
    """msgid's message of aircraft i from the table (build()'s, and the radio's relay)."""
    cls, layout = _layout(msgid)
    values = {name: fn(f, i, t_ms) for name, fn in _FIELDS[msgid]}
    return cls(*[_python(values[name], ftype, n) if name in values else ([0] * n if n else 0)
                 for name, ftype, n in layout])


def fleet_payloads(msgid: int, tel: FleetTelemetry, idx: IntArray, out: StructArray) -> None:
    """Fill ``out`` (a zeroed payload array of msgid's wire layout, one row per aircraft of
    ``idx``) with what build() gives those aircraft: the same fields, as one array operation
    per field. Only for VECTOR_STREAMED; fields build() leaves at 0 stay 0."""
    fields = _FIELDS.get(msgid)
    if fields is None:
        raise ValueError(f"no fleet payload for message {msgid}")
    t_ms = tel.time_boot_ms & 0xFFFFFFFF
    for name, fn in fields:
        out[name] = fn(tel, idx, t_ms)


def position_payloads(time_boot_ms: int, f: HasPositionFields, idx: IntArray,
                      out: StructArray) -> None:
    """GLOBAL_POSITION_INT payloads of aircraft idx: global_position_int()'s fields."""
    for name, fn in _POSITION:
        out[name] = fn(f, idx, time_boot_ms)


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
    """Angles to non-negative integer degrees (times scale), in [0, 360 * scale): one
    compiled pass of np.mod(np.round(np.degrees(np.mod(rad, 2 pi)) * scale), 360 scale)."""
    a = np.asarray(rad, dtype=np.float64)
    flat = a.reshape(-1)
    out = np.empty(flat.size, dtype=np.int64)
    _wrap_deg_kernel(flat, float(scale), float(round(360.0 * scale)), out)
    return out.reshape(a.shape)


@jit
def wrap_deg_element(rad: float, scale: float, full: float) -> float:
    # numba's float % is CPython's float_rem: fmod, then np.mod's sign fix (scenarios.kernels)
    return float(np.rint(rad % _TWO_PI * RAD2DEG * scale) % full)


@jit
def _wrap_deg_kernel(rad: FloatArray, scale: float, full: float, out: IntArray) -> None:
    for i in range(rad.shape[0]):
        out[i] = int(wrap_deg_element(rad[i], scale, full))
