"""Companion-side outer loops for ``--output attitude``: speed -> thrust, heading -> bank.

ArduPlane (GUIDED) and PX4 (offboard) accept attitude + thrust from a companion computer for
fixed-wing, so in this mode the agent closes the speed and heading loops itself and the
vehicle only tracks roll, pitch and thrust. The gains are the vehicle's own (read from its
SPD_* and YAW_* parameters), so both output modes fly the same loops. The agent cannot import
the fdm's PID (the process boundary is the package boundary), hence this small scalar one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field


def wrap_pi(angle_rad: float) -> float:
    """Wrap to (-pi, pi]."""
    return math.pi - (math.pi - angle_rad) % (2.0 * math.pi)


@dataclass
class ScalarPid:
    """C(s) = kp + ki/s + kd s/(tau s + 1), backward Euler, clamped integrator, output limits."""

    kp: float
    ki: float
    kd: float
    out_min: float
    out_max: float
    tau_s: float = 0.05
    integral: float = 0.0
    _d_state: float = 0.0
    _prev_error: float | None = None

    def update(self, error: float, dt_s: float, feedforward: float = 0.0) -> float:
        if self._prev_error is None:
            self._prev_error = error
        # Filtered derivative: d' = (de/dt - d) / tau, discretised exactly for a step.
        alpha = dt_s / (self.tau_s + dt_s)
        raw_d = (error - self._prev_error) / dt_s
        self._d_state += alpha * (raw_d - self._d_state)
        self._prev_error = error
        unclamped = (feedforward + self.kp * error + self.ki * self.integral
                     + self.kd * self._d_state)
        out = min(self.out_max, max(self.out_min, unclamped))
        # Conditional integration: stop integrating while saturated in the same direction.
        if out == unclamped or (unclamped > out) != (error > 0):
            self.integral += error * dt_s
        return out


@dataclass
class AttitudeOutput:
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    thrust: float


@dataclass
class AttitudeController:
    speed_pid: ScalarPid
    heading_pid: ScalarPid
    thrust_trim: float = 0.5
    initialised: bool = field(default=False)

    @staticmethod
    def from_params(params: dict[str, float], roll_limit_rad: float) -> AttitudeController:
        return AttitudeController(
            speed_pid=ScalarPid(params["SPD_KP"], params["SPD_KI"], params["SPD_KD"], -1.0, 1.0),
            heading_pid=ScalarPid(params["YAW_KP"], params["YAW_KI"], params["YAW_KD"],
                                  -roll_limit_rad, roll_limit_rad),
        )

    def update(self, airspeed_cmd_mps: float, heading_cmd_rad: float, pitch_cmd_rad: float,
               airspeed_mps: float, heading_rad: float, throttle_now: float,
               dt_s: float) -> AttitudeOutput:
        if not self.initialised:
            # Start from the throttle the vehicle flies with, so the switch is bumpless.
            self.thrust_trim = throttle_now
            self.initialised = True
        dthrust = self.speed_pid.update(airspeed_cmd_mps - airspeed_mps, dt_s)
        thrust = min(1.0, max(0.0, self.thrust_trim + dthrust))
        roll = self.heading_pid.update(wrap_pi(heading_cmd_rad - heading_rad), dt_s)
        return AttitudeOutput(roll, pitch_cmd_rad, heading_cmd_rad, thrust)
