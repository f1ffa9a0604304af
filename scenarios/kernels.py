"""Compiled scalar building blocks of the physics and loop kernels (numba, one element each).

The fleet's physics and inner loops run as numba kernels that loop over aircraft (fdm.model,
fdm.loops, scenarios.pid): at a few aircraft a numpy call costs its ~0.5 us call, not its
arithmetic. These helpers give, element by element, the bits of the numpy operations the
kernels replaced, including the cases where numpy's loops differ from the naive formula:

- ``clip_keep(x, lo, hi)``: ``np.clip`` with 1-D stride-0 or 0-d bounds (its scalar-bound
  loop): at a tie, x itself (so -0.0 clipped to [+0.0, 1] stays -0.0);
- ``clip_to_bound(x, lo, hi)``: ``np.clip`` with array bounds (or 2-D stride-0 rows): at a
  tie, the bound;
- ``maximum(a, b)``: ``np.maximum`` (NaN in a propagates; at a tie, b);
- ``wrap_pi(a)``: ``scenarios.frames.wrap_pi``, to (-pi, pi]: pi - (pi - a) mod 2 pi, with
  np.mod's sign rule (fmod, then + 2 pi where negative, +0.0 for a zero remainder).

``jit`` is the one decorator the kernels use: ``njit(cache=True)`` (no fastmath: no FMA
contraction or reassociation, so a*b + c is two roundings as numpy does it). Compiled code is
cached beside the sources, or where numba falls back to when that is not writable
(NUMBA_CACHE_DIR, else the user's cache directory); ``tests/scenarios/test_kernels.py``
checks these against numpy.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, TypeVar, cast

import numba

F = TypeVar("F", bound=Callable[..., Any])


def jit(fn: F) -> F:
    """numba.njit(cache=True), typed for mypy: the compiled function keeps fn's signature."""
    return cast(F, numba.njit(cache=True)(fn))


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
