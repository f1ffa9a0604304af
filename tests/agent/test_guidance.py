"""Guidance: commands from a velocity (all quadrants, saturation) and navigation velocities."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray
from unit_scenario import EDGES, unit_scenario

from agent.guidance import (
    GuidanceConfig,
    commands_from_velocity,
    max_turn_rate_radps,
    navigation_velocity,
    rejoin_velocity,
    route_velocity,
)
from agent.limits import Limits
from agent.methods import NeighbourStates, OwnState, get_method
from agent.topology import topology_for
from agent.topology_row import TopologyRow
from scenarios import Scenario


def scenario(**overrides: Any) -> Scenario:
    return unit_scenario(**({"topology": {"edges": EDGES}} | overrides))

FloatArray = NDArray[np.float64]
LIMITS = Limits(airspeed_min_mps=12.0, airspeed_max_mps=30.0,
                pitch_limit_rad=math.radians(20.0), roll_limit_rad=math.radians(45.0))
CFG = GuidanceConfig()


def test_commands_for_negative_north_component() -> None:
    # South-west at 20 m/s: arctan(Vy/Vx) = arctan(1) = +45 deg, pointing north-east: wrong.
    cmd = commands_from_velocity([-10.0 * math.sqrt(2), -10.0 * math.sqrt(2), 0.0], LIMITS)
    assert cmd.airspeed_mps == pytest.approx(20.0)
    assert cmd.heading_rad == pytest.approx(-3.0 * math.pi / 4.0)
    assert math.atan(1.0) != pytest.approx(cmd.heading_rad)
    # Due south, climbing: pitch must be positive (arctan(Vz/Vx) would give negative).
    _, heading, pitch = commands_from_velocity([-20.0, 0.0, -2.0], LIMITS)
    assert abs(heading) == pytest.approx(math.pi)
    assert pitch == pytest.approx(math.atan2(2.0, 20.0))
    # Due east (Vx = 0): arctan(Vy/Vx) divides by zero.
    assert commands_from_velocity([0.0, 15.0, 0.0], LIMITS).heading_rad == pytest.approx(
        math.pi / 2)


def test_commands_saturate_to_airframe() -> None:
    slow = commands_from_velocity([3.0, 0.0, 0.0], LIMITS)
    assert slow.airspeed_mps == LIMITS.airspeed_min_mps  # cannot stop: clamped up
    assert commands_from_velocity([50.0, 0, 0], LIMITS).airspeed_mps == LIMITS.airspeed_max_mps
    steep = commands_from_velocity([10.0, 0.0, -20.0], LIMITS)
    assert steep.pitch_rad == pytest.approx(LIMITS.pitch_limit_rad)
    still = commands_from_velocity(np.zeros(3), LIMITS, fallback_heading_rad=1.0)
    assert still == (LIMITS.airspeed_min_mps, 1.0, 0.0)
    level = commands_from_velocity([18.0, 0.0, 1e-4], LIMITS)
    assert abs(level.pitch_rad) < 1e-4  # v_up ~ 0 keeps altitude
    assert max_turn_rate_radps(18.0, LIMITS) == pytest.approx(9.80665 / 18.0)


def test_limits_from_params_and_errors() -> None:
    lim = Limits.from_params({"ASPD_MIN": 12.0, "ASPD_MAX": 30.0, "LIM_PTCH_DEG": 20.0,
                              "LIM_ROLL_DEG": 45.0})
    assert lim == LIMITS
    with pytest.raises(ValueError, match="LIM_ROLL_DEG"):
        Limits.from_params({"ASPD_MIN": 12.0, "ASPD_MAX": 30.0, "LIM_PTCH_DEG": 20.0})
    with pytest.raises(ValueError, match="airspeed_min_mps < airspeed_max_mps"):
        Limits(30.0, 12.0, 0.3, 0.7)


ROUTE = np.array([[0.0, 0.0, -100.0], [1000.0, 0.0, -100.0], [1000.0, 1000.0, -100.0]])


def test_leader_on_line_flies_the_leg_at_cruise() -> None:
    v = route_velocity([100.0, 0.0, -100.0], ROUTE, 18.0, CFG)
    np.testing.assert_allclose(v, [18.0, 0.0, 0.0], atol=1e-12)


def test_leader_displaced_returns_to_line() -> None:
    v = route_velocity([100.0, 50.0, -100.0], ROUTE, 18.0, CFG)  # 50 m east of leg 1
    assert v[0] > 0.0 and v[1] < 0.0
    assert float(np.linalg.norm(v)) == pytest.approx(18.0)


def test_leader_turns_onto_next_leg_and_holds_last_direction() -> None:
    near_corner = route_velocity([990.0, 0.0, -100.0], ROUTE, 18.0, CFG)
    assert near_corner[1] > 0.0  # the carrot is already on leg 2
    past_end = route_velocity([1000.0, 3000.0, -100.0], ROUTE, 18.0, CFG)
    np.testing.assert_allclose(past_end, [0.0, 18.0, 0.0], atol=1e-12)


def test_leader_altitude_error_feeds_bounded_climb() -> None:
    low = route_velocity([100.0, 0.0, -90.0], ROUTE, 18.0, CFG)  # 10 m below the route
    assert -low[2] == pytest.approx(CFG.max_climb_mps)
    slightly_high = route_velocity([100.0, 0.0, -101.0], ROUTE, 18.0, CFG)
    assert -slightly_high[2] == pytest.approx(-CFG.altitude_gain_per_s)
    assert float(np.linalg.norm(low)) == pytest.approx(18.0)


def test_navigation_by_role() -> None:
    s = scenario()
    topo = topology_for(s, "improved")
    leader = OwnState(1, np.array([10.0, 0.0, -100.0]), np.array([18.0, 0.0, 0.0]))
    v1 = navigation_velocity(s, leader, NeighbourStates.empty(), topo.row(1))
    np.testing.assert_allclose(v1, [18.0, 0.0, 0.0], atol=1e-12)
    follower = OwnState(2, np.array([-3.0, 0.0, -100.0]), np.array([15.0, 1.0, 0.0]))
    nbrs = NeighbourStates(np.array([3, 1]), np.zeros((2, 3)),
                           np.array([[12.0, 3.0, 0.0], [18.0, 0.0, 0.0]]))
    # Neighbours at the origin are ~100 m away: switch the rejoin pull off to see consensus.
    no_rejoin = GuidanceConfig(rejoin_gain_per_s=0.0)
    v2 = navigation_velocity(s, follower, nbrs, topo.row(2), no_rejoin)
    np.testing.assert_allclose(v2, (2 * np.array([18.0, 0, 0]) + [12.0, 3.0, 0.0]) / 3)
    alone = navigation_velocity(s, follower, NeighbourStates.empty(), topo.row(2))
    np.testing.assert_allclose(alone, follower.vel_ned_mps)
    parked = OwnState(2, follower.pos_ned_m, np.zeros(3))
    start = navigation_velocity(s, parked, NeighbourStates.empty(), topo.row(2))
    np.testing.assert_allclose(start, [s.cruise_speed_mps, 0.0, 0.0])


def test_optional_slot_keeping_pulls_toward_slot() -> None:
    slots = {1: {"x_m": 0.0, "y_m": 0.0, "alt_m": 0.0}, 2: {"x_m": -5.0, "y_m": 0.0, "alt_m": 0.0},
             3: {"x_m": 0.0, "y_m": -5.0, "alt_m": 0.0}}
    s = scenario(formation={"slots": slots})
    row = topology_for(s, "improved").row(2)
    # Leader flying east: slot 2 (5 m behind) is 5 m west of it; drone 2 sits 10 m west.
    nbrs = NeighbourStates(np.array([1]), np.array([[0.0, 0.0, -100.0]]),
                           np.array([[0.0, 18.0, 0.0]]))
    own = OwnState(2, np.array([0.0, -10.0, -100.0]), np.array([0.0, 18.0, 0.0]))
    off = navigation_velocity(s, own, nbrs, row)
    on = navigation_velocity(s, own, nbrs, row, GuidanceConfig(slot_gain_per_s=0.2))
    np.testing.assert_allclose(off, [0.0, 18.0, 0.0])
    np.testing.assert_allclose(on, [0.0, 19.0, 0.0], atol=1e-12)


def test_rejoin_pulls_a_follower_back_into_field_range() -> None:
    s = scenario()
    row = topology_for(s, "improved").row(2)
    own = OwnState(2, np.array([0.0, 0.0, -100.0]), np.array([18.0, 0.0, 0.0]))
    vel = np.array([[18.0, 0.0, 0.0], [18.0, 0.0, 0.0]])
    r_max = row.pair_params.r_max_m
    inside = NeighbourStates(np.array([1, 3]), np.array([[0.0, 6.0, -100.0], [0.0, -8.0, -100.0]]),
                             vel)
    np.testing.assert_allclose(rejoin_velocity(own, inside, row, CFG), 0.0)
    # Leader (a_21 = 2) 14 m east, drone 3 (a_23 = 1) inside range: pull east, 2/3 of 0.2 x 4.
    split = NeighbourStates(np.array([1, 3]),
                            np.array([[0.0, r_max + 4.0, -100.0], [0.0, -8.0, -100.0]]), vel)
    v = rejoin_velocity(own, split, row, CFG)
    np.testing.assert_allclose(v, [0.0, 2.0 / 3.0 * CFG.rejoin_gain_per_s * 4.0, 0.0], atol=1e-12)
    far = NeighbourStates(np.array([1]), np.array([[0.0, 0.0, -1100.0]]), vel[:1])
    v_far = rejoin_velocity(own, far, row, CFG)
    assert float(np.linalg.norm(v_far)) == pytest.approx(CFG.max_rejoin_speed_mps)
    assert v_far[2] < 0.0  # the leader is 1 km above: climb (NED down negative)
    with_consensus = navigation_velocity(s, own, split, row)
    np.testing.assert_allclose(with_consensus, vel[0] + v, atol=1e-12)


def test_route_velocities_is_route_velocity_row_by_row_bit_for_bit() -> None:
    # the vectorized agents (agent/vector.py) fly many leaders with it; route_velocity is
    # its one-row case, so the two must not differ by one ulp
    from agent.guidance import GuidanceConfig, route_velocities, route_velocity

    rng = np.random.default_rng(7)
    cfg = GuidanceConfig()
    for _ in range(50):
        route = rng.normal(0.0, 500.0, (int(rng.integers(2, 6)), 3))
        points = np.concatenate([rng.normal(0.0, 600.0, (10, 3)), route[:2]])  # on the route too
        together = route_velocities(points, route, 18.0, cfg)
        for k, p in enumerate(points):
            assert np.array_equal(route_velocity(p, route, 18.0, cfg), together[k])


def _numpy_route_velocities(
    pos_ned_m: FloatArray, route_ned_m: FloatArray, cruise_speed_mps: float, cfg: GuidanceConfig
) -> FloatArray:
    # the numpy formula the compiled kernel replaced, kept as its oracle
    p = np.asarray(pos_ned_m, dtype=np.float64).reshape(-1, 3)
    route = np.asarray(route_ned_m, dtype=np.float64).reshape(-1, 3)
    m = p.shape[0]
    a, b = route[:-1, :2], route[1:, :2]
    seg = b - a
    length = np.maximum(np.linalg.norm(seg, axis=1), 1e-9)
    cum = np.concatenate([[0.0], np.cumsum(length)])
    rel = p[:, None, :2] - a[None]  # (M, L, 2)
    t = (rel[..., 0] * seg[:, 0] + rel[..., 1] * seg[:, 1]) / length**2
    lo = np.zeros(t.shape[1])
    hi = np.ones(t.shape[1])
    lo[0], hi[-1] = -np.inf, np.inf
    t = np.clip(t, lo, hi)
    foot = a[None] + t[..., None] * seg[None] - p[:, None, :2]
    dist = np.linalg.norm(foot, axis=2)
    n_legs = t.shape[1]
    leg = n_legs - 1 - np.argmin(dist[:, ::-1], axis=1)  # ties -> the later leg
    rows = np.arange(m)
    s_closest = cum[leg] + t[rows, leg] * length[leg]
    s_carrot = s_closest + cfg.lookahead_m
    k = np.clip(np.searchsorted(cum, s_carrot, side="right") - 1, 0, len(length) - 1)
    carrot = a[k] + ((s_carrot - cum[k]) / length[k])[:, None] * seg[k]
    to_carrot = carrot - p[:, :2]
    norm = np.linalg.norm(to_carrot, axis=1)
    flat = norm < 1e-9
    direction = to_carrot / np.where(flat, 1.0, norm)[:, None]
    direction[flat] = (seg[leg] / length[leg][:, None])[flat]
    alt_route = np.interp(s_closest, cum, -route[:, 2])
    climb_max = min(cfg.max_climb_mps, 0.5 * cruise_speed_mps)
    v_up = np.clip(cfg.altitude_gain_per_s * (alt_route + p[:, 2]), -climb_max, climb_max)
    v_h = np.sqrt(cruise_speed_mps**2 - v_up**2)
    result: FloatArray = np.column_stack((v_h * direction[:, 0], v_h * direction[:, 1], -v_up))
    return result


def test_route_velocities_kernel_is_the_numpy_formula_bit_for_bit() -> None:
    from agent.guidance import GuidanceConfig, route_velocities

    rng = np.random.default_rng(11)
    for cfg in (GuidanceConfig(), GuidanceConfig(lookahead_m=0.0, max_climb_mps=50.0)):
        for n in range(200):
            route = rng.normal(0.0, 500.0, (int(rng.integers(2, 7)), 3))
            if n % 5 == 0:
                route[1] = route[0]  # a zero-length leg
            if n % 7 == 0:
                route[:, 2] = -300.0  # level
            points = np.concatenate([rng.normal(0.0, 600.0, (10, 3)), route,
                                     (route[:-1] + route[1:]) / 2.0,
                                     rng.normal(0.0, 1e5, (3, 3))])
            for speed in (18.0, 3.0):
                got = route_velocities(points, route, speed, cfg)
                want = _numpy_route_velocities(points, route, speed, cfg)
                np.testing.assert_array_equal(got.view(np.int64), want.view(np.int64))


def _numpy_rejoin_velocity(
    own: OwnState, nbrs: NeighbourStates, row: TopologyRow, cfg: GuidanceConfig
) -> FloatArray:
    # the whole formula, without the early answer for "nobody beyond r_max"
    idx = row.index_of(nbrs.ids)
    heard = idx >= 0
    if cfg.rejoin_gain_per_s <= 0.0 or not np.any(heard):
        return np.zeros(3)
    r_max = row.pair_params.r_max_m
    to_j = nbrs.pos_ned_m[heard] - np.asarray(own.pos_ned_m, dtype=np.float64)[None, :]
    r = np.sqrt(np.einsum("mi,mi->m", to_j, to_j))
    wants = row.desired_distances_m[idx[heard]] <= r_max
    w = row.weights[idx[heard]] * wants
    if float(w.sum()) <= 0.0:
        return np.zeros(3)
    pull = np.where(r > r_max, r - r_max, 0.0) / np.maximum(r, 1e-9)
    v = cfg.rejoin_gain_per_s * (w * pull) @ to_j / float(w.sum())
    n = float(np.linalg.norm(v))
    result: FloatArray = v if n <= cfg.max_rejoin_speed_mps else v * (cfg.max_rejoin_speed_mps / n)
    return result


def test_rejoin_early_answer_is_the_formula_bit_for_bit() -> None:
    rng = np.random.default_rng(13)
    for m in range(1, 12):
        ids = list(range(1, m + 2))
        s = unit_scenario({i: (3.0 * i, 0.0, 100.0) for i in ids},
                          topology={"edges": [[i, j] for i in ids for j in ids if i != j]})
        row = topology_for(s, get_method("improved")).row(1)
        r_max = row.pair_params.r_max_m
        for _ in range(200):
            own = OwnState(1, rng.normal(0.0, 100.0, 3), rng.normal(0.0, 10.0, 3))
            scale = rng.choice([0.3, 0.6, 1.2]) * r_max  # all in range, or some beyond
            nbr_pos = own.pos_ned_m + rng.uniform(-scale, scale, (m, 3)) / math.sqrt(3.0)
            nbrs = NeighbourStates(np.arange(2, m + 2), nbr_pos, rng.normal(0.0, 10.0, (m, 3)))
            got = rejoin_velocity(own, nbrs, row, CFG)
            want = _numpy_rejoin_velocity(own, nbrs, row, CFG)
            np.testing.assert_array_equal(got.view(np.int64), want.view(np.int64))


def test_consensus_kernel_is_the_numpy_formulas_bit_for_bit() -> None:
    """_consensus_follower's compiled usual tick against consensus_velocity +
    rejoin_velocity: sizes across numpy's pairwise blocks (8, 16, 128), ids the row does not
    hear, zero and negative-zero weights and velocities, some neighbours beyond r_max."""
    from agent.guidance import _consensus_follower, consensus_velocity

    rng = np.random.default_rng(17)
    for m in (1, 2, 3, 7, 8, 9, 15, 16, 17, 40, 127, 128, 129, 140):
        ids = list(range(1, m + 2))
        s = unit_scenario({i: (3.0 * i, 0.0, 100.0) for i in ids},
                          topology={"edges": [[i, j] for i in ids for j in ids if i != j]})
        row = topology_for(s, get_method("improved")).row(1)
        route = np.array([[0.0, 0.0, -100.0], [1000.0, 0.0, -100.0]])
        r_max = row.pair_params.r_max_m
        for trial in range(60):
            weights = rng.uniform(0.0, 3.0, row.ids.size)
            weights[rng.random(row.ids.size) < 0.2] = rng.choice([0.0, -0.0])
            row_t = TopologyRow(row.own_id, row.is_leader, row.ids, weights,
                                row.desired_distances_m, row.k, row.pair_params,
                                row.obstacle_params, row.max_correction_mps)
            own = OwnState(1, rng.normal(0.0, 100.0, 3), rng.normal(0.0, 10.0, 3))
            scale = rng.choice([0.3, 0.6, 1.2]) * r_max
            nbr_ids = np.arange(2, m + 2) if trial % 3 else np.arange(2, m + 2) + m // 2
            vel = rng.normal(0.0, 10.0, (m, 3)) * 10.0 ** rng.integers(-3, 3, (m, 3))
            vel[rng.random((m, 3)) < 0.1] = -0.0
            nbrs = NeighbourStates(nbr_ids, own.pos_ned_m
                                   + rng.uniform(-scale, scale, (m, 3)) / math.sqrt(3.0), vel)
            for cfg in (CFG, GuidanceConfig(rejoin_gain_per_s=0.0)):
                got = _consensus_follower(s, own, nbrs, row_t, cfg, route)
                fallback = s.cruise_speed_mps * np.array([1.0, 0.0, 0.0])
                want = (consensus_velocity(own, nbrs, row_t, fallback)
                        + rejoin_velocity(own, nbrs, row_t, cfg))
                np.testing.assert_array_equal(got.view(np.int64), want.view(np.int64))
