"""Small-array numpy helpers for the physics and loop hot paths (same results, less overhead).

The fleet step runs ~100 array operations per substep, so for a few aircraft numpy's Python
wrappers, not the arithmetic, set the cost. ``np.clip`` spends ~4 us in argument checks
before calling its ufunc, ``np.broadcast_to`` ~5 us building a view; these call the same
ufunc directly and skip the view when the shape already matches, bit for bit the same.

Interface: ``clip(x, lo, hi)``, ``clip_ufunc`` (that ufunc itself, for ``out=``),
``as_fleet(x, n)``, ``count_nonzero(a)`` (np.count_nonzero's C function, without its Python
wrapper's axis handling: ~0.2 us less per call), ``hypot(x, y)`` (math.hypot element by
element, its bits: np.hypot is libm's, which differs from CPython's in ~0.5 % of cases).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy._core import _multiarray_umath, umath  # type: ignore[attr-defined]
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

# the ufunc np.clip dispatches to (NaN propagates, same rounding); numpy's stubs omit it
clip_ufunc: Callable[..., Any] = umath.clip  # type: ignore[attr-defined]
_CLIP = clip_ufunc
count_nonzero: Callable[[ArrayLike], int] = _multiarray_umath.count_nonzero


def clip(x: ArrayLike, lo: ArrayLike, hi: ArrayLike) -> FloatArray:
    """np.clip(x, lo, hi) without its argument checks."""
    out: FloatArray = _CLIP(x, lo, hi)
    return out


def as_fleet(x: ArrayLike, n: int) -> FloatArray:
    """float64 x broadcast to shape (n,): x itself when it already has that shape."""
    a = np.asarray(x, dtype=np.float64)
    if a.shape == (n,):
        return a
    return np.broadcast_to(a, (n,))


_VELTKAMP = 134217729.0  # 2**27 + 1
_HYPOT_LOOP_BELOW = 512  # rows: math.hypot one by one is cheaper than the ~45 array calls


def _two_product(x: FloatArray, y: FloatArray) -> tuple[FloatArray, FloatArray]:
    """fl(x y) and its exact error (Dekker), what fma(x, y, -fl(x y)) gives."""
    z = x * y
    tx = _VELTKAMP * x
    xh = tx - (tx - x)
    xl = x - xh
    ty = _VELTKAMP * y
    yh = ty - (ty - y)
    yl = y - yh
    return z, ((xh * yh - z) + xh * yl + xl * yh) + xl * yl


def hypot(x: FloatArray, y: FloatArray) -> FloatArray:
    """math.hypot(x[k], y[k]) for every k, bit for bit, for finite x and y: CPython's
    vector_norm (power-of-two scaling, exact squares, compensated sum, corrected root)
    column-wise, or math.hypot itself for few rows."""
    if x.size < _HYPOT_LOOP_BELOW:
        return np.array([math.hypot(a, b) for a, b in zip(x.tolist(), y.tolist(), strict=True)],
                        dtype=np.float64).reshape(x.shape)
    ax, ay = np.abs(x), np.abs(y)
    top = np.maximum(ax, ay)
    tiny = top < 2.0 ** -1000  # CPython rescales subnormals first: these one by one
    # the tiny rows (their scale overflows) and top == 0 (h = 0) are replaced below
    with np.errstate(all="ignore"):
        _, exp = np.frexp(top)
        scale = np.ldexp(1.0, -exp)
        csum = np.ones_like(top)
        frac1 = np.zeros_like(top)
        frac2 = np.zeros_like(top)
        for v in (ax * scale, ay * scale):
            hi, lo = _two_product(v, v)
            s = csum + hi
            frac2 = frac2 + ((csum - s) + hi)
            csum = s
            frac1 = frac1 + lo
        h = np.sqrt(csum - 1.0 + (frac1 + frac2))
        hi, lo = _two_product(-h, h)
        s = csum + hi
        frac2 = frac2 + ((csum - s) + hi)
        csum = s
        frac1 = frac1 + lo
        h = h + (csum - 1.0 + (frac1 + frac2)) / (2.0 * h)
        out: FloatArray = np.where(top == 0.0, 0.0, h / scale)
    for k in np.flatnonzero(tiny & (top != 0.0)).tolist():
        out.flat[k] = math.hypot(float(x.flat[k]), float(y.flat[k]))
    return out
