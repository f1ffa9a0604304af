"""The fleet's whole behaviour in one in-process object, free of sockets, clocks and MAVLink.

One concern: what the fleet does between two control ticks, vectorized over aircraft. Modes
and arming, the setpoint stream failsafe, setpoints -> inner-loop commands (the hold law in
HOLD / FAILSAFE), the inner loops and PHYSICS_DT_S substeps, the simulated radio's schedule
and the telemetry snapshot. fdm/sim.py wraps it in MAVLink vehicles, sockets and a clock; a
test or a batch engine steps it directly:

    core = FleetCore(scenario)
    tel = core.snapshot()                 # state at core.t_us, MAVLink units
    core.set_mode(i, MODE_GUIDED, "test"); core.set_velocity(i, v_ned_mps)   # or apply([...])
    core.step()                           # failsafe, commands, loops + physics, t += period

Interface:
    FleetControl                          # per-aircraft mode, arming, latest setpoint (arrays)
    VelocityInput(index, v_ned_mps), AttitudeInput(index, q_wxyz, thrust | None),
    ModeInput(index, mode, why), ArmInput(index, armed)      # for apply()
    FleetCore(scenario, gains=None, loss=None, latency_ms=None, seed=None)
        .t_us / .t_s / .time_boot_ms; .n, .sysids, .index_of, .state, .control, .params,
        .loops, .airframe, .radio, .wind_ned_mps, .home, .fs_timeout_s
        .snapshot() -> FleetTelemetry     # also kept as .telemetry (what set_mode reads)
        .set_mode / .set_armed / .set_velocity / .set_attitude / .reject / .apply(inputs)
        .set_velocities(v_ned_mps (k, 3), index=None)  # many aircraft's setpoints at once, as
                                          # set_velocity each (batch stacks, fdm/inbox.py)
        .request_mode(i, mode) -> MAV_RESULT  # a ground station's or agent's request, by rules
        .reposition(i, target_ned_m, radius_m, speed_mps, change_mode) -> MAV_RESULT (go-to)
        .plans[i]: MissionPlan | None     # the mission MISSION flies (set by the MAVLink layer)
        .mission_index(i) -> int | None   # the point MISSION flies to now
    ModeRules, PX4_RULES, GENERIC_RULES   # which mode requests an autopilot convention honours
    PX4_FW_RULES, ARDUPLANE_RULES; AUTOPILOT_RULES[profile]   # fdm --autopilot's rules
    PositionInput(index, pos_ned_m, tangent | None); .set_position(i, pos, tangent)  # px4
    .slew_heading / .slew_speed / .slew_altitude(i, ...)   # ArduPlane's guided-slew targets
    .targets: GuidedTargets               # position and guided-slew targets (re-aimed)
        .events[i]                        # queued (severity, text) of aircraft i
        .eventful                         # indices queued to since the caller last cleared it
        .relay(payloads_by_sysid) -> [(to_sysid, payload)]   # the radio, once per tick
        .intruders_due() -> IntruderTelemetry | None          # ADSB_VEHICLE schedule
        .silent(time_boot_ms) -> indices without an answer for that tick (lockstep)
        .step()
    ALT_HOLD_KP, ALT_HOLD_KD, ALT_HOLD_PITCH_MAX_RAD, ICAO_BASE, ADSB_INTERVAL_US
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any, Final, TypeVar

import numpy as np
import numpy.typing as npt
from pymavlink.dialects.v20 import common as mavlink2

from fdm import streams
from fdm import telemetry as tm
from fdm.airframe import GRAVITY_MPS2, Airframe, airframe_named
from fdm.goto import DEFAULT_LOITER_RADIUS_M, goto_course
from fdm.loops import TABLE2_GAINS, TUNED_GAINS, Commands, InnerLoops, compile_kernels
from fdm.model import (
    A_AILERON,
    A_ELEVATOR,
    X_AIRSPEED,
    X_ENERGY,
    X_FLIGHT_PATH,
    X_HEADING,
    X_ROLL,
    X_THROTTLE,
    Actuators,
    FleetState,
    initial_state,
    pack_actuators,
    pack_state,
    wind_rows,
)
from fdm.params import ParamSpec, ParamTable
from fdm.radio import Radio, radio_edges
from scenarios import Scenario, frames
from scenarios.autopilots import ARDUPLANE_PARAMS, CDEG_PER_RAD, VEL_SP_PARAM
from scenarios.fastnp import clip, hypot
from scenarios.kernels import clip_keep, clip_to_bound, jit, maximum
from scenarios.links import (
    CONTROL_PERIOD_S,
    MODE_FAILSAFE,
    MODE_GUIDED,
    MODE_HOLD,
    MODE_MISSION,
    MODE_NAMES,
    MODE_RTL,
    PHYSICS_DT_S,
    SIM_EPOCH_US,
)

M = mavlink2
FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]
P = TypeVar("P")

# Hold course and altitude: pitch = Kp (h_hold - h) - Kd climb, bounded. Kp V ~ 0.36 1/s at
# cruise: a ~3 s altitude time constant, well below the pitch / flight-path lags' bandwidth.
ALT_HOLD_KP = 0.02  # rad of pitch per m of altitude error
ALT_HOLD_KD = 0.01  # rad of pitch per m/s of climb: damps the flight-path lag
ALT_HOLD_PITCH_MAX_RAD = math.radians(10.0)
ADSB_INTERVAL_US = round(1e6 / tm.ADSB_RATE_HZ)
ICAO_BASE = 0xF00000  # ICAO address of intruder k = ICAO_BASE + k (obstacle index)
# SERVO_OUTPUT_RAW: aileron and elevator [-1, 1] about 1500 us, throttle [0, 1] from 1000 us
_SERVO_MIN = np.array([-1.0, -1.0, 0.0])
_SERVO_CENTRE_US = np.array([1500.0, 1500.0, 1000.0])
_SERVO_HALF_US = np.array([500.0, 500.0, 1000.0])
_LLA_TO_E7_E7_MM = np.array([1e7, 1e7, 1e3])  # degrees, degrees, metres -> MAVLink ints
PERIOD_US = round(CONTROL_PERIOD_S * 1e6)
SUBSTEPS = round(CONTROL_PERIOD_S / PHYSICS_DT_S)
TECS_TIME_CONST_MAX_S = 1000.0  # served when SPD_KI is 0 (no integral)
# Rows of the snapshot kernel's float and integer outputs (FleetTelemetry fields)
_F_REL_ALT, _F_YAWSPEED, _F_GROUND, _F_CLIMB, _F_NAV_ROLL, _F_NAV_PITCH, _F_ASPD_ERROR, \
    _F_ROWS = range(8)
_I_HEADING, _I_COG, _I_THROTTLE, _I_NAV_BEARING, _I_ENERGY, _I_ROWS = range(6)


@jit
def _snapshot_kernel(pos: FloatArray, lla: FloatArray, x: FloatArray, act: FloatArray,
                     wind: FloatArray, last_roll: FloatArray, last_pitch: FloatArray,
                     last_heading: FloatArray, last_airspeed: FloatArray, vel: FloatArray,
                     fl: FloatArray, ints: IntArray, pos_ints: IntArray, vel_cms: IntArray,
                     hdg: IntArray, servo: IntArray) -> None:
    """FleetCore.snapshot's derived fields, aircraft by aircraft, each the numpy formula it
    replaced in that formula's order (tests/fdm/test_core.py): the ground velocity
    (FleetState.velocity_ned_mps), yaw rate g tan(roll) / max(V, 1), np.hypot's ground
    speed, np.degrees, wrap_deg_int's headings, np.clip's servo travel (array bounds: ties
    to the bound) and np.round's integers; then GLOBAL_POSITION_INT's conversion
    (fdm.telemetry.position_fields)."""
    n = x.shape[1]
    for i in range(n):
        v = x[X_AIRSPEED, i]
        heading = x[X_HEADING, i]
        cg = math.cos(x[X_FLIGHT_PATH, i])
        w = wind[i if wind.shape[0] > 1 else 0]
        vel[i, 0] = v * cg * math.cos(heading) + w[0]
        vel[i, 1] = v * cg * math.sin(heading) + w[1]
        vel[i, 2] = -v * math.sin(x[X_FLIGHT_PATH, i]) + w[2]
        fl[_F_REL_ALT, i] = -pos[i, 2]
        fl[_F_YAWSPEED, i] = GRAVITY_MPS2 * math.tan(x[X_ROLL, i]) / maximum(v, 1.0)
        fl[_F_GROUND, i] = math.hypot(vel[i, 0], vel[i, 1])
        fl[_F_CLIMB, i] = -vel[i, 2]
        fl[_F_NAV_ROLL, i] = last_roll[i] * tm.RAD2DEG
        fl[_F_NAV_PITCH, i] = last_pitch[i] * tm.RAD2DEG
        fl[_F_ASPD_ERROR, i] = last_airspeed[i] - v
        ints[_I_HEADING, i] = int(tm.wrap_deg_element(heading, 1.0, 360.0))
        ints[_I_COG, i] = int(tm.wrap_deg_element(math.atan2(vel[i, 1], vel[i, 0]), 100.0,
                                                  36000.0))
        ints[_I_NAV_BEARING, i] = int(tm.wrap_deg_element(last_heading[i], 1.0, 360.0))
        ints[_I_ENERGY, i] = int(np.rint(x[X_ENERGY, i] / 100.0))
        for a in range(3):
            value = act[A_AILERON, i] if a == 0 else (act[A_ELEVATOR, i] if a == 1
                                                      else x[X_THROTTLE, i])
            surface = clip_to_bound(value, _SERVO_MIN[a], 1.0)
            servo[i, a] = int(np.rint(_SERVO_CENTRE_US[a] + _SERVO_HALF_US[a] * surface))
            if a == 2:
                ints[_I_THROTTLE, i] = int(np.rint(surface * 100.0))
    tm.position_fields_kernel(lla[:, 0], lla[:, 1], lla[:, 2], fl[_F_REL_ALT], vel,
                              x[X_HEADING], pos_ints, vel_cms, hdg)


@jit
def _set_velocities_kernel(rows: IntArray, v: FloatArray, air: FloatArray,
                           horizontal: FloatArray, t_s: float, keep: bool,
                           sp_seen_s: FloatArray, kept_v: FloatArray, kept_in_array: BoolArray,
                           sp_time_s: FloatArray, sp_attitude: BoolArray,
                           sp_airspeed_mps: FloatArray, sp_heading_rad: FloatArray,
                           sp_pitch_rad: FloatArray) -> None:
    """FleetCore.set_velocities' writes for rows flown now (GUIDED, finite), row by row:
    set_velocity's bookkeeping and air-relative airspeed, heading (kept below 1e-6 m/s
    horizontal) and pitch."""
    for r in range(rows.shape[0]):
        i = rows[r]
        if keep:
            sp_seen_s[i] = t_s
            kept_v[i, 0], kept_v[i, 1], kept_v[i, 2] = v[r, 0], v[r, 1], v[r, 2]
            kept_in_array[i] = True
        sp_time_s[i] = t_s
        north, east, down = air[r, 0], air[r, 1], air[r, 2]
        sp_attitude[i] = False
        sp_airspeed_mps[i] = math.sqrt(north * north + east * east + down * down)
        if horizontal[r] > 1e-6:  # else no heading: keep the last one, as set_velocity
            sp_heading_rad[i] = math.atan2(east, north)
        sp_pitch_rad[i] = math.atan2(-down, horizontal[r])


@jit
def _lost_kernel(mode: IntArray, sp_time_s: FloatArray, t_s: float, timeout_s: float,
                 out: IntArray) -> int:
    """The aircraft in GUIDED whose setpoint stream is older than timeout_s, into out
    (ascending); how many."""
    k = 0
    for i in range(mode.shape[0]):
        if mode[i] == MODE_GUIDED and t_s - sp_time_s[i] > timeout_s:
            out[k] = i
            k += 1
    return k


@jit
def _commands_kernel(guided: BoolArray, sp_attitude: BoolArray, sp_airspeed: FloatArray,
                     sp_pitch: FloatArray, sp_heading: FloatArray, sp_roll: FloatArray,
                     sp_throttle: FloatArray, hold_alt: FloatArray, hold_heading: FloatArray,
                     hold_airspeed: FloatArray, pos: FloatArray, x: FloatArray,
                     out: FloatArray, attitude: BoolArray) -> None:
    """FleetCore._commands, aircraft by aircraft: GUIDED flies its setpoint, the others
    the hold law (pitch = Kp (h_hold - h) - Kd climb, clipped; the hold heading and speed);
    a NaN setpoint throttle keeps the aircraft's. out rows: airspeed, pitch, heading, roll,
    throttle."""
    for i in range(guided.shape[0]):
        climb = x[X_AIRSPEED, i] * math.sin(x[X_FLIGHT_PATH, i])
        hold_pitch = clip_keep(ALT_HOLD_KP * (hold_alt[i] - -pos[i, 2]) - ALT_HOLD_KD * climb,
                               -ALT_HOLD_PITCH_MAX_RAD, ALT_HOLD_PITCH_MAX_RAD)
        g = guided[i]
        attitude[i] = g and sp_attitude[i]
        out[0, i] = sp_airspeed[i] if g else hold_airspeed[i if hold_airspeed.shape[0] > 1
                                                          else 0]
        out[1, i] = sp_pitch[i] if g else hold_pitch
        out[2, i] = sp_heading[i] if g else hold_heading[i]
        out[3, i] = sp_roll[i] if g else 0.0
        out[4, i] = x[X_THROTTLE, i] if math.isnan(sp_throttle[i]) else sp_throttle[i]


VELOCITY_FLOWN, VELOCITY_REFUSED, VELOCITY_IGNORED = "flown", "refused", "ignored"
PARAMS_FSITL, PARAMS_ARDUPLANE = "fsitl", "arduplane"
_VELOCITY_NOTE = {  # the STATUSTEXT said once per vehicle (at most 50 characters)
    VELOCITY_REFUSED: "Velocity-only setpoint refused: send att or pos",
    VELOCITY_IGNORED: "Velocity-only target ignored: send att or slew",
}
# PX4 position setpoints (FleetCore.set_position): velocity = tangent + gain x cross-track
# error (the correction at most the tangent speed: an intercept at 45 deg or less); without
# a tangent, fly to the point and circle it (the go-to's field) at cruise
POS_CROSS_TRACK_GAIN = 0.1  # m/s per m of cross-track error
POS_ALT_GAIN = 0.3  # m/s of climb per m of altitude error
POS_CLIMB_MAX_MPS = 3.0
POS_MIN_TANGENT_MPS = 0.5  # below this a setpoint's velocity is no tangent


@dataclass(frozen=True)
class ModeRules:
    """What an autopilot convention demands of a mode change (fdm --autopilot).

    offboard_window_s: entering GUIDED needs a setpoint received within this many seconds,
    else the request is TEMPORARILY_REJECTED; setpoints received outside GUIDED are kept
    (not flown, not counted as rejected) and the latest is flown on entry, as PX4 keeps the
    offboard setpoint. None: no condition, setpoints outside GUIDED are rejected.
    failsafe_holds: a lost stream leaves GUIDED for a hold that only a new GUIDED request
    ends (PX4); False: the next setpoint resumes GUIDED by itself.
    velocity: VELOCITY_FLOWN (fsitl, generic: the Table 2 loops track it), VELOCITY_REFUSED
    (PX4 fixed wing: rejected, said once by STATUSTEXT, never kept for OFFBOARD entry) or
    VELOCITY_IGNORED (ArduPlane: counted as rejected, said once, not flown).
    attitude_lapse_s: ArduPlane's GUIDED. An attitude target older than this lapses; GUIDED
    without a live one flies the guided hold (course and altitude as at entry or lapse, or
    the guided-slew targets: GuidedSlew), and there is no setpoint-stream failsafe.
    """

    offboard_window_s: float | None = None
    failsafe_holds: bool = False
    velocity: str = VELOCITY_FLOWN  # what a velocity-only setpoint does (VELOCITY_*)
    positions: bool = False  # position setpoints flown (PositionInput); else velocity only
    attitude_lapse_s: float | None = None  # set: no stream failsafe (ArduPlane GUIDED)
    params: str = PARAMS_FSITL  # the parameter table's names (PARAMS_*)
    vel_sp: float | None = 1.0  # FSITL_VEL_SP's read-only value; None: no such parameter
    # the mode the vehicles start in (in the air): HOLD; ArduPlane's GUIDED, as a pilot hands
    # a real one over after its take-off (gcs_tools/ardupilot.py), so an agent, which never
    # switches an ArduPilot vehicle, flies it from t = 0 as it flies fsitl's own
    start_mode: int = MODE_HOLD


GENERIC_RULES = ModeRules()
PX4_RULES = ModeRules(offboard_window_s=0.5, failsafe_holds=True)
# PX4 fixed-wing OFFBOARD as v1.14-1.16 has it: attitude, and position setpoints (the
# velocity as the path's tangent); a velocity-only one is refused and is no offboard setpoint
PX4_FW_RULES = replace(PX4_RULES, velocity=VELOCITY_REFUSED, positions=True, vel_sp=0.0)
# ArduPlane GUIDED: entered without a setpoint, no stream failsafe (an attitude target lapses
# after 3 s and the vehicle holds course and altitude, still GUIDED), velocity-only targets
# ignored, ArduPlane's parameter names, no FSITL_VEL_SP
ARDUPLANE_RULES = ModeRules(velocity=VELOCITY_IGNORED, attitude_lapse_s=3.0,
                            params=PARAMS_ARDUPLANE, vel_sp=None, start_mode=MODE_GUIDED)
# fdm --autopilot NAME: the rules of each profile of scenarios.autopilots
AUTOPILOT_RULES: Final = {"fsitl": PX4_RULES, "px4": PX4_FW_RULES,
                          "ardupilot": ARDUPLANE_RULES, "generic": GENERIC_RULES}
# MISSION: the next point is taken within this horizontal distance of the current one (PX4's
# fixed-wing acceptance is about the turn radius; the go-to's circle, 80 m, turns onto it)
MISSION_ACCEPT_M = 80.0


@dataclass
class MissionPlan:
    """A mission as the vehicle flies it in MISSION: points in NED, each leg's speed (NaN:
    cruise; speeds_mps[k] is flown from point k on), what follows the last point."""

    points_ned_m: FloatArray  # (K, 3)
    speeds_mps: FloatArray  # (K,)
    loop: bool = False  # else circle the last point (PX4 loiters at a mission's end)
    loiter_radius_m: float = DEFAULT_LOITER_RADIUS_M
    index: int = 0  # the point flown to


@dataclass
class FleetControl:
    """Per-aircraft mode, arming and latest setpoint, as arrays the core reads in one go."""

    mode: IntArray
    armed: BoolArray
    sp_attitude: BoolArray  # latest setpoint was an attitude one
    sp_airspeed_mps: FloatArray
    sp_heading_rad: FloatArray
    sp_pitch_rad: FloatArray
    sp_roll_rad: FloatArray
    sp_throttle: FloatArray  # NaN: thrust ignored, keep the speed loop
    sp_time_s: FloatArray  # sim time of the latest accepted setpoint
    answer_ms: IntArray  # time_boot_ms of the latest setpoint received (lockstep answer)
    hold_heading_rad: FloatArray
    hold_alt_m: FloatArray
    foreign_count: IntArray
    parse_errors: IntArray
    rejected_setpoints: IntArray
    sp_seen_s: FloatArray  # sim time of the latest well-formed setpoint, flown or not
    goto_active: BoolArray  # HOLD flies to (and circles) a point: a go-to (DO_REPOSITION)
    goto_ne_m: FloatArray  # (N, 2) its north / east, local NED
    goto_radius_m: FloatArray  # signed: > 0 clockwise
    goto_speed_mps: FloatArray  # NaN: cruise

    @classmethod
    def create(cls, heading_rad: FloatArray, alt_m: FloatArray, cruise_mps: float,
               start_mode: int = MODE_HOLD) -> FleetControl:
        n = len(heading_rad)

        def zeros() -> IntArray:
            return np.zeros(n, dtype=np.int64)

        return cls(
            mode=np.full(n, start_mode, dtype=np.int64),
            armed=np.ones(n, dtype=bool),
            sp_attitude=np.zeros(n, dtype=bool),
            sp_airspeed_mps=np.full(n, cruise_mps),
            sp_heading_rad=np.array(heading_rad, dtype=np.float64),
            sp_pitch_rad=np.zeros(n),
            sp_roll_rad=np.zeros(n),
            sp_throttle=np.full(n, np.nan),
            sp_time_s=np.zeros(n),
            answer_ms=np.full(n, -1, dtype=np.int64),
            hold_heading_rad=np.array(heading_rad, dtype=np.float64),
            hold_alt_m=np.array(alt_m, dtype=np.float64),
            foreign_count=zeros(),
            parse_errors=zeros(),
            rejected_setpoints=zeros(),
            sp_seen_s=np.full(n, -np.inf),
            goto_active=np.zeros(n, dtype=bool),
            goto_ne_m=np.zeros((n, 2)),
            goto_radius_m=np.full(n, DEFAULT_LOITER_RADIUS_M),
            goto_speed_mps=np.full(n, np.nan),
        )


@dataclass
class GuidedTargets:
    """What some profiles fly in GUIDED and re-aim every period: PX4 position setpoints
    (FleetCore.set_position) and ArduPlane's guided-slew targets (FleetCore.slew_*), which
    hold until changed or until GUIDED is entered again. NaN: none."""

    pos_active: BoolArray  # the latest setpoint is a position one
    pos_ned_m: FloatArray  # (N, 3)
    pos_tangent_ned_mps: FloatArray  # (N, 3); NaN: no tangent, fly to the point and circle it
    heading_rad: FloatArray  # CHANGE_HEADING's target
    heading_cog: BoolArray  # course over ground, not heading
    bank_rad: FloatArray  # its bank limit: atan(accel / g), at most the roll limit
    alt_m: FloatArray  # CHANGE_ALTITUDE's target, local up
    alt_rate_mps: FloatArray  # its slew rate; 0: at once (the hold law's pitch limit)
    airspeed_mps: FloatArray  # CHANGE_SPEED's target
    velocity_said: BoolArray  # the velocity refusal's STATUSTEXT has been said

    @classmethod
    def create(cls, n: int) -> GuidedTargets:
        return cls(np.zeros(n, dtype=bool), np.zeros((n, 3)), np.full((n, 3), np.nan),
                   np.full(n, np.nan), np.zeros(n, dtype=bool), np.zeros(n),
                   np.full(n, np.nan), np.zeros(n), np.full(n, np.nan),
                   np.zeros(n, dtype=bool))

    def clear_slew(self, i: int) -> None:
        self.heading_rad[i] = self.alt_m[i] = self.airspeed_mps[i] = math.nan


@dataclass(frozen=True)
class VelocityInput:
    index: int
    v_ned_mps: tuple[float, float, float]  # ground velocity


@dataclass(frozen=True)
class AttitudeInput:
    index: int
    q_wxyz: tuple[float, float, float, float]
    thrust: float | None  # None: thrust ignored, the speed loop keeps the throttle


@dataclass(frozen=True)
class PositionInput:
    index: int
    pos_ned_m: tuple[float, float, float]
    tangent_ned_mps: tuple[float, float, float] | None  # None: fly to the point, circle it


@dataclass(frozen=True)
class ModeInput:
    index: int
    mode: int
    why: str = "request"


@dataclass(frozen=True)
class ArmInput:
    index: int
    armed: bool


Input = VelocityInput | AttitudeInput | PositionInput | ModeInput | ArmInput
Setpoint = VelocityInput | AttitudeInput | PositionInput


def _read_only(name: str, value: float) -> ParamSpec:
    """A parameter that says what the vehicle is: a PARAM_SET on it is rejected (STATUSTEXT,
    and the PARAM_VALUE of the value in force, as for a value out of bounds)."""

    def get(_i: int) -> float:
        return value

    def put(_i: int, _value: float) -> None:
        raise ValueError("read-only")

    return ParamSpec(name, -math.inf, math.inf, get, put)


class FleetCore:
    """Every aircraft of a scenario: state, loops, control arrays, parameters, radio, time.

    The fleet shares one airframe and one set of loop gains (the loops are vectorized over
    the fleet), so a parameter set on any aircraft applies to every aircraft.
    """

    def __init__(
        self,
        scenario: Scenario,
        gains: str | None = None,
        loss: float | None = None,
        latency_ms: float | None = None,
        seed: int | None = None,
        rules: ModeRules = GENERIC_RULES,
    ) -> None:
        compile_kernels()  # a first compile takes seconds: before any vehicle is on a link
        sc = self.scenario = scenario
        self.rules = rules
        self.sysids: list[int] = list(sc.drone_ids)
        n = self.n = len(self.sysids)
        self.index_of = {s: k for k, s in enumerate(self.sysids)}
        wind = sc.wind.as_array()
        self.wind_ned_mps = np.array([wind[0], wind[1], -wind[2]], dtype=np.float64)
        self.home = sc.home
        self.t_us = 0
        cruise = float(sc.cruise_speed_mps)
        af = airframe_named(sc.vehicle.airframe)
        if af.airspeed_min_mps <= cruise <= af.airspeed_max_mps:
            af = replace(af, airspeed_cruise_mps=cruise)
        gain_set = gains or sc.vehicle.gains
        loop_gains = (TUNED_GAINS if gain_set == "tuned" else TABLE2_GAINS).copy()
        self.loops = InnerLoops(n, loop_gains, af)
        self.fs_timeout_s = 1.0
        start_local = sc.start_positions_m()
        headings = np.array([sc.start_heading_rad(i) for i in self.sysids], dtype=np.float64)
        self.state: FleetState = initial_state(
            frames.local_to_ned(start_local), headings, cruise, af
        )
        self.act = Actuators(np.zeros(n), np.zeros(n), self.state.throttle.copy())
        self.control = FleetControl.create(headings, start_local[:, 2].copy(), cruise,
                                           self.rules.start_mode)
        self.targets = GuidedTargets.create(n)
        # the latest setpoint of each aircraft, replayed on entering GUIDED (ModeRules)
        self._kept: list[Setpoint | None] = [None] * n
        # set_velocities keeps the fleet's setpoints as one array; a row marked here is the
        # kept setpoint of its aircraft instead of _kept[i] (materialised only on a replay)
        self._kept_v = np.zeros((n, 3))
        self._kept_in_array = np.zeros(n, dtype=bool)
        self.plans: list[MissionPlan | None] = [None] * n
        # NAV_CONTROLLER_OUTPUT at t = 0 shows the hold commands, not the loops' zero start.
        self.loops.prime(self.state, self._commands())
        specs = self._param_specs()
        self.params = ParamTable(specs, [p.name for p in specs])
        # the payload is the driver's: MAVLink bytes over UDP, anything in a batch engine
        self.radio: Radio[Any] = Radio(
            radio_edges(sc),
            sc.radio.loss if loss is None else loss,
            (sc.radio.latency_ms if latency_ms is None else latency_ms) / 1000.0,
            sc.seed if seed is None else seed,
        )
        self.events: list[list[tuple[int, str]]] = [[] for _ in range(n)]
        # who queued any: a fleet's consumer visits those, not every aircraft every tick
        self.eventful: set[int] = set()
        # moving obstacles: indices and velocities never change, so build their arrays once
        self._intruders = np.array(
            [k for k, o in enumerate(sc.obstacles) if o.velocity is not None], dtype=np.int64
        )
        self._intruder_vel = np.array(
            [v.as_array() for o in sc.obstacles if (v := o.velocity) is not None]
        ).reshape(-1, 3)
        self._intruder_callsigns = tuple(sc.obstacles[k].id.encode()[:8] for k in self._intruders)
        self._next_adsb_us = 0
        self.telemetry = self.snapshot()
        # the step's other kernels loaded from numba's cache now (ms each), not in a first
        # tick: no setpoint, and no stream can be lost with an infinite timeout
        self.set_velocities(np.zeros((0, 3)), np.zeros(0, dtype=np.int64))
        _lost_kernel(self.control.mode, self.control.sp_time_s, 0.0, math.inf,
                     np.empty(n, dtype=np.int64))
        streams.load_kernels()

    # ----- time ---------------------------------------------------------------------------
    @property
    def t_s(self) -> float:
        return self.t_us / 1e6

    @property
    def time_boot_ms(self) -> int:
        return self.t_us // 1000

    @property
    def airframe(self) -> Airframe:
        return self.loops.airframe

    # ----- parameters ---------------------------------------------------------------------
    def _param_specs(self) -> list[ParamSpec]:
        loops = self.loops

        def gain(loop: str, term: str, hi: float) -> ParamSpec:
            name = {"speed": "SPD", "pitch": "PTCH", "yaw": "YAW"}[loop] + "_" + term.upper()

            def get(_i: int) -> float:
                return float(getattr(getattr(loops.gains, loop), term))

            def put(_i: int, value: float) -> None:
                setattr(getattr(loops.gains, loop), term, value)

            return ParamSpec(name, 0.0, hi, get, put)

        def frame(name: str, field: str, lo: float, hi: float, scale: float = 1.0) -> ParamSpec:
            def get(_i: int) -> float:
                return float(getattr(loops.airframe, field)) / scale

            def put(_i: int, value: float) -> None:
                loops.airframe = replace(loops.airframe, **{field: value * scale})

            return ParamSpec(name, lo, hi, get, put)

        def roll(term: str, hi: float) -> ParamSpec:
            def get(_i: int) -> float:
                return float(getattr(loops.gains, term))

            def put(_i: int, value: float) -> None:
                setattr(loops.gains, term, value)

            return ParamSpec(term.upper(), 0.0, hi, get, put)

        def fs_get(_i: int) -> float:
            return self.fs_timeout_s

        def fs_put(_i: int, value: float) -> None:
            self.fs_timeout_s = value

        deg = math.pi / 180.0
        specs = [gain(lp, t, 50.0) for lp in ("speed", "pitch", "yaw") for t in ("kp", "ki", "kd")]
        specs += [roll("roll_kp", 20.0), roll("roll_kd", 5.0)]
        specs += [
            frame("ASPD_MIN", "airspeed_min_mps", 5.0, 60.0),
            frame("ASPD_MAX", "airspeed_max_mps", 5.0, 60.0),
            frame("ASPD_CRUISE", "airspeed_cruise_mps", 5.0, 60.0),
            frame("LIM_ROLL_DEG", "roll_limit_rad", 5.0, 80.0, deg),
            frame("LIM_PTCH_DEG", "pitch_limit_rad", 2.0, 45.0, deg),
            frame("THR_MAX", "throttle_max", 0.05, 1.0),
            ParamSpec("FS_TIMEOUT_S", 0.1, 60.0, fs_get, fs_put),
            frame("COLL_RADIUS_M", "collision_radius_m", 0.05, 50.0),
        ]
        if self.rules.params == PARAMS_ARDUPLANE:
            specs = self._arduplane_specs(specs, frame)
        vel_sp = self.rules.vel_sp
        if vel_sp is not None:
            specs.append(_read_only(VEL_SP_PARAM, vel_sp))
        return specs

    def _arduplane_specs(self, fsitl: list[ParamSpec],
                         frame: Callable[..., ParamSpec]) -> list[ParamSpec]:
        """ArduPlane's names (scenarios.autopilots ARDUPLANE_PARAMS) for the same airframe
        values and gains, in ArduPlane's units, then fsitl's own loop gains that ArduPlane
        has no name for. fsitl's pitch limit is symmetric: either PTCH_LIM sets it. GUIDED_P
        / I / D are the heading -> bank loop's gains in centidegrees of bank per radian
        (what _from_arduplane turns back into YAW_KP / KI / KD); TECS_TIME_CONST is the speed
        loop's integral time SPD_KP / SPD_KI (seconds; setting it sets SPD_KI)."""
        loops = self.loops
        deg = math.pi / 180.0

        def guided(term: str) -> ParamSpec:
            def get(_i: int) -> float:
                return float(getattr(loops.gains.yaw, term)) / CDEG_PER_RAD

            def put(_i: int, value: float) -> None:
                setattr(loops.gains.yaw, term, value * CDEG_PER_RAD)

            return ParamSpec("GUIDED_" + term[1:].upper(), 0.0, 50.0 / CDEG_PER_RAD, get,
                             put)

        def pitch_min_get(_i: int) -> float:
            return -float(loops.airframe.pitch_limit_rad) / deg

        def pitch_min_put(_i: int, value: float) -> None:
            loops.airframe = replace(loops.airframe, pitch_limit_rad=-value * deg)

        def tecs_get(_i: int) -> float:
            speed = loops.gains.speed
            return speed.kp / speed.ki if speed.ki > 0.0 else TECS_TIME_CONST_MAX_S

        def tecs_put(_i: int, value: float) -> None:
            loops.gains.speed.ki = loops.gains.speed.kp / value

        specs = [
            frame("AIRSPEED_MIN", "airspeed_min_mps", 5.0, 60.0),
            frame("AIRSPEED_MAX", "airspeed_max_mps", 5.0, 60.0),
            frame("AIRSPEED_CRUISE", "airspeed_cruise_mps", 5.0, 60.0),
            frame("ROLL_LIMIT_DEG", "roll_limit_rad", 5.0, 80.0, deg),
            frame("PTCH_LIM_MAX_DEG", "pitch_limit_rad", 2.0, 45.0, deg),
            ParamSpec("PTCH_LIM_MIN_DEG", -45.0, -2.0, pitch_min_get, pitch_min_put),
            guided("kp"), guided("ki"), guided("kd"),
            frame("THR_MAX", "throttle_max", 5.0, 100.0, 0.01),
            frame("THR_MIN", "throttle_min", 0.0, 100.0, 0.01),
            ParamSpec("TECS_TIME_CONST", 0.1, TECS_TIME_CONST_MAX_S, tecs_get, tecs_put),
        ]
        assert tuple(p.name for p in specs) == ARDUPLANE_PARAMS
        own = {"SPD_KP", "SPD_KI", "SPD_KD", "PTCH_KP", "PTCH_KI", "PTCH_KD", "ROLL_KP",
               "ROLL_KD", "COLL_RADIUS_M"}
        return specs + [p for p in fsitl if p.name in own]

    # ----- telemetry ----------------------------------------------------------------------
    def snapshot(self) -> tm.FleetTelemetry:
        """Every aircraft's state now, in MAVLink units; kept as ``telemetry`` too."""
        s = self.state
        t_us = self.t_us
        n = self.n
        lla = frames.ned_to_geodetic(s.pos_ned_m, self.home)
        loops = self.loops
        vel = np.empty((n, 3))
        fl = np.empty((_F_ROWS, n))
        ints = np.empty((_I_ROWS, n), dtype=np.int64)
        pos_ints = np.empty((4, n), dtype=np.int64)
        vel_cms = np.empty((n, 3), dtype=np.int64)
        hdg = np.empty(n, dtype=np.int64)
        servo = np.empty((n, 3), dtype=np.int64)
        _snapshot_kernel(
            np.ascontiguousarray(s.pos_ned_m, dtype=np.float64), lla,
            pack_state(s), pack_actuators(self.act, n), wind_rows(self.wind_ned_mps),
            loops.last_roll_cmd_rad, loops.last_pitch_cmd_rad, loops.last_heading_cmd_rad,
            loops.last_airspeed_cmd_mps, vel, fl, ints, pos_ints, vel_cms, hdg, servo)
        home_lla = (self.home.lat_deg, self.home.lon_deg, self.home.alt_m)
        self.telemetry = tm.FleetTelemetry(
            time_boot_ms=t_us // 1000,
            time_usec=SIM_EPOCH_US + t_us,
            lat_deg=lla[:, 0],
            lon_deg=lla[:, 1],
            alt_msl_m=lla[:, 2],
            rel_alt_m=fl[_F_REL_ALT],
            lat_e7=pos_ints[0],
            lon_e7=pos_ints[1],
            alt_msl_mm=pos_ints[2],
            rel_alt_mm=pos_ints[3],
            pos_ned_m=s.pos_ned_m,
            vel_ned_mps=vel,
            vel_cms=vel_cms,
            roll_rad=s.roll_rad,
            pitch_rad=s.pitch_rad,
            yaw_rad=s.heading_rad,
            rollspeed_rps=s.roll_rate_rps,
            pitchspeed_rps=s.pitch_rate_rps,
            yawspeed_rps=fl[_F_YAWSPEED],
            airspeed_mps=s.airspeed_mps,
            groundspeed_mps=fl[_F_GROUND],
            climb_mps=fl[_F_CLIMB],
            heading_deg=ints[_I_HEADING],
            hdg_cdeg=hdg,
            cog_cdeg=ints[_I_COG],
            throttle_pct=ints[_I_THROTTLE],
            nav_roll_deg=fl[_F_NAV_ROLL],
            nav_pitch_deg=fl[_F_NAV_PITCH],
            nav_bearing_deg=ints[_I_NAV_BEARING],
            aspd_error_mps=fl[_F_ASPD_ERROR],
            servo_us=servo,
            energy_hj=ints[_I_ENERGY],
            home_lat_e7=round(home_lla[0] * 1e7),
            home_lon_e7=round(home_lla[1] * 1e7),
            home_alt_mm=round(home_lla[2] * 1e3),
        )
        return self.telemetry

    def intruders_due(self) -> tm.IntruderTelemetry | None:
        """The moving obstacles' state when an ADSB_VEHICLE round is due now, else None."""
        if self._intruders.size == 0 or self.t_us < self._next_adsb_us:
            return None
        self._next_adsb_us = self.t_us + ADSB_INTERVAL_US
        idx = self._intruders
        centers = self.scenario.obstacle_center_at(self.t_s)[idx]
        lla_int = np.round(frames.local_to_geodetic(centers, self.home) * _LLA_TO_E7_E7_MM
                           ).astype(np.int64)
        vel = self._intruder_vel
        return tm.IntruderTelemetry(
            icao=ICAO_BASE + idx,
            callsign=self._intruder_callsigns,
            lat_e7=lla_int[:, 0],
            lon_e7=lla_int[:, 1],
            alt_mm=lla_int[:, 2],
            heading_cdeg=tm.wrap_deg_int(np.arctan2(vel[:, 1], vel[:, 0]), 100.0),
            hor_velocity_cms=np.clip(np.round(np.hypot(vel[:, 0], vel[:, 1]) * 100), 0, 65535)
            .astype(np.int64),
            ver_velocity_cms=np.clip(np.round(vel[:, 2] * 100), -32768, 32767).astype(np.int64),
        )

    def relay(self, payloads_by_sysid: Mapping[int, P]) -> list[tuple[int, P]]:
        """This tick's radio: submit every source's payload, return what is due now."""
        self.radio.submit(self.t_s, payloads_by_sysid)
        return self.radio.due(self.t_s)

    def silent(self, time_boot_ms: int) -> IntArray:
        """Indices of the aircraft whose latest setpoint does not answer tick time_boot_ms."""
        return np.flatnonzero(self.control.answer_ms != time_boot_ms)

    # ----- inputs -------------------------------------------------------------------------
    def event(self, i: int, severity: int, text: str) -> None:
        """Queue a STATUSTEXT of aircraft i (the vehicle layer sends and clears them)."""
        self.events[i].append((severity, text[:50]))
        self.eventful.add(i)

    def set_mode(self, i: int, mode: int, why: str) -> None:
        c = self.control
        old = int(c.mode[i])
        if old == mode:
            return
        tel = self.telemetry
        c.goto_active[i] = False  # a go-to ends with any mode change (reposition sets it after)
        # ArduPlane's GUIDED entry holds too: no target yet, course and altitude held
        arduplane_guided = mode == MODE_GUIDED and self.rules.attitude_lapse_s is not None
        if mode in (MODE_HOLD, MODE_FAILSAFE, MODE_RTL) or arduplane_guided:
            c.hold_heading_rad[i] = tel.yaw_rad[i]
            c.hold_alt_m[i] = -tel.pos_ned_m[i, 2]  # local altitude, up
        if arduplane_guided:  # ... and the guided-slew targets of an earlier GUIDED cleared
            self.targets.clear_slew(i)
            c.sp_attitude[i] = False
        if mode == MODE_GUIDED and old in (MODE_HOLD, MODE_RTL):
            # until the first setpoint arrives, guided keeps the current course and speed
            c.sp_attitude[i] = False
            c.sp_heading_rad[i] = tel.yaw_rad[i]
            c.sp_airspeed_mps[i] = tel.airspeed_mps[i]
            c.sp_pitch_rad[i] = 0.0
            c.sp_time_s[i] = self.t_s
        c.mode[i] = mode
        if mode == MODE_FAILSAFE:
            self.event(i, M.MAV_SEVERITY_CRITICAL, "FAILSAFE on: setpoint stream lost, holding")
        elif old == MODE_FAILSAFE and mode == MODE_GUIDED:
            self.event(i, M.MAV_SEVERITY_NOTICE, "FAILSAFE off: setpoint stream resumed")
        else:
            self.event(i, M.MAV_SEVERITY_INFO, f"Mode {MODE_NAMES[mode]} ({why})")

    def request_mode(self, i: int, mode: int) -> int:
        """A ground station's or agent's mode change, by the rules; the MAV_RESULT that says
        what happened. FAILSAFE cannot be requested. Generic rules: GUIDED during a failsafe
        is already guided (the next setpoint ends the failsafe). PX4 rules: GUIDED needs a
        setpoint within offboard_window_s and flies the latest one at once."""
        c = self.control
        old = int(c.mode[i])
        window = self.rules.offboard_window_s
        if mode == MODE_MISSION:
            return self._start_mission(i)
        if mode == MODE_RTL:
            self._start_return(i)
            return int(M.MAV_RESULT_ACCEPTED)
        if mode not in (MODE_HOLD, MODE_GUIDED):
            return int(M.MAV_RESULT_DENIED)
        if mode == MODE_GUIDED and old == MODE_FAILSAFE and not self.rules.failsafe_holds:
            return int(M.MAV_RESULT_ACCEPTED)
        if mode != MODE_GUIDED or window is None or old == MODE_GUIDED:
            self.set_mode(i, mode, "request")
            return int(M.MAV_RESULT_ACCEPTED)
        kept = self._kept_input(i)
        seen_s = float(c.sp_seen_s[i])
        if kept is None or self.t_s - seen_s > window:
            return int(M.MAV_RESULT_TEMPORARILY_REJECTED)
        self.set_mode(i, mode, "request")
        self._fly(kept)
        c.sp_time_s[i] = seen_s  # the stream's age counts from the setpoint, not the switch
        return int(M.MAV_RESULT_ACCEPTED)

    def _start_mission(self, i: int) -> int:
        """MISSION from the first point of ``plans[i]``; DENIED without a mission."""
        plan = self.plans[i]
        if plan is None or len(plan.points_ned_m) == 0:
            return int(M.MAV_RESULT_DENIED)
        self.set_mode(i, MODE_MISSION, "request")
        plan.index = 0
        self._aim(i, plan)
        return int(M.MAV_RESULT_ACCEPTED)

    def _start_return(self, i: int) -> None:
        """RTL: home (the NED origin) at the altitude flown, then circle it at the default
        loiter radius, cruise speed. (PX4 would first climb to RTL_RETURN_ALT; fsitl flies
        formations at their altitude, and a climb is the pilot's to ask for.)"""
        if int(self.control.mode[i]) == MODE_RTL:
            return
        self.set_mode(i, MODE_RTL, "request")
        c = self.control
        c.goto_active[i] = True
        c.goto_ne_m[i] = 0.0
        c.goto_radius_m[i] = DEFAULT_LOITER_RADIUS_M
        c.goto_speed_mps[i] = math.nan

    def _aim(self, i: int, plan: MissionPlan) -> None:
        """MISSION steers with the go-to's law, to the plan's current point."""
        c = self.control
        k = plan.index
        last = k == len(plan.points_ned_m) - 1 and not plan.loop
        c.goto_active[i] = True
        c.goto_ne_m[i] = plan.points_ned_m[k, :2]
        c.hold_alt_m[i] = -plan.points_ned_m[k, 2]
        # a point passed on the way: a small circle, so the field points at it until taken
        c.goto_radius_m[i] = plan.loiter_radius_m if last else MISSION_ACCEPT_M / 4
        c.goto_speed_mps[i] = plan.speeds_mps[k - 1] if k > 0 else math.nan

    def mission_index(self, i: int) -> int | None:
        plan = self.plans[i]
        if int(self.control.mode[i]) != MODE_MISSION or plan is None:
            return None
        return plan.index

    def _advance_missions(self) -> None:
        for k in np.flatnonzero(self.control.mode == MODE_MISSION):
            i = int(k)
            plan = self.plans[i]
            if plan is None:
                continue
            n = len(plan.points_ned_m)
            if plan.index == n - 1 and not plan.loop:
                continue  # circling the last point
            d = float(np.hypot(*(self.state.pos_ned_m[i, :2] - plan.points_ned_m[plan.index, :2])))
            if d < MISSION_ACCEPT_M:
                plan.index = (plan.index + 1) % n
                self._aim(i, plan)

    def _fly(self, inp: Setpoint) -> None:
        if isinstance(inp, VelocityInput):
            self.set_velocity(inp.index, inp.v_ned_mps)
        elif isinstance(inp, PositionInput):
            self.set_position(inp.index, inp.pos_ned_m, inp.tangent_ned_mps)
        else:
            self.set_attitude(inp.index, inp.q_wxyz, inp.thrust)

    def reposition(self, i: int, target_ned_m: npt.ArrayLike, radius_m: float,
                   speed_mps: float | None, change_mode: bool) -> int:
        """Fly to a point and circle it (radius > 0 clockwise), in HOLD: the go-to of
        MAV_CMD_DO_REPOSITION. Outside HOLD it needs ``change_mode`` (the command's
        MAV_DO_REPOSITION_FLAGS_CHANGE_MODE), else DENIED: never accepted without effect."""
        c = self.control
        target = np.array(target_ned_m, dtype=np.float64)
        if target.shape != (3,) or not np.isfinite(target).all() or not math.isfinite(radius_m):
            return int(M.MAV_RESULT_DENIED)
        if int(c.mode[i]) != MODE_HOLD:
            if not change_mode:
                return int(M.MAV_RESULT_DENIED)
            self.set_mode(i, MODE_HOLD, "reposition")
        c.goto_active[i] = True
        c.goto_ne_m[i] = target[:2]
        c.hold_alt_m[i] = -target[2]
        c.goto_radius_m[i] = radius_m
        c.goto_speed_mps[i] = math.nan if speed_mps is None else speed_mps
        pos = self.telemetry.pos_ned_m[i]
        self.event(i, M.MAV_SEVERITY_INFO,
                   f"Reposition: {math.hypot(*(target[:2] - pos[:2])):.0f} m away")
        return int(M.MAV_RESULT_ACCEPTED)

    def set_armed(self, i: int, armed: bool) -> None:
        c = self.control
        if bool(c.armed[i]) != armed:
            c.armed[i] = armed
            self.event(i, M.MAV_SEVERITY_NOTICE, "Armed" if armed else "Disarmed: throttle cut")

    def reject(self, i: int) -> None:
        self.control.rejected_setpoints[i] += 1

    def _accept(self, i: int, inp: Setpoint) -> bool:
        """Whether a well-formed setpoint is flown now (see ModeRules for the others)."""
        c = self.control
        mode = int(c.mode[i])
        keep = self.rules.offboard_window_s is not None
        if keep:
            c.sp_seen_s[i] = self.t_s
            self._kept[i] = inp
            self._kept_in_array[i] = False
        if mode == MODE_GUIDED or (mode == MODE_FAILSAFE and not self.rules.failsafe_holds):
            c.sp_time_s[i] = self.t_s
            if mode == MODE_FAILSAFE:
                self.set_mode(i, MODE_GUIDED, "stream resumed")
            return True
        if not keep:
            self.reject(i)
        return False

    def set_velocity(self, i: int, v_ned_mps: Sequence[float]) -> bool:
        """A ground-velocity setpoint: flown as airspeed, heading and pitch (air-relative)."""
        v = np.array(v_ned_mps, dtype=np.float64)
        if not np.isfinite(v).all():
            self.reject(i)
            return False
        if self.rules.velocity != VELOCITY_FLOWN:
            self._refuse_velocity(i)
            return False
        if not self._accept(i, VelocityInput(i, (float(v[0]), float(v[1]), float(v[2])))):
            return False
        self._steer(i, v)
        return True

    def _refuse_velocity(self, i: int) -> None:
        """A velocity-only setpoint on a vehicle that does not fly them (ModeRules.velocity):
        counted as rejected, said once; never the setpoint OFFBOARD entry needs."""
        self.reject(i)
        if not self.targets.velocity_said[i]:
            self.targets.velocity_said[i] = True
            self.event(i, M.MAV_SEVERITY_WARNING, _VELOCITY_NOTE[self.rules.velocity])

    def _steer(self, i: int, v: FloatArray) -> None:
        """Fly ground velocity v (NED) as airspeed, heading and pitch (air-relative)."""
        air = v - self.wind_ned_mps  # the loops track airspeed: make it air-relative
        c = self.control
        horizontal = math.hypot(air[0], air[1])
        c.sp_attitude[i] = False
        c.sp_airspeed_mps[i] = float(np.linalg.norm(air))
        if horizontal > 1e-6:
            c.sp_heading_rad[i] = math.atan2(air[1], air[0])
        # else: a vertical-only (or zero) vector has no heading: keep the last one
        c.sp_pitch_rad[i] = math.atan2(-air[2], horizontal)

    def set_position(self, i: int, pos_ned_m: Sequence[float],
                     tangent_ned_mps: Sequence[float] | None) -> bool:
        """A position setpoint (PX4 fixed wing, ModeRules.positions): flown toward the
        position, the velocity (if any) as the path's tangent, re-aimed every period
        (_aim_positions: the law at POS_CROSS_TRACK_GAIN)."""
        p = np.array(pos_ned_m, dtype=np.float64)
        t = None if tangent_ned_mps is None else np.array(tangent_ned_mps, dtype=np.float64)
        if not self.rules.positions or not np.isfinite(p).all() or (
                t is not None and not np.isfinite(t).all()):
            self.reject(i)
            return False
        tangent = None if t is None else (float(t[0]), float(t[1]), float(t[2]))
        if not self._accept(i, PositionInput(i, (float(p[0]), float(p[1]), float(p[2])),
                                             tangent)):
            return False
        g = self.targets
        g.pos_active[i] = True
        g.pos_ned_m[i] = p
        g.pos_tangent_ned_mps[i] = math.nan if t is None else t
        self._aim_positions(np.array([i]))
        return True

    def _aim_positions(self, rows: IntArray) -> None:
        """The velocity each position target asks for now (POS_* law), steered to."""
        g = self.targets
        pos = self.state.pos_ned_m[rows]
        err = g.pos_ned_m[rows] - pos
        tangent = g.pos_tangent_ned_mps[rows]
        cruise = self.airframe.airspeed_cruise_mps
        course = goto_course(pos[:, :2], g.pos_ned_m[rows, :2],
                             np.full(len(rows), DEFAULT_LOITER_RADIUS_M))
        for k, i in enumerate(rows.tolist()):
            t = tangent[k]
            has_tangent = bool(np.isfinite(t).all()) and math.hypot(t[0], t[1]) >= (
                POS_MIN_TANGENT_MPS)
            if has_tangent:
                speed = math.hypot(t[0], t[1])
                along = (err[k, 0] * t[0] + err[k, 1] * t[1]) / speed
                cross = err[k, :2] - along * t[:2] / speed
                fix = POS_CROSS_TRACK_GAIN * cross
                n_fix = math.hypot(fix[0], fix[1])
                if n_fix > speed:
                    fix *= speed / n_fix
                north, east, down = t[0] + fix[0], t[1] + fix[1], t[2]
            else:
                north, east = cruise * math.cos(course[k]), cruise * math.sin(course[k])
                down = 0.0
            down += min(POS_CLIMB_MAX_MPS, max(-POS_CLIMB_MAX_MPS, POS_ALT_GAIN * err[k, 2]))
            self._steer(i, np.array([north, east, down]))

    # ----- ArduPlane's guided-slew targets (fdm/commands.py guided_slew) ------------------
    def slew_heading(self, i: int, heading_rad: float, cog: bool, bank_rad: float) -> int:
        """MAV_CMD_GUIDED_CHANGE_HEADING: turn to heading_rad (course over ground with
        ``cog``) banking at most bank_rad; held until changed. The turn starts from the
        heading flown now (ArduPlane resets its heading integrator on each command)."""
        g = self.targets
        g.heading_rad[i], g.heading_cog[i], g.bank_rad[i] = heading_rad, cog, bank_rad
        self.control.hold_heading_rad[i] = self.telemetry.yaw_rad[i]
        return int(M.MAV_RESULT_ACCEPTED)

    def slew_speed(self, i: int, airspeed_mps: float) -> int:
        self.targets.airspeed_mps[i] = airspeed_mps
        return int(M.MAV_RESULT_ACCEPTED)

    def slew_altitude(self, i: int, alt_m: float, rate_mps: float) -> int:
        """MAV_CMD_GUIDED_CHANGE_ALTITUDE: local altitude (up), reached at rate_mps (0: at
        once, as fast as the hold law climbs)."""
        self.targets.alt_m[i], self.targets.alt_rate_mps[i] = alt_m, rate_mps
        return int(M.MAV_RESULT_ACCEPTED)

    def set_velocities(self, v_ned_mps: FloatArray, index: npt.ArrayLike | None = None) -> None:
        """Ground-velocity setpoints of the aircraft ``index`` (distinct; default every
        aircraft), (k, 3): what one set_velocity per row does, bit for bit (tests/fdm/
        test_core.py), vectorized for the rows in GUIDED with finite values; the other rows
        go one by one through set_velocity."""
        c = self.control
        rows = (np.arange(self.n) if index is None
                else np.asarray(index, dtype=np.int64).reshape(-1))
        v = np.asarray(v_ned_mps, dtype=np.float64).reshape(rows.size, 3)
        common = (c.mode[rows] == MODE_GUIDED) & np.isfinite(v).all(axis=1)
        if self.rules.velocity != VELOCITY_FLOWN:
            common[:] = False  # each refused by set_velocity
        if not common.all():
            for k in np.flatnonzero(~common).tolist():
                self.set_velocity(int(rows[k]), (float(v[k, 0]), float(v[k, 1]),
                                                 float(v[k, 2])))
            rows, v = rows[common], v[common]
        air = v - self.wind_ned_mps
        # set_velocity's functions, element by element: math.hypot's own algorithm (here:
        # libm's differs), then in the kernel the norm's dot as its sum in order, libm's atan2
        horizontal = hypot(air[:, 0], air[:, 1])
        _set_velocities_kernel(rows, v, air, horizontal, self.t_s,
                               self.rules.offboard_window_s is not None, c.sp_seen_s,
                               self._kept_v, self._kept_in_array, c.sp_time_s, c.sp_attitude,
                               c.sp_airspeed_mps, c.sp_heading_rad, c.sp_pitch_rad)

    def _kept_input(self, i: int) -> Setpoint | None:
        if self._kept_in_array[i]:
            v = self._kept_v[i]
            return VelocityInput(i, (float(v[0]), float(v[1]), float(v[2])))
        return self._kept[i]

    def set_attitude(self, i: int, q_wxyz: Sequence[float], thrust: float | None) -> bool:
        """An attitude setpoint (quaternion, thrust 0..1 or None to keep the speed loop)."""
        q = np.array(q_wxyz, dtype=np.float64)
        norm = float(np.linalg.norm(q)) if np.isfinite(q).all() else math.nan
        if not math.isfinite(norm) or norm < 1e-6 or (thrust is not None
                                                      and not math.isfinite(thrust)):
            self.reject(i)
            return False
        if not self._accept(i, AttitudeInput(i, (float(q[0]), float(q[1]), float(q[2]),
                                                  float(q[3])), thrust)):
            return False
        w, x, y, z = q / norm
        c = self.control
        if self.rules.positions:
            self.targets.pos_active[i] = False
        c.sp_attitude[i] = True
        c.sp_roll_rad[i] = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
        c.sp_pitch_rad[i] = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
        c.sp_throttle[i] = math.nan if thrust is None else min(1.0, max(0.0, thrust))
        return True

    def apply(self, inputs: Sequence[Input]) -> None:
        """Inputs in order, as the MAVLink layer applies the messages that carry them."""
        for inp in inputs:
            if isinstance(inp, VelocityInput):
                self.set_velocity(inp.index, inp.v_ned_mps)
            elif isinstance(inp, AttitudeInput):
                self.set_attitude(inp.index, inp.q_wxyz, inp.thrust)
            elif isinstance(inp, PositionInput):
                self.set_position(inp.index, inp.pos_ned_m, inp.tangent_ned_mps)
            elif isinstance(inp, ModeInput):
                self.request_mode(inp.index, inp.mode)
            else:
                self.set_armed(inp.index, inp.armed)

    # ----- stepping -----------------------------------------------------------------------
    def step(self) -> None:
        """One control period: failsafe, commands, loops and physics substeps, time."""
        if self.rules.attitude_lapse_s is None:
            self._apply_failsafe()
        else:
            self._guided_hold()
        if self.rules.positions:
            g = self.targets
            rows = np.flatnonzero(g.pos_active & (self.control.mode == MODE_GUIDED))
            if rows.size:
                self._aim_positions(rows)
        self._advance_missions()
        self._physics()
        self.t_us += PERIOD_US

    def _apply_failsafe(self) -> None:
        c = self.control
        t_s = self.t_s
        lost = np.empty(self.n, dtype=np.int64)
        for k in lost[:_lost_kernel(c.mode, c.sp_time_s, t_s, self.fs_timeout_s, lost)].tolist():
            self.set_mode(k, MODE_FAILSAFE, "stream lost")

    def _guided_hold(self) -> None:
        """ArduPlane's GUIDED (ModeRules.attitude_lapse_s), each period: attitude targets
        older than the lapse end (the hold starts from the course and altitude flown then);
        the guided hold's heading and altitude references move toward the guided-slew
        targets: the heading at the turn rate the bank limit allows, g tan(bank) / V, so the
        hold law's turn banks about that much; the altitude at its rate, or at once."""
        c = self.control
        g = self.targets
        tel = self.telemetry
        lapse = self.rules.attitude_lapse_s
        assert lapse is not None
        guided = c.mode == MODE_GUIDED
        for i in np.flatnonzero(guided & c.sp_attitude & (self.t_s - c.sp_time_s > lapse)
                                ).tolist():
            c.sp_attitude[i] = False
            c.hold_heading_rad[i] = tel.yaw_rad[i]
            c.hold_alt_m[i] = -tel.pos_ned_m[i, 2]
            self.event(i, M.MAV_SEVERITY_INFO, "Attitude target lapsed: holding course")
        hold = guided & ~c.sp_attitude
        dt = CONTROL_PERIOD_S
        for i in np.flatnonzero(hold & np.isfinite(g.heading_rad)).tolist():
            target = float(g.heading_rad[i])
            if g.heading_cog[i]:  # the heading that makes this course: less the wind's crab
                cog = math.atan2(tel.vel_ned_mps[i, 1], tel.vel_ned_mps[i, 0])
                target -= float(frames.wrap_pi(cog - float(tel.yaw_rad[i])))
            rate = GRAVITY_MPS2 * math.tan(float(g.bank_rad[i])) / max(
                float(tel.airspeed_mps[i]), 1.0)
            ref = float(c.hold_heading_rad[i])
            turn = float(frames.wrap_pi(target - ref))
            c.hold_heading_rad[i] = ref + max(-rate * dt, min(rate * dt, turn))
        for i in np.flatnonzero(hold & np.isfinite(g.alt_m)).tolist():
            target, rate = float(g.alt_m[i]), float(g.alt_rate_mps[i])
            ref = float(c.hold_alt_m[i])
            c.hold_alt_m[i] = target if rate <= 0.0 else ref + max(
                -rate * dt, min(rate * dt, target - ref))

    def _commands(self) -> Commands:
        c = self.control
        s = self.state
        af = self.airframe
        n = self.n
        guided = c.mode == MODE_GUIDED
        hold_heading: FloatArray = c.hold_heading_rad
        hold_airspeed = np.full(1, af.airspeed_cruise_mps)  # one for all, or one each
        going = c.goto_active & ~guided
        if going.any():  # only with a go-to set: other flights compute exactly as before
            course = goto_course(s.pos_ned_m[:, :2], c.goto_ne_m, c.goto_radius_m)
            hold_heading = np.where(going, course, hold_heading)
            speed = clip(c.goto_speed_mps, af.airspeed_min_mps, af.airspeed_max_mps)
            hold_airspeed = np.where(going & ~np.isnan(speed), speed, af.airspeed_cruise_mps)
        if self.rules.attitude_lapse_s is not None:
            # ArduPlane's GUIDED without a live attitude target: the hold law (_guided_hold)
            held = guided & ~c.sp_attitude
            guided = guided & c.sp_attitude
            slew = self.targets.airspeed_mps
            hold_airspeed = np.where(held & ~np.isnan(slew), slew,
                                     np.broadcast_to(hold_airspeed, (n,)))
        out = np.empty((5, n))
        attitude = np.empty(n, dtype=np.bool_)
        _commands_kernel(guided, c.sp_attitude, c.sp_airspeed_mps, c.sp_pitch_rad,
                         c.sp_heading_rad, c.sp_roll_rad, c.sp_throttle, c.hold_alt_m,
                         hold_heading, hold_airspeed, np.ascontiguousarray(s.pos_ned_m),
                         pack_state(s), out, attitude)
        return Commands(attitude_mode=attitude, airspeed_mps=out[0], pitch_rad=out[1],
                        heading_rad=out[2], roll_rad=out[3], throttle=out[4])

    def _physics(self) -> None:
        # the period's SUBSTEPS x (loops, disarmed throttle 0, model step) in one compiled call
        self.state, self.act = self.loops.fly(self.state, self._commands(), PHYSICS_DT_S,
                                              SUBSTEPS, ~self.control.armed, self.wind_ned_mps)
        if not np.isfinite(self.state.pos_ned_m).all():
            raise FloatingPointError("aircraft state became non-finite")
