"""The article's scenario flown closed loop: fdm + three agent processes over loopback UDP.

Lockstep, so every figure here is reproducible: the same run twice gives identical tlogs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gcs_tools.metrics import MetricContext, compute_report, fleet_track, pair_distances
from gcs_tools.run import RunConfig, RunResult, fly
from gcs_tools.tlog import FlightLog
from scenarios import load_scenario
from scenarios.variants import effective_scenario
from tests.flights import SHIPPED_FLIGHT_S, SharedFlights, hosted_agents_per_process

pytestmark = pytest.mark.closedloop

DURATION_S = 120.0
# Measured (lockstep, `fsitl run --duration 120 [--output attitude]`): convergence 71.6 s with
# velocity setpoints, 95.6 s with attitude setpoints (the companion closes the slower loops).
# The tests hold the method to these bounds.
CONVERGED_BY_S = {"velocity": 80.0, "attitude": 110.0}


def _shared(flights: SharedFlights, output: str) -> tuple[RunResult, FlightLog]:
    # the session's flights (tests/flights.py): test_shipped_scenarios, test_equivalence and
    # the MQTT radio's tests use the velocity one too
    result = flights.get("paper_three_drones", DURATION_S, output=output)
    return result, FlightLog.load(result.tlog, load_scenario("paper_three_drones").home)


@pytest.fixture(scope="module")
def velocity_run(shared_flights: SharedFlights) -> tuple[RunResult, FlightLog]:
    assert SHIPPED_FLIGHT_S["paper_three_drones"] == DURATION_S
    return _shared(shared_flights, "velocity")


def _check_formation(flight: FlightLog, converged_by_s: float) -> None:
    scenario = load_scenario("paper_three_drones")
    from fdm.airframe import DEFAULT_AIRFRAME

    track = fleet_track(flight, 1)
    assert track.sysids == (1, 2, 3)
    assert track.time_s[-1] >= DURATION_S - 1.0
    ii, jj = [0, 0, 1], [1, 2, 2]
    d = pair_distances(track.positions_m, ii, jj)
    # The start is the article's: 2.80, 2.80, 1.98 m.
    np.testing.assert_allclose(d[0], [2.80, 2.80, 1.98], atol=0.05)
    # Never closer than the airframe's collision radius.
    assert d.min() > DEFAULT_AIRFRAME.collision_radius_m
    # Every pair within 4 +- 0.4 m from converged_by_s on, to the end.
    late = track.time_s >= converged_by_s
    assert np.all(np.abs(d[late] - 4.0) <= 0.4), (d[late].min(axis=0), d[late].max(axis=0))
    # The leader (weight 2) yields less: its deviation from its nominal track is smaller.
    ctx = MetricContext.from_scenario(scenario, DEFAULT_AIRFRAME.collision_radius_m)
    report = compute_report(flight, ctx, "improved", 0)
    assert report.leader_deviation_m is not None
    for sysid, dev in report.follower_deviation_m.items():
        assert report.leader_deviation_m < dev, (sysid, report.leader_deviation_m, dev)
    assert report.collisions == 0
    assert report.convergence_time_s is not None and report.convergence_time_s <= converged_by_s


def test_paper_scenario_velocity_output(velocity_run: tuple[RunResult, FlightLog]) -> None:
    _check_formation(velocity_run[1], CONVERGED_BY_S["velocity"])


def test_paper_scenario_attitude_output(shared_flights: SharedFlights) -> None:
    _check_formation(_shared(shared_flights, "attitude")[1], CONVERGED_BY_S["attitude"])


AGAIN_S = 30.0


def test_lockstep_runs_are_identical(velocity_run: tuple[RunResult, FlightLog],
                                     tmp_path: Path) -> None:
    # The second run is shorter: a lockstep flight's tlog only grows with its duration (the
    # shorter flight's file is the longer one's first bytes), so any difference between two
    # runs within these 30 s (600 control periods) shows as a byte that differs. The agents
    # fly in the hosts the first run's did: one run twice, nothing else changed.
    scenario = effective_scenario(load_scenario("paper_three_drones"), duration_s=AGAIN_S)
    again = fly(RunConfig(scenario=scenario, out_dir=tmp_path / "again",
                          agents_per_process=hosted_agents_per_process(3)))
    assert again.ok, f"processes failed: {again.failed} {again.returncodes}"
    assert again.hosts == velocity_run[0].hosts
    first = velocity_run[0].tlog.read_bytes()
    second = again.tlog.read_bytes()
    assert len(first) > 100_000 and len(second) > 100_000
    assert len(second) < len(first)
    assert first[:len(second)] == second
