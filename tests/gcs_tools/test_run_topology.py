"""`fsitl run` hands the fdm the topology the method hears, so the radio relays exactly that."""

from __future__ import annotations

from gcs_tools.run import scenario_for_method
from scenarios import load_scenario


def test_traditional_hears_everyone_on_a_sparse_topology() -> None:
    swarm = load_scenario("swarm_50")
    ids = swarm.drone_ids
    assert sum(len(swarm.neighbours(i)) for i in ids) < len(ids) * (len(ids) - 1)
    flown = scenario_for_method(swarm, "traditional")
    for i in ids:
        assert flown.neighbours(i) == sorted(j for j in ids if j != i)


def test_methods_on_the_scenario_topology_leave_it_unchanged() -> None:
    swarm = load_scenario("swarm_50")
    for method in ("improved", "no-weights", "no-velocity-term"):
        assert scenario_for_method(swarm, method) is swarm
