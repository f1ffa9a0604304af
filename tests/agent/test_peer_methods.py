"""ORCA and the CBF safety filter as avoidance methods, stepped in process (no sockets).

Head-on encounters fly a point-mass fixed wing: commands saturated by
``commands_from_velocity`` (as the agent sends them), velocity following the command with a
1 s first-order lag (about the heading loop's), 20 Hz like the agent.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from agent.cbf import CbfConfig, CbfFilter, barriers
from agent.guidance import commands_from_velocity
from agent.limits import Limits, max_turn_rate_radps
from agent.methods import (
    CbfMethod,
    Envelope,
    NeighbourStates,
    Obstacles,
    OwnState,
    get_method,
    new_method,
)
from agent.orca import bound_to_fixed_wing
from agent.summary import TickTimes, parse_summary_lines, summary_line
from agent.topology import topology_for
from scenarios import Scenario

LIMITS = Limits(airspeed_min_mps=13.0, airspeed_max_mps=25.0,
                pitch_limit_rad=math.radians(20.0), roll_limit_rad=math.radians(45.0))
ENVELOPE = Envelope(LIMITS, heading_tau_s=1.0)
DT_S = 0.05
LAG_S = 1.0


def two_drones(**overrides: Any) -> Scenario:
    data: dict[str, Any] = {
        "name": "pair",
        "duration_s": 30.0,
        "home": {"lat_deg": 30.0, "lon_deg": 120.0},
        "guidance": "consensus",
        "drones": [
            {"id": 1, "role": "leader", "start": {"x_m": 0.0, "y_m": 0.0, "alt_m": 300.0}},
            {"id": 2, "role": "follower", "start": {"x_m": 300.0, "y_m": 0.0, "alt_m": 300.0}},
        ],
        "route": [{"x_m": 0.0, "y_m": 0.0, "alt_m": 300.0},
                  {"x_m": 5000.0, "y_m": 0.0, "alt_m": 300.0}],
    }
    data.update(overrides)
    return Scenario.model_validate(data)


def fly_head_on(method: str, lateral_offset_m: float, duration_s: float = 20.0,
                reciprocal: bool = True) -> tuple[float, list[dict[str, float]]]:
    """Two drones 300 m apart flying at each other at 18 m/s; their minimum distance."""
    topo = topology_for(two_drones(), method)
    methods = [new_method(method), new_method(method)]
    pos = np.array([[0.0, 0.0, -300.0], [300.0, lateral_offset_m, -300.0]])
    vel = np.array([[18.0, 0.0, 0.0], [-18.0, 0.0, 0.0]])
    nav = vel.copy()
    closest = math.inf
    for _ in range(round(duration_s / DT_S)):
        cmd = np.empty((2, 3))
        for i in (0, 1):
            j = 1 - i
            own = OwnState(i + 1, pos[i], vel[i])
            heard = NeighbourStates(np.array([j + 1]), pos[j:j + 1], vel[j:j + 1])
            if i == 1 and not reciprocal:
                heard = NeighbourStates.empty()
            v = methods[i].velocity(nav[i], own, heard, Obstacles.empty(), topo.row(i + 1),
                                    ENVELOPE)
            speed, heading, pitch = commands_from_velocity(v, LIMITS)
            cmd[i] = speed * np.array([math.cos(pitch) * math.cos(heading),
                                       math.cos(pitch) * math.sin(heading), -math.sin(pitch)])
        vel = vel + (cmd - vel) * DT_S / LAG_S
        pos = pos + vel * DT_S
        closest = min(closest, float(np.linalg.norm(pos[0] - pos[1])))
    return closest, [m.stats() for m in methods]


@pytest.mark.parametrize("offset_m", [0.0, 0.5, 3.0])
@pytest.mark.parametrize("method", ["orca", "cbf"])
def test_head_on_pair_kept_apart(method: str, offset_m: float) -> None:
    closest, _ = fly_head_on(method, offset_m)
    # Both keep r_min = 2 m (ORCA's combined radius, the CBF's safe distance) to within the
    # lag's overshoot; the collision distance is 1.5 m.
    assert closest >= 1.9, closest


def test_head_on_is_a_case_the_field_alone_loses() -> None:
    # The APF reaches only r_max = 10 m: at 36 m/s closing that is 0.3 s, too late for the
    # heading loop. This is what makes the head-on tests above mean something.
    closest, _ = fly_head_on("improved", 0.5)
    assert closest < 1.5


def test_cbf_alone_keeps_apart_a_drone_that_does_not_avoid() -> None:
    closest, stats = fly_head_on("cbf", 0.5, reciprocal=False)
    assert closest >= 1.9, closest
    assert stats[1]["cbf_ticks"] == 400.0


def test_field_methods_fly_v_nav_plus_correction_exactly() -> None:
    scen = two_drones()
    own = OwnState(1, np.array([0.0, 0.0, -300.0]), np.array([18.0, 0.0, 0.0]))
    nbrs = NeighbourStates(np.array([2]), np.array([[3.1, 0.4, -300.2]]),
                           np.array([[17.0, 0.3, 0.0]]))
    obstacles = Obstacles(np.array([[20.0, 1.0, -300.0]]), np.array([3.0]), np.zeros((1, 3)))
    v_nav = np.array([17.9, 0.2, -0.1])
    for name in ("improved", "traditional", "no-weights", "no-velocity-term"):
        m = get_method(name)
        row = topology_for(scen, name).row(1)
        expected = v_nav + m.correction(own, nbrs, obstacles, row)
        got = m.velocity(v_nav, own, nbrs, obstacles, row, ENVELOPE)
        assert np.array_equal(got, expected), name  # bit for bit: lockstep flights unchanged
        assert m.stats() == {}


def test_new_method_gives_each_agent_its_own_state() -> None:
    a, b = new_method("cbf"), new_method("cbf")
    assert isinstance(a, CbfMethod) and isinstance(b, CbfMethod)
    assert a.filter is not b.filter
    fly_head_on("cbf", 0.5, duration_s=1.0)
    assert a.stats()["cbf_ticks"] == 0.0


def test_orca_without_neighbours_flies_v_nav() -> None:
    m = get_method("orca")
    row = topology_for(two_drones(), "orca").row(1)
    own = OwnState(1, np.zeros(3), np.array([18.0, 0.0, 0.0]))
    v_nav = np.array([17.5, 2.0, -0.5])
    got = m.velocity(v_nav, own, NeighbourStates.empty(), Obstacles.empty(), row, ENVELOPE)
    np.testing.assert_allclose(got, v_nav, atol=1e-12)


def test_orca_avoids_an_obstacle_on_its_path() -> None:
    m = get_method("orca")
    row = topology_for(two_drones(), "orca").row(1)
    own = OwnState(1, np.zeros(3), np.array([18.0, 0.0, 0.0]))
    obstacle = Obstacles(np.array([[40.0, 0.2, 0.0]]), np.array([3.0]), np.zeros((1, 3)))
    v = m.velocity(own.vel_ned_mps, own, NeighbourStates.empty(), obstacle, row, ENVELOPE)
    # It turns away from the sphere (0.2 m east of its path: so west), by half of what it
    # needs this period (reciprocity, see agent.orca); asked again next period.
    assert v[1] < -0.5
    assert LIMITS.airspeed_min_mps - 1e-9 <= float(np.linalg.norm(v))


def test_bound_to_fixed_wing_clamps_speed_and_turn() -> None:
    cur = np.array([18.0, 0.0, 0.0])
    slow = bound_to_fixed_wing(np.array([2.0, 0.0, 0.0]), cur, LIMITS, 1.0)
    np.testing.assert_allclose(slow, [13.0, 0.0, 0.0])  # ORCA may stop; a fixed wing cannot
    fast = bound_to_fixed_wing(np.array([40.0, 0.0, 0.0]), cur, LIMITS, 1.0)
    np.testing.assert_allclose(fast, [25.0, 0.0, 0.0])
    asked = np.array([-18.0, 1.0, 0.0])  # nearly behind: the steepest turn toward it
    behind = bound_to_fixed_wing(asked, cur, LIMITS, 1.0)
    speed = float(np.linalg.norm(asked))
    assert math.atan2(behind[1], behind[0]) == pytest.approx(
        max_turn_rate_radps(speed, LIMITS) * 1.0)
    assert float(np.linalg.norm(behind)) == pytest.approx(speed)
    still = bound_to_fixed_wing(np.zeros(3), cur, LIMITS, 1.0)
    np.testing.assert_allclose(still, [13.0, 0.0, 0.0])


def test_cbf_leaves_a_safe_nominal_alone_and_holds_its_rows() -> None:
    f = CbfFilter()
    own_vel = np.array([18.0, 0.0, 0.0])
    far = barriers(np.zeros(3), np.array([[500.0, 30.0, 0.0]]), np.array([[-18.0, 0.0, 0.0]]),
                   np.array([2.0]), 1.0)
    np.testing.assert_allclose(f.filter(own_vel, own_vel, far, LIMITS), own_vel, atol=1e-9)
    # one cutting in from ahead-right, one flying alongside 10 m to the left
    near = barriers(np.zeros(3), np.array([[5.0, 2.5, 0.0], [0.0, -10.0, 0.0]]),
                    np.array([[18.0, -8.0, 0.0], [18.0, 0.0, 0.0]]), np.array([2.0, 2.0]), 1.0)
    assert not np.all(near.normals @ own_vel >= near.rhs_mps)  # the nominal is unsafe
    u = f.filter(own_vel, own_vel, near, LIMITS)
    assert np.all(near.normals @ u >= near.rhs_mps - 1e-7)
    assert float(np.linalg.norm(u - own_vel)) > 1.0
    e = own_vel / np.linalg.norm(own_vel)
    assert LIMITS.airspeed_min_mps - 1e-7 <= float(e @ u) <= LIMITS.airspeed_max_mps + 1e-7
    assert f.infeasible_ticks == 0 and f.ticks == 2


def test_cbf_infeasible_case_gives_the_least_violating_answer_and_counts_it() -> None:
    # Neighbours 1 m either side (h = 1 - 4 < 0), holding still: one demands opening east at
    # alpha 3 / 2 = 1.5 m/s, the other west. No u does both; the least-violating one splits
    # the difference (u_east = 0) and violates each row by 1.5 m/s.
    f = CbfFilter(CbfConfig(alpha_per_s=1.0))
    own_vel = np.array([18.0, 0.0, 0.0])
    b = barriers(np.zeros(3), np.array([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0]]), np.zeros((2, 3)),
                 np.array([2.0, 2.0]), 1.0)
    u = f.filter(own_vel, own_vel, b, LIMITS)
    assert f.infeasible_ticks == 1 and f.ticks == 1
    assert u[1] == pytest.approx(0.0, abs=1e-4)
    assert f.max_violation_mps == pytest.approx(1.5, abs=1e-3)
    assert LIMITS.airspeed_min_mps - 1e-6 <= u[0]  # the envelope stays hard
    # a feasible period next is solved exactly again, and not counted
    far = barriers(np.zeros(3), np.array([[0.0, 50.0, 0.0]]), np.zeros((1, 3)),
                   np.array([2.0]), 1.0)
    np.testing.assert_allclose(f.filter(own_vel, own_vel, far, LIMITS), own_vel, atol=1e-9)
    assert f.infeasible_ticks == 1 and f.ticks == 2


def test_cbf_method_reports_its_counters() -> None:
    _, stats = fly_head_on("cbf", 0.0)
    assert stats[0]["cbf_ticks"] == 400.0
    assert 0.0 <= stats[0]["cbf_infeasible_ticks"] <= 400.0
    assert set(stats[0]) == {"cbf_ticks", "cbf_infeasible_ticks", "cbf_max_violation_mps"}


def test_summary_line_round_trip() -> None:
    times = TickTimes(ticks=4, compute_cpu_s=0.002, avoidance_cpu_s=0.001)
    line = summary_line(3, "cbf", times, {"cbf_infeasible_ticks": 1.0})
    records = parse_summary_lines(f"agent 3: noise\n{line}\nagent-summary {{torn\n")
    assert records == [{"sysid": 3, "method": "cbf", "ticks": 4,
                        "compute_cpu_us_per_tick": 500.0, "avoidance_cpu_us_per_tick": 250.0,
                        "cbf_infeasible_ticks": 1.0}]


def _random_neighbourhoods(seed: int, agents: int) -> tuple[np.ndarray, ...]:
    """M agents' own states and their rows of neighbours (1-6 each), for the batch calls."""
    rng = np.random.default_rng(seed)
    counts = rng.integers(0, 7, size=agents)
    bounds = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    p = int(bounds[-1])
    pos = rng.normal(size=(agents, 3)) * 100.0
    vel = np.array([18.0, 0.0, 0.0]) + rng.normal(size=(agents, 3)) * 3.0
    owner = np.repeat(np.arange(agents), counts)
    o_pos = pos[owner] + rng.normal(size=(p, 3)) * rng.uniform(1.0, 30.0, size=(p, 1))
    o_vel = np.array([18.0, 0.0, 0.0]) + rng.normal(size=(p, 3)) * 5.0
    v_nav = vel + rng.normal(size=(agents, 3)) * 4.0
    return pos, vel, v_nav, owner, o_pos, o_vel, bounds


def test_orca_for_many_agents_is_each_agents_own_answer() -> None:
    from agent.methods import OrcaMethod, Others

    pos, vel, v_nav, owner, o_pos, o_vel, bounds = _random_neighbourhoods(3, 40)
    radius = np.full(len(owner), np.nan)
    last = bounds[1:][np.diff(bounds) > 0] - 1
    radius[last[::2]] = 4.0  # every other agent's last row is an obstacle (they come last)
    row = topology_for(two_drones(), "orca").row(1)
    orca = OrcaMethod()
    many = orca.velocities(v_nav, pos, vel, Others(owner, o_pos, o_vel, radius, bounds), row,
                           ENVELOPE)
    for a in range(len(pos)):
        lo, hi = bounds[a], bounds[a + 1]
        obstacle = ~np.isnan(radius[lo:hi])
        nbrs = NeighbourStates(np.arange(int((~obstacle).sum())), o_pos[lo:hi][~obstacle],
                               o_vel[lo:hi][~obstacle])
        obs = Obstacles(o_pos[lo:hi][obstacle], radius[lo:hi][obstacle], o_vel[lo:hi][obstacle])
        alone = orca.velocity(v_nav[a], OwnState(1, pos[a], vel[a]), nbrs, obs, row, ENVELOPE)
        np.testing.assert_array_equal(many[a], alone)


def test_orca_neighbours_without_neighbours_of_their_own_change_nothing() -> None:
    # agent.orca gives the other agents of its one-step simulator no neighbour search (only
    # the own agent's answer is used); with full searches the answer is the same.
    import rvo23d

    from agent.orca import OrcaConfig, orca_velocity

    rng = np.random.default_rng(5)
    cfg = OrcaConfig()
    for _ in range(200):
        m = int(rng.integers(1, 10))
        rel = rng.normal(size=(m, 3)) * rng.uniform(2.0, 40.0)
        nv = np.array([18.0, 0.0, 0.0]) + rng.normal(size=(m, 3)) * 5.0
        radii = rng.uniform(0.5, 3.0, size=m)
        pref, own_vel = np.array([18.0, 1.0, 0.0]), np.array([18.0, -1.0, 0.5])
        reach = float(np.max(np.linalg.norm(rel, axis=1))) + 1.0
        sim = rvo23d.PyRVOSimulator(cfg.time_step_s, reach, m, cfg.time_horizon_s, 1.0, 25.0,
                                    (0.0, 0.0, 0.0))
        own = sim.addAgent((0.0, 0.0, 0.0))
        sim.setAgentVelocity(own, tuple(own_vel.tolist()))
        sim.setAgentPrefVelocity(own, tuple(pref.tolist()))
        for k in range(m):
            v = tuple(nv[k].tolist())
            j = sim.addAgent(tuple(rel[k].tolist()), reach, m, cfg.time_horizon_s,
                             float(radii[k]), max(float(np.linalg.norm(nv[k])), 25.0), v)
            sim.setAgentPrefVelocity(j, v)
        sim.doStep()
        full = np.array(sim.getAgentVelocity(own))
        np.testing.assert_array_equal(orca_velocity(pref, own_vel, rel, nv, radii, 1.0, 25.0,
                                                    cfg), full)


def test_bound_to_fixed_wing_rows_are_each_rows_own_bound() -> None:
    rng = np.random.default_rng(7)
    v = rng.normal(size=(200, 3)) * 20.0
    v[:5] = 0.0  # no direction asked
    cur = np.array([18.0, 0.0, 0.0]) + rng.normal(size=(200, 3)) * 4.0
    cur[5:8] = 0.0  # not moving
    rows = bound_to_fixed_wing(v, cur, LIMITS, 1.0)
    for k in range(len(v)):
        np.testing.assert_array_equal(rows[k], bound_to_fixed_wing(v[k], cur[k], LIMITS, 1.0))
    speed = np.linalg.norm(rows, axis=1)
    assert np.all(speed >= LIMITS.airspeed_min_mps - 1e-9)
    assert np.all(speed <= LIMITS.airspeed_max_mps + 1e-9)


def test_cbf_for_many_agents_is_each_agents_own_filter() -> None:
    from agent.cbf import filter_many

    pos, vel, v_nav, owner, o_pos, o_vel, bounds = _random_neighbourhoods(11, 60)
    for a in range(0, 60, 6):  # squeezed: held 1 m either side (infeasible, as above)
        lo, hi = bounds[a], bounds[a + 1]
        if hi - lo >= 2:
            o_pos[lo], o_pos[lo + 1] = pos[a] + [0.0, 1.0, 0.0], pos[a] - [0.0, 1.0, 0.0]
            o_vel[lo:lo + 2] = 0.0
    safe = np.full(len(owner), 2.0)
    cfg = CbfConfig()
    batch = barriers(pos[owner], o_pos, o_vel, safe, cfg.alpha_per_s)
    many_filters = [CbfFilter(cfg) for _ in pos]
    alone_filters = [CbfFilter(cfg) for _ in pos]
    for _ in range(2):  # twice: the warm starts and counters carry over alike
        many = filter_many(many_filters, v_nav, vel, batch, bounds, LIMITS)
        for a in range(len(pos)):
            lo, hi = bounds[a], bounds[a + 1]
            b = barriers(pos[a], o_pos[lo:hi], o_vel[lo:hi], safe[lo:hi], cfg.alpha_per_s)
            np.testing.assert_array_equal(many[a], alone_filters[a].filter(v_nav[a], vel[a], b,
                                                                           LIMITS))
    for f, g in zip(many_filters, alone_filters, strict=True):
        assert (f.ticks, f.infeasible_ticks, f.max_violation_mps) == (
            g.ticks, g.infeasible_ticks, g.max_violation_mps)
    solved = sum(f.infeasible_ticks for f in many_filters)
    assert solved > 0  # the sample holds infeasible periods too
    # a safe nominal is the answer itself, unsolved
    safe_rows = barriers(np.zeros(3), np.array([[500.0, 0.0, 0.0]]), np.zeros((1, 3)),
                         np.array([2.0]), 1.0)
    f = CbfFilter(cfg)
    own = np.array([[18.0, 0.0, 0.0]])
    np.testing.assert_array_equal(filter_many([f], own, own, safe_rows, np.array([0, 1]),
                                              LIMITS), own)
    assert f.ticks == 1 and f.infeasible_ticks == 0
