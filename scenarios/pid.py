"""Vectorized discrete PID over N aircraft: filtered derivative, anti-windup, output limits.

Shared by both sides of the link: the vehicle's inner loops (fdm.loops) and an agent that
closes the speed and heading loops itself (agent.attitude, ``--output attitude``) run the
same law with the same SPD_*/YAW_* gains, so both output modes fly the same loops.

Interface: ``VectorPid(n, kp, ki, kd, deriv_tau_s, out_min, out_max, wrap_error=False)`` with
``update(setpoint, measurement, dt_s, feedforward=0, out_min=None, out_max=None) -> u`` and
``reset(mask=None)``. ``kp``, ``ki``, ``kd``, ``deriv_tau_s`` are plain attributes: a GCS
parameter change takes effect at the next update.
``PidBank(n, rows, wrap_rows=())``: R loops over N aircraft as (R, N) arrays, each row its own
gains and output limits, in one set of array operations (the vehicle's speed, pitch and yaw
loops); ``set_gains(kp, ki, kd, deriv_tau_s)`` (one value per row, the next update uses them),
``update(setpoint, measurement, dt_s, feedforward, limits) -> u`` ((R, N) each; ``limits``
a ``PidLimits`` from ``limits(out_min, out_max)``), ``reset(rows, mask=None)``. Row r
computes bit for bit what a VectorPid with row r's gains and limits computes: both run
``_law``.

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

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from scenarios.fastnp import as_fleet, clip, count_nonzero
from scenarios.frames import wrap_pi, wrap_pi_array

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
Operand = FloatArray | float  # a law operand: a float or an array of the same values


def _law(
    err: FloatArray, dy: FloatArray, integral: FloatArray, derivative: FloatArray,
    kp: Operand, ki: Operand, kd: Operand, tau: Operand, tau_dt: Operand, dt: Operand,
    ff: Operand, lo: Operand, hi: Operand, zero: Operand, clip_lo: Operand, clip_hi: Operand,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """One sample of the law: (u, integral, derivative). tau_dt is tau + dt; the operands
    may be floats or arrays of the same values (the same IEEE operations either way);
    clip_lo / clip_hi are lo / hi for the final clip, whose loop for float bounds differs
    from its array loop on signed zeros."""
    derivative = (tau * derivative - kd * dy) / tau_dt
    push = ki * err  # direction the integrator would move
    i_candidate = integral + push * dt
    proportional = ff + kp * err
    u_free = proportional + i_candidate + derivative
    above, below = u_free > hi, u_free < lo
    # blocked: saturated and pushing further; with nothing saturated nothing is blocked
    if count_nonzero(above) or count_nonzero(below):
        blocked = (above & (push > zero)) | (below & (push < zero))
    else:
        blocked = None
    if blocked is not None and count_nonzero(blocked):
        integral = np.where(blocked, integral, i_candidate)
        u = proportional + integral + derivative
    else:  # nothing blocked: the integral is the candidate and u is u_free itself
        integral, u = i_candidate, u_free
    return np.asarray(clip(u, clip_lo, clip_hi), dtype=np.float64), integral, derivative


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
        u, self.integral, self.derivative = _law(
            err, dy, self.integral, self.derivative, self.kp, self.ki, self.kd, tau,
            tau + dt_s, dt_s, ff, lo, hi, 0.0, lo, hi,
        )
        self._prev_meas = y.copy()
        self._has_prev[:] = True
        self.last_error = err.copy()
        return u


class PidLimits(NamedTuple):
    """A PidBank's (R, N) output limits; clip_lo / clip_hi the same values as stride-0 rows."""

    lo: FloatArray
    hi: FloatArray
    clip_lo: FloatArray
    clip_hi: FloatArray


class PidBank:
    """R loops over N aircraft, (R, N) arrays; ``wrap_rows`` wrap their errors (headings).

    At a few aircraft each array operation costs its call, so one (R, N) operation in place
    of R (N,) ones divides the loops' cost by about R. Gains and limits are (R, N) arrays of
    the row's float (``rows_of``); the final clip gets them as stride-0 rows, so numpy runs
    the scalar-bound loop a VectorPid given floats runs (it differs from the array loop on
    signed zeros).
    """

    def __init__(self, n: int, rows: int, wrap_rows: Sequence[int] = ()) -> None:
        if n < 1 or rows < 1:
            raise ValueError(f"PidBank needs n >= 1 and rows >= 1, got {n}, {rows}")
        self.n, self.rows = n, rows
        self.wrap_rows = tuple(wrap_rows)
        self.integral = np.zeros((rows, n))
        self.derivative = np.zeros((rows, n))
        self.prev_meas = np.zeros((rows, n))
        self.has_prev = np.zeros((rows, n), dtype=np.bool_)
        self._all_prev = False  # has_prev is all True: its np.where changes nothing
        self.last_error = np.zeros((rows, n))
        self._gains: tuple[tuple[float, ...], ...] = ()
        self._dt_s = math.nan
        self._zero = self.rows_of([0.0] * rows)
        self._pi, self._two_pi = np.full(n, np.pi), np.full(n, 2.0 * np.pi)

    def rows_of(self, values: Sequence[float]) -> FloatArray:
        """(len(values), n) read-only array, row r all values[r]: a copy at a few aircraft,
        where a stride-0 operand costs more per call, a stride-0 view from 256 on."""
        col = np.array(values, dtype=np.float64)[:, None]
        if self.n >= 256:
            return np.broadcast_to(col, (len(values), self.n))
        a = np.repeat(col, self.n, axis=1)
        a.flags.writeable = False
        return a

    def limits(self, out_min: Sequence[float], out_max: Sequence[float]) -> PidLimits:
        """The output limits of update() from one (min, max) per row."""
        def stride0(values: Sequence[float]) -> FloatArray:
            return np.broadcast_to(np.array(values, dtype=np.float64)[:, None],
                                   (len(values), self.n))

        return PidLimits(self.rows_of(out_min), self.rows_of(out_max), stride0(out_min),
                         stride0(out_max))

    def set_gains(self, kp: Sequence[float], ki: Sequence[float], kd: Sequence[float],
                  deriv_tau_s: float) -> None:
        gains = (tuple(kp), tuple(ki), tuple(kd), (deriv_tau_s,))
        if gains != self._gains:
            self._gains = gains
            self._dt_s = math.nan  # tau + dt is rebuilt at the next update
            self._kp, self._ki, self._kd = self.rows_of(kp), self.rows_of(ki), self.rows_of(kd)
            self._tau_f = max(deriv_tau_s, 0.0)
            self._tau = self.rows_of([self._tau_f] * self.rows)

    def reset(self, rows: slice | int, mask: ArrayLike | None = None) -> None:
        """Clear the history of rows for the aircraft in mask (all if None)."""
        m = slice(None) if mask is None else np.asarray(mask, dtype=np.bool_)
        for a in (self.integral, self.derivative, self.last_error):
            a[rows, m] = 0.0
        self.has_prev[rows, m] = False
        self._all_prev = False

    def update(self, setpoint: FloatArray, measurement: FloatArray, dt_s: float,
               feedforward: FloatArray, limits: PidLimits) -> FloatArray:
        """u, (R, N), for setpoint and measurement (R, N); measurement is kept, not copied."""
        if not dt_s > 0.0:
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        if not self._gains:
            raise RuntimeError("PidBank.set_gains must be called before update")
        if dt_s != self._dt_s:
            self._dt_s = dt_s
            self._dt = self.rows_of([dt_s] * self.rows)
            self._tau_dt = self.rows_of([self._tau_f + dt_s] * self.rows)
        y = measurement
        err = setpoint - y
        dy = y - self.prev_meas
        for r in self.wrap_rows:
            wrap_pi_array(err[r], self._pi, self._two_pi, out=err[r])
            wrap_pi_array(dy[r], self._pi, self._two_pi, out=dy[r])
        if not self._all_prev:
            dy = np.where(self.has_prev, dy, 0.0)
        u, self.integral, self.derivative = _law(
            err, dy, self.integral, self.derivative, self._kp, self._ki, self._kd, self._tau,
            self._tau_dt, self._dt, feedforward, limits.lo, limits.hi, self._zero,
            limits.clip_lo, limits.clip_hi,
        )
        self.prev_meas = y
        if not self._all_prev:
            self.has_prev[:] = True
            self._all_prev = True
        self.last_error = err
        return u
