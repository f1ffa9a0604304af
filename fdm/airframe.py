"""The airframe: every physical number of the simulated small electric fixed-wing, with its source.

Interface: ``Airframe`` (frozen dataclass), ``DEFAULT_AIRFRAME``, ``thrust_n(throttle,
airspeed_mps, airframe)`` (vectorized; used by the model and by the report's energy metric),
``stall_speed_mps(airframe, load_factor=1)``.

Basis: the Zagi flying wing of Beard & McLain, *Small Unmanned Aircraft: Theory and Practice*
(Princeton UP, 2012), appendix E (mass, wing area, span, Oswald factor, parasitic drag, air
density, static thrust of its motor model). Its 1.42 m span fits the article's 2 m minimum
separation. The thrust-vs-airspeed law, the limits and the attitude time constants are typical
small-UAV autopilot values (ArduPlane / PX4 defaults where cited) chosen for this airframe.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from scenarios.fastnp import clip

GRAVITY_MPS2 = 9.80665


@dataclass(frozen=True)
class Airframe:
    # Beard & McLain app. E (Zagi): m = 1.56 kg, S = 0.2589 m^2, b = 1.4224 m.
    mass_kg: float = 1.56
    wing_area_m2: float = 0.2589
    span_m: float = 1.4224
    # Beard & McLain app. E: C_D_p = 0.0254 (parasitic), e = 0.9.
    cd0: float = 0.0254
    oswald: float = 0.9
    # Typical thick reflexed-airfoil flying wing; gives stall ~9.6 m/s at 1 g.
    cl_max: float = 1.0
    # Beard & McLain's motor model 0.5 rho S_prop C_prop k_motor^2 at full throttle, V = 0:
    # 0.5 * 1.2682 * 0.0314 * 1 * 20^2 = 7.96 N.
    thrust_max_n: float = 8.0
    # Thrust falls linearly to zero at this airspeed (fixed-pitch prop "pitch speed"); chosen
    # so level full-throttle speed is ~26 m/s, just above airspeed_max_mps.
    prop_zero_thrust_speed_mps: float = 40.0
    # Stall margin 1.3 x V_stall(1 g) = 12.5 m/s, rounded up (FAR 25-style margin).
    airspeed_min_mps: float = 13.0
    airspeed_max_mps: float = 25.0
    airspeed_cruise_mps: float = 18.0
    # ArduPlane LIM_ROLL_CD default 45 deg; 40 deg keeps n = 1.3 g at cruise.
    roll_limit_rad: float = math.radians(40.0)
    # ArduPlane LIM_PITCH_MAX 20 deg default.
    pitch_limit_rad: float = math.radians(20.0)
    throttle_min: float = 0.0
    throttle_max: float = 1.0
    # Half span (0.71 m) rounded up: two aircraft closer than 2 x this have touched.
    collision_radius_m: float = 0.75
    # Roll subsidence of a ~1.4 m wing at cruise: tau ~0.15 s (Beard & McLain ch. 5: a_phi1
    # of order 5-10 1/s); full aileron gives a steady ~170 deg/s roll rate at cruise.
    roll_rate_tau_s: float = 0.15
    roll_rate_max_rps: float = 3.0
    # Pitch-rate response to elevator (short-period, alpha absorbed): tau 0.2 s, 1.5 rad/s max.
    pitch_rate_tau_s: float = 0.2
    pitch_rate_max_rps: float = 1.5
    # Flight path follows pitch with tau ~ V / (Z_alpha) ~ 0.5 s at cruise for this wing loading.
    flight_path_tau_s: float = 0.5
    # Small brushless motor + prop spin-up: ~0.1 s.
    motor_tau_s: float = 0.1
    # Turn rate over g tan(phi) / V at a bank: 1 is the coordinated turn; an airframe flown
    # uncoordinated (ArduPlane SITL's plane with no rudder demand) turns slower at a bank.
    turn_rate_factor: float = 1.0
    # Beard & McLain app. E: rho = 1.2682 kg/m^3.
    air_density_kgpm3: float = 1.2682
    gravity_mps2: float = GRAVITY_MPS2

    def __post_init__(self) -> None:
        positive = {
            "mass_kg": self.mass_kg, "wing_area_m2": self.wing_area_m2, "span_m": self.span_m,
            "cl_max": self.cl_max, "thrust_max_n": self.thrust_max_n,
            "prop_zero_thrust_speed_mps": self.prop_zero_thrust_speed_mps,
            "roll_rate_tau_s": self.roll_rate_tau_s, "pitch_rate_tau_s": self.pitch_rate_tau_s,
            "flight_path_tau_s": self.flight_path_tau_s, "motor_tau_s": self.motor_tau_s,
            "air_density_kgpm3": self.air_density_kgpm3,
            "turn_rate_factor": self.turn_rate_factor,
        }
        for name, value in positive.items():
            if not value > 0.0:
                raise ValueError(f"Airframe.{name} must be > 0, got {value}")
        if not 0.0 <= self.throttle_min < self.throttle_max <= 1.0:
            raise ValueError("Airframe throttle limits must satisfy 0 <= min < max <= 1")
        if not 0.0 < self.airspeed_min_mps <= self.airspeed_cruise_mps <= self.airspeed_max_mps:
            raise ValueError("Airframe airspeeds must satisfy 0 < min <= cruise <= max")
        if not 0.0 < self.roll_limit_rad < math.pi / 2:
            raise ValueError("Airframe.roll_limit_rad must be in (0, pi/2)")
        if not 0.0 < self.pitch_limit_rad < math.pi / 2:
            raise ValueError("Airframe.pitch_limit_rad must be in (0, pi/2)")

    @property
    def aspect_ratio(self) -> float:
        return self.span_m**2 / self.wing_area_m2

    @property
    def k_induced(self) -> float:
        """Induced-drag factor k in C_D = C_D0 + k C_L^2."""
        return 1.0 / (math.pi * self.oswald * self.aspect_ratio)

    @property
    def weight_n(self) -> float:
        return self.mass_kg * self.gravity_mps2


DEFAULT_AIRFRAME = Airframe()


def thrust_n(
    throttle: ArrayLike, airspeed_mps: ArrayLike, airframe: Airframe = DEFAULT_AIRFRAME
) -> NDArray[np.float64]:
    """Propeller thrust: proportional to throttle, falling linearly to 0 at the pitch speed.

    Never negative (a windmilling prop's drag is lumped into cd0).
    """
    thr = np.asarray(throttle, dtype=np.float64)
    v = np.asarray(airspeed_mps, dtype=np.float64)
    fall = clip(1.0 - v / airframe.prop_zero_thrust_speed_mps, 0.0, 1.0)
    return np.asarray(airframe.thrust_max_n * clip(thr, 0.0, 1.0) * fall, dtype=np.float64)


def stall_speed_mps(airframe: Airframe = DEFAULT_AIRFRAME, load_factor: float = 1.0) -> float:
    """Speed at which C_L max just carries load_factor x weight."""
    q_needed = load_factor * airframe.weight_n / (airframe.wing_area_m2 * airframe.cl_max)
    return math.sqrt(2.0 * q_needed / airframe.air_density_kgpm3)


# ArduPlane SITL's built-in plane (`--model plane`, plane.parm) as fsitl models it: its
# geometry (SIM_Plane: 2 kg, S 0.45 m^2, b 1.88 m) and plane.parm's limits; drag, thrust,
# rate lags and turn factor fitted by gcs_tools.airframe_check.fit_airframe to its measured
# responses under attitude targets (docs/airframe-vs-arduplane.md), rounded.
ARDUPLANE_AIRFRAME = replace(
    DEFAULT_AIRFRAME,
    mass_kg=2.0, wing_area_m2=0.45, span_m=1.88,
    cl_max=1.2,  # stall 7.6 m/s at 1 g: AIRSPEED_MIN 10 keeps a 1.3 margin
    # level 21.4 m/s at 50 % throttle (ArduPlane: 21.4), 17.0 at 30 % (16.4), 25.9 at 80 %
    # (27.5): the three-point least-squares fit
    cd0=0.0217, thrust_max_n=9.40, prop_zero_thrust_speed_mps=59.3,
    airspeed_min_mps=10.0, airspeed_cruise_mps=22.0, airspeed_max_mps=30.0,
    roll_limit_rad=math.radians(65.0),  # ROLL_LIMIT_DEG 65
    pitch_limit_rad=math.radians(20.0),  # PTCH_LIM_MIN_DEG -20 (MAX 25: one limit here)
    # the 0 -> 20 deg roll step under Table 2 gains: tau 0.39 s, 18 % overshoot, as ArduPlane
    roll_rate_tau_s=0.339, roll_rate_max_rps=4.96,
    # as fast as the fit's bounds allow: Table 2's pitch PID stays slower than ArduPlane
    pitch_rate_tau_s=0.05, pitch_rate_max_rps=6.0,
    turn_rate_factor=0.724,  # ArduPlane's turns at 20 / 30 / 40 deg: 0.71-0.73 of coordinated
)

# The shipped airframes a scenario names (vehicle.airframe)
AIRFRAMES: dict[str, Airframe] = {"default": DEFAULT_AIRFRAME, "arduplane": ARDUPLANE_AIRFRAME}


def airframe_named(name: str) -> Airframe:
    """A shipped airframe by its scenario name; ValueError naming the known ones."""
    try:
        return AIRFRAMES[name]
    except KeyError:
        raise ValueError(f"unknown airframe {name!r}: one of {', '.join(AIRFRAMES)}") from None
