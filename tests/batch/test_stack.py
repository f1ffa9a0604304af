"""A run stack flies each of its runs as the batch engine flies it alone.

batch/stack.py flies R runs as one fleet with agent/vector.py's vectorized agents; each run
must be the flight `fsitl run --engine batch` flies for that run's scenario (itself the
MAVLink lockstep flight byte for byte, tests/batch/test_equivalence.py). Measured here: the
GLOBAL_POSITION_INT integers of every vehicle at every GCS sample are identical, on every
shipped scenario the stack covers, for every field method, and through radio loss and
latency (each run's own seeded draws), and through the leaders' turns of ``guidance: slots``
(route trackers, slot keeping, the slotless freeze: agent/vector_slots.py). The vectorized
sums run in another order than the per-agent ones, so identity is not guaranteed by
construction; the test holds it.
Also: reports from the stack's arrays agree with reports from the run's tlog, and what the
stack does not fly is refused with the reason.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from agent.methods import get_method
from batch.engine import BatchConfig, BatchFlight
from batch.stack import RunStack, StackResult, unsupported
from gcs_tools.flight_arrays import PositionRecord
from gcs_tools.sweep import RunTask, fly_and_report, fly_stack
from scenarios import Scenario, load_scenario
from scenarios.loader import shipped_scenarios
from scenarios.variants import effective_scenario, perturbed, scenario_for_rule

pytestmark = pytest.mark.timeout(600)

COVERED = [n for n in shipped_scenarios()
           if unsupported(load_scenario(n), "improved") is None]
DURATION_S = {"swarm_50": 4.0, "dense_ten": 8.0}


def _runs(name: str | Scenario, method: str, runs: int, duration_s: float,
          **overrides: float) -> list[Scenario]:
    scenario = load_scenario(name) if isinstance(name, str) else name
    base = effective_scenario(scenario, duration_s=duration_s,
                              **overrides)  # type: ignore[arg-type]
    return [scenario_for_rule(perturbed(base, k, 0.5, 1.5), get_method(method))
            for k in range(runs)]


def _alone(scenario: Scenario, method: str) -> np.ndarray:
    rec = PositionRecord()
    BatchFlight(BatchConfig(scenario, method), None, rec).run()
    return np.stack(rec.rows)


def _assert_stack_is_alone(scenarios: list[Scenario], method: str, duration_s: float
                           ) -> tuple[RunStack, StackResult]:
    stack = RunStack(scenarios, method, duration_s)
    result = stack.run()
    for k, sc in enumerate(scenarios):
        alone = _alone(sc, method)
        assert alone.shape == result.gpi[:, k].shape
        diff = np.abs(alone.astype(np.int64) - result.gpi[:, k].astype(np.int64))
        first = int(np.argmax(diff.max(axis=(1, 2)) > 0))
        assert diff.max() == 0, f"run {k}: first differing sample {first}"
    return stack, result


def _shrunk(name: str, scale: float) -> Scenario:
    """The scenario with its route shrunk about the first waypoint (altitudes kept): the
    shipped routes turn after 60 s or more, this one within a short test flight."""
    sc = load_scenario(name)
    x0, y0 = sc.route[0].x_m, sc.route[0].y_m
    route = [p.model_copy(update={"x_m": x0 + scale * (p.x_m - x0),
                                  "y_m": y0 + scale * (p.y_m - y0)}) for p in sc.route]
    return sc.model_copy(update={"route": route})


@pytest.mark.parametrize("name", COVERED)
def test_stack_flies_each_run_as_alone(name: str) -> None:
    assert "paper_three_drones" in COVERED and "paper_obstacle" in COVERED
    duration = DURATION_S.get(name, 12.0)
    _assert_stack_is_alone(_runs(name, "improved", 2, duration), "improved", duration)


@pytest.mark.parametrize(("name", "scale"), [("paper_turns", 0.2),
                                           ("paper_turns_slotless", 0.2),
                                           ("racetrack_ten", 0.15)])
def test_stack_flies_the_leaders_turns_as_alone(name: str, scale: float) -> None:
    # paper_turns at a fifth: the right 90-degree turn from about 11 s, the left one by
    # 28 s; the racetrack's loop: its first reversal, some 60 degrees into it by 28 s
    duration = 28.0
    sc = _shrunk(name, scale)
    stack, result = _assert_stack_is_alone(_runs(sc, "improved", 2, duration), "improved",
                                           duration)
    leader = sc.drone_ids.index(sc.leader_id)
    course = np.arctan2(result.gpi[:, :, leader, 4], result.gpi[:, :, leader, 3])
    turned = np.abs(np.angle(np.exp(1j * (course - course[0]))))
    assert np.all(turned.max(axis=0) > math.radians(45.0))  # every run's leader turned
    assert np.all(stack.agents.tracker.leg >= 1)  # on a later leg of its route
    # the followers flew their slots (slotless: frozen from the shape reached)
    assert stack.agents.followers.frozen.sum() == 2 * (len(sc.drone_ids) - 1)


@pytest.mark.parametrize("method", ["traditional", "no-weights", "no-velocity-term"])
def test_stack_flies_every_field_method(method: str) -> None:
    # the obstacle scenario: the velocity term and the weights both matter there
    _assert_stack_is_alone(_runs("paper_obstacle", method, 2, 15.0), method, 15.0)


def test_stack_reproduces_each_runs_radio_draws() -> None:
    # loss and latency: every run draws its own losses (its seed), delivered 4 ticks later
    scenarios = _runs("dense_ten", "improved", 3, 6.0, loss=0.3, latency_ms=200.0)
    assert len({sc.seed for sc in scenarios}) == 3
    _assert_stack_is_alone(scenarios, "improved", 6.0)


def test_stack_reports_agree_with_the_tlog_reports(tmp_path: Path) -> None:
    base = load_scenario("paper_obstacle")
    tasks = [RunTask("improved", k, yaml.safe_dump(perturbed(base, k, 0.3, 1.5).model_dump(
        mode="json", exclude_none=True)), 30.0, str(tmp_path / f"seed{k}")) for k in range(2)]
    stacked = fly_stack(tasks)
    for (method, seed, report), task in zip(stacked, tasks, strict=True):
        alone = fly_and_report(task)
        assert report is not None and alone is not None and method == "improved"
        assert seed == task.seed and report["engine"] == "batch-stack"
        for key in ("min_separation_m", "collisions", "convergence_time_s",
                    "formation_error_rms_m", "obstacle_clearance_m", "leader_deviation_m",
                    "time_below_rmin_s"):
            assert report[key] == alone[key], key
        for key in ("control_effort", "propulsive_energy_j"):
            for sysid, value in alone[key].items():
                # the same servo and HUD samples; a tlog stamps a HUD a tick earlier or later
                assert report[key][sysid] == pytest.approx(value, rel=2e-3), (key, sysid)
        assert len(report["agents"]) == len(base.drone_ids)


@pytest.mark.parametrize(("name", "method", "duration_s"),
                         [("head_on", "orca", 20.0), ("head_on", "cbf", 20.0),
                          ("paper_obstacle", "cbf", 15.0), ("paper_obstacle", "orca", 15.0),
                          ("dense_ten", "orca", 6.0)])
def test_stack_flies_orca_and_cbf_as_alone(name: str, method: str, duration_s: float) -> None:
    # the solvers answer per agent on the vectorized neighbour states; head_on makes both
    # act (the CBF's infeasible periods included), the sphere adds obstacle rows
    stack, _ = _assert_stack_is_alone(_runs(name, method, 2, duration_s), method, duration_s)
    stats = stack.agent_stats(1)
    if method == "cbf":
        assert all(s["cbf_ticks"] == stack.agents.ticks for s in stats)
        if name == "head_on":  # the closing pair inside its reaction distance
            assert sum(s["cbf_infeasible_ticks"] for s in stats) > 0
    else:
        assert stats == [{}] * len(stats)


def test_unsupported_cases_are_named() -> None:
    paper = load_scenario("paper_three_drones")
    assert unsupported(paper, "improved") is None
    assert unsupported(paper, "orca") is None and unsupported(paper, "cbf") is None
    assert unsupported(load_scenario("paper_turns"), "improved") is None  # slots: flown
    assert "attitude" in (unsupported(paper, "improved", output="attitude") or "")
    assert "nonesuch" in (unsupported(paper, "nonesuch") or "")
    with pytest.raises(ValueError, match="nonesuch"):
        RunStack([paper], "nonesuch", 1.0)


def test_a_stack_refuses_runs_of_different_scenarios() -> None:
    a = effective_scenario(load_scenario("paper_three_drones"), duration_s=5.0)
    b = effective_scenario(a, loss=0.2)  # another radio: not a run of the same scenario
    with pytest.raises(ValueError, match="run 1 differs"):
        RunStack([a, b], "improved", 5.0)
    RunStack([a, perturbed(a, 3, 0.5, 1.5)], "improved", 5.0)  # starts and seed: fine


def test_a_chunk_stacks_large_groups_and_flies_small_ones_alone(tmp_path: Path) -> None:
    from gcs_tools import sweep

    base = load_scenario("paper_three_drones")

    def task(method: str, k: int) -> RunTask:
        text = yaml.safe_dump(perturbed(base, k, 0.3, 1.5).model_dump(mode="json",
                                                                        exclude_none=True))
        return RunTask(method, k, text, 2.0, str(tmp_path / method / f"seed{k}"))

    many = [task("improved", k) for k in range(sweep.STACK_MIN_RUNS)]
    few = [task("no-weights", 0), task("orca", 0)]  # too few to stack
    out = {(m, s): r for m, s, r in sweep.fly_chunk(many + few)}
    assert len(out) == len(many) + len(few)
    assert all(r is not None and r["engine"] == "batch-stack"
               for (m, _), r in out.items() if m == "improved")
    for method in ("no-weights", "orca"):
        report = out[(method, 0)]
        assert report is not None and "engine" not in report
        assert (tmp_path / method / "seed0" / "flight.tlog").stat().st_size > 0
