"""Formation generators, range topologies and the KD-tree neighbour search (vs brute force)."""

from __future__ import annotations

import itertools
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from scenarios import ScenarioError
from scenarios.loader import parse_scenario
from scenarios.neighbourhood import neighbour_lists, pairs_within


def generated(shape: str = "grid", count: int = 20, spacing_m: float = 4.0,
              jitter_m: float = 0.3, **extra: object) -> dict[str, object]:
    data: dict[str, object] = {
        "name": f"{shape}_{count}", "duration_s": 20.0, "seed": 5,
        "home": {"lat_deg": 30.0, "lon_deg": 120.0, "alt_m": 0.0},
        "route": [{"x_m": 0.0, "y_m": 0.0, "alt_m": 300.0},
                  {"x_m": 3000.0, "y_m": 3000.0, "alt_m": 300.0}],
        "guidance": "slots",
        "formation": {"generate": {"shape": shape, "count": count, "spacing_m": spacing_m,
                                   "start_jitter_m": jitter_m}},
    }
    data.update(extra)
    return data


def _brute_pairs(pts: np.ndarray, r: float) -> list[tuple[int, int]]:
    return [(i, j) for i, j in itertools.combinations(range(len(pts)), 2)
            if np.linalg.norm(pts[i] - pts[j]) <= r]


@settings(max_examples=60, deadline=None)
@given(st.integers(min_value=0, max_value=60), st.floats(min_value=0.1, max_value=30.0),
       st.integers(min_value=0, max_value=10_000))
def test_pairs_within_equals_brute_force(n: int, r: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-20.0, 20.0, size=(n, 3))
    if n > 3:
        pts[1] = pts[0] + np.array([r, 0.0, 0.0])  # a pair at exactly r counts
    ii, jj = pairs_within(pts, r)
    assert list(zip(ii.tolist(), jj.tolist(), strict=True)) == _brute_pairs(pts, r)
    lists = neighbour_lists(pts, r)
    for k in range(n):
        brute = [j for j in range(n) if j != k and np.linalg.norm(pts[k] - pts[j]) <= r]
        assert lists[k].tolist() == brute


@pytest.mark.parametrize("shape", ["grid", "vee", "line"])
def test_generated_formation_has_its_shape(shape: str) -> None:
    s = parse_scenario(generated(shape, 25))
    assert s.drone_ids == list(range(1, 26)) and s.leader_id == 1
    assert s.formation.slots is not None and s.formation.slots[1].as_array().tolist() == [0, 0, 0]
    slots = np.array([s.formation.slots[i].as_array() for i in s.drone_ids])
    d = np.linalg.norm(slots[:, None] - slots[None], axis=-1) + np.eye(25) * 1e9
    assert d.min() == pytest.approx(4.0)  # neighbours exactly spacing_m apart
    # starts: the slots turned to the first leg (north-east), within the jitter
    heading = np.radians(45.0)
    rot = np.array([[np.cos(heading), -np.sin(heading)], [np.sin(heading), np.cos(heading)]])
    nominal = slots[:, :2] @ rot.T
    starts = s.start_positions_m()
    assert np.abs(starts[:, :2] - nominal).max() <= 0.3
    assert np.abs(starts[:, 2] - 300.0).max() <= 0.3
    assert np.abs(starts[:, :2] - nominal).max() > 0.05  # the jitter is there
    # seeded: the same file gives the same starts
    np.testing.assert_array_equal(parse_scenario(generated(shape, 25)).start_positions_m(),
                                  starts)


def test_range_topology_equals_brute_force_and_hears_the_leader() -> None:
    s = parse_scenario(generated("grid", 64, topology={"range_m": 6.0}))
    assert s.formation.slots is not None
    slots = {i: s.formation.slots[i].as_array() for i in s.drone_ids}
    for i in s.drone_ids:
        brute = {j for j in s.drone_ids if j != i and np.linalg.norm(slots[i] - slots[j]) <= 6.0}
        if i != 1:
            brute.add(1)
        assert s.neighbours(i) == sorted(brute)
    deaf = parse_scenario(generated("grid", 64, topology={"range_m": 6.0, "hear_leader": False}))
    assert 1 not in deaf.neighbours(64)
    # formation pairs: every slot pair within r_max, as the O(N^2) definition gives
    brute_pairs = [(i, j) for i, j in itertools.combinations(s.drone_ids, 2)
                   if np.linalg.norm(slots[i] - slots[j]) <= s.apf.r_max_m]
    assert [(i, j) for i, j, _ in s.formation_pairs()] == brute_pairs


def test_ten_thousand_drones_in_a_few_lines() -> None:
    s = parse_scenario(generated("grid", 10_000, topology={"range_m": 4.5}))
    assert len(s.drone_ids) == 10_000 and max(s.drone_ids) == 10_000
    assert len(s.neighbours(5050)) == 5  # four grid neighbours and the leader


def test_generator_errors_name_the_field() -> None:
    with pytest.raises(ScenarioError, match=r"formation\.generate\.shape"):
        parse_scenario(generated("circle"))
    with pytest.raises(ScenarioError, match=r"formation\.generate\.count"):
        parse_scenario(generated(count=0))
    with pytest.raises(ScenarioError, match=r"slots.*r_min"):
        parse_scenario(generated(spacing_m=1.5))
    with pytest.raises(ScenarioError, match="either edges or range_m"):
        parse_scenario(generated(topology={"range_m": 5.0, "edges": [[1, 2]]}))


def test_mavlink_engine_refuses_more_than_255_vehicles(tmp_path: Path) -> None:
    path = tmp_path / "grid300.yaml"
    path.write_text(yaml.safe_dump(generated("grid", 300, topology={"range_m": 4.5})))
    for cmd in (["-m", "gcs_tools", "run", str(path), "--out", str(tmp_path / "r")],
                ["-m", "fdm", str(path), "--lockstep"],
                ["-m", "agent", str(path), "--id", "1"]):
        proc = subprocess.run([sys.executable, *cmd], capture_output=True, text=True,
                              timeout=120)
        assert proc.returncode == 2, proc.stderr
        assert "sysid is one byte" in proc.stderr and "Traceback" not in proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1


def test_a_range_topology_flown_by_a_rule_that_hears_everyone() -> None:
    # `traditional` on a generated grid: the rule's edges replace the range (the schema takes
    # one or the other; keeping both made every such run fail to load)
    from agent.methods import get_method
    from scenarios.loader import parse_scenario
    from scenarios.variants import scenario_for_rule

    sc = parse_scenario({
        "name": "g", "duration_s": 5.0, "home": {"lat_deg": 30.0, "lon_deg": 120.0, "alt_m": 0.0},
        "route": [{"x_m": 0.0, "y_m": 0.0, "alt_m": 300.0},
                  {"x_m": 5000.0, "y_m": 0.0, "alt_m": 300.0}],
        "topology": {"range_m": 4.5, "hear_leader": True},
        "formation": {"generate": {"shape": "grid", "count": 16, "spacing_m": 4.0}}},
        source="test")
    assert len(sc.neighbours(16)) < 15
    flown = scenario_for_rule(sc, get_method("traditional"))
    assert flown.topology.range_m is None
    assert all(flown.neighbours(i) == [j for j in flown.drone_ids if j != i]
               for i in flown.drone_ids)
    assert scenario_for_rule(sc, get_method("improved")) is sc  # its own rule: unchanged


def test_a_scenario_error_survives_a_process_boundary() -> None:
    # a sweep's worker sends it back pickled: the errors must stay whole lines
    import pickle

    from scenarios.loader import ScenarioError

    err = pickle.loads(pickle.dumps(ScenarioError(["topology.range_m: bad", "x: y"], "s")))
    assert err.errors == ["topology.range_m: bad", "x: y"] and err.source == "s"
