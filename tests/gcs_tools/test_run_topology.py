"""`fsitl run` hands the fdm the topology the method hears, so the radio relays exactly that."""

from __future__ import annotations

from pathlib import Path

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


def test_compare_states_the_radio_load_of_each_method() -> None:
    from gcs_tools.compare import radio_rate_per_agent

    paper = load_scenario("paper_three_drones")
    # Complete digraph of 3: every agent hears 2 neighbours at 20 Hz, whatever the method.
    assert radio_rate_per_agent(paper, "improved") == 40.0
    assert radio_rate_per_agent(paper, "traditional") == 40.0
    swarm = load_scenario("swarm_50")
    assert radio_rate_per_agent(swarm, "traditional") == 49 * 20.0
    assert radio_rate_per_agent(swarm, "improved") < radio_rate_per_agent(swarm, "traditional")


def test_report_names_the_method_from_the_run_json_beside_the_tlog(tmp_path: Path) -> None:
    import json

    from gcs_tools.rundir import method_beside

    tlog = tmp_path / "flight.tlog"
    tlog.write_bytes(b"")
    assert method_beside(tlog) == "unknown"
    (tmp_path / "run.json").write_text(json.dumps({"method": "no-weights"}))
    assert method_beside(tlog) == "no-weights"
    (tmp_path / "run.json").write_text("not json")
    assert method_beside(tlog) == "unknown"
