"""The go-to's steering: fly to a point and circle it, vectorized over aircraft.

One concern: the course that takes a fixed wing to a circle of radius R about a point and
keeps it there, the orbit vector field of Beard & McLain, *Small Unmanned Aircraft* (2012),
ch. 10: chi = phi + lambda (pi/2 + atan(k (d - R) / R)), phi the bearing of the aircraft seen
from the centre, d its distance, lambda = +1 clockwise, -1 counter-clockwise. Far from the
circle (d >> R) it points at the centre, on the circle it is tangent, so one law covers the
approach and the loiter (PX4 holds a reposition the same way: fly there, then loiter).

Interface: goto_course(pos_ne_m (N, 2), center_ne_m (N, 2), radius_m (N,)) -> course (N,)
    DEFAULT_LOITER_RADIUS_M (PX4's NAV_LOITER_RAD default), ORBIT_GAIN
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

DEFAULT_LOITER_RADIUS_M = 80.0  # PX4's NAV_LOITER_RAD default
# k: how hard the field turns onto the circle. 2 gives a ~R/2 approach band, slow enough for
# Table 2's heading loop (a ~37 s settling time) not to overshoot the circle badly.
ORBIT_GAIN = 2.0


def goto_course(pos_ne_m: FloatArray, center_ne_m: FloatArray, radius_m: FloatArray) -> FloatArray:
    """Course (rad from north) of the orbit vector field, per aircraft; radius > 0 clockwise."""
    rel = pos_ne_m - center_ne_m
    d = np.hypot(rel[:, 0], rel[:, 1])
    r = np.maximum(np.abs(radius_m), 1.0)
    direction = np.where(radius_m < 0.0, -1.0, 1.0)
    phi = np.arctan2(rel[:, 1], rel[:, 0])
    course: FloatArray = phi + direction * (np.pi / 2 + np.arctan(ORBIT_GAIN * (d - r) / r))
    return course
