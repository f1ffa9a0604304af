"""Frame conversions, the only place they live: local (x north, y east, alt up) <-> NED <-> WGS84.

Interface (every function takes arrays of points, shape (..., 3), and returns float64 arrays
of the same shape): ``local_to_ned``, ``ned_to_local``, ``ned_to_geodetic(ned, home)``,
``geodetic_to_ned(lla, home)``, ``local_to_geodetic(local, home)``,
``geodetic_to_local(lla, home)``. Geodetic points are (lat_deg, lon_deg, alt_m) on WGS84;
``home`` is anything with ``lat_deg``, ``lon_deg``, ``alt_m`` (e.g. ``schema.Home``).
``wrap_pi(angle_rad)``: the one angle wrap, to (-pi, pi], for floats and arrays alike (the
vehicle's heading state, its heading loop and the agents' course laws must agree on it);
``wrap_pi_array(angle, pi, two_pi, out=None)`` the same for hot paths that hold pi and 2 pi
as arrays.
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
        c = _WRAP_CONSTANTS.get(angle_rad.shape)
        if c is None:
            if len(_WRAP_CONSTANTS) > 64:
                _WRAP_CONSTANTS.clear()
            c = _WRAP_CONSTANTS[angle_rad.shape] = (
                np.full(angle_rad.shape, np.pi), np.full(angle_rad.shape, 2.0 * np.pi))
        return wrap_pi_array(angle_rad, c[0], c[1])
    return np.asarray(wrap_pi_array(angle_rad, np.pi, 2.0 * np.pi), dtype=np.float64)


def wrap_pi_array(
    angle_rad: npt.NDArray[np.floating], pi: FloatArray | float, two_pi: FloatArray | float,
    out: FloatArray | None = None,
) -> FloatArray:
    """wrap_pi of an array, given pi and 2 pi as floats or as arrays of its shape (cheaper at
    a few elements: a float operand is converted on every call), into out if given.

    The same operations either way (np.mod's array and scalar loops agree); from
    _WRAP_CHECK_MIN_SIZE elements np.mod is skipped where it changes nothing.
    """
    shifted = np.subtract(pi, angle_rad)
    if (shifted.size >= _WRAP_CHECK_MIN_SIZE and shifted.min() >= 0.0
            and shifted.max() < 2.0 * np.pi):
        # np.mod(y, 2 pi) is y itself for every y in [0, 2 pi) (fmod exact, no sign fix):
        # the same bits without the remainder. NaN fails the test and takes the full path.
        result: FloatArray = np.subtract(pi, shifted, out=out)
    else:
        result = np.subtract(pi, np.mod(shifted, two_pi), out=out)
    return result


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


def _columns(c0: npt.ArrayLike, c1: npt.ArrayLike, c2: npt.ArrayLike) -> FloatArray:
    """(..., 3) float64 from three arrays of one shape: np.stack(axis=-1)'s values, cheaper."""
    first = np.asarray(c0)
    out = np.empty((*first.shape, 3))
    out[..., 0], out[..., 1], out[..., 2] = first, c1, c2
    return out


class _GeodeticFrame:
    """The numbers of pymap3d's ned2geodetic / geodetic2ned that depend on home and the
    ellipsoid alone (WGS84), computed by the same calls, once."""

    def __init__(self, lat0_deg: float, lon0_deg: float, h0_m: float) -> None:
        ell = pymap3d.Ellipsoid.from_name("wgs84")
        self.a, self.b = a, b = ell.semimajor_axis, ell.semiminor_axis
        self.x0, self.y0, self.z0 = pymap3d.geodetic2ecef(lat0_deg, lon0_deg, h0_m, ell)
        lat0, lon0 = np.radians(lat0_deg), np.radians(lon0_deg)
        self.cos_lat0, self.sin_lat0 = np.cos(lat0), np.sin(lat0)
        self.cos_lon0, self.sin_lon0 = np.cos(lon0), np.sin(lon0)
        self.e = e = np.sqrt(a**2 - b**2)
        self.e2, self.two_e = e**2, 2 * e
        self.a_over_b = a / b
        self.lim_pi2 = math.pi / 2 - np.finfo(np.float64).eps
        self.a2, self.b2 = a**2, b**2
        # the terms in the order scenarios.frame_kernels reads them (C_* there)
        self.consts = np.array([
            a, b, self.e2, self.two_e, e, self.x0, self.y0, self.z0, self.cos_lat0,
            self.sin_lat0, self.cos_lon0, self.sin_lon0, self.a_over_b, self.lim_pi2, self.a2,
            self.b2, (b / a) ** 2], dtype=np.float64)


_GEODETIC_FRAMES: dict[tuple[float, float, float], _GeodeticFrame] = {}


def _frame(home: HomeLike) -> _GeodeticFrame:
    key = (float(home.lat_deg), float(home.lon_deg), float(home.alt_m))
    f = _GEODETIC_FRAMES.get(key)
    if f is None:
        if len(_GEODETIC_FRAMES) > 16:
            _GEODETIC_FRAMES.clear()
        f = _GEODETIC_FRAMES[key] = _GeodeticFrame(*key)
    return f


def _ned2geodetic(n: FloatArray, e: FloatArray, d: FloatArray, home: HomeLike
                  ) -> tuple[FloatArray, FloatArray, FloatArray] | None:
    """pymap3d.ned2geodetic (3.2, WGS84, degrees) for float64 points: its operations in its
    order, home's terms cached, one compiled pass (scenarios.frame_kernels). None where it
    would take a special branch (a point at the centre or on the polar axis)."""
    from scenarios.frame_kernels import ned2geodetic_kernel  # numba: loaded when first used

    f = _frame(home)
    m = n.shape[0]
    lat, lon, alt = np.empty(m), np.empty(m), np.empty(m)
    if not ned2geodetic_kernel(n, e, d, f.consts, lat, lon, alt):
        return None
    return lat, lon, alt


def ned_to_geodetic(ned: npt.ArrayLike, home: HomeLike) -> FloatArray:
    a = _points(ned)
    n, e, d = a[..., 0], a[..., 1], a[..., 2]
    fast = _ned2geodetic(n, e, d, home) if a.ndim == 2 and a.shape[0] > 0 else None
    if fast is None:
        fast = pymap3d.ned2geodetic(n, e, d, home.lat_deg, home.lon_deg, home.alt_m)
    return _columns(*fast)


def _geodetic2ned(lat: FloatArray, lon: FloatArray, h: FloatArray, home: HomeLike
                  ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """pymap3d.geodetic2ned (3.2, WGS84, degrees): geodetic2ecef of the points, minus home's,
    uvw2enu; its operations in its order, home's terms cached, one compiled pass."""
    from scenarios.frame_kernels import geodetic2ned_kernel

    f = _frame(home)
    m = lat.shape[0]
    north, east, down = np.empty(m), np.empty(m), np.empty(m)
    geodetic2ned_kernel(lat, lon, h, f.consts, north, east, down)
    return north, east, down


def geodetic_to_ned(lla: npt.ArrayLike, home: HomeLike) -> FloatArray:
    a = _points(lla)
    if a.ndim == 2 and a.dtype == np.float64:
        return _columns(*_geodetic2ned(a[..., 0], a[..., 1], a[..., 2], home))
    n, e, d = pymap3d.geodetic2ned(
        a[..., 0], a[..., 1], a[..., 2], home.lat_deg, home.lon_deg, home.alt_m
    )
    return _columns(n, e, d)


def local_to_geodetic(local: npt.ArrayLike, home: HomeLike) -> FloatArray:
    return ned_to_geodetic(local_to_ned(local), home)


def geodetic_to_local(lla: npt.ArrayLike, home: HomeLike) -> FloatArray:
    return ned_to_local(geodetic_to_ned(lla, home))
