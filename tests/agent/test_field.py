"""Field math: Table 1 numbers, gradient of the potential, mended regions, batch == per-agent."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from agent.field import (
    ObstacleFieldParams,
    PairFieldParams,
    batch_obstacle_corrections,
    batch_pair_corrections,
    closing_speed_mps,
    equilibrium_distance,
    k_balance,
    obstacle_corrections,
    obstacle_factor,
    obstacle_repulsion,
    pair_corrections,
    pair_potential,
    pair_speed,
    pair_vectors,
    restoring_stiffness,
)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

TABLE1 = PairFieldParams(r_min_m=2.0, r_max_m=10.0, b=1.0, c=1.0, max_separation_speed_mps=5.0)
OBST = ObstacleFieldParams(r_min_m=1.0, r_max_m=30.0, b=5.0, c=3.0, k_factor_max=5.0)
K_TABLE = 0.0061


def test_table1_k_and_equilibrium() -> None:
    k = k_balance(4.0, TABLE1)
    assert round(k, 4) == K_TABLE
    assert k == pytest.approx(0.0061244, abs=1e-7)
    assert equilibrium_distance(k, TABLE1) == pytest.approx(4.0, abs=1e-9)
    # With the article's rounded k the equilibrium moves out to 4.0026 m.
    assert equilibrium_distance(K_TABLE, TABLE1) == pytest.approx(4.0026, abs=5e-5)


def test_restoring_stiffness_near_4m() -> None:
    analytic = restoring_stiffness(4.0, K_TABLE, TABLE1)
    h = 1e-5
    numeric = float((pair_speed(4.0 + h, K_TABLE, TABLE1) - pair_speed(4.0 - h, K_TABLE, TABLE1))
                    / (2 * h))
    assert analytic == pytest.approx(-0.038, abs=5e-4)
    assert numeric == pytest.approx(analytic, rel=1e-5)


def test_equilibrium_rejects_too_small_k() -> None:
    with pytest.raises(ValueError, match="too small"):
        equilibrium_distance(1e-9, TABLE1)


@settings(max_examples=200, deadline=None)
@given(r=st.floats(min_value=2.3, max_value=9.99), k=st.floats(min_value=1e-4, max_value=0.05))
def test_field_is_minus_gradient_of_potential(r: float, k: float) -> None:
    assert float(pair_speed(r, k, TABLE1)) < TABLE1.max_separation_speed_mps  # unsaturated
    h = 1e-6
    grad = (pair_potential(r + h, k, TABLE1) - pair_potential(r - h, k, TABLE1)) / (2 * h)
    assert float(pair_speed(r, k, TABLE1)) == pytest.approx(-float(grad), rel=1e-5, abs=1e-7)


@settings(max_examples=100, deadline=None)
@given(
    own=st.lists(st.floats(-6, 6), min_size=3, max_size=3),
    nbr=st.lists(st.floats(-6, 6), min_size=3, max_size=3),
)
def test_vector_field_is_minus_gradient_in_3d(own: list[float], nbr: list[float]) -> None:
    p, q = np.array(own), np.array(nbr)
    r = float(np.linalg.norm(p - q))
    if not 2.3 < r < 9.99:
        return
    v = pair_corrections(p, q[None], [1.0], [K_TABLE], TABLE1, own_id=1, nbr_ids=[2])
    h = 1e-6
    grad = np.array([
        (pair_potential(np.linalg.norm(p + h * e - q), K_TABLE, TABLE1)
         - pair_potential(np.linalg.norm(p - h * e - q), K_TABLE, TABLE1)) / (2 * h)
        for e in np.eye(3)
    ])
    np.testing.assert_allclose(v, -grad, rtol=1e-4, atol=1e-7)


def test_below_r_min_saturated_continuous_and_separating() -> None:
    sat = TABLE1.max_separation_speed_mps
    r = np.array([0.0, 1.0, 1.98, 2.0, 2.0 + 1e-12, 2.05])
    f = pair_speed(r, K_TABLE, TABLE1)
    assert np.all(np.isfinite(f))
    np.testing.assert_allclose(f, sat)  # reached before r_min: continuous across it
    assert float(pair_speed(2.5, K_TABLE, TABLE1)) < sat  # and it does come off saturation
    # The article's drones 2 and 3 at 1.98 m push straight apart at full speed.
    p2, p3 = np.array([1035.6, 4262.9, -497.0]), np.array([1037.0, 4261.5, -497.0])
    v2 = pair_corrections(p2, p3[None], [1.0], [K_TABLE], TABLE1, own_id=2, nbr_ids=[3])
    assert np.linalg.norm(p2 - p3) == pytest.approx(1.98, abs=0.01)
    assert float(np.dot(v2, p2 - p3)) > 0.0
    assert float(np.linalg.norm(v2)) == pytest.approx(sat)


def test_beyond_r_max_zero_with_small_jump() -> None:
    assert float(pair_speed(10.0 + 1e-9, K_TABLE, TABLE1)) == 0.0
    assert abs(float(pair_speed(10.0, K_TABLE, TABLE1))) < 0.1


def test_small_c_no_overflow_never_nan() -> None:
    p = PairFieldParams(r_min_m=200.0, r_max_m=400.0, b=1.0, c=0.01, max_separation_speed_mps=5.0)
    r = np.linspace(0.0, 500.0, 2001)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        f = pair_speed(r, 1e-3, p)
        j = pair_potential(r[r > 200.0], 1e-3, p)
        g = obstacle_repulsion(r, ObstacleFieldParams(200.0, 400.0, 1.0, 0.01, 1.0))
    assert np.all(np.isfinite(f)) and np.all(np.isfinite(j)) and np.all(np.isfinite(g))
    assert float(f[0]) == 5.0


def test_coincident_drones_finite_and_opposite() -> None:
    p = np.array([10.0, 20.0, -100.0])
    v1 = pair_corrections(p, p[None], [1.0], [K_TABLE], TABLE1, own_id=1, nbr_ids=[2])
    v2 = pair_corrections(p, p[None], [1.0], [K_TABLE], TABLE1, own_id=2, nbr_ids=[1])
    assert np.all(np.isfinite(v1)) and np.all(np.isfinite(v2))
    assert float(np.linalg.norm(v1)) == pytest.approx(TABLE1.max_separation_speed_mps)
    np.testing.assert_allclose(v1, -v2)


def test_low_weight_drone_corrects_twice_the_leader() -> None:
    leader, follower = np.zeros(3), np.array([3.0, 0.0, 0.0])
    # The follower applies a = 2 to the leader; the leader applies a = 1 to the follower.
    v_f = pair_corrections(follower, leader[None], [2.0], [K_TABLE], TABLE1, own_id=2, nbr_ids=[1])
    v_l = pair_corrections(leader, follower[None], [1.0], [K_TABLE], TABLE1, own_id=1, nbr_ids=[2])
    assert float(np.linalg.norm(v_l)) > 0.0
    np.testing.assert_allclose(v_f, -2.0 * v_l)


def _random_swarm(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0.0, 3.0 * n ** (1 / 3) * 2.0, size=(n, 3))
    pos[1] = pos[0]  # one coincident pair
    pos[3] = pos[2] + [1.0, 0.0, 0.0]  # one pair inside r_min
    w = rng.choice([0.0, 1.0, 2.0], size=(n, n))
    np.fill_diagonal(w, 0.0)
    k = rng.uniform(0.002, 0.01, size=(n, n))
    return pos, w, k


@pytest.mark.parametrize("n", [5, 80])
def test_batch_equals_per_agent(n: int) -> None:
    pos, w, k = _random_swarm(n, seed=n)
    ids = np.arange(10, 10 + n)
    dense = batch_pair_corrections(pos, w, k, TABLE1, ids=ids, use_kdtree=False)
    tree = batch_pair_corrections(pos, w, k, TABLE1, ids=ids, use_kdtree=True)
    auto = batch_pair_corrections(pos, w, k, TABLE1, ids=ids)
    per_agent = np.array([
        pair_corrections(pos[i], pos[w[i] > 0], w[i][w[i] > 0], k[i][w[i] > 0], TABLE1,
                         own_id=int(ids[i]), nbr_ids=ids[w[i] > 0])
        for i in range(n)
    ])
    assert np.all(np.isfinite(per_agent)) and np.any(np.abs(per_agent) > 0.1)
    np.testing.assert_allclose(dense, per_agent, atol=1e-12)
    np.testing.assert_allclose(tree, per_agent, atol=1e-12)
    np.testing.assert_allclose(auto, per_agent, atol=1e-12)


def test_obstacle_factor_grows_with_closing_speed_and_is_bounded() -> None:
    v = np.array([-5.0, 0.0, 1.0, 2.0, 5.0, 100.0])
    f = obstacle_factor(v, OBST)
    np.testing.assert_allclose(f[:2], 1.0)  # receding / still: k = 0
    assert f[2] == pytest.approx(1.0 + math.exp(-1.0))
    assert np.all(np.diff(f[1:5]) > 0.0)
    assert f[-1] == pytest.approx(1.0 + OBST.k_factor_max)


def test_closing_speed_sign() -> None:
    rel = np.array([10.0, 0.0, 0.0])  # drone 10 m north of the obstacle
    assert float(closing_speed_mps(rel, [-3.0, 0.0, 0.0], [0.0, 0.0, 0.0])) == pytest.approx(3.0)
    assert float(closing_speed_mps(rel, [0.0, 0.0, 0.0], [2.0, 0.0, 0.0])) == pytest.approx(2.0)
    assert float(closing_speed_mps(rel, [3.0, 0.0, 0.0], [0.0, 0.0, 0.0])) == pytest.approx(-3.0)


def test_obstacle_corrections_velocity_term() -> None:
    center, radius = np.array([[0.0, 0.0, -100.0]]), np.array([5.0])
    pos = np.array([15.0, 0.0, -100.0])  # 10 m from the surface
    still = np.zeros((1, 3))
    approaching = obstacle_corrections(pos, [-10.0, 0, 0], center, radius, still, OBST, True)
    receding = obstacle_corrections(pos, [10.0, 0, 0], center, radius, still, OBST, True)
    off = obstacle_corrections(pos, [-10.0, 0, 0], center, radius, still, OBST, False)
    base = float(obstacle_repulsion(10.0, OBST))
    assert base > 0.0
    np.testing.assert_allclose(receding, [base, 0, 0])  # repulsion only, no k when receding
    np.testing.assert_allclose(off, [base, 0, 0])
    np.testing.assert_allclose(approaching, [base * (1 + 10 * math.exp(-1.0)), 0, 0])
    far = obstacle_corrections([50.0, 0, -100], [-10.0, 0, 0], center, radius, still, OBST, True)
    np.testing.assert_allclose(far, 0.0)


def test_obstacle_inside_sphere_finite_and_outward() -> None:
    center, radius = np.array([[0.0, 0.0, 0.0]]), np.array([5.0])
    inside = obstacle_corrections([0.0, 2.0, 0.0], np.zeros(3), center, radius,
                                  np.zeros((1, 3)), OBST, True)
    at_centre = obstacle_corrections(np.zeros(3), np.zeros(3), center, radius,
                                     np.zeros((1, 3)), OBST, True)
    np.testing.assert_allclose(inside, [0.0, OBST.max_repulsion_mps, 0.0])
    assert np.all(np.isfinite(at_centre)) and float(np.linalg.norm(at_centre)) > 0.0


def test_batch_obstacles_equal_per_agent() -> None:
    rng = np.random.default_rng(3)
    pos, vel = rng.uniform(-40, 40, (20, 3)), rng.uniform(-20, 20, (20, 3))
    centers, radii, ovel = rng.uniform(-30, 30, (3, 3)), np.array([3.0, 5.0, 8.0]), rng.normal(
        size=(3, 3))
    batch = batch_obstacle_corrections(pos, vel, centers, radii, ovel, OBST, True)
    single = np.array([obstacle_corrections(p, v, centers, radii, ovel, OBST, True)
                       for p, v in zip(pos, vel, strict=True)])
    assert np.any(np.abs(single) > 0.0)
    np.testing.assert_allclose(batch, single)


def test_bad_params_rejected() -> None:
    with pytest.raises(ValueError, match="r_min_m < r_max_m"):
        PairFieldParams(5.0, 2.0, 1.0, 1.0, 5.0)
    with pytest.raises(ValueError, match="c must be > 0"):
        ObstacleFieldParams(1.0, 30.0, 5.0, 0.0, 5.0)
    with pytest.raises(ValueError, match="must exceed r_min_m"):
        k_balance(1.5, TABLE1)


def test_velocity_term_amplifies_before_the_saturation() -> None:
    """k(V_o) moves the reaction outward; near the sphere both methods saturate alike."""
    params = ObstacleFieldParams(3.0, 100.0, 120.0, 20.0, 20.0, max_repulsion_mps=18.0)
    center, radius, still = np.zeros((1, 3)), np.array([6.0]), np.zeros((1, 3))
    approach = np.array([-18.0, 0.0, 0.0])  # flying at the sphere: closing at 18 m/s
    factor = float(obstacle_factor(18.0, params))
    far = np.array([80.0, 0.0, 0.0])  # 74 m from the surface: unsaturated either way
    on = obstacle_corrections(far, approach, center, radius, still, params, True)
    off = obstacle_corrections(far, approach, center, radius, still, params, False)
    assert on[0] == pytest.approx(factor * off[0]) and on[0] < params.max_repulsion_mps
    near = np.array([12.0, 0.0, 0.0])  # 6 m from the surface
    on_near = obstacle_corrections(near, approach, center, radius, still, params, True)
    assert on_near[0] == pytest.approx(params.max_repulsion_mps)
    two = obstacle_corrections(near, approach, np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.5]]),
                               np.array([6.0, 6.0]), np.zeros((2, 3)), params, True)
    assert float(np.linalg.norm(two)) == pytest.approx(params.max_repulsion_mps)


# The numpy formulas the compiled field replaced, kept as the oracle it must equal bit for bit.
def _numpy_pair_vectors(diff: FloatArray, weights: FloatArray, k: FloatArray,
                        p: PairFieldParams, own_ids: IntArray, nbr_ids: IntArray) -> FloatArray:
    r = np.sqrt(np.einsum("pi,pi->p", diff, diff))
    coincident = r < 1e-9
    unit = diff / np.where(coincident, 1.0, r)[:, None]
    if np.any(coincident):
        a, b = own_ids[coincident], nbr_ids[coincident]
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        angle = ((lo * 40503 + hi * 9973) % 65536) / 65536.0 * 2.0 * np.pi
        sign = np.where(a < b, 1.0, -1.0)
        unit[coincident] = np.stack([sign * np.cos(angle), sign * np.sin(angle),
                                     np.zeros_like(angle)], axis=-1)
    safe_r = np.where(r > p.r_min_m, r, p.r_min_m + 1.0)
    u = (safe_r - p.r_min_m) / p.c
    log_rep = math.log(p.b / p.c) - safe_r / p.c - 2.0 * np.log(-np.expm1(-u))
    f = -k * r + np.exp(np.minimum(log_rep, 700.0))
    f = np.minimum(f, p.max_separation_speed_mps)
    f = np.where(r <= p.r_min_m, p.max_separation_speed_mps, f)
    f = np.where(r > p.r_max_m, 0.0, f)
    out: FloatArray = (weights * f)[:, None] * unit
    return out


def test_compiled_pair_field_is_the_numpy_formula_bit_for_bit() -> None:
    rng = np.random.default_rng(3)
    n = 20000
    params = [TABLE1, PairFieldParams(1.5, 12.0, 2.0, 0.7, 6.0)]
    diff = rng.normal(0.0, 4.0, (n, 3))
    diff[:20] = 0.0  # coincident
    diff[20:40] *= 1e-10
    diff[40:400] *= 0.3  # inside r_min
    w = rng.choice([1.0, 2.0, 0.5], n)
    k = rng.uniform(0.001, 0.02, n)
    own = rng.integers(1, 400, n)
    nbr = rng.integers(1, 400, n)
    for p in params:
        got = pair_vectors(diff, w, k, p, own, nbr)
        want = _numpy_pair_vectors(diff, w, k, p, own, nbr)
        np.testing.assert_array_equal(got.view(np.int64), want.view(np.int64))
        r = np.linalg.norm(diff, axis=1)  # pair_speed broadcasts as numpy does
        np.testing.assert_array_equal(pair_speed(r, k, p),
                                      pair_speed(r[:, None], k[:, None], p)[:, 0])
        for m in (1, 2, 3, 7, 30):
            own_pos = rng.normal(0.0, 3.0, 3)
            nbr_pos = own_pos - diff[:m] if m < 5 else rng.normal(0.0, 6.0, (m, 3))
            ids = np.arange(2, 2 + m)
            got_sum = pair_corrections(own_pos, nbr_pos, w[:m], k[:m], p, own_id=1, nbr_ids=ids)
            want_sum = _numpy_pair_vectors(own_pos[None, :] - nbr_pos, w[:m], k[:m], p,
                                           np.full(m, 1), ids).sum(axis=0)
            np.testing.assert_array_equal(got_sum.view(np.int64), want_sum.view(np.int64))
