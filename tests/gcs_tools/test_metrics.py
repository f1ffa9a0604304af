"""Every metric against the synthetic flight with hand-computed answers (conftest.py)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import N_TICKS, known_y_m, scenario_dict

from fdm.airframe import DEFAULT_AIRFRAME, thrust_n
from gcs_tools.metrics import (
    MetricContext,
    compute_report,
    convergence_time_s,
    count_events,
    distance_to_track_m,
    time_below_s,
)
from gcs_tools.tlog import FlightLog
from scenarios import Scenario, parse_scenario

REPORT_KEYS = [
    "scenario", "method", "seed", "gains", "guidance", "duration_s", "convergence_time_s",
    "formation_error_rms_m", "formation_error_max_m", "time_out_of_formation_s",
    "min_formation_pair_after_10s_m", "max_formation_pair_after_10s_m",
    "formation_within_limits_after_10s", "worst_recovery_s", "unrecovered_manoeuvres",
    "min_separation_m", "time_below_rmin_s", "collisions", "control_effort",
    "propulsive_energy_j", "leader_deviation_m", "follower_deviation_m",
    "obstacle_clearance_m", "messages_per_s_per_agent", "manoeuvres",
]


def _report(tlog: Path, scenario: Scenario) -> dict[str, object]:
    flight = FlightLog.load(tlog, scenario.home)
    ctx = MetricContext.from_scenario(scenario, DEFAULT_AIRFRAME.collision_radius_m)
    return compute_report(flight, ctx, "improved", 7).to_json_dict()


def test_known_answers(known_tlog: Path, scenario: Scenario) -> None:
    r = _report(known_tlog, scenario)
    assert r["scenario"] == "synthetic_three" and r["method"] == "improved" and r["seed"] == 7
    assert r["duration_s"] == pytest.approx(20.0)
    # last out-of-tolerance sample is drone 3's second dip ending at k = 89
    assert r["convergence_time_s"] == pytest.approx(9.0)
    assert r["min_separation_m"] == pytest.approx(1.0, abs=0.02)
    # drone 2 below 2 m for samples 0..0.5 s (0.6 s) + two 1 s dips of drone 3
    assert r["time_below_rmin_s"] == pytest.approx(2.6)
    assert DEFAULT_AIRFRAME.collision_radius_m * 2 > 1.02  # the dips (1 m) are collisions
    assert r["collisions"] == 2
    assert r["control_effort"] == pytest.approx({k: 0.30 * 20.0 for k in ("1", "2", "3")})
    e = float(thrust_n(0.5, 18.0)) * 18.0 * 20.0
    assert r["propulsive_energy_j"] == pytest.approx({k: e for k in ("1", "2", "3")})
    assert r["leader_deviation_m"] == pytest.approx(1.0, abs=0.02)
    # follower deviation: offset-removed position against the route (y = 0)
    ks = range(N_TICKS)
    dev2 = np.mean([abs(known_y_m(2, k) - 4.0) for k in ks])
    dev3 = np.mean([abs(known_y_m(3, k) + 4.0) for k in ks])
    fd = r["follower_deviation_m"]
    assert isinstance(fd, dict) and set(fd) == {"2", "3"}
    assert fd["2"] == pytest.approx(dev2, abs=0.02)
    assert fd["3"] == pytest.approx(dev3, abs=0.02)
    # tower at (200, 20) r = 5: nearest is drone 2 at y = 5 -> 10 m
    assert r["obstacle_clearance_m"] == pytest.approx(10.0, abs=0.02)
    assert r["messages_per_s_per_agent"] == pytest.approx(
        {k: (5 * N_TICKS + 21) / 20.0 for k in ("1", "2", "3")})
    # After 10 s every formation pair sits at its slot distance (drone 2 reached 4 m at
    # 3.2 s, drone 3's dips end at 9 s); only the 1 cm position encoding remains. Over the
    # whole flight the errors would be metres (drone 2 starts at 1.6 m, drone 3 dips to 1 m).
    assert r["formation_error_rms_m"] == pytest.approx(0.0, abs=0.02)
    assert r["formation_error_max_m"] == pytest.approx(0.0, abs=0.02)
    assert r["time_out_of_formation_s"] == 0.0
    assert r["min_formation_pair_after_10s_m"] == pytest.approx(4.0, abs=0.02)
    assert r["max_formation_pair_after_10s_m"] == pytest.approx(8.0, abs=0.02)
    assert r["formation_within_limits_after_10s"] is True  # [2, 10] m
    # a straight, level flight has no manoeuvre
    assert r["manoeuvres"] == [] and r["worst_recovery_s"] is None
    assert r["unrecovered_manoeuvres"] == 0


def test_report_keys_and_types(known_tlog: Path, scenario: Scenario) -> None:
    r = _report(known_tlog, scenario)
    assert list(r) == REPORT_KEYS
    json.dumps(r, allow_nan=False)
    assert isinstance(r["seed"], int) and isinstance(r["collisions"], int)
    for k in ("duration_s", "time_below_rmin_s", "min_separation_m", "convergence_time_s"):
        assert isinstance(r[k], float)
    for k in ("control_effort", "propulsive_energy_j", "messages_per_s_per_agent"):
        v = r[k]
        assert isinstance(v, dict) and all(isinstance(x, float) for x in v.values())


def test_no_obstacles_gives_null_clearance(known_tlog: Path) -> None:
    r = _report(known_tlog, parse_scenario(scenario_dict(obstacles=False)))
    assert r["obstacle_clearance_m"] is None


def test_convergence_never() -> None:
    t = np.arange(5.0)
    d = np.array([[4.0], [4.0], [4.0], [4.0], [5.0]])
    assert convergence_time_s(t, d, np.array([4.0])) is None
    d[-1] = 4.3
    assert convergence_time_s(t, d, np.array([4.0])) == 0.0


def test_time_below_and_events() -> None:
    t = np.array([0.0, 0.5, 1.0, 2.0, 3.0])
    below = np.array([True, False, True, True, False])
    assert time_below_s(t, below) == pytest.approx(0.5 + 1.0 + 1.0)
    b2 = np.column_stack([below, [False, True, True, False, True]])
    assert count_events(b2) == 2 + 2


def test_distance_to_track_extends_last_leg() -> None:
    track = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [10.0, 10.0, 0.0]])
    pts = np.array([[5.0, 2.0, 0.0], [-3.0, 4.0, 0.0], [12.0, 30.0, 0.0]])
    np.testing.assert_allclose(distance_to_track_m(pts, track), [2.0, 5.0, 2.0])


def test_formation_pair_columns_are_the_pairs_found_by_sysid() -> None:
    # the column lookup (sorted search) against the plain dict lookup, with pairs naming
    # drones absent from the track left out, in the pairs' order
    from gcs_tools.metrics import FleetTrack, MetricContext, formation_pair_indices

    rng = np.random.default_rng(4)
    sysids = tuple(int(s) for s in rng.permutation(np.arange(1, 400))[:300])
    pairs = tuple((int(i), int(j), float(d)) for i, j, d in zip(
        rng.integers(1, 420, 500), rng.integers(1, 420, 500), rng.uniform(1, 9, 500),
        strict=True))
    ctx = MetricContext("t", None, pairs, 1.0, 0.5, None)
    track = FleetTrack(np.zeros(1), sysids, np.zeros((1, len(sysids), 3)))
    fi, fj, desired = formation_pair_indices(track, ctx)
    col = {s: k for k, s in enumerate(sysids)}
    known = [p for p in pairs if p[0] in col and p[1] in col]
    assert 0 < len(known) < len(pairs)
    assert fi.tolist() == [col[p[0]] for p in known]
    assert fj.tolist() == [col[p[1]] for p in known]
    assert desired.tolist() == [p[2] for p in known]
    empty = FleetTrack(np.zeros(1), (), np.zeros((1, 0, 3)))
    assert [len(a) for a in formation_pair_indices(empty, ctx)] == [0, 0, 0]
