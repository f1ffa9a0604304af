"""Scenario helpers: the paper's geometry, weights, neighbours, formation pairs, obstacles."""

from __future__ import annotations

import math
from itertools import combinations

import numpy as np
import pytest
from pydantic import ValidationError

from scenarios import Scenario, load_scenario


@pytest.fixture(scope="module")
def paper() -> Scenario:
    return load_scenario("paper_three_drones")


def test_paper_start_distances(paper: Scenario) -> None:
    p = {d.id: d.start.as_array() for d in paper.drones}
    dist = {(i, j): float(np.linalg.norm(p[i] - p[j])) for i, j in combinations(p, 2)}
    assert dist[(1, 2)] == pytest.approx(2.80, abs=0.01)
    assert dist[(1, 3)] == pytest.approx(2.80, abs=0.01)
    assert dist[(2, 3)] == pytest.approx(1.98, abs=0.01)
    assert dist[(2, 3)] < paper.apf.r_min_m  # the article's start is inside r_min


def test_paper_table1_and_route(paper: Scenario) -> None:
    assert (paper.apf.r_min_m, paper.apf.desired_distance_m, paper.apf.r_max_m) == (2, 4, 10)
    assert (paper.apf.b, paper.apf.c) == (1, 1)
    assert paper.duration_s == 500
    a, b = (q.as_array() for q in paper.route)
    assert np.allclose(a, paper.drone(1).start.as_array())
    leg_m = float(np.linalg.norm(b - a))
    assert leg_m > paper.cruise_speed_mps * paper.duration_s  # never runs out of route
    assert b[2] == a[2]


def test_leader_and_ids(paper: Scenario) -> None:
    assert paper.leader_id == 1
    assert paper.drone_ids == [1, 2, 3]
    with pytest.raises(KeyError):
        paper.drone(9)


def test_weights_leader_two_follower_one(paper: Scenario) -> None:
    assert paper.weight(2, 1) == 2.0
    assert paper.weight(3, 1) == 2.0
    assert paper.weight(1, 2) == 1.0
    assert paper.weight(2, 3) == 1.0


def test_default_weights_without_explicit_values() -> None:
    s = load_scenario("paper_obstacle")
    assert all(d.weight is None for d in s.drones)
    assert (s.weight(2, 1), s.weight(1, 3), s.weight(3, 2)) == (2.0, 1.0, 1.0)


def test_edge_weight_override_and_carried_weight(paper: Scenario) -> None:
    topo = paper.topology.model_copy(update={"edge_weights": [(3, 1, 0.5)]})
    s = paper.model_copy(update={"topology": topo})
    assert s.weight(3, 1) == 0.5  # overridden
    assert s.weight(2, 1) == 2.0  # untouched


def test_neighbours_complete_and_explicit(paper: Scenario) -> None:
    assert paper.neighbours(1) == [2, 3]
    assert paper.neighbours(3) == [1, 2]
    directed = paper.model_copy(
        update={"topology": paper.topology.model_copy(update={"edges": [(2, 1), (3, 1)]})}
    )
    assert directed.neighbours(1) == []
    assert directed.neighbours(2) == [1]
    complete = paper.model_copy(
        update={"topology": paper.topology.model_copy(update={"edges": None})}
    )
    assert complete.neighbours(2) == [1, 3]


def test_formation_pairs_without_slots(paper: Scenario) -> None:
    assert paper.formation_pairs() == [(1, 2, 4.0), (1, 3, 4.0), (2, 3, 4.0)]
    assert paper.desired_distance(3, 1) == 4.0


def test_formation_pairs_with_slots_limited_to_r_max() -> None:
    s = load_scenario("dense_ten")
    pairs = s.formation_pairs()
    assert all(i < j for i, j, _ in pairs)
    assert all(d <= s.apf.r_max_m for _, _, d in pairs)
    # 2 x 5 grid, 4 m: 13 pairs at 4 m, 8 diagonals 5.66 m, 6 at 8 m, 6 at 8.94 m
    assert len(pairs) == 13 + 8 + 6 + 6
    assert s.desired_distance(1, 8) == pytest.approx(4.0)
    assert s.desired_distance(2, 5) == pytest.approx(16.0)  # not a formation pair
    assert all((i, j) != (2, 5) for i, j, _ in pairs)


def test_formation_pairs_equal_the_per_pair_distances() -> None:
    """formation_pairs and desired_distances_m (arrays of pairs) give, bit for bit, what
    desired_distance computed pair by pair before: float(np.linalg.norm(s_i - s_j)), on
    slots with arbitrary decimals, where a different summation would show."""
    from scenarios.neighbourhood import pairs_within

    base = load_scenario("dense_ten")
    rng = np.random.default_rng(7)
    slots = {d.id: {"x_m": float(x), "y_m": float(y), "alt_m": float(a)}
             for d, (x, y, a) in zip(base.drones, rng.uniform(-9.0, 9.0, (10, 3)), strict=True)}
    data = base.model_dump(mode="json", exclude_none=True)
    data["formation"]["slots"] = slots
    data["apf"]["r_max_m"] = 12.0
    s = Scenario.model_validate(data)
    pts = {i: s.formation.slots[i].as_array() for i in s.drone_ids}  # type: ignore[index]

    def old(i: int, j: int) -> float:
        return float(np.linalg.norm(pts[i] - pts[j]))

    ids = sorted(s.drone_ids)
    near = pairs_within(np.array([pts[i] for i in ids]), s.apf.r_max_m * 1.000001)
    expected = [(ids[a], ids[b], old(ids[a], ids[b])) for a, b in zip(*near, strict=True)]
    expected = [p for p in expected if p[2] <= s.apf.r_max_m]
    assert 10 < len(expected) < 45  # some pairs cut by r_max, so the filter is exercised
    assert s.formation_pairs() == expected
    every = list(combinations(ids, 2))
    got = s.desired_distances_m([i for i, _ in every], [j for _, j in every])
    assert got.tolist() == [old(i, j) for i, j in every]
    assert all(s.desired_distance(i, j) == old(i, j) for i, j in every)


def test_dense_ten_starts_below_r_min() -> None:
    s = load_scenario("dense_ten")
    p = s.start_positions_m()
    d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)
    np.fill_diagonal(d, np.inf)
    nearest = d.min(axis=1)
    assert nearest.min() < s.apf.r_min_m
    assert nearest.max() <= 3.0


def test_swarm_50_shape() -> None:
    s = load_scenario("swarm_50")
    assert len(s.drone_ids) == 50
    assert s.formation.slots is not None and len(s.formation.slots) == 50
    assert all(1 in s.neighbours(i) for i in s.drone_ids if i != 1)  # all hear the leader
    assert s.start_positions_m().shape == (50, 3)


def test_start_heading_defaults_to_first_leg(paper: Scenario) -> None:
    assert paper.start_heading_rad(2) == pytest.approx(math.radians(45.0), abs=1e-4)
    drones = [paper.drones[0].model_copy(update={"heading_deg": 90.0}), *paper.drones[1:]]
    s = paper.model_copy(update={"drones": drones})
    assert s.start_heading_rad(1) == pytest.approx(math.pi / 2)
    assert s.start_heading_rad(3) == pytest.approx(math.radians(45.0), abs=1e-4)
    assert load_scenario("swarm_50").start_heading_rad(7) == pytest.approx(0.0)


def test_obstacle_centres_move_with_velocity() -> None:
    static = load_scenario("paper_obstacle")
    assert np.array_equal(static.obstacle_center_at(0.0), static.obstacle_center_at(60.0))
    moving = load_scenario("intruder")
    c0, c10 = moving.obstacle_center_at(0.0), moving.obstacle_center_at(10.0)
    assert c0.shape == (1, 3)
    assert float(np.linalg.norm(c10 - c0)) == pytest.approx(250.0, rel=1e-3)  # 25 m/s
    assert moving.obstacle_radii_m().tolist() == [3.0]
    assert load_scenario("paper_three_drones").obstacle_center_at(5.0).shape == (0, 3)


def test_intruder_is_head_on_and_offset() -> None:
    s = load_scenario("intruder")
    a, b = (q.as_array() for q in s.route)
    track = (b - a) / np.linalg.norm(b - a)
    obstacle = s.obstacles[0]
    assert obstacle.velocity is not None
    v = obstacle.velocity.as_array()
    closing_mps = s.cruise_speed_mps - float(v @ track)
    assert closing_mps == pytest.approx(43.0, abs=0.1)
    rel = obstacle.center.as_array() - a
    lateral_m = float(np.linalg.norm(rel[:2] - (rel[:2] @ track[:2]) * track[:2]))
    assert 2.0 < lateral_m < 6.0


def test_obstacle_is_on_the_paper_route() -> None:
    s = load_scenario("paper_obstacle")
    a, b = (q.as_array() for q in s.route)
    track = (b - a) / np.linalg.norm(b - a)
    rel = s.obstacles[0].center.as_array() - a
    assert float(rel @ track) == pytest.approx(600.0, abs=1.0)
    assert float(np.linalg.norm(rel - (rel @ track) * track)) < 0.05


def test_models_are_frozen(paper: Scenario) -> None:
    with pytest.raises(ValidationError):
        paper.duration_s = 1.0  # type: ignore[misc]
