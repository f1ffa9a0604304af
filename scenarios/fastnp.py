"""Small-array numpy helpers for the physics and loop hot paths (same results, less overhead).

The fleet step runs ~100 array operations per substep, so for a few aircraft numpy's Python
wrappers, not the arithmetic, set the cost. ``np.clip`` spends ~4 us in argument checks
before calling its ufunc, ``np.broadcast_to`` ~5 us building a view; these call the same
ufunc directly and skip the view when the shape already matches, bit for bit the same.

Interface: ``clip(x, lo, hi)``, ``clip_ufunc`` (that ufunc itself, for ``out=``),
``as_fleet(x, n)``, ``count_nonzero(a)`` (np.count_nonzero's C function, without its Python
wrapper's axis handling: ~0.2 us less per call).
"""

from __future__ import annotations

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
