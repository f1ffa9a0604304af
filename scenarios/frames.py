"""Frame conversions, the only place they live: local (x north, y east, alt up) <-> NED <-> WGS84.

Interface (every function takes arrays of points, shape (..., 3), and returns float64 arrays
of the same shape): ``local_to_ned``, ``ned_to_local``, ``ned_to_geodetic(ned, home)``,
``geodetic_to_ned(lla, home)``, ``local_to_geodetic(local, home)``,
``geodetic_to_local(lla, home)``. Geodetic points are (lat_deg, lon_deg, alt_m) on WGS84;
``home`` is anything with ``lat_deg``, ``lon_deg``, ``alt_m`` (e.g. ``schema.Home``).
``wrap_pi(angle_rad)``: the one angle wrap, to (-pi, pi], for floats and arrays alike (the
vehicle's heading state, its heading loop and the agents' course laws must agree on it).
NED and local are about home, alt measured from home's altitude along home's vertical: the
local frame is home's tangent plane, so a point at local alt h, r metres away, is about
r^2 / (2 R_earth) higher above the ellipsoid than h + home.alt_m (1.5 m at the paper's 4.4 km).
"""

from __future__ import annotations

import math
from typing import Protocol, overload

import numpy as np
import numpy.typing as npt
import pymap3d

FloatArray = npt.NDArray[np.float64]


class HomeLike(Protocol):
    """Scenario.home or anything with the same three fields (lat, lon in degrees, alt WGS84)."""

    @property
    def lat_deg(self) -> float: ...

    @property
    def lon_deg(self) -> float: ...

    @property
    def alt_m(self) -> float: ...


# From this size two reductions cost less than the remainder they can skip (np.mod is ~30x
# an addition per element); below it the reductions' calls cost more.
_WRAP_CHECK_MIN_SIZE = 64
_WRAP_CONSTANTS: dict[tuple[int, ...], tuple[FloatArray, FloatArray]] = {}


@overload
def wrap_pi(angle_rad: float) -> float: ...


@overload
def wrap_pi(angle_rad: npt.NDArray[np.floating]) -> FloatArray: ...


def wrap_pi(angle_rad: float | npt.NDArray[np.floating]) -> float | FloatArray:
    """Wrap to (-pi, pi]."""
    if isinstance(angle_rad, float | int):
        return math.pi - (math.pi - angle_rad) % (2.0 * math.pi)
    if (angle_rad.size < _WRAP_CHECK_MIN_SIZE and type(angle_rad) is np.ndarray
            and angle_rad.dtype == np.float64):
        # pi and 2 pi as arrays of the shape, since a Python float is converted on every
        # call: the same subtraction and remainder (np.mod's array and scalar loops agree)
        c = _WRAP_CONSTANTS.get(angle_rad.shape)
        if c is None:
            if len(_WRAP_CONSTANTS) > 64:
                _WRAP_CONSTANTS.clear()
            c = _WRAP_CONSTANTS[angle_rad.shape] = (
                np.full(angle_rad.shape, np.pi), np.full(angle_rad.shape, 2.0 * np.pi))
        pi, two_pi = c
        return np.asarray(np.subtract(pi, np.mod(np.subtract(pi, angle_rad), two_pi)),
                          dtype=np.float64)
    shifted = np.pi - angle_rad
    if shifted.min() >= 0.0 and shifted.max() < 2.0 * np.pi:
        # np.mod(y, 2 pi) is y itself for every y in [0, 2 pi) (fmod exact, no sign fix):
        # the same bits without the remainder. NaN fails the test and takes the full path.
        return np.asarray(np.pi - shifted, dtype=np.float64)
    return np.asarray(np.pi - np.mod(shifted, 2.0 * np.pi), dtype=np.float64)


def _points(p: npt.ArrayLike) -> FloatArray:
    a = np.asarray(p, dtype=np.float64)
    if a.shape[-1:] != (3,):
        raise ValueError(f"points must have shape (..., 3), got {a.shape}")
    return a


def local_to_ned(local: npt.ArrayLike) -> FloatArray:
    """(x north, y east, alt up) -> (north, east, down)."""
    a = _points(local)
    out: FloatArray = a * np.array([1.0, 1.0, -1.0])
    return out


def ned_to_local(ned: npt.ArrayLike) -> FloatArray:
    """(north, east, down) -> (x north, y east, alt up); the same flip of the last axis."""
    return local_to_ned(ned)


def ned_to_geodetic(ned: npt.ArrayLike, home: HomeLike) -> FloatArray:
    a = _points(ned)
    lat, lon, alt = pymap3d.ned2geodetic(
        a[..., 0], a[..., 1], a[..., 2], home.lat_deg, home.lon_deg, home.alt_m
    )
    return np.stack([np.asarray(lat), np.asarray(lon), np.asarray(alt)], axis=-1).astype(
        np.float64
    )


def geodetic_to_ned(lla: npt.ArrayLike, home: HomeLike) -> FloatArray:
    a = _points(lla)
    n, e, d = pymap3d.geodetic2ned(
        a[..., 0], a[..., 1], a[..., 2], home.lat_deg, home.lon_deg, home.alt_m
    )
    return np.stack([np.asarray(n), np.asarray(e), np.asarray(d)], axis=-1).astype(np.float64)


def local_to_geodetic(local: npt.ArrayLike, home: HomeLike) -> FloatArray:
    return ned_to_geodetic(local_to_ned(local), home)


def geodetic_to_local(lla: npt.ArrayLike, home: HomeLike) -> FloatArray:
    return ned_to_local(geodetic_to_ned(lla, home))
