"""Companion-side outer loops for ``--output attitude``: speed -> thrust, heading -> bank.

ArduPlane (GUIDED) and PX4 (offboard) accept attitude + thrust from a companion computer for
fixed-wing, so in this mode the agent closes the speed and heading loops itself and the
vehicle only tracks roll, pitch and thrust. The gains are the vehicle's own (read from its
SPD_* and YAW_* parameters), so both output modes fly the same loops. The agent cannot import
the fdm, so both sides run the one PID law of ``scenarios.pid``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from scenarios.pid import VectorPid

# The vehicle's derivative filter (fdm.loops TABLE2_GAINS / TUNED_GAINS deriv_tau_s); it is
# not a parameter, so the companion uses the same constant.
DERIV_TAU_S = 0.05
# A real airframe flies at an angle of attack: pitch = flight path + alpha. With
# ``estimate_pitch_trim`` the companion adds alpha, low-passed over this long (seconds, about
# an airspeed change's settling), to the flight-path command: without it ArduPlane's plane
# (alpha -2.8 deg at 18 m/s) held 2.4 m off its altitude under the P-only vertical guidance.
PITCH_TRIM_TAU_S = 5.0
PITCH_TRIM_MAX_RAD = 0.25


@dataclass
class AttitudeOutput:
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    thrust: float


@dataclass
class AttitudeController:
    speed_pid: VectorPid
    heading_pid: VectorPid
    thrust_trim: float = 0.5
    initialised: bool = field(default=False)
    estimate_pitch_trim: bool = False  # add the angle of attack flown (PITCH_TRIM_TAU_S)
    pitch_trim_rad: float = 0.0

    @staticmethod
    def from_params(params: dict[str, float], roll_limit_rad: float) -> AttitudeController:
        return AttitudeController(
            speed_pid=VectorPid(1, params["SPD_KP"], params["SPD_KI"], params["SPD_KD"],
                                DERIV_TAU_S, -1.0, 1.0),
            heading_pid=VectorPid(1, params["YAW_KP"], params["YAW_KI"], params["YAW_KD"],
                                  DERIV_TAU_S, -roll_limit_rad, roll_limit_rad, wrap_error=True),
        )

    def update(self, airspeed_cmd_mps: float, heading_cmd_rad: float, pitch_cmd_rad: float,
               airspeed_mps: float, heading_rad: float, throttle_now: float,
               dt_s: float, pitch_rad: float = 0.0,
               flight_path_rad: float = 0.0) -> AttitudeOutput:
        """``pitch_rad``, ``flight_path_rad``: what the vehicle flies now (read only with
        ``estimate_pitch_trim``)."""
        alpha = min(max(pitch_rad - flight_path_rad, -PITCH_TRIM_MAX_RAD), PITCH_TRIM_MAX_RAD)
        if not self.initialised:
            # Start from the throttle the vehicle flies with, so the switch is bumpless.
            self.thrust_trim = throttle_now
            self.pitch_trim_rad = alpha if self.estimate_pitch_trim else 0.0
            self.initialised = True
        elif self.estimate_pitch_trim:
            self.pitch_trim_rad += (alpha - self.pitch_trim_rad) * min(dt_s / PITCH_TRIM_TAU_S,
                                                                       1.0)
        dthrust = float(self.speed_pid.update(airspeed_cmd_mps, airspeed_mps, dt_s)[0])
        thrust = min(1.0, max(0.0, self.thrust_trim + dthrust))
        roll = float(self.heading_pid.update(heading_cmd_rad, heading_rad, dt_s)[0])
        return AttitudeOutput(roll, pitch_cmd_rad + self.pitch_trim_rad, heading_cmd_rad, thrust)
