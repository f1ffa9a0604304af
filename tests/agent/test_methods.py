"""Topology from a scenario, the methods registry and each method's correction."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from agent.field import pair_speed
from agent.methods import (
    METHODS,
    NeighbourStates,
    Obstacles,
    OwnState,
    UnknownMethodError,
    get_method,
)
from agent.topology import topology_for
from scenarios import Scenario


def scenario(**overrides: Any) -> Scenario:
    data: dict[str, Any] = {
        "name": "unit",
        "duration_s": 10.0,
        "home": {"lat_deg": 30.0, "lon_deg": 120.0},
        "drones": [
            {"id": 1, "role": "leader", "start": {"x_m": 0.0, "y_m": 0.0, "alt_m": 100.0}},
            {"id": 2, "role": "follower", "start": {"x_m": -3.0, "y_m": 0.0, "alt_m": 100.0}},
            {"id": 3, "role": "follower", "start": {"x_m": 0.0, "y_m": -3.0, "alt_m": 100.0}},
        ],
        "route": [{"x_m": 0.0, "y_m": 0.0, "alt_m": 100.0},
                  {"x_m": 1000.0, "y_m": 0.0, "alt_m": 100.0}],
        # 1 hears only 2; 2 and 3 hear the leader and each other.
        "topology": {"edges": [[1, 2], [2, 1], [2, 3], [3, 1], [3, 2]]},
    }
    data.update(overrides)
    return Scenario.model_validate(data)


def test_registry_names_and_unknown_method_error() -> None:
    assert set(METHODS) == {"improved", "traditional", "no-weights", "no-velocity-term", "orca",
                            "cbf"}
    assert all(get_method(n).name == n for n in METHODS)
    with pytest.raises(UnknownMethodError) as err:
        get_method("magic")
    msg = str(err.value)
    assert "'magic'" in msg
    for name in METHODS:
        assert name in msg


def test_topology_improved_uses_scenario_edges_and_weights() -> None:
    topo = topology_for(scenario(), "improved")
    r1, r2 = topo.row(1), topo.row(2)
    assert r1.is_leader and not r2.is_leader
    assert r1.ids.tolist() == [2]
    assert r2.ids.tolist() == [1, 3]
    assert r2.weights.tolist() == [2.0, 1.0]  # the leader carries a = 2
    assert r2.k == pytest.approx([0.0061244, 0.0061244], abs=1e-7)
    w = topo.weight_matrix()
    assert w.tolist() == [[0.0, 1.0, 0.0], [2.0, 0.0, 1.0], [2.0, 1.0, 0.0]]
    with pytest.raises(KeyError, match="no drone with id 9"):
        topo.row(9)


def test_topology_traditional_hears_everyone_uniformly() -> None:
    topo = topology_for(scenario(), get_method("traditional"))
    assert topo.row(1).ids.tolist() == [2, 3]
    assert all(r.weights.tolist() == [1.0, 1.0] for r in topo.rows)
    assert topology_for(scenario(), "no-weights").row(2).weights.tolist() == [1.0, 1.0]
    assert topology_for(scenario(), "no-velocity-term").row(2).weights.tolist() == [2.0, 1.0]


def test_topology_explicit_k_and_slots() -> None:
    s = scenario(
        apf={"k_ij": 0.01},
        topology={"edges": None},
    )
    assert topology_for(s, "improved").row(1).k.tolist() == [0.01, 0.01]
    slots = {1: {"x_m": 0.0, "y_m": 0.0, "alt_m": 0.0}, 2: {"x_m": -5.0, "y_m": 0.0, "alt_m": 0.0},
             3: {"x_m": -20.0, "y_m": 0.0, "alt_m": 0.0}}
    row = topology_for(scenario(formation={"slots": slots}, topology={"edges": None}),
                       "improved").row(1)
    assert row.desired_distances_m.tolist() == [5.0, 20.0]
    assert row.k[0] > 0.0 and row.k[1] == 0.0  # beyond r_max: repel only, never pulled in
    # k from the balance condition at 5 m: f(5) = 0.
    assert float(pair_speed(5.0, row.k[0], row.pair_params)) == pytest.approx(0.0, abs=1e-12)


def _states(s: Scenario) -> tuple[dict[int, OwnState], np.ndarray]:
    pos = s.start_positions_m() * np.array([1.0, 1.0, -1.0])
    vel = np.array([18.0, 0.0, 0.0])
    return {i: OwnState(i, pos[n], vel) for n, i in enumerate(s.drone_ids)}, pos


def _nbrs(own: dict[int, OwnState], ids: list[int]) -> NeighbourStates:
    return NeighbourStates(
        np.array(ids, dtype=np.int64),
        np.array([own[j].pos_ned_m for j in ids]),
        np.array([own[j].vel_ned_mps for j in ids]),
    )


def test_low_weight_follower_yields_twice_as_much() -> None:
    s = scenario(topology={"edges": [[1, 2], [2, 1]]},
                 drones=scenario().model_dump()["drones"][:2])
    topo = topology_for(s, "improved")
    own, _ = _states(s)
    m = get_method("improved")
    v1 = m.correction(own[1], _nbrs(own, [2]), Obstacles.empty(), topo.row(1))
    v2 = m.correction(own[2], _nbrs(own, [1]), Obstacles.empty(), topo.row(2))
    assert float(np.linalg.norm(v1)) > 0.0
    np.testing.assert_allclose(v2, -2.0 * v1)
    v2_nw = get_method("no-weights").correction(
        own[2], _nbrs(own, [1]), Obstacles.empty(), topology_for(s, "no-weights").row(2))
    np.testing.assert_allclose(v2_nw, -v1)


def test_correction_ignores_unheard_and_is_bounded() -> None:
    s = scenario()
    topo = topology_for(s, "improved")
    own, _ = _states(s)
    m = get_method("improved")
    # Drone 1 hears only 2: a state from 3 must not change its correction.
    only2 = m.correction(own[1], _nbrs(own, [2]), Obstacles.empty(), topo.row(1))
    with3 = m.correction(own[1], _nbrs(own, [3, 2]), Obstacles.empty(), topo.row(1))
    np.testing.assert_allclose(with3, only2)
    # Everyone on top of drone 1: each pair saturates, the sum is bounded.
    close = own[1].pos_ned_m + np.array([0.5, 0.0, 0.0])
    crowd = NeighbourStates(np.array([2, 3]), np.tile(close, (2, 1)), np.zeros((2, 3)))
    obst = Obstacles(own[1].pos_ned_m[None] + [0.0, 3.0, 0.0], np.array([2.0]),
                     np.array([[0.0, -20.0, 0.0]]))
    v = get_method("traditional").correction(own[1], crowd, obst,
                                             topology_for(s, "traditional").row(1))
    assert np.all(np.isfinite(v))
    # The pair part is bounded by max_correction; the obstacle part (the drone is inside the
    # sphere's r_min) adds its own saturation, the cruise speed, on top and is not clipped.
    row = topology_for(s, "traditional").row(1)
    pair_only = get_method("traditional").correction(own[1], crowd, Obstacles.empty(), row)
    assert float(np.linalg.norm(pair_only)) == pytest.approx(s.apf.max_correction_mps)
    obstacle_part = v - pair_only
    assert row.obstacle_params.max_repulsion_mps == pytest.approx(s.cruise_speed_mps)
    assert float(np.linalg.norm(obstacle_part)) == pytest.approx(s.cruise_speed_mps)
    np.testing.assert_allclose(obstacle_part / np.linalg.norm(obstacle_part), [0.0, -1.0, 0.0])


def test_velocity_term_only_in_methods_that_use_it() -> None:
    s = scenario()
    own, _ = _states(s)
    me = OwnState(1, own[1].pos_ned_m, np.array([18.0, 0.0, 0.0]))
    obst = Obstacles(me.pos_ned_m[None] + [25.0, 0.0, 0.0], np.array([5.0]), np.zeros((1, 3)))
    none = NeighbourStates.empty()
    with_term = get_method("improved").correction(me, none, obst,
                                                  topology_for(s, "improved").row(1))
    without = get_method("no-velocity-term").correction(me, none, obst,
                                                        topology_for(s, "no-velocity-term").row(1))
    assert with_term[0] < without[0] < 0.0  # pushed back, harder when closing in
    assert abs(with_term[0] / without[0]) == pytest.approx(1.0 + min(18.0 / np.e, 5.0))


def test_row_heard_is_index_of_without_the_unheard() -> None:
    from unit_scenario import EDGES, unit_scenario

    from agent.methods import get_method

    s = unit_scenario(topology={"edges": EDGES})
    row = topology_for(s, get_method("improved")).row(2)
    rng = np.random.default_rng(2)
    for _ in range(200):
        ids = rng.choice(np.arange(0, 6), rng.integers(0, 6), replace=False).astype(np.int64)
        for _repeat in range(2):  # the second answer is the cached one
            idx, mask = row.heard(ids)
            full = row.index_of(ids)
            np.testing.assert_array_equal(idx, full[full >= 0])
            if mask is None:
                assert (full >= 0).all()
            else:
                np.testing.assert_array_equal(mask, full >= 0)
                assert not mask.all()
