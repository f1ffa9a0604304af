"""Compiled passes of scenarios.frames' geodetic conversions (numba, one loop over points).

One concern: pymap3d's ned2geodetic / geodetic2ned (3.2, WGS84, degrees) as frames.py had
them in numpy, operation for operation in the same order, so the bits are pymap3d's
(tests/scenarios/test_frames.py compares them with pymap3d itself). At a few aircraft each
numpy call of those ~40 costs its ~1 us call, not its arithmetic. Kept apart from frames.py
so that importing the frames does not load numba; frames imports this when first converting.

Interface (``consts``: frames._GeodeticFrame.consts, the home's and ellipsoid's terms):
    ned2geodetic_kernel(n, e, d, consts, lat_deg, lon_deg, alt_m) -> bool
        # False where pymap3d takes a special branch (a point at the centre or on the
        # polar axis): the outputs are then unusable and the caller asks pymap3d itself
    geodetic2ned_kernel(lat_deg, lon_deg, alt_m, consts, north, east, down) -> None
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from scenarios.kernels import jit

FloatArray = NDArray[np.float64]

# consts' layout (frames._GeodeticFrame)
C_A, C_B, C_E2, C_TWO_E, C_E, C_X0, C_Y0, C_Z0 = 0, 1, 2, 3, 4, 5, 6, 7
C_COS_LAT0, C_SIN_LAT0, C_COS_LON0, C_SIN_LON0, C_A_OVER_B, C_LIM_PI2 = 8, 9, 10, 11, 12, 13
C_A2, C_B2, C_BA2 = 14, 15, 16
_RAD2DEG = 180.0 / math.pi  # np.degrees' factor
_DEG2RAD = math.pi / 180.0  # np.radians'


@jit
def ned2geodetic_kernel(n: FloatArray, e: FloatArray, d: FloatArray, consts: FloatArray,
                        lat_deg: FloatArray, lon_deg: FloatArray, alt_m: FloatArray) -> bool:
    a, b, e2, two_e, ecc = consts[C_A], consts[C_B], consts[C_E2], consts[C_TWO_E], consts[C_E]
    cos_lat0, sin_lat0 = consts[C_COS_LAT0], consts[C_SIN_LAT0]
    cos_lon0, sin_lon0 = consts[C_COS_LON0], consts[C_SIN_LON0]
    lim = consts[C_LIM_PI2]
    for i in range(n.shape[0]):
        # enu2ecef(e, n, -d): enu2uvw, then home's ECEF added
        up = -d[i]
        t = cos_lat0 * up - sin_lat0 * n[i]
        w = sin_lat0 * up + cos_lat0 * n[i]
        u = cos_lon0 * t - sin_lon0 * e[i]
        v = sin_lon0 * t + cos_lon0 * e[i]
        x, y, z = consts[C_X0] + u, consts[C_Y0] + v, consts[C_Z0] + w
        # ecef2geodetic (You 2000)
        r = math.sqrt(x * x + y * y + z * z)
        r2_e2 = r * r - e2
        u = math.sqrt(0.5 * r2_e2 + 0.5 * math.hypot(r2_e2, two_e * z))
        hxy = math.hypot(x, y)
        hue = math.hypot(u, ecc)
        # isclose(u, 0) | isclose(hxy, 0): |.| <= atol 1e-8 (NaN and inf are not close)
        if abs(u) <= 1e-8 or abs(hxy) <= 1e-8:
            return False
        beta = math.atan(hue / u * z / hxy)
        # a * huE * 1 / cos(Beta): x * 1 is x, exactly
        beta = beta + ((b * u - a * hue + e2) * math.sin(beta)) / (
            a * hue / math.cos(beta) - e2 * math.cos(beta))
        lat = math.atan(consts[C_A_OVER_B] * math.tan(beta))
        lon = math.atan2(y, x)
        cos_beta = math.cos(beta)
        if beta >= lim:  # pymap3d's float32 patches: never at our sizes
            lat, cos_beta = math.pi / 2, 0.0
        elif beta <= -lim:
            lat, cos_beta = -math.pi / 2, 0.0
        alt = math.hypot(z - b * math.sin(beta), hxy - a * cos_beta)
        if x * x / consts[C_A2] + y * y / consts[C_A2] + z * z / consts[C_B2] < 1:
            alt = -alt
        lat_deg[i], lon_deg[i], alt_m[i] = lat * _RAD2DEG, lon * _RAD2DEG, alt
    return True


@jit
def geodetic2ned_kernel(lat_deg: FloatArray, lon_deg: FloatArray, h: FloatArray,
                        consts: FloatArray, north: FloatArray, east: FloatArray,
                        down: FloatArray) -> None:
    a, b = consts[C_A], consts[C_B]
    cos_lat0, sin_lat0 = consts[C_COS_LAT0], consts[C_SIN_LAT0]
    cos_lon0, sin_lon0 = consts[C_COS_LON0], consts[C_SIN_LON0]
    for i in range(lat_deg.shape[0]):
        lat, lon = lat_deg[i] * _DEG2RAD, lon_deg[i] * _DEG2RAD
        cos_lat = math.cos(lat)
        n_curv = consts[C_A2] / math.hypot(a * cos_lat, b * math.sin(lat))
        n_alt = n_curv + h[i]
        u = n_alt * cos_lat * math.cos(lon) - consts[C_X0]
        v = n_alt * cos_lat * math.sin(lon) - consts[C_Y0]
        w = (n_curv * consts[C_BA2] + h[i]) * math.sin(lat) - consts[C_Z0]
        t = cos_lon0 * u + sin_lon0 * v
        east[i] = -sin_lon0 * u + cos_lon0 * v
        up = cos_lat0 * t + sin_lat0 * w
        north[i] = -sin_lat0 * t + cos_lat0 * w
        down[i] = -up
