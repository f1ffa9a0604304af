"""Point-mass fixed-wing flight dynamics for N aircraft at once (numpy arrays, no Python loop).

Interface: ``FleetState``, ``Actuators``, ``initial_state``, ``trim_throttle``, ``step``; and
the model's building blocks, which ``fdm.analysis`` linearizes (``drag_n``,
``airspeed_rate_mps2``, ``roll_coefficients``, ``pitch_coefficients``, ``flight_path_gain``),
so the analysed plant is the simulated one.

Equations (NED, wind constant):
    V'     = (T(thr, V) - D(V, n)) / m - g sin(gamma)
             D = q S (C_D0 + k C_L^2), C_L = n W / (q S), n = cos(gamma) / cos(phi)
    gamma' = (theta - gamma) / tau_gamma * (V / V_c)  - stall sink when V < V_stall(n)
    q'     = -a_q q + b_q elevator      theta' = q       (a ~ V, b ~ V^2: damping / dyn. pressure)
    p'     = -a_p p + b_p aileron       phi'   = p
    psi'   = g tan(phi) / V                              (coordinated turn)
    thr'   = (thr_cmd - thr) / tau_motor
    x'     = V [cos gamma cos psi, cos gamma sin psi, -sin gamma] + wind
Bank and pitch are held inside the airframe limits (the rate is zeroed at a limit), actuator
commands are clipped to their ranges. energy_j integrates thrust x airspeed.

Integration (dt 0.01 s): the linear lags (p, q, throttle) are advanced with their exact
zero-order-hold solution, then angles, speed and position semi-implicitly with the new rates,
which is unconditionally stable for the lags and accurate for the slow states.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fdm.airframe import DEFAULT_AIRFRAME, Airframe, stall_speed_mps, thrust_n
from scenarios.fastnp import clip, clip_ufunc, count_nonzero
from scenarios.frames import wrap_pi, wrap_pi_array

FloatArray = NDArray[np.float64]

# From this fleet size the per-call cost is small beside the arithmetic: the constant pairs
# stay stride-0 views (no N-sized copies, 160 bytes per aircraft less)
_STRIDE0_PAIRS_FROM = 256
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
    """Throttle that holds level, wings-level flight at airspeed (clipped to the throttle range)."""
    v = _f64(airspeed_mps)
    d = drag_n(v, 1.0, airframe)
    full = thrust_n(1.0, v, airframe)
    with np.errstate(divide="ignore", invalid="ignore"):
        thr = np.where(full > 0.0, d / np.where(full > 0.0, full, 1.0), airframe.throttle_max)
    return np.asarray(clip(thr, airframe.throttle_min, airframe.throttle_max), dtype=np.float64)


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


class _StepConstants:
    """The airframe's numbers as read-only arrays of the fleet's shape, for one dt.

    At a few aircraft a ufunc's cost is its call, not its arithmetic, and a Python float
    operand is converted on every call. These hold the very floats the scalar formulas used,
    the single ones as stride-0 views, on which numpy runs its scalar-operand loops (np.clip's
    differs from its array loop on signed zeros), so the results are bit for bit the
    building blocks'.
    """

    def __init__(self, af: Airframe, dt_s: float, n: int) -> None:
        self.airframe, self.dt_s, self.n = af, dt_s, n

        def full(*rows: float) -> FloatArray:
            if len(rows) == 1:
                return np.broadcast_to(np.float64(rows[0]), (n,))
            col = np.array(rows, dtype=np.float64)[:, None]
            if n >= _STRIDE0_PAIRS_FROM:
                return np.broadcast_to(col, (len(rows), n))
            # a (2, N) operand with stride-0 rows costs two calls' worth at a few aircraft (no
            # loop coalescing): copies then. These pairs only meet arithmetic, comparisons and
            # a clip to nonzero bounds, where the array loops agree with the scalar ones.
            a = np.repeat(col, n, axis=1)
            a.flags.writeable = False
            return a

        g = af.gravity_mps2
        a0_p, a0_q = 1.0 / af.roll_rate_tau_s, 1.0 / af.pitch_rate_tau_s
        self.v_min = full(_MIN_AIRSPEED_MPS)
        self.minus_one, self.one, self.zero = full(-1.0), full(1.0), full(0.0)
        self.thr_min, self.thr_max = full(af.throttle_min), full(af.throttle_max)
        self.cruise = full(af.airspeed_cruise_mps)
        # (roll, pitch) pairs: _rate_coefficients' a0 and a0 * rate_max, the attitude limits
        self.a0_pq = full(a0_p, a0_q)
        self.b0_pq = full(a0_p * af.roll_rate_max_rps, a0_q * af.pitch_rate_max_rps)
        self.dt_pq, self.minus_dt_pq = full(dt_s, dt_s), full(-dt_s, -dt_s)
        self.one_pq, self.zero_pq = full(1.0, 1.0), full(0.0, 0.0)
        self.limit_pq = full(af.roll_limit_rad, af.pitch_limit_rad)
        self.minus_limit_pq = full(-af.roll_limit_rad, -af.pitch_limit_rad)
        # the motor lag's a is the constant 1 / tau: its exp(-a dt) once, as _lag computes it
        e_m = np.exp(-np.full(1, 1.0 / af.motor_tau_s) * dt_s)
        self.motor_tau, self.motor_inv_tau = full(af.motor_tau_s), full(1.0 / af.motor_tau_s)
        self.motor_e, self.motor_one_minus_e = full(float(e_m[0])), full(float(1.0 - e_m[0]))
        self.dt, self.minus_dt = full(dt_s), full(-dt_s)
        self.flight_path_tau = full(af.flight_path_tau_s)
        self.load_floor, self.stall_1g = full(1e-6), full(stall_speed_mps(af))
        self.g = full(g)
        self.half_pi, self.minus_half_pi = full(np.pi / 2), full(-np.pi / 2)
        self.prop_zero = full(af.prop_zero_thrust_speed_mps)
        self.thrust_max = full(af.thrust_max_n)
        self.half_rho, self.wing_area = full(0.5 * af.air_density_kgpm3), full(af.wing_area_m2)
        self.weight, self.cd0, self.k_induced = full(af.weight_n), full(af.cd0), full(af.k_induced)
        self.mass = full(af.mass_kg)
        self.pi, self.two_pi = full(np.pi), full(2.0 * np.pi)


_constants: list[_StepConstants] = []  # the last few (airframe, dt, n), newest last


def _step_constants(af: Airframe, dt_s: float, n: int) -> _StepConstants:
    for k in reversed(_constants):
        if k.airframe is af and k.dt_s == dt_s and k.n == n:
            return k
    k = _StepConstants(af, dt_s, n)
    _constants.append(k)
    del _constants[:-8]  # a few fleets or airframes in one process; a PARAM_SET makes a new one
    return k


def step(
    state: FleetState,
    act: Actuators,
    airframe: Airframe = DEFAULT_AIRFRAME,
    dt_s: float = 0.01,
    wind_ned_mps: ArrayLike = (0.0, 0.0, 0.0),
) -> FleetState:
    """Advance every aircraft by dt_s; returns a new state (the input is not modified).

    The building blocks above, inlined: every elementwise operation is theirs, in their
    order, on operands of the same values (tests/fdm/test_model.py holds them composed as
    the reference), with roll and pitch stacked as (2, N) pairs and repeated subexpressions
    computed once.
    """
    if not dt_s > 0.0:
        raise ValueError(f"dt_s must be > 0, got {dt_s}")
    n = state.airspeed_mps.shape[0]
    k = _step_constants(airframe, dt_s, n)
    v0 = np.maximum(state.airspeed_mps, k.v_min)

    surf = np.empty((2, n))  # aileron, elevator
    clip_ufunc(act.aileron, k.minus_one, k.one, out=surf[0])
    clip_ufunc(act.elevator, k.minus_one, k.one, out=surf[1])
    thr_cmd = clip_ufunc(act.throttle, k.thr_min, k.thr_max)

    # Lags first (exact), so the angles below integrate the end-of-step rates. _cruise_ratio's
    # floor is v0's own: max(max(v, 1), 1) == max(v, 1).
    ratio = np.empty((2, n))
    np.divide(v0, k.cruise, out=ratio[0])
    ratio[1] = ratio[0]
    a_pq = k.a0_pq * ratio
    bu_pq = k.b0_pq * (ratio * ratio) * surf
    e_pq = np.exp(a_pq * k.minus_dt_pq)  # (-a) dt: negation is exact
    rates0 = np.array((state.roll_rate_rps, state.pitch_rate_rps))
    pq = rates0 * e_pq + bu_pq / a_pq * (k.one_pq - e_pq)
    thr = state.throttle * k.motor_e + thr_cmd / k.motor_tau / k.motor_inv_tau \
        * k.motor_one_minus_e

    # _limit_angle on both: |angle| >= limit is (angle >= limit) | (angle <= -limit), and
    # below the limits the clip and the rate mask change nothing
    angles = np.array((state.roll_rad, state.pitch_rad)) + pq * k.dt_pq
    if count_nonzero(np.abs(angles) >= k.limit_pq):
        outward = ((angles >= k.limit_pq) & (pq > k.zero_pq)) \
            | ((angles <= k.minus_limit_pq) & (pq < k.zero_pq))
        np.putmask(pq, outward, 0.0)
        angles = clip_ufunc(angles, k.minus_limit_pq, k.limit_pq)
    phi, theta = angles[0], angles[1]
    p, q = pq[0], pq[1]

    # Flight path relaxes toward pitch (exact ZOH with the new theta); below the stall speed
    # for the current load factor the wing cannot carry the weight and the path sags.
    k_gamma = ratio[0] / k.flight_path_tau
    gamma = theta + (state.flight_path_rad - theta) * np.exp(k_gamma * k.minus_dt)
    cos_gamma = np.cos(gamma)
    cos_phi = np.cos(phi)
    load = cos_gamma / cos_phi
    v_stall = k.stall_1g * np.sqrt(np.maximum(load, k.load_floor))
    v_ratio = v0 / v_stall
    lift_deficit = clip_ufunc(k.one - v_ratio * v_ratio, k.zero, k.one)
    # a zero deficit everywhere leaves gamma as it is: the sag term is then +-0 with cos(gamma)
    # finite, and -0 only where |gamma| > pi/2, never at a gamma of zero
    sags = count_nonzero(lift_deficit)
    if sags:
        gamma = gamma - k.g * cos_gamma * lift_deficit / v0 * k.dt
    # the clip to +-pi/2 changes nothing inside it: then gamma, its cosine and the load
    # factor are the ones just computed (a cosine less per step, 100 us at N = 10,000)
    if sags or count_nonzero(np.abs(gamma) > k.half_pi):
        gamma = clip_ufunc(gamma, k.minus_half_pi, k.half_pi)
        cos_gamma = np.cos(gamma)
        n_load = cos_gamma / cos_phi
    else:
        n_load = load

    # airspeed_rate_mps2(thr, v0, gamma, phi): thrust_n and drag_n inlined
    sin_gamma = np.sin(gamma)
    thrust_per_fall = k.thrust_max * clip_ufunc(thr, k.zero, k.one)
    thrust = thrust_per_fall * clip_ufunc(k.one - v0 / k.prop_zero, k.zero, k.one)
    qs = k.half_rho * (v0 * v0) * k.wing_area
    cl = n_load * k.weight / qs
    drag = qs * (k.cd0 + k.k_induced * (cl * cl))
    v_dot = (thrust - drag) / k.mass - k.g * sin_gamma
    v1 = np.maximum(v0 + v_dot * k.dt, k.v_min)

    psi = wrap_pi_array(state.heading_rad + k.g * np.tan(phi) / v1 * k.dt, k.pi, k.two_pi)

    # velocity_ned_mps of the new state, column by column, then (air + wind) * dt in place
    vel = np.empty((n, 3))
    v_cos_gamma = v1 * cos_gamma
    np.multiply(v_cos_gamma, np.cos(psi), out=vel[:, 0])
    np.multiply(v_cos_gamma, np.sin(psi), out=vel[:, 1])
    np.multiply(np.negative(v1), sin_gamma, out=vel[:, 2])
    vel += np.asarray(wind_ned_mps, dtype=np.float64)
    vel *= dt_s
    pos = state.pos_ned_m + vel
    fall1 = clip_ufunc(k.one - v1 / k.prop_zero, k.zero, k.one)
    energy = state.energy_j + thrust_per_fall * fall1 * v1 * k.dt
    return FleetState(pos, v1, gamma, psi, phi, p, theta, q, thr, energy)
