"""Every shipped scenario flown closed loop (fdm + agents over loopback UDP, lockstep).

One flight per scenario (two for the intruder: improved vs no-velocity-term), shortened with
``RunConfig.duration_s`` (tests/flights.py SHIPPED_FLIGHT_S) so the file stays well under 3
minutes on 2 cores; the flights are shared for the session (test_paper_scenario and
tests/batch/test_equivalence fly them too). The bounds are
the measured figures (lockstep is deterministic) with a margin, stated next to each:
`python3 -m gcs_tools run SCENARIO --duration S [--method M]` reproduces them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from fdm.airframe import DEFAULT_AIRFRAME
from gcs_tools.metrics import (
    FleetTrack,
    MetricContext,
    Report,
    all_pairs,
    compute_report,
    fleet_track,
    obstacle_clearance_series_m,
    pair_distances,
)
from gcs_tools.tlog import FlightLog
from scenarios import Scenario, load_scenario
from scenarios.variants import effective_scenario
from tests.flights import SHIPPED_FLIGHT_S, SharedFlights

pytestmark = pytest.mark.closedloop

COLLISION_DISTANCE_M = 2.0 * DEFAULT_AIRFRAME.collision_radius_m  # 1.5 m: airframes touch


@dataclass(frozen=True)
class Flight:
    scenario: Scenario
    track: FleetTrack
    report: Report
    min_pair_m: np.ndarray  # closest pair at each grid time, m


def _fly(flights: SharedFlights, name: str, method: str = "improved") -> Flight:
    duration_s = SHIPPED_FLIGHT_S[name]
    scenario = effective_scenario(load_scenario(name), duration_s=duration_s)
    result = flights.get(name, duration_s, method)
    flight = FlightLog.load(result.tlog, scenario.home)
    track = fleet_track(flight, scenario.leader_id)
    assert track.sysids == tuple(sorted(scenario.drone_ids))
    assert track.time_s[-1] - track.time_s[0] >= duration_s - 1.0, "the flight ended early"
    ctx = MetricContext.from_scenario(scenario, DEFAULT_AIRFRAME.collision_radius_m)
    report = compute_report(flight, ctx, method, scenario.seed)
    ii, jj = all_pairs(len(track.sysids))
    min_pair = pair_distances(track.positions_m, ii, jj).min(axis=1)
    return Flight(scenario, track, report, min_pair)


def _last_time_below(flight: Flight, distance_m: float) -> float:
    """Last grid time (from the first sample) at which some pair is closer than distance_m."""
    t = flight.track.time_s - flight.track.time_s[0]
    below = np.nonzero(flight.min_pair_m < distance_m)[0]
    return float(t[below[-1]]) if below.size else -np.inf


def _no_collisions(flight: Flight) -> None:
    assert flight.report.collisions == 0
    assert flight.report.min_separation_m is not None
    assert flight.report.min_separation_m > COLLISION_DISTANCE_M


def test_paper_three_drones_separates_from_its_close_start(shared_flights: SharedFlights) -> None:
    # Measured (15 s, 40 s): min separation 1.977 m (the 1.98 m start), below r_min until
    # 0.2 s, every pair above 3 m from 0.9 s on (3.85 m from 3 s to 40 s). Flown on
    # test_paper_scenario's 120 s flight, whose converged formation that file checks.
    f = _fly(shared_flights, "paper_three_drones")
    _no_collisions(f)
    assert f.report.min_separation_m == pytest.approx(1.98, abs=0.02)  # never worse than start
    assert _last_time_below(f, f.scenario.apf.r_min_m) <= 1.0
    assert _last_time_below(f, 3.0) <= 3.0


def test_paper_obstacle_formation_passes_the_sphere(shared_flights: SharedFlights) -> None:
    # Measured (45 s, sphere reached ~33 s): clearance 4.15 m from the surface (r_min_o 3 m);
    # no-velocity-term, same seed, enters it (-3.7 m; `--method no-velocity-term`).
    f = _fly(shared_flights, "paper_obstacle")
    _no_collisions(f)
    clearance = f.report.obstacle_clearance_m
    assert clearance is not None
    assert clearance > f.scenario.obstacle_field.r_min_m
    # The avoidance does not push drones into each other: every pair above r_min after 1 s.
    assert _last_time_below(f, f.scenario.apf.r_min_m) <= 1.0


def _intruder_clearance(f: Flight) -> float:
    assert f.report.obstacle_clearance_m is not None
    return f.report.obstacle_clearance_m


def test_intruder_velocity_term_keeps_the_formation_out(shared_flights: SharedFlights) -> None:
    # Measured (42 s; the 25 m/s intruder meets the formation at ~35 s, closing at 43 m/s):
    # improved 1.74 m clearance, no-velocity-term -0.34 m (inside the sphere), same seed.
    improved = _fly(shared_flights, "intruder")
    ablated = _fly(shared_flights, "intruder", method="no-velocity-term")
    for f in (improved, ablated):
        _no_collisions(f)
    c_on, c_off = _intruder_clearance(improved), _intruder_clearance(ablated)
    assert c_on > 1.0, c_on
    assert c_on - c_off > 1.0, (c_on, c_off)
    # The intruder really passed the formation within the flight: the closest approach is
    # in the middle of the log, not at one of its ends.
    ctx = MetricContext.from_scenario(improved.scenario, DEFAULT_AIRFRAME.collision_radius_m)
    series = obstacle_clearance_series_m(improved.track.time_s, improved.track.positions_m, ctx)
    k = int(np.argmin(series.min(axis=1)))
    assert 0 < k < series.shape[0] - 1


def test_dense_ten_opens_out_without_collisions_and_settles(
        shared_flights: SharedFlights) -> None:
    # Measured (25 s): start 1.80 m (two pairs below r_min), last below r_min at 0.4 s,
    # closest pair above 3 m from 5.7 s; formation-pair error max |d - d_ij| / d_ij 0.66 at
    # 10 s -> 0.42 at 25 s (-> 0.17 at 60 s: the article's k gives a ~26 s time constant).
    f = _fly(shared_flights, "dense_ten")
    _no_collisions(f)
    assert _last_time_below(f, f.scenario.apf.r_min_m) <= 2.0
    assert _last_time_below(f, 3.0) <= 8.0
    ids = {s: k for k, s in enumerate(f.track.sysids)}
    pairs = f.scenario.formation_pairs()
    ii = [ids[i] for i, _, _ in pairs]
    jj = [ids[j] for _, j, _ in pairs]
    desired = np.array([d for _, _, d in pairs])
    err = np.abs(pair_distances(f.track.positions_m, ii, jj) - desired) / desired
    t = f.track.time_s - f.track.time_s[0]
    at_10, at_end = err[np.searchsorted(t, 10.0)].max(), err[-1].max()
    assert at_end < 0.5, at_end
    assert at_end < 0.75 * at_10, (at_10, at_end)


def test_swarm_50_flies_without_collisions(shared_flights: SharedFlights) -> None:
    # Measured (10 s, 50 agents in 4 host processes; also 20 s): min separation 2.83 m (the
    # start's closest pair, 2.84 m), never below r_min, no collision.
    f = _fly(shared_flights, "swarm_50")
    _no_collisions(f)
    assert f.report.min_separation_m is not None
    assert f.report.min_separation_m > SWARM_MIN_SEPARATION_M
    assert _last_time_below(f, f.scenario.apf.r_min_m) < 0.0  # never below r_min


SWARM_MIN_SEPARATION_M = 2.5


def _manoeuvre_checks(f: Flight, recovery_bound_s: float) -> None:
    """The issue-8 targets: no collision; after 10 s every formation pair within
    [r_min, r_max]; every manoeuvre recovered (pairs back within +-10 %) within the bound."""
    _no_collisions(f)
    r = f.report
    assert r.formation_within_limits_after_10s is True, (
        r.min_formation_pair_after_10s_m, r.max_formation_pair_after_10s_m)
    assert r.manoeuvres, "the route's manoeuvres were not flown"
    for m in r.manoeuvres:
        assert m.recovery_s is not None, m
        assert m.recovery_s <= recovery_bound_s, m


@pytest.mark.timeout(900)  # 300 s simulated: ~45 s idle, several minutes on a loaded machine
def test_paper_turns_keeps_its_slots_through_every_manoeuvre(
        shared_flights: SharedFlights) -> None:
    # Measured (400 s, tuned gains as the scenario declares): see README "Manoeuvres". The
    # reversal, the last manoeuvre, ends at 260.7 s (recovered 2 s later): 300 s leaves the
    # whole 30 s recovery bound after it (`fsitl run paper_turns --duration 300`).
    f = _fly(shared_flights, "paper_turns")
    _manoeuvre_checks(f, 30.0)
    headings = sorted(round(m.heading_change_deg) for m in f.report.manoeuvres
                      if m.kind != "climb" and abs(m.heading_change_deg) > 45.0)
    # A right 90, a left 90 and a reversal: three turns of the route, flown in order.
    assert len(headings) == 3, headings
    assert f.report.min_formation_pair_after_10s_m is not None
    assert f.report.min_formation_pair_after_10s_m > 2.5
    assert f.report.max_formation_pair_after_10s_m is not None
    assert f.report.max_formation_pair_after_10s_m < 8.0


@pytest.mark.timeout(900)
def test_climb_turn_climbs_and_turns_in_formation(shared_flights: SharedFlights) -> None:
    # Measured (200 s): see README "Manoeuvres". The leader ends 50 m up, heading east. The
    # climbing turn ends at 109 s (recovered 12.7 s later), all three within 0.1 m of 350 m
    # from 120 s on: 150 s leaves the whole 30 s recovery bound after it.
    f = _fly(shared_flights, "climb_turn")
    _manoeuvre_checks(f, 30.0)
    alt = f.track.positions_m[:, :, 2]
    assert float(np.min(alt[-1])) > 345.0, alt[-1]
    assert float(np.max(np.abs(alt[-1] - alt[-1].mean()))) < 1.0  # offsets stay level
