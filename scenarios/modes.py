"""Flight modes on the wire: how each autopilot convention encodes fsitl's modes.

fsitl's vehicle has five modes (scenarios.links MODE_HOLD / GUIDED / FAILSAFE / MISSION /
RTL).
A HEARTBEAT carries them in the encoding of the autopilot it names, and a mode request
(MAV_CMD_DO_SET_MODE, SET_MODE) is read in the vehicle's encoding. Both ends (the fdm's
vehicle, the agent, the ground tools that decode heartbeats) use this one module.

- ``px4`` (MAV_AUTOPILOT_PX4, the default): PX4's px4_custom_mode.h layout, main mode in
  bits 16-23 and sub mode in bits 24-31 of custom_mode. HOLD is AUTO / LOITER, GUIDED is
  OFFBOARD, MISSION is AUTO / MISSION, RTL is AUTO / RTL. A failsafe is PX4's: the vehicle
  leaves OFFBOARD for AUTO / LOITER, and system_status CRITICAL tells the failsafe hold from
  a requested one.
  DO_SET_MODE carries main and sub mode in param2 / param3 (as MAVSDK, MAVProxy and
  QGroundControl send it); SET_MODE carries the whole custom_mode.
- ``generic`` (MAV_AUTOPILOT_GENERIC): fsitl's own numbers, custom_mode 1 / 2 / 3 / 4 / 5.
- ``ardupilot`` (MAV_AUTOPILOT_ARDUPILOTMEGA): ArduPlane's mode numbers (PLANE_MODE: GUIDED 15,
  LOITER 12, AUTO 10, RTL 11; the others, TAKEOFF 13, MANUAL 0, FBWA 5..., are modes fsitl
  does not fly and decode to None, named by ``mode_name``). ArduPlane reports no failsafe
  in the heartbeat: a lapsed attitude target leaves it in GUIDED, flying its guided point,
  so FAILSAFE encodes as GUIDED. DO_SET_MODE carries the mode number in param2.

The vehicle profiles (which of these encodings a vehicle speaks and which setpoints it flies)
are scenarios.autopilots; this module is only the mode numbers.

Either way, a request without MAV_MODE_FLAG_CUSTOM_MODE_ENABLED selects GUIDED when
MAV_MODE_FLAG_GUIDED_ENABLED is set and HOLD otherwise (the generic MAVLink request).

Interface:
    MAV_AUTOPILOT_PX4, MAV_AUTOPILOT_GENERIC, MAV_AUTOPILOT_ARDUPILOTMEGA; PLANE_MODES
    Encoding: .name, .mav_autopilot, .px4, .ardupilot, .custom_mode(mode), .base_flags(mode),
              .parse(base_mode, main_or_custom, sub) -> mode | None (None: no such mode here),
              .request(mode) -> (param1, param2, param3) of a DO_SET_MODE
    ENCODINGS[name]; encoding_of(mav_autopilot) -> Encoding | None
    decode_heartbeat(autopilot, base_mode, custom_mode, system_status) -> mode | None
    mode_name(autopilot, base_mode, custom_mode, system_status) -> str
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

from scenarios.links import (
    MODE_FAILSAFE,
    MODE_GUIDED,
    MODE_HOLD,
    MODE_MISSION,
    MODE_NAMES,
    MODE_RTL,
)

# MAVLink common.xml values, repeated so that decoding a heartbeat needs no pymavlink import
MAV_AUTOPILOT_GENERIC: Final = 0
MAV_AUTOPILOT_ARDUPILOTMEGA: Final = 3
MAV_AUTOPILOT_PX4: Final = 12
FLAG_CUSTOM_MODE_ENABLED: Final = 1
FLAG_GUIDED_ENABLED: Final = 8
FLAG_STABILIZE_ENABLED: Final = 16
FLAG_AUTO_ENABLED: Final = 4
MAV_STATE_CRITICAL: Final = 5

# px4_custom_mode.h
PX4_MAIN_AUTO: Final = 4
PX4_MAIN_OFFBOARD: Final = 6
PX4_SUB_AUTO_LOITER: Final = 3
PX4_SUB_AUTO_MISSION: Final = 4
PX4_SUB_AUTO_RTL: Final = 5

# ArduPlane's PLANE_MODE numbers (ardupilotmega.xml), by name: what a heartbeat is called
PLANE_MODES: Final = {
    0: "MANUAL", 1: "CIRCLE", 2: "STABILIZE", 3: "TRAINING", 4: "ACRO", 5: "FBWA", 6: "FBWB",
    7: "CRUISE", 8: "AUTOTUNE", 10: "AUTO", 11: "RTL", 12: "LOITER", 13: "TAKEOFF",
    14: "AVOID_ADSB", 15: "GUIDED", 16: "INITIALISING", 17: "QSTABILIZE", 18: "QHOVER",
    19: "QLOITER", 20: "QLAND", 21: "QRTL", 22: "QAUTOTUNE", 23: "QACRO", 24: "THERMAL",
    25: "LOITER_ALT_QLAND", 26: "AUTOLAND",
}
PLANE_GUIDED: Final = 15
PLANE_LOITER: Final = 12
PLANE_AUTO: Final = 10
PLANE_RTL: Final = 11
PLANE_TAKEOFF: Final = 13


def px4_custom_mode(main: int, sub: int = 0) -> int:
    return ((sub & 0xFF) << 24) | ((main & 0xFF) << 16)


# fsitl's mode -> PX4 (main, sub); FAILSAFE is PX4's failsafe hold, told apart by CRITICAL
_PX4_MODES: Final = {
    MODE_HOLD: (PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER),
    MODE_GUIDED: (PX4_MAIN_OFFBOARD, 0),
    MODE_MISSION: (PX4_MAIN_AUTO, PX4_SUB_AUTO_MISSION),
    MODE_FAILSAFE: (PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER),
    MODE_RTL: (PX4_MAIN_AUTO, PX4_SUB_AUTO_RTL),
}
_FROM_PX4: Final = {_PX4_MODES[m]: m for m in (MODE_HOLD, MODE_GUIDED, MODE_MISSION, MODE_RTL)}
# fsitl's mode -> ArduPlane's number; FAILSAFE is GUIDED, as ArduPlane reports it (module doc)
_PLANE_MODES: Final = {
    MODE_HOLD: PLANE_LOITER,
    MODE_GUIDED: PLANE_GUIDED,
    MODE_MISSION: PLANE_AUTO,
    MODE_FAILSAFE: PLANE_GUIDED,
    MODE_RTL: PLANE_RTL,
}
_FROM_PLANE: Final = {_PLANE_MODES[m]: m for m in (MODE_HOLD, MODE_GUIDED, MODE_MISSION,
                                                     MODE_RTL)}


@dataclass(frozen=True)
class Encoding:
    name: str
    mav_autopilot: int

    @property
    def px4(self) -> bool:
        return self.mav_autopilot == MAV_AUTOPILOT_PX4

    @property
    def ardupilot(self) -> bool:
        return self.mav_autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA

    def custom_mode(self, mode: int) -> int:
        if self.ardupilot:
            return _PLANE_MODES[mode]
        if not self.px4:
            return mode
        return px4_custom_mode(*_PX4_MODES[mode])

    def base_flags(self, mode: int) -> int:
        """base_mode flags of a mode (arming apart), as the autopilot sets them."""
        flags = FLAG_CUSTOM_MODE_ENABLED | FLAG_STABILIZE_ENABLED
        if self.ardupilot:
            # ArduPlane flags its navigating modes GUIDED | STABILIZE, never AUTO
            return flags | FLAG_GUIDED_ENABLED
        if self.px4:
            # PX4 flags every autonomous mode (hold, offboard, mission) AUTO | GUIDED
            return flags | FLAG_AUTO_ENABLED | FLAG_GUIDED_ENABLED
        if mode in (MODE_GUIDED, MODE_FAILSAFE):
            flags |= FLAG_GUIDED_ENABLED
        if mode in (MODE_MISSION, MODE_RTL):
            flags |= FLAG_AUTO_ENABLED
        return flags

    def parse(self, base_mode: int, custom: int, sub: int = 0) -> int | None:
        """The mode a request names (FAILSAFE included: the caller refuses it), None when
        this vehicle has no such mode. ``custom``: a DO_SET_MODE's param2 (PX4: the main
        mode, param3 the sub mode) or a SET_MODE's whole custom_mode."""
        if not base_mode & FLAG_CUSTOM_MODE_ENABLED:
            return MODE_GUIDED if base_mode & FLAG_GUIDED_ENABLED else MODE_HOLD
        if self.ardupilot:
            return _FROM_PLANE.get(custom)
        if not self.px4:
            return custom if custom in MODE_NAMES else None
        if custom > 0xFF:  # a whole custom_mode (SET_MODE, or a DO_SET_MODE sent that way)
            custom, sub = (custom >> 16) & 0xFF, (custom >> 24) & 0xFF
        if custom == PX4_MAIN_OFFBOARD:
            sub = 0  # OFFBOARD has no sub mode: whatever param3 says
        return _FROM_PX4.get((custom, sub))

    def request(self, mode: int) -> tuple[float, float, float]:
        """DO_SET_MODE param1..3 that select ``mode`` on a vehicle of this encoding."""
        if self.ardupilot:
            return (float(FLAG_CUSTOM_MODE_ENABLED), float(_PLANE_MODES[mode]), 0.0)
        if not self.px4:
            return (float(self.base_flags(mode)), float(mode), 0.0)
        main, sub = _PX4_MODES[mode]
        return (float(FLAG_CUSTOM_MODE_ENABLED), float(main), float(sub))


ENCODINGS: Final = {
    "px4": Encoding("px4", MAV_AUTOPILOT_PX4),
    "generic": Encoding("generic", MAV_AUTOPILOT_GENERIC),
    "ardupilot": Encoding("ardupilot", MAV_AUTOPILOT_ARDUPILOTMEGA),
}
_BY_ID: Final = {e.mav_autopilot: e for e in ENCODINGS.values()}


def encoding_of(mav_autopilot: int) -> Encoding | None:
    """The encoding a heartbeat's autopilot field names; None for one fsitl does not speak."""
    return _BY_ID.get(mav_autopilot)


def decode_heartbeat(autopilot: int, base_mode: int, custom_mode: int,
                     system_status: int) -> int | None:
    """fsitl's mode of a vehicle's HEARTBEAT, None when it is none of fsitl's modes (another
    autopilot, or a PX4 mode fsitl does not have)."""
    enc = encoding_of(autopilot)
    if enc is None:
        return None
    if enc.ardupilot:
        return _FROM_PLANE.get(custom_mode)
    if not enc.px4:
        return custom_mode if custom_mode in MODE_NAMES else None
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    mode = _FROM_PX4.get((main, 0 if main == PX4_MAIN_OFFBOARD else sub))
    if mode == MODE_HOLD and system_status == MAV_STATE_CRITICAL:
        return MODE_FAILSAFE
    return mode


def mode_name(autopilot: int, base_mode: int, custom_mode: int, system_status: int) -> str:
    mode = decode_heartbeat(autopilot, base_mode, custom_mode, system_status)
    if autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA:  # its own names: GUIDED, TAKEOFF, MANUAL
        return PLANE_MODES.get(custom_mode, f"mode {custom_mode}")
    if mode is None:
        return f"mode {custom_mode:#x}" if autopilot == MAV_AUTOPILOT_PX4 else f"mode {custom_mode}"
    return MODE_NAMES[mode]
