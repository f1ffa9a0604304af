"""Point-mass fixed-wing flight dynamics for N aircraft at once (one compiled loop over them).

Interface: ``FleetState``, ``Actuators``, ``initial_state``, ``trim_throttle``, ``step``; and
the model's building blocks, which ``fdm.analysis`` linearizes (``drag_n``,
``airspeed_rate_mps2``, ``roll_coefficients``, ``pitch_coefficients``, ``flight_path_gain``),
so the analysed plant is the simulated one. ``step`` runs ``step_fleet``, the building
blocks inlined as a numba kernel looping over aircraft (scenarios.kernels), which fdm.loops' period
kernel calls too; its operands: ``model_constants(airframe, dt)``, the state packed as
(9, N) rows (``pack_state`` / ``unpack_state``, X_* rows; ``pos_ned_m`` apart), actuators as
(3, N) (``pack_actuators`` / ``unpack_actuators``), wind as ``wind_rows``.
``trim_throttle_element(c, v)`` is trim_throttle's compiled formula, for the loops' kernel
(c = ``model_constants(airframe, TRIM_DT_S)``).

Equations (NED, wind constant):
    V'     = (T(thr, V) - D(V, n)) / m - g sin(gamma)
             D = q S (C_D0 + k C_L^2), C_L = n W / (q S), n = cos(gamma) / cos(phi)
    gamma' = (theta - gamma) / tau_gamma * (V / V_c)  - stall sink when V < V_stall(n)
    q'     = -a_q q + b_q elevator      theta' = q       (a ~ V, b ~ V^2: damping / dyn. pressure)
    p'     = -a_p p + b_p aileron       phi'   = p
    psi'   = k_turn g tan(phi) / V                       (k_turn 1: coordinated turn)
    thr'   = (thr_cmd - thr) / tau_motor
    x'     = V [cos gamma cos psi, cos gamma sin psi, -sin gamma] + wind
Bank and pitch are held inside the airframe limits (the rate is zeroed at a limit), actuator
commands are clipped to their ranges. energy_j integrates thrust x airspeed.

Integration (dt 0.01 s): the linear lags (p, q, throttle) are advanced with their exact
zero-order-hold solution, then angles, speed and position semi-implicitly with the new rates,
which is unconditionally stable for the lags and accurate for the slow states.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fdm.airframe import DEFAULT_AIRFRAME, Airframe, stall_speed_mps, thrust_n
from scenarios.frames import wrap_pi
from scenarios.kernels import clip_keep, clip_to_bound, jit, maximum
from scenarios.kernels import wrap_pi as wrap_pi_scalar

FloatArray = NDArray[np.float64]

_MIN_AIRSPEED_MPS = 1.0  # numerical floor: keeps g tan(phi)/V and q S finite in a deep stall


@dataclass
class FleetState:
    """State of N aircraft; every array has shape (N,) except ``pos_ned_m`` (N, 3)."""

    pos_ned_m: FloatArray
    airspeed_mps: FloatArray
    flight_path_rad: FloatArray
    heading_rad: FloatArray
    roll_rad: FloatArray
    roll_rate_rps: FloatArray
    pitch_rad: FloatArray
    pitch_rate_rps: FloatArray
    throttle: FloatArray
    energy_j: FloatArray
    # the kernels' (9, N) buffer whose rows these fields are, while they still are (pack_state)
    _x: tuple[FloatArray, tuple[FloatArray, ...]] | None = field(
        default=None, init=False, repr=False, compare=False)

    @property
    def n(self) -> int:
        return int(self.airspeed_mps.shape[0])

    def air_velocity_ned_mps(self) -> FloatArray:
        """(N, 3) velocity relative to the air mass."""
        cg = np.cos(self.flight_path_rad)
        return np.stack(
            (
                self.airspeed_mps * cg * np.cos(self.heading_rad),
                self.airspeed_mps * cg * np.sin(self.heading_rad),
                -self.airspeed_mps * np.sin(self.flight_path_rad),
            ),
            axis=1,
        )

    def velocity_ned_mps(self, wind_ned_mps: ArrayLike = (0.0, 0.0, 0.0)) -> FloatArray:
        """(N, 3) ground velocity: air velocity plus wind ((3,) or (N, 3))."""
        return self.air_velocity_ned_mps() + np.asarray(wind_ned_mps, dtype=np.float64)

    def copy(self) -> FleetState:
        return FleetState(
            pos_ned_m=self.pos_ned_m.copy(),
            airspeed_mps=self.airspeed_mps.copy(),
            flight_path_rad=self.flight_path_rad.copy(),
            heading_rad=self.heading_rad.copy(),
            roll_rad=self.roll_rad.copy(),
            roll_rate_rps=self.roll_rate_rps.copy(),
            pitch_rad=self.pitch_rad.copy(),
            pitch_rate_rps=self.pitch_rate_rps.copy(),
            throttle=self.throttle.copy(),
            energy_j=self.energy_j.copy(),
        )


@dataclass
class Actuators:
    """Normalized surface / motor commands, arrays (N,): aileron, elevator -1..1; throttle 0..1.

    Positive aileron rolls right (phi up), positive elevator pitches nose up.
    """

    aileron: FloatArray
    elevator: FloatArray
    throttle: FloatArray
    # the kernels' (3, N) buffer whose rows these fields are, while they still are (pack_actuators)
    _a: tuple[FloatArray, tuple[FloatArray, ...]] | None = field(
        default=None, init=False, repr=False, compare=False)

    @staticmethod
    def neutral(n: int, throttle: ArrayLike = 0.0) -> Actuators:
        return Actuators(
            aileron=np.zeros(n),
            elevator=np.zeros(n),
            throttle=np.broadcast_to(np.asarray(throttle, dtype=np.float64), (n,)).copy(),
        )


def _f64(x: ArrayLike) -> FloatArray:
    return np.asarray(x, dtype=np.float64)


def drag_n(
    airspeed_mps: ArrayLike, load_factor: ArrayLike, airframe: Airframe = DEFAULT_AIRFRAME
) -> FloatArray:
    """Parasitic + induced drag at the given load factor (lift = n x weight)."""
    v = np.maximum(_f64(airspeed_mps), _MIN_AIRSPEED_MPS)
    qs = 0.5 * airframe.air_density_kgpm3 * v**2 * airframe.wing_area_m2
    cl = _f64(load_factor) * airframe.weight_n / qs
    return np.asarray(qs * (airframe.cd0 + airframe.k_induced * cl**2), dtype=np.float64)


def airspeed_rate_mps2(
    throttle: ArrayLike,
    airspeed_mps: ArrayLike,
    flight_path_rad: ArrayLike,
    roll_rad: ArrayLike,
    airframe: Airframe = DEFAULT_AIRFRAME,
) -> FloatArray:
    """dV/dt along the flight path: (T - D) / m - g sin(gamma)."""
    gamma = _f64(flight_path_rad)
    n = np.cos(gamma) / np.cos(_f64(roll_rad))
    t = thrust_n(throttle, airspeed_mps, airframe)
    d = drag_n(airspeed_mps, n, airframe)
    return np.asarray(
        (t - d) / airframe.mass_kg - airframe.gravity_mps2 * np.sin(gamma), dtype=np.float64
    )


def _cruise_ratio(airspeed_mps: ArrayLike, airframe: Airframe) -> FloatArray:
    """V / V_cruise, floored so the coefficients stay positive at (near) zero airspeed."""
    return np.maximum(_f64(airspeed_mps), _MIN_AIRSPEED_MPS) / airframe.airspeed_cruise_mps


def _rate_coefficients(
    ratio: FloatArray, tau_s: float, rate_max_rps: float
) -> tuple[FloatArray, FloatArray]:
    # Damping scales with V, control power with dynamic pressure (V^2); at cruise the rate
    # settles to rate_max for a full deflection with time constant tau.
    a0 = 1.0 / tau_s
    return a0 * ratio, a0 * rate_max_rps * ratio**2


def roll_coefficients(
    airspeed_mps: ArrayLike, airframe: Airframe = DEFAULT_AIRFRAME
) -> tuple[FloatArray, FloatArray]:
    """(a_p, b_p) of p' = -a_p p + b_p aileron; a ~ V (roll damping), b ~ V^2 (dyn. pressure)."""
    return _rate_coefficients(
        _cruise_ratio(airspeed_mps, airframe), airframe.roll_rate_tau_s, airframe.roll_rate_max_rps
    )


def pitch_coefficients(
    airspeed_mps: ArrayLike, airframe: Airframe = DEFAULT_AIRFRAME
) -> tuple[FloatArray, FloatArray]:
    """(a_q, b_q) of q' = -a_q q + b_q elevator, scaled with airspeed like the roll pair."""
    return _rate_coefficients(
        _cruise_ratio(airspeed_mps, airframe),
        airframe.pitch_rate_tau_s,
        airframe.pitch_rate_max_rps,
    )


def flight_path_gain(airspeed_mps: ArrayLike, airframe: Airframe = DEFAULT_AIRFRAME) -> FloatArray:
    """1/tau of gamma' = (theta - gamma) / tau: lift-curve response grows with airspeed."""
    ratio = _cruise_ratio(airspeed_mps, airframe)
    return np.asarray(ratio / airframe.flight_path_tau_s, dtype=np.float64)


def trim_throttle(airspeed_mps: ArrayLike, airframe: Airframe = DEFAULT_AIRFRAME) -> FloatArray:
    """Throttle that holds level, wings-level flight at airspeed (clipped to the throttle
    range): drag_n at load 1 over thrust_n at full throttle, one compiled pass
    (``trim_throttle_element``; the numpy formula is tests/fdm/test_model.py's oracle)."""
    v = _f64(airspeed_mps)
    flat = np.ascontiguousarray(v).reshape(-1)
    out = np.empty(flat.size)
    _trim_throttle_kernel(model_constants(airframe, TRIM_DT_S), flat, out)
    return out.reshape(v.shape)


def initial_state(
    pos_ned_m: ArrayLike,
    heading_rad: ArrayLike,
    airspeed_mps: ArrayLike,
    airframe: Airframe = DEFAULT_AIRFRAME,
) -> FleetState:
    """Level, wings-level trimmed flight: gamma = theta = 0, rates 0, trim throttle."""
    pos = np.array(pos_ned_m, dtype=np.float64, ndmin=2)
    if pos.ndim != 2 or pos.shape[1] != 3:
        raise ValueError(f"pos_ned_m must have shape (N, 3), got {pos.shape}")
    n = pos.shape[0]
    v = np.broadcast_to(_f64(airspeed_mps), (n,)).copy()
    if np.any(v <= 0.0):
        raise ValueError("initial airspeed_mps must be > 0")
    zeros = np.zeros(n)
    return FleetState(
        pos_ned_m=pos,
        airspeed_mps=v,
        flight_path_rad=zeros.copy(),
        heading_rad=wrap_pi(np.broadcast_to(_f64(heading_rad), (n,)).copy()),
        roll_rad=zeros.copy(),
        roll_rate_rps=zeros.copy(),
        pitch_rad=zeros.copy(),
        pitch_rate_rps=zeros.copy(),
        throttle=trim_throttle(v, airframe),
        energy_j=zeros.copy(),
    )


# The step's constants, one float64 vector per (airframe, dt) (model_constants): the very
# floats the building blocks' formulas use, in these slots
(_C_CRUISE, _C_A0P, _C_A0Q, _C_B0P, _C_B0Q, _C_THR_MIN, _C_THR_MAX, _C_MOTOR_E,
 _C_MOTOR_1ME, _C_MOTOR_TAU, _C_MOTOR_INV_TAU, _C_ROLL_LIM, _C_PITCH_LIM, _C_FP_TAU,
 _C_STALL_1G, _C_G, _C_PROP_ZERO, _C_THRUST_MAX, _C_HALF_RHO, _C_WING_AREA, _C_WEIGHT, _C_CD0,
 _C_K_INDUCED, _C_MASS, _C_DT, _C_TURN, _C_SIZE) = range(27)
# Rows of the packed scalar state x (9, N) the kernels read and write (pos_ned_m apart, (N, 3))
(X_AIRSPEED, X_FLIGHT_PATH, X_HEADING, X_ROLL, X_ROLL_RATE, X_PITCH, X_PITCH_RATE,
 X_THROTTLE, X_ENERGY, X_ROWS) = range(10)
# Rows of packed actuators (3, N)
A_AILERON, A_ELEVATOR, A_THROTTLE = 0, 1, 2
_HALF_PI = math.pi / 2
_LOAD_FLOOR = 1e-6


def _constants_of(af: Airframe, dt_s: float) -> FloatArray:
    c = np.empty(_C_SIZE)
    a0_p, a0_q = 1.0 / af.roll_rate_tau_s, 1.0 / af.pitch_rate_tau_s
    c[_C_CRUISE] = af.airspeed_cruise_mps
    c[_C_A0P], c[_C_A0Q] = a0_p, a0_q
    c[_C_B0P], c[_C_B0Q] = a0_p * af.roll_rate_max_rps, a0_q * af.pitch_rate_max_rps
    c[_C_THR_MIN], c[_C_THR_MAX] = af.throttle_min, af.throttle_max
    # the motor lag's a is the constant 1 / tau: its exp(-a dt) once, as _lag computes it
    e_m = np.exp(-np.full(1, 1.0 / af.motor_tau_s) * dt_s)
    c[_C_MOTOR_E], c[_C_MOTOR_1ME] = float(e_m[0]), float(1.0 - e_m[0])
    c[_C_MOTOR_TAU], c[_C_MOTOR_INV_TAU] = af.motor_tau_s, 1.0 / af.motor_tau_s
    c[_C_ROLL_LIM], c[_C_PITCH_LIM] = af.roll_limit_rad, af.pitch_limit_rad
    c[_C_FP_TAU], c[_C_STALL_1G] = af.flight_path_tau_s, stall_speed_mps(af)
    c[_C_G], c[_C_PROP_ZERO] = af.gravity_mps2, af.prop_zero_thrust_speed_mps
    c[_C_THRUST_MAX], c[_C_HALF_RHO] = af.thrust_max_n, 0.5 * af.air_density_kgpm3
    c[_C_WING_AREA], c[_C_WEIGHT] = af.wing_area_m2, af.weight_n
    c[_C_CD0], c[_C_K_INDUCED], c[_C_MASS] = af.cd0, af.k_induced, af.mass_kg
    c[_C_DT] = dt_s
    c[_C_TURN] = af.turn_rate_factor
    c.flags.writeable = False
    return c


_constants: list[tuple[Airframe, float, FloatArray]] = []  # the last few, newest last


def model_constants(af: Airframe, dt_s: float) -> FloatArray:
    """The step kernel's constants for (airframe, dt), cached (a PARAM_SET makes a new one)."""
    for a, d, c in reversed(_constants):
        if a is af and d == dt_s:
            return c
    c = _constants_of(af, dt_s)
    _constants.append((af, dt_s, c))
    del _constants[:-8]
    return c


def pack_state(state: FleetState) -> FloatArray:
    """The (9, N) scalar rows of state (X_* order): the kernels' buffer if the fields are
    still its rows (a state unpack_state made), else a new array. Not to be written to."""
    s = state
    if s._x is not None:
        r = s._x[1]
        if (s.airspeed_mps is r[0] and s.flight_path_rad is r[1] and s.heading_rad is r[2]
                and s.roll_rad is r[3] and s.roll_rate_rps is r[4] and s.pitch_rad is r[5]
                and s.pitch_rate_rps is r[6] and s.throttle is r[7] and s.energy_j is r[8]):
            return s._x[0]
    return np.array((s.airspeed_mps, s.flight_path_rad, s.heading_rad, s.roll_rad,
                     s.roll_rate_rps, s.pitch_rad, s.pitch_rate_rps, s.throttle, s.energy_j),
                    dtype=np.float64)


def unpack_state(pos_ned_m: FloatArray, x: FloatArray) -> FleetState:
    """The FleetState whose arrays are pos_ned_m and the rows of x (views, no copies)."""
    rows = (x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7], x[8])  # X_* order
    s = FleetState(pos_ned_m, *rows)
    s._x = (x, rows)
    return s


def pack_actuators(act: Actuators, n: int) -> FloatArray:
    """act as a (3, N) array (A_* rows): the kernels' buffer if its fields are still its
    rows (Actuators unpack_actuators made), else a new array. Not to be written to."""
    if act._a is not None:
        r = act._a[1]
        if act.aileron is r[0] and act.elevator is r[1] and act.throttle is r[2]:
            return act._a[0]
    a = np.empty((3, n))  # the actuators may be floats or (N,) arrays
    a[A_AILERON], a[A_ELEVATOR], a[A_THROTTLE] = act.aileron, act.elevator, act.throttle
    return a


def unpack_actuators(a: FloatArray) -> Actuators:
    """The Actuators whose arrays are the rows of a (3, N) (views)."""
    rows = (a[0], a[1], a[2])  # A_* order
    act = Actuators(*rows)
    act._a = (a, rows)
    return act


def wind_rows(wind_ned_mps: ArrayLike) -> FloatArray:
    """Wind as the kernels take it: C-contiguous (1, 3) for one wind, (N, 3) per aircraft."""
    return np.ascontiguousarray(np.asarray(wind_ned_mps, dtype=np.float64).reshape(-1, 3))


# trim_throttle reads only the airframe's constants: any dt gives them (one cached set)
TRIM_DT_S = 1.0


@jit
def trim_throttle_element(c: FloatArray, v: float) -> float:
    """trim_throttle of one airspeed, c = model_constants(airframe, any dt): drag_n(v, 1)
    and thrust_n(1, v) inlined, in their order (full thrust 0: the throttle's maximum)."""
    v_floor = maximum(v, _MIN_AIRSPEED_MPS)
    qs = c[_C_HALF_RHO] * (v_floor * v_floor) * c[_C_WING_AREA]
    cl = c[_C_WEIGHT] / qs
    drag = qs * (c[_C_CD0] + c[_C_K_INDUCED] * (cl * cl))
    full = c[_C_THRUST_MAX] * clip_keep(1.0 - v / c[_C_PROP_ZERO], 0.0, 1.0)
    thr = drag / full if full > 0.0 else c[_C_THR_MAX]
    return clip_keep(thr, c[_C_THR_MIN], c[_C_THR_MAX])


@jit
def _trim_throttle_kernel(c: FloatArray, v: FloatArray, out: FloatArray) -> None:
    for i in range(v.shape[0]):
        out[i] = trim_throttle_element(c, v[i])


@jit
def limit_angle(angle: float, rate: float, lim: float) -> tuple[float, float]:
    """At a limit the rate is zeroed if it points outward and the angle clipped to it."""
    if abs(angle) >= lim:
        if (angle >= lim and rate > 0.0) or (angle <= -lim and rate < 0.0):
            rate = 0.0
        angle = clip_to_bound(angle, -lim, lim)
    return angle, rate


@jit
def step_fleet(c: FloatArray, pos: FloatArray, x: FloatArray, act: FloatArray,
               wind: FloatArray, pos_out: FloatArray, x_out: FloatArray) -> None:
    """Advance every aircraft by c[_C_DT], actuators act (3, N) (A_* rows): reads pos[i],
    x[:, i], writes pos_out[i], x_out[:, i] (they may be pos and x: each aircraft's reads
    come first).

    The building blocks above, inlined: every operation is theirs, in their order
    (tests/fdm/test_model.py holds them composed as the reference); clips and maxima with
    numpy's tie rules (scenarios.kernels). (The aircraft's body is this loop's, not a
    function per aircraft: a call per aircraft cost numba several times the arithmetic.)"""
    for i in range(x.shape[1]):
        dt = c[_C_DT]
        v0 = maximum(x[X_AIRSPEED, i], _MIN_AIRSPEED_MPS)
        ail = clip_keep(act[A_AILERON, i], -1.0, 1.0)
        elev = clip_keep(act[A_ELEVATOR, i], -1.0, 1.0)
        thr_cmd = clip_keep(act[A_THROTTLE, i], c[_C_THR_MIN], c[_C_THR_MAX])

        # Lags first (exact), so the angles below integrate the end-of-step rates. _cruise_ratio's
        # floor is v0's own: max(max(v, 1), 1) == max(v, 1).
        ratio = v0 / c[_C_CRUISE]
        a_p = c[_C_A0P] * ratio
        a_q = c[_C_A0Q] * ratio
        bu_p = c[_C_B0P] * (ratio * ratio) * ail
        bu_q = c[_C_B0Q] * (ratio * ratio) * elev
        e_p = math.exp(a_p * -dt)  # (-a) dt: negation is exact
        e_q = math.exp(a_q * -dt)
        p = x[X_ROLL_RATE, i] * e_p + bu_p / a_p * (1.0 - e_p)
        q = x[X_PITCH_RATE, i] * e_q + bu_q / a_q * (1.0 - e_q)
        thr = x[X_THROTTLE, i] * c[_C_MOTOR_E] \
            + thr_cmd / c[_C_MOTOR_TAU] / c[_C_MOTOR_INV_TAU] * c[_C_MOTOR_1ME]

        phi, p = limit_angle(x[X_ROLL, i] + p * dt, p, c[_C_ROLL_LIM])
        theta, q = limit_angle(x[X_PITCH, i] + q * dt, q, c[_C_PITCH_LIM])

        # Flight path relaxes toward pitch (exact ZOH with the new theta); below the stall speed
        # for the current load factor the wing cannot carry the weight and the path sags.
        k_gamma = ratio / c[_C_FP_TAU]
        gamma = theta + (x[X_FLIGHT_PATH, i] - theta) * math.exp(k_gamma * -dt)
        cos_gamma = math.cos(gamma)
        cos_phi = math.cos(phi)
        load = cos_gamma / cos_phi
        v_stall = c[_C_STALL_1G] * math.sqrt(maximum(load, _LOAD_FLOOR))
        v_ratio = v0 / v_stall
        lift_deficit = clip_keep(1.0 - v_ratio * v_ratio, 0.0, 1.0)
        # a zero deficit leaves gamma as it is (the sag term is +-0 with cos(gamma) finite, -0
        # only where |gamma| > pi/2, never at a gamma of -0), and the clip to +-pi/2 changes
        # nothing inside it: then gamma, its cosine and the load factor are the ones above
        sags = lift_deficit != 0.0
        if sags:
            gamma = gamma - c[_C_G] * cos_gamma * lift_deficit / v0 * dt
        if sags or abs(gamma) > _HALF_PI:
            gamma = clip_keep(gamma, -_HALF_PI, _HALF_PI)
            cos_gamma = math.cos(gamma)
            n_load = cos_gamma / cos_phi
        else:
            n_load = load

        # airspeed_rate_mps2(thr, v0, gamma, phi): thrust_n and drag_n inlined
        sin_gamma = math.sin(gamma)
        thrust_per_fall = c[_C_THRUST_MAX] * clip_keep(thr, 0.0, 1.0)
        thrust = thrust_per_fall * clip_keep(1.0 - v0 / c[_C_PROP_ZERO], 0.0, 1.0)
        qs = c[_C_HALF_RHO] * (v0 * v0) * c[_C_WING_AREA]
        cl = n_load * c[_C_WEIGHT] / qs
        drag = qs * (c[_C_CD0] + c[_C_K_INDUCED] * (cl * cl))
        v_dot = (thrust - drag) / c[_C_MASS] - c[_C_G] * sin_gamma
        v1 = maximum(v0 + v_dot * dt, _MIN_AIRSPEED_MPS)

        # turn_rate_factor 1 (a coordinated turn) leaves the product g exactly
        psi = wrap_pi_scalar(x[X_HEADING, i] + (c[_C_TURN] * c[_C_G]) * math.tan(phi) / v1 * dt)

        # velocity_ned_mps of the new state, plus wind, times dt
        w = wind[i if wind.shape[0] > 1 else 0]
        v_cos_gamma = v1 * cos_gamma
        pos_out[i, 0] = pos[i, 0] + (v_cos_gamma * math.cos(psi) + w[0]) * dt
        pos_out[i, 1] = pos[i, 1] + (v_cos_gamma * math.sin(psi) + w[1]) * dt
        pos_out[i, 2] = pos[i, 2] + (-v1 * sin_gamma + w[2]) * dt
        fall1 = clip_keep(1.0 - v1 / c[_C_PROP_ZERO], 0.0, 1.0)
        x_out[X_ENERGY, i] = x[X_ENERGY, i] + thrust_per_fall * fall1 * v1 * dt
        x_out[X_AIRSPEED, i] = v1
        x_out[X_FLIGHT_PATH, i] = gamma
        x_out[X_HEADING, i] = psi
        x_out[X_ROLL, i] = phi
        x_out[X_ROLL_RATE, i] = p
        x_out[X_PITCH, i] = theta
        x_out[X_PITCH_RATE, i] = q
        x_out[X_THROTTLE, i] = thr


def step(
    state: FleetState,
    act: Actuators,
    airframe: Airframe = DEFAULT_AIRFRAME,
    dt_s: float = 0.01,
    wind_ned_mps: ArrayLike = (0.0, 0.0, 0.0),
) -> FleetState:
    """Advance every aircraft by dt_s; returns a new state (the input is not modified)."""
    if not dt_s > 0.0:
        raise ValueError(f"dt_s must be > 0, got {dt_s}")
    n = state.airspeed_mps.shape[0]
    x_out = np.empty((X_ROWS, n))
    pos_out = np.empty((n, 3))
    step_fleet(model_constants(airframe, float(dt_s)),
               np.ascontiguousarray(state.pos_ned_m, dtype=np.float64), pack_state(state),
               pack_actuators(act, n), wind_rows(wind_ned_mps), pos_out, x_out)
    return unpack_state(pos_out, x_out)
