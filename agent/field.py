"""The improved-APF field math: pair field, its potential, obstacle field.

Interface
---------
- ``PairFieldParams``, ``k_balance(d_m, p)``, ``equilibrium_distance(k, p)``,
  ``restoring_stiffness(r_m, k, p)``
- ``pair_speed(r, k, p)`` signed magnitude f(r); ``pair_potential(r, k, p)`` J(r), -dJ/dr = f
- ``pair_vectors(rho (P, 3), weights, k, p, own_ids, nbr_ids)`` -> (P, 3): a_ij f rho / r
  per pair, what every pair-field sum below (and agent/vector.py's) adds up
- ``pair_corrections(own_pos, nbr_pos, weights, k, p, own_id=, nbr_ids=)`` -> (3,)
- ``batch_pair_corrections(pos, weights, k, p, ids=, use_kdtree=)`` -> (N, 3)
- ``ObstacleFieldParams``, ``closing_speed_mps``, ``obstacle_factor``,
  ``obstacle_corrections(...)`` -> (3,), ``batch_obstacle_corrections(...)`` -> (N, 3)

The pair field along rho_ij = rho_i - rho_j, r = |rho_ij|, on D = (r_min, r_max]:

    f(r) = -k r + (b/c) e^(r/c) / (e^(r/c) - e^(r_min/c))^2,   v_i += a_ij f(r) rho_ij / r

Mended defects of the article (see docs/architecture.md and the brief):
- r <= r_min: the article returns 0 (no repulsion when drones are closest). Here f is
  ``max_separation_speed_mps`` there. The unsaturated f diverges at r_min+, so the saturation
  is reached just above r_min and the field is finite, continuous and strongly separating.
- r > r_max: 0 (the article's choice). The jump at r_max is f(r_max) ~ -k r_max, e.g.
  -0.061 m/s for Table 1: small next to cruise speed.
- Coincident drones (r ~ 0) get a deterministic horizontal direction derived from the pair's
  ids, signed so the two drones push opposite ways; never NaN.
- Exponentials are evaluated in the log domain, g = (b/c) e^(-r/c) / (1 - e^(-(r-r_min)/c))^2,
  so small c never overflows.

Table 1 figures (b = c = 1, r_min = 2, d = 4): k_balance = 0.0061238 (rounded 0.0061 in the
article); with the ROUNDED k = 0.0061 the equilibrium is 4.0026 m; restoring stiffness
f'(4 m) = -0.0383 1/s (per neighbour, times a_ij), i.e. a time constant of ~26 s, not the
article's 0.5 s.

The per-pair arithmetic (``pair_vectors``, ``pair_corrections``, ``pair_speed``, the
repulsion the obstacle field shares) runs as numba kernels built on one element function,
bit for bit the numpy formula they replaced (tests/agent/test_field.py): at an agent's few
neighbours each numpy call cost its ~1 us call, not its arithmetic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from scenarios.kernels import jit

FloatArray = NDArray[np.float64]

_LOG_CAP = 700.0  # exp(700) ~ 1e304: finite, and far above any saturation value
_COINCIDENT_M = 1e-9  # closer than this, the pair direction is undefined
KDTREE_MIN_AGENTS = 64  # batch size from which the O(N log N) neighbour search pays off


@dataclass(frozen=True)
class PairFieldParams:
    """Inter-drone field constants (Table 1) and the separating-speed saturation."""

    r_min_m: float
    r_max_m: float
    b: float
    c: float
    max_separation_speed_mps: float

    def __post_init__(self) -> None:
        _check_common(self.r_min_m, self.r_max_m, self.b, self.c, "pair field")
        if not self.max_separation_speed_mps > 0.0:
            raise ValueError("pair field: max_separation_speed_mps must be > 0")


@dataclass(frozen=True)
class ObstacleFieldParams:
    """Obstacle field constants; distances are to the obstacle's surface.

    ``max_repulsion_mps`` saturates the amplified repulsion [1 + k(V_o)] g_o(s) and the sum
    over spheres (the agent fills it with the cruise speed: a correction that can cancel the
    formation's own approach, so a fixed-wing that cannot brake turns away instead).
    """

    r_min_m: float
    r_max_m: float
    b: float
    c: float
    k_factor_max: float
    max_repulsion_mps: float = 5.0

    def __post_init__(self) -> None:
        _check_common(self.r_min_m, self.r_max_m, self.b, self.c, "obstacle field")
        if not self.k_factor_max >= 0.0:
            raise ValueError("obstacle field: k_factor_max must be >= 0")
        if not self.max_repulsion_mps > 0.0:
            raise ValueError("obstacle field: max_repulsion_mps must be > 0")


def _check_common(r_min: float, r_max: float, b: float, c: float, what: str) -> None:
    if not 0.0 <= r_min < r_max:
        raise ValueError(f"{what}: need 0 <= r_min_m < r_max_m, got {r_min}, {r_max}")
    if not b > 0.0:
        raise ValueError(f"{what}: b must be > 0, got {b}")
    if not c > 0.0:
        raise ValueError(f"{what}: c must be > 0, got {c}")


@jit
def _log_repulsion_element(r: float, r_min: float, b: float, c: float) -> float:
    """log of (b/c) e^(r/c) / (e^(r/c) - e^(r_min/c))^2 for r > r_min (exponent-shifted)."""
    u = (r - r_min) / c
    return math.log(b / c) - r / c - 2.0 * math.log(-math.expm1(-u))


@jit
def _repulsion_element(r: float, r_min: float, b: float, c: float) -> float:
    """The repulsive term at r > r_min, capped below overflow; the caller masks r <= r_min."""
    safe_r = r if r > r_min else r_min + 1.0  # keeps the log finite where masked out
    return math.exp(_minimum(_log_repulsion_element(safe_r, r_min, b, c), _LOG_CAP))


@jit
def _minimum(a: float, b: float) -> float:
    """np.minimum: NaN in either propagates."""
    if a != a:
        return a
    if b != b:
        return b
    return a if a < b else b


@jit
def _repulsion_kernel(r: FloatArray, r_min: float, b: float, c: float, out: FloatArray) -> None:
    for i in range(r.shape[0]):
        out[i] = _repulsion_element(r[i], r_min, b, c)


def _repulsion(r: FloatArray, r_min: float, b: float, c: float) -> FloatArray:
    """``_repulsion_element`` of every element of r (any shape)."""
    flat = np.ascontiguousarray(r, dtype=np.float64).reshape(-1)
    out = np.empty(flat.size)
    _repulsion_kernel(flat, r_min, b, c, out)
    return out.reshape(np.shape(r))


def k_balance(d_m: float, params: PairFieldParams) -> float:
    """Attraction constant k that makes f(d) = 0 (the article's balance condition)."""
    if not params.r_min_m < d_m:
        raise ValueError(f"desired distance {d_m} m must exceed r_min_m = {params.r_min_m} m")
    log_g = _log_repulsion_element(d_m, params.r_min_m, params.b, params.c)
    return float(math.exp(min(float(log_g), _LOG_CAP)) / d_m)


def equilibrium_distance(k: float, params: PairFieldParams) -> float:
    """The root of the unsaturated f in D (f is strictly decreasing there, so it is unique)."""
    if not k > 0.0:
        raise ValueError(f"k must be > 0 for an equilibrium, got {k}")

    def f(r: float) -> float:
        g = float(_repulsion(np.array([r]), params.r_min_m, params.b, params.c)[0])
        return -k * r + g

    hi = params.r_max_m
    if f(hi) > 0.0:
        raise ValueError(f"k = {k} too small: no equilibrium inside r_max_m = {hi} m")
    lo = params.r_min_m + params.c * 1e-9  # f -> +inf at r_min+
    from scipy.optimize import brentq  # here, not at import: it costs every agent start ~0.4 s

    return float(brentq(f, lo, hi, xtol=1e-12, rtol=1e-14))


def restoring_stiffness(r_m: float, k: float, params: PairFieldParams) -> float:
    """Analytic f'(r) of the unsaturated field, 1/s (negative: restoring)."""
    b, c, r_min = params.b, params.c, params.r_min_m
    u = (r_m - r_min) / c  # exponent-shifted form: e^(-r/c), e^(-u) cannot overflow
    shape = math.exp(-r_m / c) * (1.0 + math.exp(-u)) / (-math.expm1(-u)) ** 3
    return -k - (b / c**2) * shape


@jit
def _pair_speed_element(r: float, k: float, r_min: float, r_max: float, b: float, c: float,
                        sat: float) -> float:
    """f(r) of ``pair_speed``, one pair."""
    if r > r_max:
        return 0.0
    if r <= r_min:
        return sat
    return _minimum(-k * r + _repulsion_element(r, r_min, b, c), sat)


@jit
def _pair_speed_kernel(r: FloatArray, k: FloatArray, r_min: float, r_max: float, b: float,
                       c: float, sat: float, out: FloatArray) -> None:
    for i in range(r.shape[0]):
        out[i] = _pair_speed_element(r[i], k[i], r_min, r_max, b, c, sat)


def pair_speed(r: ArrayLike, k: ArrayLike, params: PairFieldParams) -> FloatArray:
    """Signed field magnitude f(r) (m/s, > 0 separates), mended below r_min; see module doc."""
    r_arr, k_arr = np.broadcast_arrays(np.asarray(r, dtype=np.float64),
                                       np.asarray(k, dtype=np.float64))
    out = np.empty(r_arr.size)
    _pair_speed_kernel(np.ascontiguousarray(r_arr).reshape(-1),
                       np.ascontiguousarray(k_arr).reshape(-1), params.r_min_m,
                       params.r_max_m, params.b, params.c, params.max_separation_speed_mps,
                       out)
    return out.reshape(r_arr.shape)


def pair_potential(r: ArrayLike, k: ArrayLike, params: PairFieldParams) -> FloatArray:
    """J(r) = k r^2 / 2 + b / (e^(r/c) - e^(r_min/c)) on D; 0 beyond r_max; +inf at r <= r_min.

    -dJ/dr equals ``pair_speed`` wherever the latter is not saturated.
    """
    r_arr = np.asarray(r, dtype=np.float64)
    k_arr = np.asarray(k, dtype=np.float64)
    r_min, b, c = params.r_min_m, params.b, params.c
    safe_r = np.where(r_arr > r_min, r_arr, r_min + 1.0)
    log_rep = math.log(b) - safe_r / c - np.log(-np.expm1(-(safe_r - r_min) / c))
    j = 0.5 * k_arr * r_arr**2 + np.exp(np.minimum(log_rep, _LOG_CAP))
    j = np.where(r_arr <= r_min, np.inf, j)
    result: FloatArray = np.where(r_arr > params.r_max_m, 0.0, j)
    return result


@jit
def _coincident_element(own_id: int, nbr_id: int) -> tuple[float, float, float]:
    """Unit horizontal NED direction for a coincident pair: the angle depends on the
    unordered pair only, the sign on which id is smaller, so the two drones of a pair are
    pushed exactly opposite ways."""
    lo, hi = min(own_id, nbr_id), max(own_id, nbr_id)
    angle = ((lo * 40503 + hi * 9973) % 65536) / 65536.0 * 2.0 * math.pi
    sign = 1.0 if own_id < nbr_id else -1.0
    return sign * math.cos(angle), sign * math.sin(angle), 0.0


@jit
def _pair_vector_element(dx: float, dy: float, dz: float, w: float, k: float, own_id: int,
                         nbr_id: int, r_min: float, r_max: float, b: float, c: float,
                         sat: float) -> tuple[float, float, float]:
    """a_ij f(r_ij) rho_ij / r_ij of one pair, rho_ij = (dx, dy, dz)."""
    # numpy's einsum("pi,pi->p") summed the squares in this order (its two-lane loop here:
    # x + z, then y); tests/agent/test_field.py checks the bits against it
    r = math.sqrt((dx * dx + dz * dz) + dy * dy)
    if r < _COINCIDENT_M:
        ux, uy, uz = _coincident_element(own_id, nbr_id)
    else:
        ux, uy, uz = dx / r, dy / r, dz / r
    m = w * _pair_speed_element(r, k, r_min, r_max, b, c, sat)
    return m * ux, m * uy, m * uz


@jit
def _pair_vectors_kernel(diff: FloatArray, w: FloatArray, k: FloatArray,
                         own_ids: NDArray[np.int64], nbr_ids: NDArray[np.int64], r_min: float,
                         r_max: float, b: float, c: float, sat: float, out: FloatArray) -> None:
    for p in range(diff.shape[0]):
        out[p, 0], out[p, 1], out[p, 2] = _pair_vector_element(
            diff[p, 0], diff[p, 1], diff[p, 2], w[p], k[p], own_ids[p], nbr_ids[p], r_min,
            r_max, b, c, sat)


@jit
def _pair_sum_kernel(own: FloatArray, nbr: FloatArray, w: FloatArray, k: FloatArray,
                     own_id: int, nbr_ids: NDArray[np.int64], r_min: float, r_max: float,
                     b: float, c: float, sat: float, out: FloatArray) -> None:
    """out = the sum over M >= 1 neighbours of the pair vectors, added in row order from the
    first row itself (numpy's sum over axis 0)."""
    for p in range(nbr.shape[0]):
        vx, vy, vz = _pair_vector_element(own[0] - nbr[p, 0], own[1] - nbr[p, 1],
                                          own[2] - nbr[p, 2], w[p], k[p], own_id, nbr_ids[p],
                                          r_min, r_max, b, c, sat)
        if p == 0:
            out[0], out[1], out[2] = vx, vy, vz
        else:
            out[0] += vx
            out[1] += vy
            out[2] += vz


def _rows(x: ArrayLike, m: int, dtype: type[np.generic]) -> NDArray[Any]:
    """x as m rows of dtype, broadcast only when it is not already (np.broadcast_to costs
    ~5 us, more than a small kernel's work)."""
    a = np.asarray(x, dtype=dtype)
    return a if a.shape == (m,) else np.broadcast_to(a, (m,))


def pair_vectors(
    diff: FloatArray,
    weights: FloatArray,
    k: FloatArray,
    params: PairFieldParams,
    own_ids: NDArray[np.int64],
    nbr_ids: NDArray[np.int64],
) -> FloatArray:
    """a_ij f(r_ij) rho_ij / r_ij for P pairs given rho_ij (P, 3) -> (P, 3)."""
    p = len(diff)
    out = np.empty((p, 3))
    f64, i64 = np.float64, np.int64
    _pair_vectors_kernel(np.asarray(diff, dtype=f64).reshape(p, 3), _rows(weights, p, f64),
                         _rows(k, p, f64), _rows(own_ids, p, i64), _rows(nbr_ids, p, i64),
                         params.r_min_m, params.r_max_m, params.b, params.c,
                         params.max_separation_speed_mps, out)
    return out


def pair_corrections(
    own_pos: ArrayLike,
    nbr_pos: ArrayLike,
    weights: ArrayLike,
    k: ArrayLike,
    params: PairFieldParams,
    *,
    own_id: int,
    nbr_ids: ArrayLike,
) -> FloatArray:
    """Sum over neighbours of a_ij f(r_ij) rho_ij / r_ij: own (3,), neighbours (M, 3) -> (3,)."""
    own = np.asarray(own_pos, dtype=np.float64).reshape(3)
    nbr = np.asarray(nbr_pos, dtype=np.float64).reshape(-1, 3)
    m = nbr.shape[0]
    out = np.zeros(3)
    if m == 0:
        return out
    _pair_sum_kernel(own, nbr, _rows(weights, m, np.float64), _rows(k, m, np.float64), own_id,
                     np.asarray(nbr_ids, dtype=np.int64).reshape(m), params.r_min_m,
                     params.r_max_m, params.b, params.c, params.max_separation_speed_mps, out)
    return out


def batch_pair_corrections(
    pos: ArrayLike,
    weights: ArrayLike,
    k: ArrayLike,
    params: PairFieldParams,
    *,
    ids: ArrayLike | None = None,
    use_kdtree: bool | None = None,
) -> FloatArray:
    """Pair corrections of N agents at once: pos (N, 3), weights a_ij (N, N), k_ij (N, N).

    ``weights[i, j]`` is what agent i applies to neighbour j (0: i does not hear j); ``ids``
    (default 1..N) orient coincident pairs. Two paths with the same numbers:
    - dense numpy over all N^2 ordered pairs (small N);
    - scipy cKDTree ``query_pairs(r_max)``: O(N log N) to find the P pairs inside r_max (the
      field is 0 beyond), then O(P) field math and a bincount scatter. Chosen automatically
      from ``KDTREE_MIN_AGENTS`` agents unless ``use_kdtree`` says otherwise.
    """
    p = np.asarray(pos, dtype=np.float64).reshape(-1, 3)
    n = p.shape[0]
    w = np.asarray(weights, dtype=np.float64)
    kk = np.broadcast_to(np.asarray(k, dtype=np.float64), (n, n))
    if w.shape != (n, n):
        raise ValueError(f"weights must be ({n}, {n}), got {w.shape}")
    id_arr = (np.arange(1, n + 1) if ids is None else np.asarray(ids)).astype(np.int64)
    if use_kdtree is None:
        use_kdtree = n >= KDTREE_MIN_AGENTS
    if use_kdtree:
        from scipy.spatial import cKDTree  # here: scipy.spatial costs every start ~0.4 s

        pairs = cKDTree(p).query_pairs(params.r_max_m, output_type="ndarray")
        hearer = np.concatenate([pairs[:, 0], pairs[:, 1]])
        source = np.concatenate([pairs[:, 1], pairs[:, 0]])
    else:
        hearer, source = np.nonzero(~np.eye(n, dtype=bool))
    heard = w[hearer, source] != 0.0
    hearer, source = hearer[heard], source[heard]
    vec = pair_vectors(
        p[hearer] - p[source],
        w[hearer, source],
        kk[hearer, source],
        params,
        id_arr[hearer],
        id_arr[source],
    )
    out: FloatArray = np.stack(
        [np.bincount(hearer, weights=vec[:, a], minlength=n) for a in range(3)], axis=1
    )
    return out


def obstacle_repulsion(s_m: ArrayLike, params: ObstacleFieldParams) -> FloatArray:
    """Base repulsion (m/s) at surface distance s: saturated, max inside r_min, 0 beyond r_max."""
    s = np.asarray(s_m, dtype=np.float64)
    sat = params.max_repulsion_mps
    g = np.minimum(_repulsion(s, params.r_min_m, params.b, params.c), sat)
    g = np.where(s <= params.r_min_m, sat, g)
    result: FloatArray = np.where(s > params.r_max_m, 0.0, g)
    return result


def obstacle_factor(closing_speed_mps: ArrayLike, params: ObstacleFieldParams) -> FloatArray:
    """1 + k(V_o), k = e^-1 V_o for closing V_o > 0, 0 when receding, k <= k_factor_max."""
    v = np.asarray(closing_speed_mps, dtype=np.float64)
    k = np.clip(v * math.exp(-1.0), 0.0, params.k_factor_max)
    result: FloatArray = 1.0 + k
    return result


def closing_speed_mps(
    rel_pos: ArrayLike, drone_vel: ArrayLike, obstacle_vel: ArrayLike
) -> FloatArray:
    """-(d/dt)|rho_io| for rho_io = drone - obstacle (..., 3): > 0 when they close in."""
    rel = np.asarray(rel_pos, dtype=np.float64)
    rel_vel = np.asarray(drone_vel, dtype=np.float64) - np.asarray(obstacle_vel, dtype=np.float64)
    dist = np.sqrt(np.sum(rel * rel, axis=-1))
    rate = np.sum(rel * rel_vel, axis=-1) / np.where(dist < _COINCIDENT_M, 1.0, dist)
    result: FloatArray = np.where(dist < _COINCIDENT_M, 0.0, -rate)
    return result


def batch_obstacle_corrections(
    pos: ArrayLike,
    vel: ArrayLike,
    centers: ArrayLike,
    radii: ArrayLike,
    obstacle_vel: ArrayLike,
    params: ObstacleFieldParams,
    use_velocity_term: bool,
) -> FloatArray:
    """Obstacle corrections for N drones and K spheres -> (N, 3), vectorized over both."""
    p = np.asarray(pos, dtype=np.float64).reshape(-1, 3)
    v = np.asarray(vel, dtype=np.float64).reshape(-1, 3)
    c = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    kk = c.shape[0]
    rad = np.broadcast_to(np.asarray(radii, dtype=np.float64), (kk,))
    ov = np.broadcast_to(np.asarray(obstacle_vel, dtype=np.float64), (kk, 3))
    if kk == 0:
        return np.zeros_like(p)
    rel = p[:, None, :] - c[None, :, :]  # (N, K, 3)
    dist = np.sqrt(np.sum(rel * rel, axis=-1))
    at_centre = dist < _COINCIDENT_M
    # At the very centre there is no radial direction: climb (NED up), always available.
    unit = np.where(
        at_centre[..., None],
        np.array([0.0, 0.0, -1.0]),
        rel / np.where(at_centre, 1.0, dist)[..., None],
    )
    s = dist - rad[None, :]
    mag = _repulsion(s, params.r_min_m, params.b, params.c)
    if use_velocity_term:
        closing = closing_speed_mps(rel, v[:, None, :], ov[None, :, :])
        mag = mag * obstacle_factor(closing, params)
    # The factor amplifies the field before the saturation: a fast closing obstacle is felt
    # farther out (the profile moves out by c_o ln(1 + k)), which is what the velocity term
    # is for; saturating first would cap both methods at the same speed near the obstacle.
    mag = np.minimum(mag, params.max_repulsion_mps)
    mag = np.where(s <= params.r_min_m, params.max_repulsion_mps, mag)
    mag = np.where(s > params.r_max_m, 0.0, mag)
    total = np.sum(mag[..., None] * unit, axis=1)
    # Several spheres must not add up beyond what one may command.
    norm = np.sqrt(np.einsum("ni,ni->n", total, total))
    scale = np.minimum(1.0, params.max_repulsion_mps / np.maximum(norm, _COINCIDENT_M))
    result: FloatArray = total * scale[:, None]
    return result


def obstacle_corrections(
    own_pos: ArrayLike,
    own_vel: ArrayLike,
    centers: ArrayLike,
    radii: ArrayLike,
    obstacle_vel: ArrayLike,
    params: ObstacleFieldParams,
    use_velocity_term: bool,
) -> FloatArray:
    """Sum over K spheres of min([1 + k(V_o)] g_o(s), max) rho_io / |rho_io| -> (3,)."""
    out = batch_obstacle_corrections(
        np.asarray(own_pos, dtype=np.float64).reshape(1, 3),
        np.asarray(own_vel, dtype=np.float64).reshape(1, 3),
        centers,
        radii,
        obstacle_vel,
        params,
        use_velocity_term,
    )
    result: FloatArray = out[0]
    return result
