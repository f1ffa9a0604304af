"""A Route as MAVLink mission items and back: the vocabulary of the mission protocol.

Interface:
    MissionItem(seq, frame, command, current, autocontinue, param1..param4, x, y, z)
    encode(route, home) -> list[MissionItem]          # what a vehicle serves for a Route
    decode(items, home) -> Route                      # raises MissionDecodeError (a ValueError)
    decode_with_seqs(items, home) -> (Route, seqs)    # seqs[k]: the item seq of route point k
    check_item(item)                                  # the per-item part of decode (on arrival)
    item_from_message(msg) -> MissionItem             # MISSION_ITEM_INT or legacy MISSION_ITEM
    to_item_int_message(item, target_system, target_component) -> MISSION_ITEM_INT
    mission_id(items) -> int                          # CRC32 of the items, 0 for none
    mission_current_message(seq, total, state, mission_id) / mission_id_of(msg)
    MissionDecodeError(reason, result, seq)           # result: a MAV_MISSION_RESULT

Conventions (PX4's, since the vehicle is to behave like PX4 SITL):
- Every item is a mission item, seq 0 included: there is no implicit home at seq 0 (that is
  ArduPilot's convention). A QGC WPL file saved from ArduPilot starts with a home line; load
  it without that line, or the home becomes the first waypoint. Home is the scenario's.
- Encoding: waypoint k -> MAV_CMD_NAV_WAYPOINT in MAV_FRAME_GLOBAL_INT, preceded by
  MAV_CMD_DO_CHANGE_SPEED (param1 0 = airspeed, param2 the speed, param3 -1 = throttle
  unchanged) when it has a speed. End: loop -> MAV_CMD_DO_JUMP to seq 0 repeating forever
  (param2 -1; seq 0 so that a speed set for the first waypoint applies again every lap);
  loiter -> MAV_CMD_NAV_LOITER_UNLIM at the last point, param3 = radius (positive:
  clockwise, as the schema says); hold -> nothing after the last waypoint. Non-position items
  use MAV_FRAME_MISSION, as PX4 and QGC write them.
- Geodesy is scenarios.frames (the fdm's GLOBAL_POSITION_INT uses the same): absolute
  altitudes are WGS84 heights, home.alt_m + the local altitude + the tangent plane's drop
  (r^2 / 2R: 1.5 m at 4.4 km), so a vehicle at a waypoint reports the item's lat/lon/alt.
  Relative frames carry the local altitude itself (what GLOBAL_POSITION_INT.relative_alt
  reports), solved for the point whose tangent-plane altitude it is.
- Decoding accepts MAV_FRAME_GLOBAL(_INT) and MAV_FRAME_GLOBAL_RELATIVE_ALT(_INT), from
  MISSION_ITEM_INT or MISSION_ITEM (MAVProxy 1.8.75 `wp load` sends MISSION_ITEM_INT keeping
  the file's frame, e.g. 0 or 3, with lat/lon truncated to 1e-7 deg ints), and ignores the
  `current` and `autocontinue` flags and the waypoint's hold / acceptance / yaw params
  (a fixed wing passes through, the agent steers). DO_CHANGE_SPEED param2 -1 / -2 (no change
  / default) sets nothing; param1 0 (air) and 1 (ground) both set the route speed. A loiter
  whose position differs from the last waypoint's becomes one more point. A LOITER_UNLIM
  radius of 0 means the default (80 m); its sign (direction) is dropped.
- Round trip: decode(encode(r)) equals r to item precision (1e-7 deg ~ 1 cm, float32
  altitude and speed), and encode(decode(items)) == items for items encode made.
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import astuple, dataclass
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from scenarios import frames
from scenarios.frames import HomeLike
from scenarios.route import Route, RouteEnd

Message = Any  # pymavlink is untyped
M = mavlink2

MAX_DISTANCE_M = 100_000.0  # beyond this the local tangent plane is no longer a useful frame
MAX_ALT_M = 100_000.0
DEFAULT_LOITER_RADIUS_M = 80.0
_E7 = 1e7
_LAT_E7_MAX = 900_000_000
_LON_E7_MAX = 1_800_000_000

ABSOLUTE_FRAMES = (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT)
RELATIVE_FRAMES = (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
POSITION_FRAMES = ABSOLUTE_FRAMES + RELATIVE_FRAMES
COMMAND_FRAMES = (*POSITION_FRAMES, M.MAV_FRAME_MISSION)  # frames a non-position item may carry
POSITION_COMMANDS = (M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_UNLIM)
SUPPORTED_COMMANDS = (*POSITION_COMMANDS, M.MAV_CMD_DO_CHANGE_SPEED, M.MAV_CMD_DO_JUMP)
_SPEED_UNCHANGED = (-1.0, -2.0)  # DO_CHANGE_SPEED param2: no change / default
_SPEED_TYPES = (0.0, 1.0)  # airspeed, ground speed


class MissionDecodeError(ValueError):
    """Why a list of items is not a Route; ``result`` is the MAV_MISSION_RESULT to ack."""

    def __init__(self, reason: str, result: int = M.MAV_MISSION_INVALID, seq: int | None = None):
        self.reason = reason
        self.result = result
        self.seq = seq
        super().__init__(reason if seq is None else f"item {seq}: {reason}")


@dataclass(frozen=True)
class MissionItem:
    """The fields of one MISSION_ITEM_INT (x, y: lat / lon in 1e-7 deg; z metres)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float


def _f32(value: float) -> float:
    """The float32 the wire carries, so an item equals itself after a trip over MAVLink."""
    return float(np.float32(value))


def _command_name(command: int) -> str:
    entry = M.enums["MAV_CMD"].get(command)
    return str(entry.name) if entry is not None else f"command {command}"


def _frame_name(frame: int) -> str:
    entry = M.enums["MAV_FRAME"].get(frame)
    return str(entry.name) if entry is not None else f"frame {frame}"


# ----- encoding ------------------------------------------------------------------------------
def encode(route: Route, home: HomeLike) -> list[MissionItem]:
    lla = frames.local_to_geodetic(route.points_m, home)
    items: list[MissionItem] = []

    def add(frame: int, command: int, p: tuple[float, float, float, float],
            x: int = 0, y: int = 0, z: float = 0.0) -> None:
        p1, p2, p3, p4 = (_f32(v) for v in p)
        items.append(MissionItem(len(items), frame, command, 0, 1, p1, p2, p3, p4, x, y, _f32(z)))

    def position(k: int) -> tuple[int, int, float]:
        return round(lla[k, 0] * _E7), round(lla[k, 1] * _E7), float(lla[k, 2])

    for k in range(len(route.points_m)):
        speed = float(route.speeds_mps[k])
        if not math.isnan(speed):
            add(M.MAV_FRAME_MISSION, M.MAV_CMD_DO_CHANGE_SPEED, (0.0, speed, -1.0, 0.0))
        add(M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_NAV_WAYPOINT, (0.0, 0.0, 0.0, 0.0), *position(k))
    if route.end == "loop":
        add(M.MAV_FRAME_MISSION, M.MAV_CMD_DO_JUMP, (0.0, -1.0, 0.0, 0.0))
    elif route.end == "loiter":
        add(M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_NAV_LOITER_UNLIM,
            (0.0, 0.0, route.loiter_radius_m, 0.0), *position(len(route.points_m) - 1))
    return items


# ----- decoding ------------------------------------------------------------------------------
def check_item(item: MissionItem) -> None:
    """The checks one item passes on its own (frame, command, coordinates, params)."""
    seq = item.seq
    if item.command not in SUPPORTED_COMMANDS:
        raise MissionDecodeError(f"unsupported {_command_name(item.command)}",
                                 M.MAV_MISSION_UNSUPPORTED, seq)
    if item.command in POSITION_COMMANDS:
        if item.frame not in POSITION_FRAMES:
            raise MissionDecodeError(f"unsupported {_frame_name(item.frame)}",
                                     M.MAV_MISSION_UNSUPPORTED_FRAME, seq)
        if not -_LAT_E7_MAX <= item.x <= _LAT_E7_MAX:
            raise MissionDecodeError(f"latitude {item.x / _E7} deg out of range",
                                     M.MAV_MISSION_INVALID_PARAM5_X, seq)
        if not -_LON_E7_MAX <= item.y <= _LON_E7_MAX:
            raise MissionDecodeError(f"longitude {item.y / _E7} deg out of range",
                                     M.MAV_MISSION_INVALID_PARAM6_Y, seq)
        if not (math.isfinite(item.z) and abs(item.z) <= MAX_ALT_M):
            raise MissionDecodeError(f"altitude {item.z} m not finite or out of range",
                                     M.MAV_MISSION_INVALID_PARAM7, seq)
    elif item.frame not in COMMAND_FRAMES:
        raise MissionDecodeError(f"unsupported {_frame_name(item.frame)}",
                                 M.MAV_MISSION_UNSUPPORTED_FRAME, seq)
    if item.command == M.MAV_CMD_NAV_LOITER_UNLIM and not math.isfinite(item.param3):
        raise MissionDecodeError("loiter radius (param3) not finite",
                                 M.MAV_MISSION_INVALID_PARAM3, seq)
    if item.command == M.MAV_CMD_DO_CHANGE_SPEED:
        if item.param1 not in _SPEED_TYPES:
            raise MissionDecodeError(f"speed type (param1) {item.param1}: only 0 (air) or 1 "
                                     "(ground)", M.MAV_MISSION_INVALID_PARAM1, seq)
        if item.param2 not in _SPEED_UNCHANGED and not (
            math.isfinite(item.param2) and item.param2 > 0.0
        ):
            raise MissionDecodeError(f"speed (param2) {item.param2} m/s",
                                     M.MAV_MISSION_INVALID_PARAM2, seq)
    if item.command == M.MAV_CMD_DO_JUMP and item.param2 != -1.0:
        raise MissionDecodeError(f"DO_JUMP repeat (param2) {item.param2}: only -1 (forever)",
                                 M.MAV_MISSION_INVALID_PARAM2, seq)


def _local_points(items: list[MissionItem], home: HomeLike) -> np.ndarray[Any, Any]:
    """Local (x, y, alt) of position items, frames.geodetic_to_local for all of them."""
    lat = np.array([it.x for it in items], dtype=np.float64) / _E7
    lon = np.array([it.y for it in items], dtype=np.float64) / _E7
    z = np.array([it.z for it in items], dtype=np.float64)
    relative = np.array([it.frame in RELATIVE_FRAMES for it in items], dtype=bool)
    h = np.where(relative, home.alt_m + z, z)
    local = frames.geodetic_to_local(np.stack([lat, lon, h], axis=-1), home)
    # A relative altitude is the local (tangent-plane) altitude: correct the WGS84 height
    # until the point's local altitude is z. d(local alt)/d(h) ~ 1, so this converges fast.
    for _ in range(3):
        if not relative.any():
            break
        h = np.where(relative, h + (z - local[:, 2]), h)
        local = frames.geodetic_to_local(np.stack([lat, lon, h], axis=-1), home)
    local[relative, 2] = z[relative]
    return local


def decode(items: list[MissionItem], home: HomeLike) -> Route:
    return decode_with_seqs(items, home)[0]


def decode_with_seqs(items: list[MissionItem], home: HomeLike) -> tuple[Route, tuple[int, ...]]:
    """The Route and, per route point, the seq of the item it came from (a NAV_WAYPOINT, or
    the LOITER_UNLIM that added a point): what MISSION_SET_CURRENT names for that point."""
    for k, it in enumerate(items):
        if it.seq != k:
            raise MissionDecodeError(f"seq {it.seq} at position {k}",
                                     M.MAV_MISSION_INVALID_SEQUENCE, it.seq)
        check_item(it)
    positions: list[MissionItem] = []
    speeds: list[float] = []
    end: RouteEnd = "hold"
    radius = DEFAULT_LOITER_RADIUS_M
    pending = math.nan
    first_waypoint_seq: int | None = None
    for k, it in enumerate(items):
        last = k == len(items) - 1
        if it.command == M.MAV_CMD_DO_CHANGE_SPEED:
            if it.param2 not in _SPEED_UNCHANGED:
                pending = it.param2
        elif it.command == M.MAV_CMD_NAV_WAYPOINT:
            if first_waypoint_seq is None:
                first_waypoint_seq = it.seq
            positions.append(it)
            speeds.append(pending)
            pending = math.nan
        elif it.command == M.MAV_CMD_DO_JUMP:
            if not last:
                raise MissionDecodeError("DO_JUMP only as the last item (loop to the start)",
                                         M.MAV_MISSION_UNSUPPORTED, it.seq)
            if first_waypoint_seq is None or not 0 <= it.param1 <= first_waypoint_seq:
                raise MissionDecodeError(f"DO_JUMP target (param1) {it.param1}: only the "
                                         "start of the mission", M.MAV_MISSION_INVALID_PARAM1,
                                         it.seq)
            end = "loop"
        else:  # NAV_LOITER_UNLIM
            if not last:
                raise MissionDecodeError("items after LOITER_UNLIM are never reached",
                                         M.MAV_MISSION_UNSUPPORTED, it.seq)
            end = "loiter"
            radius = abs(it.param3) or DEFAULT_LOITER_RADIUS_M
            prev = positions[-1] if positions else None
            same = prev is not None and (prev.frame, prev.x, prev.y, prev.z) == (
                it.frame, it.x, it.y, it.z)
            if not same or not math.isnan(pending):
                positions.append(it)
                speeds.append(pending)
                pending = math.nan
    if not math.isnan(pending):
        raise MissionDecodeError("DO_CHANGE_SPEED after the last waypoint")
    if len(positions) < 2:
        raise MissionDecodeError(f"{len(positions)} waypoint(s): a route needs at least 2")
    points = _local_points(positions, home)
    far = np.hypot(points[:, 0], points[:, 1]) > MAX_DISTANCE_M
    if far.any():
        k = int(np.flatnonzero(far)[0])
        raise MissionDecodeError(
            f"{math.hypot(points[k, 0], points[k, 1]) / 1000:.0f} km from home, beyond "
            f"{MAX_DISTANCE_M / 1000:.0f} km", M.MAV_MISSION_INVALID_PARAM5_X, positions[k].seq)
    try:
        route = Route(points, np.array(speeds, dtype=np.float64), end, float(radius))
    except ValueError as exc:
        raise MissionDecodeError(str(exc)) from exc
    return route, tuple(it.seq for it in positions)


# ----- messages ------------------------------------------------------------------------------
def item_from_message(msg: Message) -> MissionItem:
    """MISSION_ITEM_INT as is; legacy MISSION_ITEM's float lat / lon scaled to 1e-7 deg."""
    x, y = msg.x, msg.y
    if msg.get_type() == "MISSION_ITEM":
        if int(msg.command) in POSITION_COMMANDS:
            if not math.isfinite(x):
                raise MissionDecodeError("latitude not finite", M.MAV_MISSION_INVALID_PARAM5_X,
                                         int(msg.seq))
            if not math.isfinite(y):
                raise MissionDecodeError("longitude not finite", M.MAV_MISSION_INVALID_PARAM6_Y,
                                         int(msg.seq))
            x, y = round(x * _E7), round(y * _E7)
        else:  # x / y unused by the supported non-position commands
            x, y = 0, 0
    return MissionItem(
        int(msg.seq), int(msg.frame), int(msg.command), int(msg.current), int(msg.autocontinue),
        float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4),
        int(x), int(y), float(msg.z),
    )


def to_item_int_message(item: MissionItem, target_system: int, target_component: int) -> Message:
    return M.MAVLink_mission_item_int_message(
        target_system, target_component, item.seq, item.frame, item.command, item.current,
        item.autocontinue, item.param1, item.param2, item.param3, item.param4, item.x, item.y,
        item.z, M.MAV_MISSION_TYPE_MISSION,
    )


def to_item_message(item: MissionItem, target_system: int, target_component: int) -> Message:
    """Legacy MISSION_ITEM (the answer to MISSION_REQUEST): lat / lon as float degrees."""
    scale = 1.0 / _E7 if item.command in POSITION_COMMANDS else 1.0
    return M.MAVLink_mission_item_message(
        target_system, target_component, item.seq, item.frame, item.command, item.current,
        item.autocontinue, item.param1, item.param2, item.param3, item.param4,
        item.x * scale, item.y * scale, item.z, M.MAV_MISSION_TYPE_MISSION,
    )


_ITEM_STRUCT = struct.Struct("<HBHBBffffiif")


def mission_id(items: list[MissionItem]) -> int:
    """CRC32 of the items as the wire carries them (PX4 uses a CRC32 too); 0 = no mission."""
    if not items:
        return 0
    crc = 0
    for it in items:
        crc = zlib.crc32(_ITEM_STRUCT.pack(*astuple(it)), crc)
    return crc or 1


# MISSION_CURRENT.mission_id (uint32) is a MAVLink extension that pymavlink 2.4.50's common
# dialect lacks. On the wire it follows mission_mode (payload offset 6), then fence_id and
# rally_points_id; extensions leave the CRC extra unchanged, and older parsers (pymavlink
# included) drop the extra bytes, so sending it is safe for every receiver.
_MISSION_ID_OFFSET = 6


class _MissionCurrentWithId(mavlink2.MAVLink_mission_current_message):  # type: ignore[misc]
    def __init__(self, seq: int, total: int, mission_state: int, mission_mode: int,
                 mission_id_: int) -> None:
        super().__init__(seq, total, mission_state, mission_mode)
        self.mission_id = mission_id_

    def pack(self, mav: Any, force_mavlink1: bool = False) -> bytes:
        payload = self.unpacker.pack(self.seq, self.total, self.mission_state,
                                     self.mission_mode) + struct.pack("<III", self.mission_id, 0, 0)
        return bytes(self._pack(mav, self.crc_extra, payload, force_mavlink1=force_mavlink1))


def mission_current_message(seq: int, total: int, state: int, mission_id_: int) -> Message:
    return _MissionCurrentWithId(seq, total, state, 0, mission_id_)


def mission_id_of(msg: Message) -> int | None:
    """MISSION_CURRENT.mission_id, from the field if the dialect has it, else from the raw
    payload; None when the sender did not send it (MAVLink 1, or an older autopilot)."""
    value = getattr(msg, "mission_id", None)
    if value is not None:
        return int(value)
    buf = bytes(msg.get_msgbuf() or b"")
    if len(buf) < 2 or buf[0] != M.PROTOCOL_MARKER_V2:
        return None
    payload = buf[10:10 + buf[1]]
    if len(payload) <= _MISSION_ID_OFFSET:
        # zero (MAVLink 2 strips trailing zeros) or never sent; with no items 0 is right either
        # way (the spec's "no mission"), otherwise we cannot tell
        return 0 if int(msg.total) == 0 else None
    raw = payload[_MISSION_ID_OFFSET:_MISSION_ID_OFFSET + 4].ljust(4, b"\x00")
    return int(struct.unpack("<I", raw)[0])
