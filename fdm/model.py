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

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fdm.airframe import DEFAULT_AIRFRAME, Airframe, stall_speed_mps, thrust_n
from scenarios.fastnp import clip
from scenarios.frames import wrap_pi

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


def _lag(x: FloatArray, a: FloatArray, b_u: FloatArray, dt_s: float) -> FloatArray:
    """Exact ZOH step of x' = -a x + b_u (a > 0)."""
    e = np.exp(-a * dt_s)
    return np.asarray(x * e + b_u / a * (1.0 - e), dtype=np.float64)


def _limit_angle(
    angle: FloatArray, rate: FloatArray, limit_rad: float
) -> tuple[FloatArray, FloatArray]:
    """Hold an attitude angle inside +-limit; a rate pushing outward at the limit is zeroed."""
    hi = angle >= limit_rad
    lo = angle <= -limit_rad
    rate = np.where((hi & (rate > 0.0)) | (lo & (rate < 0.0)), 0.0, rate)
    return clip(angle, -limit_rad, limit_rad), rate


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
    af = airframe
    g = af.gravity_mps2
    v0 = np.maximum(state.airspeed_mps, _MIN_AIRSPEED_MPS)

    aileron = clip(_f64(act.aileron), -1.0, 1.0)
    elevator = clip(_f64(act.elevator), -1.0, 1.0)
    thr_cmd = clip(_f64(act.throttle), af.throttle_min, af.throttle_max)

    # Lags first (exact), so the angles below integrate the end-of-step rates.
    a_p, b_p = roll_coefficients(v0, af)
    a_q, b_q = pitch_coefficients(v0, af)
    p = _lag(state.roll_rate_rps, a_p, b_p * aileron, dt_s)
    q = _lag(state.pitch_rate_rps, a_q, b_q * elevator, dt_s)
    thr = _lag(state.throttle, np.full_like(v0, 1.0 / af.motor_tau_s), thr_cmd / af.motor_tau_s,
               dt_s)

    phi, p = _limit_angle(state.roll_rad + p * dt_s, p, af.roll_limit_rad)
    theta, q = _limit_angle(state.pitch_rad + q * dt_s, q, af.pitch_limit_rad)

    # Flight path relaxes toward pitch (exact ZOH with the new theta); below the stall speed
    # for the current load factor the wing cannot carry the weight and the path sags.
    k_gamma = flight_path_gain(v0, af)
    gamma = theta + (state.flight_path_rad - theta) * np.exp(-k_gamma * dt_s)
    load = np.cos(gamma) / np.cos(phi)
    v_stall = stall_speed_mps(af) * np.sqrt(np.maximum(load, 1e-6))
    lift_deficit = clip(1.0 - (v0 / v_stall) ** 2, 0.0, 1.0)
    gamma = gamma - g * np.cos(gamma) * lift_deficit / v0 * dt_s
    gamma = clip(gamma, -np.pi / 2, np.pi / 2)

    v_dot = airspeed_rate_mps2(thr, v0, gamma, phi, af)
    v1 = np.maximum(v0 + v_dot * dt_s, _MIN_AIRSPEED_MPS)

    psi = wrap_pi(state.heading_rad + g * np.tan(phi) / v1 * dt_s)

    new = replace(
        state,
        airspeed_mps=v1,
        flight_path_rad=gamma,
        heading_rad=psi,
        roll_rad=phi,
        roll_rate_rps=p,
        pitch_rad=theta,
        pitch_rate_rps=q,
        throttle=thr,
    )
    vel = new.velocity_ned_mps(wind_ned_mps)
    new.pos_ned_m = state.pos_ned_m + vel * dt_s
    new.energy_j = state.energy_j + thrust_n(thr, v1, af) * v1 * dt_s
    return new
