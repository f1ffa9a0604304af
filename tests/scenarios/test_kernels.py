"""scenarios.kernels and scenarios.pid's compiled law: the bits of the numpy code they replaced."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.typing import NDArray

from scenarios import kernels
from scenarios.fastnp import clip_ufunc
from scenarios.frames import wrap_pi, wrap_pi_array
from scenarios.pid import PidBank, VectorPid

FloatArray = NDArray[np.float64]
EDGES = [0.0, -0.0, 1.0, -1.0, math.pi, -math.pi, 2 * math.pi, -2 * math.pi, 3 * math.pi,
         math.nextafter(math.pi, 0.0), math.nextafter(-math.pi, 0.0), 1e-300, -1e-300]


def _values(rng: np.random.Generator, n: int = 4000) -> FloatArray:
    x = np.concatenate([rng.uniform(-10, 10, n), rng.normal(0, 1e-3, n), np.array(EDGES)])
    return np.asarray(x, dtype=np.float64)


def _bits(x: object) -> bytes:
    return np.asarray(x, dtype=np.float64).tobytes()


def test_scalar_helpers_give_numpys_bits() -> None:
    rng = np.random.default_rng(3)
    x = _values(rng)
    for lo, hi in [(0.0, 1.0), (-0.0, 1.0), (-1.0, 0.0), (-1.0, -0.0), (-0.5, 0.5)]:
        n = x.size
        # np.clip with 1-D stride-0 bounds (the model's constants): ties keep x
        keep = clip_ufunc(x, np.broadcast_to(np.float64(lo), (n,)),
                          np.broadcast_to(np.float64(hi), (n,)))
        # with array bounds: ties go to the bound
        bound = clip_ufunc(x, np.full(n, lo), np.full(n, hi))
        assert _bits([kernels.clip_keep(v, lo, hi) for v in x]) == _bits(keep), (lo, hi)
        assert _bits([kernels.clip_to_bound(v, lo, hi) for v in x]) == _bits(bound), (lo, hi)
    assert np.signbit(kernels.clip_keep(-0.0, 0.0, 1.0))
    assert not np.signbit(kernels.clip_to_bound(-0.0, 0.0, 1.0))
    for b in (1.0, 0.0, -0.0):
        ref = np.maximum(x, np.full(x.size, b))
        assert _bits([kernels.maximum(v, b) for v in x]) == _bits(ref)
    wrapped = wrap_pi_array(x, np.full(x.size, np.pi), np.full(x.size, 2 * np.pi))
    assert _bits([kernels.wrap_pi(v) for v in x]) == _bits(wrapped)
    assert _bits([kernels.wrap_pi(v) for v in x]) == _bits(wrap_pi(x))
    assert math.isnan(kernels.clip_keep(math.nan, 0.0, 1.0))
    assert math.isnan(kernels.clip_to_bound(math.nan, 0.0, 1.0))
    assert math.isnan(kernels.maximum(math.nan, 1.0))


class ReferenceBank:
    """PidBank as numpy computed it before the law was compiled (commit 69329c8)."""

    def __init__(self, n: int, rows: int, wrap_rows: tuple[int, ...]) -> None:
        self.n, self.rows, self.wrap_rows = n, rows, wrap_rows
        self.integral = np.zeros((rows, n))
        self.derivative = np.zeros((rows, n))
        self.prev_meas = np.zeros((rows, n))
        self.has_prev = np.zeros((rows, n), dtype=np.bool_)
        self.last_error = np.zeros((rows, n))

    def reset(self, rows: slice, mask: NDArray[np.bool_]) -> None:
        for a in (self.integral, self.derivative, self.last_error):
            a[rows, mask] = 0.0
        self.has_prev[rows, mask] = False

    def update(self, sp: FloatArray, y: FloatArray, dt: float, ff: FloatArray,
               kp: FloatArray, ki: FloatArray, kd: FloatArray, tau: float,
               lo: FloatArray, hi: FloatArray, clip_bounds: str) -> FloatArray:
        err = sp - y
        dy = y - self.prev_meas
        for r in self.wrap_rows:
            err[r] = wrap_pi(err[r])
            dy[r] = wrap_pi(dy[r])
        dy = np.where(self.has_prev, dy, 0.0)
        derivative = (tau * self.derivative - kd * dy) / (tau + dt)
        push = ki * err
        i_candidate = self.integral + push * dt
        proportional = ff + kp * err
        u_free = proportional + i_candidate + derivative
        blocked = ((u_free > hi) & (push > 0.0)) | ((u_free < lo) & (push < 0.0))
        integral = np.where(blocked, self.integral, i_candidate)
        u = np.where(blocked, proportional + integral + derivative, u_free)
        if clip_bounds == "0-d":  # VectorPid.update given float limits
            u = np.array([clip_ufunc(u[r], lo[r, 0], hi[r, 0]) for r in range(self.rows)])
        elif clip_bounds == "rows":  # the bank clipped with stride-0 rows of its row limits
            u = clip_ufunc(u, np.broadcast_to(lo[:, :1], lo.shape),
                           np.broadcast_to(hi[:, :1], hi.shape))
        else:  # VectorPid's (n,) limit arrays
            u = clip_ufunc(u, lo, hi)
        self.integral, self.derivative = integral, derivative
        self.prev_meas = y.copy()
        self.has_prev[:] = True
        self.last_error = err
        return np.asarray(u, dtype=np.float64)


@pytest.mark.parametrize("n", [1, 5, 300])
def test_pid_bank_gives_the_bits_of_the_numpy_law(n: int) -> None:
    # saturation against zero limits (signed-zero ties), heading wraps, resets, gain changes
    rng = np.random.default_rng(11)
    lo_r, hi_r = (-1.0, -0.0, -0.7), (1.0, 1.0, 0.7)  # clip(+0, -0, 1): a tie
    bank, ref = PidBank(n, 3, wrap_rows=(2,)), ReferenceBank(n, 3, (2,))
    limits = bank.limits(lo_r, hi_r)
    gains = np.array([[1.5, 0.1, 0.8], [1.0, 0.5, 0.05], [1.2, 0.05, 0.6]])
    for k in range(300):
        if k % 97 == 50:
            gains[1, 0] *= 1.3
        bank.set_gains(gains[:, 0].tolist(), gains[:, 1].tolist(), gains[:, 2].tolist(), 0.05)
        sp = rng.uniform(-4, 4, (3, n))
        y = rng.uniform(-4, 4, (3, n))
        if k % 5 == 0:  # outputs exactly +0: sp == y == 0 without history
            m = rng.random(n) < 0.5
            sp[:, m] = y[:, m] = 0.0
            bank.reset(slice(None), m)
            ref.reset(slice(None), m)
        ff = np.zeros((3, n))
        ff[1] = rng.choice([0.0, -0.0, 0.5], n)
        u = bank.update(sp, y, 0.01, ff, limits)
        kp, ki, kd = (np.repeat(gains[:, j:j + 1], n, 1) for j in range(3))
        expected = ref.update(sp, y, 0.01, ff, kp, ki, kd, 0.05, limits.lo, limits.hi, "rows")
        assert u.tobytes() == expected.tobytes(), k
        for a, b in ((bank.integral, ref.integral), (bank.derivative, ref.derivative),
                     (bank.last_error, ref.last_error)):
            assert a.tobytes() == b.tobytes(), k
        if k % 31 == 7:
            mask = rng.random(n) < 0.5
            bank.reset(slice(1, 3), mask)
            ref.reset(slice(1, 3), mask)


def test_vector_pid_is_the_one_row_bank_with_numpys_clip_rules() -> None:
    rng = np.random.default_rng(2)
    n = 6
    for given in (False, True):  # limits as constructor arrays, or floats to update()
        pid = VectorPid(n, 1.0, 0.5, 0.1, 0.05, out_min=-0.0, out_max=1.0)
        ref = ReferenceBank(n, 1, ())
        kp, ki, kd = (np.full((1, n), v) for v in (1.0, 0.5, 0.1))
        for _ in range(200):
            y = rng.choice([0.0, 0.3, -0.2], n)
            sp = np.where(rng.random(n) < 0.5, y, rng.uniform(-1, 1, n))
            fresh = rng.random(n) < 0.3  # u exactly +0 where sp == y == 0: a tie at -0
            pid.reset(fresh)
            ref.reset(slice(None), fresh)
            u = (pid.update(sp, y, 0.01, out_min=-0.0, out_max=1.0) if given
                 else pid.update(sp, y, 0.01))
            expected = ref.update(sp[None], y[None].copy(), 0.01, np.zeros((1, n)), kp, ki, kd,
                                  0.05, np.full((1, n), -0.0), np.ones((1, n)),
                                  "0-d" if given else "array")[0]
            assert u.tobytes() == expected.tobytes()


def test_numpy_sum_is_np_sum_bit_for_bit() -> None:
    from scenarios.kernels import PAIRWISE_BLOCK, numpy_sum

    rng = np.random.default_rng(11)
    for n in range(PAIRWISE_BLOCK + 1):
        for _ in range(50):
            a = rng.normal(size=n) * 10.0 ** rng.integers(-8, 8, n)
            a[rng.random(n) < 0.1] = -0.0
            if rng.random() < 0.1:
                a[:] = -0.0
            assert np.float64(numpy_sum(a)).view(np.int64) == np.sum(a).view(np.int64), n
