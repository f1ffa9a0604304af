"""Vectorized discrete PID over N aircraft: filtered derivative, anti-windup, output limits.

Shared by both sides of the link: the vehicle's inner loops (fdm.loops) and an agent that
closes the speed and heading loops itself (agent.attitude, ``--output attitude``) run the
same law with the same SPD_*/YAW_* gains, so both output modes fly the same loops.

Interface: ``PidBank(n, rows, wrap_rows=())``: R loops over N aircraft as (R, N) arrays, each
row its own gains and output limits (the vehicle's speed, pitch and yaw loops);
``set_gains(kp, ki, kd, deriv_tau_s)`` (one value per row, the next update uses them),
``update(setpoint, measurement, dt_s, feedforward, limits) -> u`` ((R, N) each; ``limits``
a ``PidLimits`` from ``limits(out_min, out_max)``), ``reset(rows, mask=None)``; its memory
``mem`` (4, R, N) with the views ``integral``, ``derivative``, ``prev_meas``, ``last_error``,
and ``has_prev``. ``VectorPid(n, kp, ki, kd, deriv_tau_s, out_min, out_max, wrap_error=False)``
is its one-row case: ``update(setpoint, measurement, dt_s, feedforward=0, out_min=None,
out_max=None) -> u`` and ``reset(mask=None)``; ``kp``, ``ki``, ``kd``, ``deriv_tau_s`` are
plain attributes: a GCS parameter change takes effect at the next update.
The law itself is ``scenarios.kernels.pid_element``, a compiled one-element function
(numba) that ``kernels.bank_update`` loops over rows and aircraft for update() and that
fdm.loops' kernel calls for its three rows: one implementation for every caller. numba is
imported at the first update(), so an agent flying velocity setpoints never loads it.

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
The final clip keeps the tie rule of the numpy code this replaced (scenarios.kernels): a
bank's limits and a VectorPid's array limits clip a tie to the bound, 0-d limits given to
VectorPid.update keep u (the two differ only on signed zeros).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

# rows of a bank's memory, mem[k] (R, N): what the law keeps between samples, and the error
M_INTEGRAL, M_DERIVATIVE, M_PREV, M_ERROR = 0, 1, 2, 3
# columns of a bank's gains, (R, 4)
G_KP, G_KI, G_KD, G_TAU = 0, 1, 2, 3


class PidLimits(NamedTuple):
    """A PidBank's (R, N) output limits."""

    lo: FloatArray
    hi: FloatArray


class PidBank:
    """R loops over N aircraft, (R, N) arrays; ``wrap_rows`` wrap their errors (headings)."""

    def __init__(self, n: int, rows: int, wrap_rows: Sequence[int] = ()) -> None:
        if n < 1 or rows < 1:
            raise ValueError(f"PidBank needs n >= 1 and rows >= 1, got {n}, {rows}")
        self.n, self.rows = n, rows
        self.wrap_rows = tuple(wrap_rows)
        self.wrap = np.zeros(rows, dtype=np.bool_)
        self.wrap[list(self.wrap_rows)] = True
        self.mem = np.zeros((4, rows, n))  # integral, derivative, prev_meas, last_error
        self.has_prev = np.zeros((rows, n), dtype=np.bool_)
        self.gains = np.zeros((rows, 4))  # kp, ki, kd, tau per row
        self._gains: tuple[tuple[float, ...], ...] = ()

    @property
    def integral(self) -> FloatArray:
        """Ki-weighted: the integral term's contribution to u."""
        out: FloatArray = self.mem[M_INTEGRAL]
        return out

    @property
    def derivative(self) -> FloatArray:
        """The filtered derivative term's contribution to u."""
        out: FloatArray = self.mem[M_DERIVATIVE]
        return out

    @property
    def prev_meas(self) -> FloatArray:
        out: FloatArray = self.mem[M_PREV]
        return out

    @property
    def last_error(self) -> FloatArray:
        out: FloatArray = self.mem[M_ERROR]
        return out

    def rows_of(self, values: Sequence[float]) -> FloatArray:
        """(len(values), n) array, row r all values[r]."""
        return np.repeat(np.array(values, dtype=np.float64)[:, None], self.n, axis=1)

    def limits(self, out_min: Sequence[float], out_max: Sequence[float]) -> PidLimits:
        """The output limits of update() from one (min, max) per row."""
        return PidLimits(self.rows_of(out_min), self.rows_of(out_max))

    def set_gains(self, kp: Sequence[float], ki: Sequence[float], kd: Sequence[float],
                  deriv_tau_s: float) -> None:
        gains = (tuple(kp), tuple(ki), tuple(kd), (deriv_tau_s,))
        if gains != self._gains:
            self._gains = gains
            self.gains[:, G_KP], self.gains[:, G_KI], self.gains[:, G_KD] = kp, ki, kd
            self.gains[:, G_TAU] = max(deriv_tau_s, 0.0)

    def reset(self, rows: slice | int, mask: ArrayLike | None = None) -> None:
        """Clear the history of rows for the aircraft in mask (all if None)."""
        m = slice(None) if mask is None else np.asarray(mask, dtype=np.bool_)
        for k in (M_INTEGRAL, M_DERIVATIVE, M_ERROR):
            self.mem[k, rows, m] = 0.0
        self.has_prev[rows, m] = False

    def update(self, setpoint: FloatArray, measurement: FloatArray, dt_s: float,
               feedforward: FloatArray, limits: PidLimits,
               ties_to_bound: bool = True) -> FloatArray:
        """u, (R, N), for setpoint and measurement (R, N, C-contiguous float64);
        ``ties_to_bound`` False: the final clip keeps u at a tie (float limits)."""
        if not dt_s > 0.0:
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        if not self._gains:
            raise RuntimeError("PidBank.set_gains must be called before update")
        from scenarios.kernels import bank_update  # numba on first use: see the docstring

        u = np.empty((self.rows, self.n))
        bank_update(self.mem, self.has_prev, self.gains, self.wrap, setpoint, measurement,
                    float(dt_s), feedforward, limits.lo, limits.hi, ties_to_bound, u)
        return u


def _row(x: ArrayLike, n: int) -> FloatArray:
    """x as a C-contiguous (1, n) float64 row (the kernels take one layout)."""
    return np.ascontiguousarray(np.broadcast_to(np.asarray(x, dtype=np.float64), (n,)))[None]


class VectorPid:
    """One loop over N aircraft: a one-row PidBank whose gains are plain attributes."""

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
        self._bank = PidBank(n, 1, wrap_rows=(0,) if wrap_error else ())

    @property
    def integral(self) -> FloatArray:
        out: FloatArray = self._bank.integral[0]
        return out

    @property
    def derivative(self) -> FloatArray:
        out: FloatArray = self._bank.derivative[0]
        return out

    @property
    def last_error(self) -> FloatArray:
        out: FloatArray = self._bank.last_error[0]
        return out

    def reset(self, mask: ArrayLike | None = None) -> None:
        """Clear integrator and derivative history for the aircraft in mask (all if None)."""
        self._bank.reset(0, mask)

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
        n = self.n
        lo = self.out_min if out_min is None else np.asarray(out_min, dtype=np.float64)
        hi = self.out_max if out_max is None else np.asarray(out_max, dtype=np.float64)
        # numpy's clip ran its scalar-bound loop (ties keep u) for two 0-d limits
        ties_to_bound = not (lo.ndim == 0 and hi.ndim == 0)
        self._bank.set_gains((self.kp,), (self.ki,), (self.kd,), self.deriv_tau_s)
        u = self._bank.update(_row(setpoint, n), _row(measurement, n), dt_s,
                              _row(feedforward, n), PidLimits(_row(lo, n), _row(hi, n)),
                              ties_to_bound)
        out: FloatArray = u[0]
        return out
