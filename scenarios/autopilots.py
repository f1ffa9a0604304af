"""Vehicle profiles: which autopilot a vehicle is, and what a companion may send it.

A profile is what both ends agree on without importing each other: the fdm's vehicle
(``fsitl fdm --autopilot NAME``) behaves as its profile says, and the agent, reading only
the vehicle's HEARTBEAT and parameters, finds the same profile and flies an output it
accepts. The profiles:

- ``fsitl`` (the default): PX4's identity and mode conventions (scenarios.modes ``px4``),
  and velocity setpoints tracked by the Table 2 loops, as the source article has it. **No
  real fixed-wing autopilot accepts velocity-only setpoints**: ArduPlane ignores them in
  GUIDED, PX4's fixed-wing offboard drops to MODE_OTHER. fsitl's vehicle says it is this
  profile with the read-only parameter FSITL_VEL_SP = 1, which no real autopilot has.
- ``px4``: PX4 fixed-wing OFFBOARD as PX4 v1.14-1.16 has it: attitude + thrust, and
  position setpoints (velocity only as the path's tangent); velocity-only refused.
- ``ardupilot``: ArduPlane 4.x GUIDED: SET_ATTITUDE_TARGET (yaw read as a rudder demand,
  so 0; thrust 0..1 is the throttle, percent / 100), and the guided-slew commands
  MAV_CMD_GUIDED_CHANGE_HEADING / CHANGE_SPEED / CHANGE_ALTITUDE. Velocity-only ignored.
  The pilot hands the vehicle over: a companion never arms it or takes it out of TAKEOFF.
- ``generic``: fsitl's old identity (MAV_AUTOPILOT_GENERIC, modes 1-5), velocity accepted.

Parameters. The agent's controller speaks fsitl's names (ASPD_MIN, LIM_ROLL_DEG, YAW_KP,
...). ``Profile.params`` names what to read from the vehicle, and ``Profile.translate``
turns what was read into fsitl's names; for ArduPlane the gains are derived from its own
parameters (not a second hand-tuned table):
- heading -> bank: ArduPlane's guided heading PID (GUIDED_P / I / D, centidegrees of bank
  per radian of heading error), the loop that flies MAV_CMD_GUIDED_CHANGE_HEADING;
- airspeed -> throttle (attitude output only, ArduPlane's TECS owns it otherwise): the
  throttle range over the airspeed envelope as the proportional gain, integrated over
  TECS_TIME_CONST, about the throttle it flies with at the hand-over (its TRIM_THROTTLE in
  level cruise).

Interface:
    OUTPUTS; PROFILES[name]; DEFAULT_PROFILE; profile_names(); VEL_SP_PARAM; CDEG_PER_RAD
    Profile: .name, .encoding, .outputs, .accepts(output), .params, .translate(raw),
             .pilot_hands_over, .yaw_is_rudder, .air_relative, .default_output, .refusal(output)
    identify(mav_autopilot, vel_sp) -> Profile | None   # what the agent reads of a vehicle
    add_autopilot_argument(parser)   # --autopilot fsitl|px4|ardupilot|generic
    add_output_argument(parser)      # --output auto|velocity|attitude|guided-slew
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Final

from scenarios.modes import (
    ENCODINGS,
    MAV_AUTOPILOT_ARDUPILOTMEGA,
    MAV_AUTOPILOT_GENERIC,
    MAV_AUTOPILOT_PX4,
    Encoding,
)

OUTPUTS: Final = ("velocity", "attitude", "guided-slew")
AUTO_OUTPUT: Final = "auto"
# a lockstep tick is answered by a setpoint; guided-slew commands hold until changed
GUIDED_SLEW_LOCKSTEP: Final = ("--output guided-slew answers no lockstep tick (its commands "
                               "hold until changed: no setpoint stream): fly it with "
                               "--speedup K or --realtime")
VEL_SP_PARAM: Final = "FSITL_VEL_SP"  # 1 on fsitl's permissive vehicle; no real autopilot has it

# fsitl's own parameter names, as the agent's controller reads them
FSITL_LIMITS: Final = ("ASPD_MIN", "ASPD_MAX", "ASPD_CRUISE", "LIM_ROLL_DEG", "LIM_PTCH_DEG")
FSITL_GAINS: Final = ("SPD_KP", "SPD_KI", "SPD_KD", "YAW_KP", "YAW_KI", "YAW_KD")
FSITL_PARAMS: Final = FSITL_LIMITS + FSITL_GAINS

ARDUPLANE_PARAMS: Final = (
    "AIRSPEED_MIN", "AIRSPEED_MAX", "AIRSPEED_CRUISE", "ROLL_LIMIT_DEG", "PTCH_LIM_MAX_DEG",
    "PTCH_LIM_MIN_DEG", "GUIDED_P", "GUIDED_I", "GUIDED_D", "THR_MAX",
    "THR_MIN", "TECS_TIME_CONST",
)
# ArduPlane's GUIDED_P unit, centidegrees of bank per radian, in radians per radian (the
# fdm serves fsitl's heading gains in it, the agent reads them back with it)
CDEG_PER_RAD: Final = math.radians(0.01)


def _same(raw: Mapping[str, float]) -> dict[str, float]:
    return {name: float(raw[name]) for name in FSITL_PARAMS}


def _from_arduplane(raw: Mapping[str, float]) -> dict[str, float]:
    """ArduPlane's parameters in fsitl's names (module doc: how the gains are derived)."""
    throttle_range = max(float(raw["THR_MAX"]) - float(raw["THR_MIN"]), 1.0) / 100.0
    envelope = max(float(raw["AIRSPEED_MAX"]) - float(raw["AIRSPEED_MIN"]), 1.0)
    spd_kp = throttle_range / envelope
    return {
        "ASPD_MIN": float(raw["AIRSPEED_MIN"]),
        "ASPD_MAX": float(raw["AIRSPEED_MAX"]),
        "ASPD_CRUISE": float(raw["AIRSPEED_CRUISE"]),
        "LIM_ROLL_DEG": float(raw["ROLL_LIMIT_DEG"]),
        # fsitl's limit is symmetric: the tighter of ArduPlane's two
        "LIM_PTCH_DEG": min(float(raw["PTCH_LIM_MAX_DEG"]), -float(raw["PTCH_LIM_MIN_DEG"])),
        "SPD_KP": spd_kp,
        "SPD_KI": spd_kp / max(float(raw["TECS_TIME_CONST"]), 0.1),
        "SPD_KD": 0.0,
        "YAW_KP": float(raw["GUIDED_P"]) * CDEG_PER_RAD,
        "YAW_KI": float(raw["GUIDED_I"]) * CDEG_PER_RAD,
        "YAW_KD": float(raw["GUIDED_D"]) * CDEG_PER_RAD,
    }


@dataclass(frozen=True)
class Profile:
    name: str
    encoding: Encoding
    outputs: tuple[str, ...]  # the setpoint kinds it flies, the agent's choice first
    params: tuple[str, ...]  # what the agent reads of the vehicle
    _translate: Callable[[Mapping[str, float]], dict[str, float]]
    pilot_hands_over: bool = False  # the agent waits for GUIDED, never arms or switches
    yaw_is_rudder: bool = False  # an attitude target's yaw steers the rudder: send 0
    # A real airframe's sensors: the companion's loops fly air-relative, pitch = flight path
    # + the angle of attack flown (agent.attitude) and airspeed / heading = the guidance's
    # ground velocity less the wind it estimates (agent.wind). fsitl's own vehicles keep
    # the published still-air law (issue 25 makes the guidance wind-aware for all).
    air_relative: bool = False

    def accepts(self, output: str) -> bool:
        return output in self.outputs

    @property
    def default_output(self) -> str:
        return self.outputs[0]

    def translate(self, raw: Mapping[str, float]) -> dict[str, float] | None:
        """fsitl's parameters from the vehicle's, None until every one has been read."""
        if any(name not in raw for name in self.params):
            return None
        return self._translate(raw)

    def refusal(self, output: str) -> str:
        """The one line an agent exits with when told to fly an output this vehicle ignores."""
        return (f"--output {output}: a {self.name} vehicle does not fly {output} setpoints; "
                f"it accepts --output {' or '.join(self.outputs)}")


PROFILES: Final = {
    "fsitl": Profile("fsitl", ENCODINGS["px4"], ("velocity", "attitude"), FSITL_PARAMS, _same),
    "px4": Profile("px4", ENCODINGS["px4"], ("attitude",), FSITL_PARAMS, _same),
    "ardupilot": Profile("ardupilot", ENCODINGS["ardupilot"], ("attitude", "guided-slew"),
                         ARDUPLANE_PARAMS, _from_arduplane, pilot_hands_over=True,
                         yaw_is_rudder=True, air_relative=True),
    "generic": Profile("generic", ENCODINGS["generic"], ("velocity", "attitude"), FSITL_PARAMS,
                       _same),
}
DEFAULT_PROFILE: Final = "fsitl"


def profile_names() -> tuple[str, ...]:
    return tuple(PROFILES)


def identify(mav_autopilot: int, vel_sp: float | None) -> Profile | None:
    """The profile of a vehicle from its HEARTBEAT.autopilot and its FSITL_VEL_SP parameter
    (None: not answered, as on every real autopilot). A PX4 heartbeat is fsitl's permissive
    vehicle only when it says so; None for an autopilot fsitl does not speak."""
    if mav_autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA:
        return PROFILES["ardupilot"]
    if mav_autopilot == MAV_AUTOPILOT_GENERIC:
        return PROFILES["generic"]
    if mav_autopilot == MAV_AUTOPILOT_PX4:
        return PROFILES["fsitl" if vel_sp is not None and vel_sp >= 0.5 else "px4"]
    return None


def add_autopilot_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--autopilot", choices=profile_names(), default=DEFAULT_PROFILE,
        help="the vehicles' profile: fsitl (PX4's identity and modes, velocity setpoints "
             "tracked as the article has it; default; no real fixed-wing autopilot accepts "
             "velocity setpoints), px4 (PX4 fixed-wing OFFBOARD: attitude, velocity "
             "refused), ardupilot (ArduPlane GUIDED: attitude and guided-slew) or generic "
             "(fsitl's old identity, modes 1 to 5)")


def add_output_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--output", choices=(AUTO_OUTPUT, *OUTPUTS), default=AUTO_OUTPUT,
        help="what the agent sends: auto (default: what the vehicle accepts, velocity where "
             "it may), velocity (SET_POSITION_TARGET_LOCAL_NED), attitude "
             "(SET_ATTITUDE_TARGET + thrust) or guided-slew (ArduPlane's "
             "MAV_CMD_GUIDED_CHANGE_HEADING / SPEED / ALTITUDE)")
