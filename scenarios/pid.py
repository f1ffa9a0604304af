"""Vectorized discrete PID over N aircraft: filtered derivative, anti-windup, output limits.

Shared by both sides of the link: the vehicle's inner loops (fdm.loops) and an agent that
closes the speed and heading loops itself (agent.attitude, ``--output attitude``) run the
same law with the same SPD_*/YAW_* gains, so both output modes fly the same loops.

Interface: ``VectorPid(n, kp, ki, kd, deriv_tau_s, out_min, out_max, wrap_error=False)`` with
``update(setpoint, measurement, dt_s, feedforward=0, out_min=None, out_max=None) -> u`` and
``reset(mask=None)``. ``kp``, ``ki``, ``kd``, ``deriv_tau_s`` are plain attributes: a GCS
parameter change takes effect at the next update.

Continuous law: C(s) = Kp + Ki/s + Kd s / (tau s + 1).
Discretization (sample dt):
- integral: forward Euler of Ki e, stored already multiplied by Ki, so changing Ki live
  does not make the output jump;
- derivative: backward Euler of Kd s/(tau s + 1), D_k = (tau D_{k-1} - Kd (y_k - y_{k-1})) /
  (tau + dt), stable for any tau >= 0, dt > 0.
The derivative acts on the measurement, not the error: setpoints arrive as steps (the agents'
commands at 20 Hz, a GCS changing a target) and a derivative on the error would kick the
actuator at every step; on the measurement the loop's damping is unchanged.
Anti-windup by clamping (conditional integration): the integrator does not grow while the
output is saturated in the direction the error pushes.
``wrap_error`` wraps the error and the measurement difference to (-pi, pi] (heading loops).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from scenarios.fastnp import as_fleet, clip
from scenarios.frames import wrap_pi

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


class VectorPid:
    def __init__(
        self,
        n: int,
        kp: float,
        ki: float,
        kd: float,
        deriv_tau_s: float = 0.05,
        out_min: ArrayLike = -np.inf,
        out_max: ArrayLike = np.inf,
        wrap_error: bool = False,
    ) -> None:
        if n < 1:
            raise ValueError(f"VectorPid needs n >= 1, got {n}")
        self.n = n
        self.kp = float(kp)
        self.ki = float(ki)
        self.kd = float(kd)
        self.deriv_tau_s = float(deriv_tau_s)
        self.out_min = np.broadcast_to(np.asarray(out_min, dtype=np.float64), (n,)).copy()
        self.out_max = np.broadcast_to(np.asarray(out_max, dtype=np.float64), (n,)).copy()
        self.wrap_error = wrap_error
        self.integral = np.zeros(n)  # Ki-weighted: the integral term's contribution to u
        self.derivative = np.zeros(n)  # the filtered derivative term's contribution to u
        self._prev_meas = np.zeros(n)
        self._has_prev = np.zeros(n, dtype=np.bool_)
        self.last_error = np.zeros(n)

    def reset(self, mask: ArrayLike | None = None) -> None:
        """Clear integrator and derivative history for the aircraft in mask (all if None)."""
        m = np.ones(self.n, dtype=np.bool_) if mask is None else np.asarray(mask, dtype=np.bool_)
        self.integral[m] = 0.0
        self.derivative[m] = 0.0
        self._has_prev[m] = False
        self.last_error[m] = 0.0

    def update(
        self,
        setpoint: ArrayLike,
        measurement: ArrayLike,
        dt_s: float,
        feedforward: ArrayLike = 0.0,
        out_min: ArrayLike | None = None,
        out_max: ArrayLike | None = None,
    ) -> FloatArray:
        if not dt_s > 0.0:
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        sp = np.asarray(setpoint, dtype=np.float64)
        y = as_fleet(measurement, self.n)
        lo = self.out_min if out_min is None else np.asarray(out_min, dtype=np.float64)
        hi = self.out_max if out_max is None else np.asarray(out_max, dtype=np.float64)
        ff = np.asarray(feedforward, dtype=np.float64)

        err = sp - y
        dy = y - self._prev_meas
        if self.wrap_error:
            err = wrap_pi(err)
            dy = wrap_pi(dy)
        err = as_fleet(err, self.n)
        dy = np.where(self._has_prev, dy, 0.0)

        tau = max(self.deriv_tau_s, 0.0)
        self.derivative = (tau * self.derivative - self.kd * dy) / (tau + dt_s)

        i_candidate = self.integral + self.ki * err * dt_s
        u_free = ff + self.kp * err + i_candidate + self.derivative
        push = self.ki * err  # direction the integrator would move
        blocked = ((u_free > hi) & (push > 0.0)) | ((u_free < lo) & (push < 0.0))
        self.integral = np.where(blocked, self.integral, i_candidate)

        self._prev_meas = y.copy()
        self._has_prev[:] = True
        self.last_error = err.copy()
        u = ff + self.kp * err + self.integral + self.derivative
        return np.asarray(clip(u, lo, hi), dtype=np.float64)
