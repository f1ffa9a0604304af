"""Compiled scalar building blocks of the kernels (numba, one element each).

The agents' kernels (agent.neighbours, agent.field, agent.guidance) use the clips and
``maximum`` too, and ``jit`` is theirs and scenarios.frame_kernels'. The fleet's physics
and inner loops run as numba kernels that loop over aircraft (fdm.model, fdm.loops,
scenarios.pid): at a few aircraft a numpy call costs its ~0.5 us call, not its
arithmetic. These helpers give, element by element, the bits of the numpy operations the
kernels replaced, including the cases where numpy's loops differ from the naive formula:

- ``clip_keep(x, lo, hi)``: ``np.clip`` with 1-D stride-0 or 0-d bounds (its scalar-bound
  loop): at a tie, x itself (so -0.0 clipped to [+0.0, 1] stays -0.0);
- ``clip_to_bound(x, lo, hi)``: ``np.clip`` with array bounds (or 2-D stride-0 rows): at a
  tie, the bound;
- ``maximum(a, b)``: ``np.maximum`` (NaN in a propagates; at a tie, b);
- ``wrap_pi(a)``: ``scenarios.frames.wrap_pi``, to (-pi, pi]: pi - (pi - a) mod 2 pi, with
  np.mod's sign rule (fmod, then + 2 pi where negative, +0.0 for a zero remainder);
- ``numpy_sum(a)``: ``np.sum`` of a 1-D array (+0.0 plus numpy's pairwise sum), up to
  ``PAIRWISE_BLOCK`` terms.

and the PID law of scenarios.pid (whose memory layout M_* / G_* it uses):
``pid_element(mem, has_prev, gains, r, i, setpoint, y, wrap, dt, ff, lo, hi, ties_to_bound)``
(one sample of loop r for aircraft i), ``pid_reset_element(mem, has_prev, r, i)``,
``bank_update(...)`` (pid_element over every row and aircraft, PidBank.update's kernel).

``jit`` is the one decorator the kernels use (``jit_parallel`` its prange form):
``njit(cache=True)`` (no fastmath: no FMA contraction or reassociation, so a*b + c is two
roundings as numpy does it). Compiled code is
cached beside the sources, or where numba falls back to when that is not writable
(NUMBA_CACHE_DIR, else the user's cache directory); ``tests/scenarios/test_kernels.py``
checks these against numpy.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, TypeVar, cast

import numba

from scenarios.pid import (
    G_KD,
    G_KI,
    G_KP,
    G_TAU,
    M_DERIVATIVE,
    M_ERROR,
    M_INTEGRAL,
    M_PREV,
    BoolArray,
    FloatArray,
)

F = TypeVar("F", bound=Callable[..., Any])


def jit(fn: F) -> F:
    """numba.njit(cache=True), typed for mypy: the compiled function keeps fn's signature."""
    return cast(F, numba.njit(cache=True)(fn))


def jit_parallel(fn: F) -> F:
    """jit with parallel=True: ``numba.prange`` loops run on numba's thread pool."""
    return cast(F, numba.njit(cache=True, parallel=True)(fn))


_PI = math.pi
_TWO_PI = 2.0 * math.pi


@jit
def clip_keep(x: float, lo: float, hi: float) -> float:
    t = lo if x < lo else x
    return hi if t > hi else t


@jit
def clip_to_bound(x: float, lo: float, hi: float) -> float:
    if x != x:
        return x
    t = x if x > lo else lo
    return t if t < hi else hi


@jit
def maximum(a: float, b: float) -> float:
    if a != a:
        return a
    return a if a > b else b


@jit
def wrap_pi(a: float) -> float:
    # numba's float % is CPython's float_rem: fmod, then the sign fix np.mod applies too
    return _PI - (_PI - a) % _TWO_PI


# numpy's pairwise summation: below this many terms a plain loop, up to PAIRWISE_BLOCK eight
# running partial sums, above it halves (numpy/_core/src/umath/loops_utils.h.src)
PAIRWISE_BLOCK = 128


@jit
def numpy_sum(a: FloatArray) -> float:
    """np.sum of a contiguous 1-D float64 array of at most PAIRWISE_BLOCK terms, its bits:
    the identity +0.0 plus numpy's pairwise sum (8 partial sums from 8 terms on)."""
    n = a.shape[0]
    if n < 8:
        res = -0.0
        for i in range(n):
            res += a[i]
        return 0.0 + res
    r0, r1, r2, r3, r4, r5, r6, r7 = a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7]
    i = 8
    while i < n - n % 8:
        r0 += a[i]
        r1 += a[i + 1]
        r2 += a[i + 2]
        r3 += a[i + 3]
        r4 += a[i + 4]
        r5 += a[i + 5]
        r6 += a[i + 6]
        r7 += a[i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[i]
        i += 1
    return float(0.0 + res)


@jit
def pid_element(mem: FloatArray, has_prev: BoolArray, gains: FloatArray, r: int, i: int,
                setpoint: float, y: float, wrap: bool, dt: float, ff: float, lo: float,
                hi: float, ties_to_bound: bool) -> float:
    """One sample of loop r for aircraft i: updates mem[:, r, i] and has_prev[r, i], returns u.

    The operations, in order, of the numpy law this replaced (tests/scenarios/test_kernels.py
    holds it as the reference)."""
    err = setpoint - y
    dy = y - mem[M_PREV, r, i]
    if wrap:
        err = wrap_pi(err)
        dy = wrap_pi(dy)
    if not has_prev[r, i]:
        dy = 0.0
    kp, ki, kd, tau = gains[r, G_KP], gains[r, G_KI], gains[r, G_KD], gains[r, G_TAU]
    integral = mem[M_INTEGRAL, r, i]
    derivative = (tau * mem[M_DERIVATIVE, r, i] - kd * dy) / (tau + dt)
    push = ki * err  # direction the integrator would move
    i_candidate = integral + push * dt
    proportional = ff + kp * err
    u = proportional + i_candidate + derivative
    # blocked: saturated and pushing further
    if (u > hi and push > 0.0) or (u < lo and push < 0.0):
        u = proportional + integral + derivative
    else:
        integral = i_candidate
    mem[M_INTEGRAL, r, i] = integral
    mem[M_DERIVATIVE, r, i] = derivative
    mem[M_PREV, r, i] = y
    mem[M_ERROR, r, i] = err
    has_prev[r, i] = True
    return clip_to_bound(u, lo, hi) if ties_to_bound else clip_keep(u, lo, hi)


@jit
def pid_reset_element(mem: FloatArray, has_prev: BoolArray, r: int, i: int) -> None:
    """PidBank.reset of loop r for aircraft i."""
    mem[M_INTEGRAL, r, i] = mem[M_DERIVATIVE, r, i] = mem[M_ERROR, r, i] = 0.0
    has_prev[r, i] = False


@jit
def bank_update(mem: FloatArray, has_prev: BoolArray, gains: FloatArray, wrap: BoolArray,
                setpoint: FloatArray, measurement: FloatArray, dt: float,
                feedforward: FloatArray, lo: FloatArray, hi: FloatArray, ties_to_bound: bool,
                u: FloatArray) -> None:
    """pid_element over every row r and aircraft i, u[r, i] its output."""
    for r in range(setpoint.shape[0]):
        for i in range(setpoint.shape[1]):
            u[r, i] = pid_element(mem, has_prev, gains, r, i, setpoint[r, i], measurement[r, i],
                                  wrap[r], dt, feedforward[r, i], lo[r, i], hi[r, i],
                                  ties_to_bound)
