"""agent/vector.py: many agents' control step at once equals each controller's own.

An agent host computes its followers together (agent.process.TickBatch ->
``controllers_setpoints``); it must give what ``AgentController.compute`` gives, from the same
own views and neighbour tables. The controllers here are mid-flight (a few seconds of a
batch flight, so tables hold two samples per neighbour and turn rates are known), with radio
loss and latency so that some neighbours are stale, propagated, or dropped.
"""

from __future__ import annotations

import numpy as np
import pytest

from agent import vector
from agent.controller import AgentController
from agent.neighbours import HostNeighbours
from agent.process import TickBatch
from batch.engine import BatchConfig, BatchFlight
from scenarios import load_scenario
from scenarios.variants import effective_scenario, perturbed


@pytest.mark.parametrize(("name", "method", "exact"), [("dense_ten", "improved", True),
                                                       ("paper_obstacle", "no-velocity-term",
                                                        True),
                                                       ("swarm_50", "traditional", False)])
def test_controllers_setpoints_equal_each_controllers_compute(name: str, method: str,
                                                              exact: bool) -> None:
    # exact: bit for bit. Above 8 neighbours (swarm_50 under `traditional` hears 49) the
    # per-agent w.sum() is numpy's pairwise sum and the vector step's bincount a running one,
    # so they agree to rounding; SET_POSITION_TARGET carries float32, which hides that here.
    from agent.methods import get_method
    from scenarios.variants import scenario_for_rule

    sc = scenario_for_rule(effective_scenario(perturbed(load_scenario(name), 2, 0.5, 1.5),
                                              duration_s=3.0, loss=0.3, latency_ms=150.0),
                           get_method(method))
    flight = BatchFlight(BatchConfig(sc, method))
    flight.run()
    followers = [c for c in flight.controllers if not c.row.is_leader]
    limits = followers[0].limits
    assert limits is not None
    agents = vector.VectorAgents(sc, method, 1, limits)
    assert all(vector.host_eligible(agents, c) for c in followers)
    t_s = flight.core.t_s
    together = vector.controllers_setpoints(agents, followers, t_s)
    ticks = [c.times.ticks for c in followers]
    for k, ctl in enumerate(followers):
        alone = np.array(ctl.compute(t_s))
        if exact:
            assert np.array_equal(alone, together[k]), (ctl.sysid, alone, together[k])
        else:
            np.testing.assert_allclose(together[k], alone, rtol=1e-12, atol=1e-12)
            assert np.array_equal(alone.astype(np.float32), together[k].astype(np.float32))
    assert [c.times.ticks for c in followers] == [t + 1 for t in ticks]  # both counted
    # the same from the tables as an agent host holds them (one HostNeighbours: the edges
    # gathered from its columns, the edge index kept between ticks), every agent and a part
    before = [(c.neighbours.ids.copy(), c.neighbours.pos_ned_m.copy()) for c in followers]
    HostNeighbours([c.neighbours for c in reversed(followers)])
    for ids, pos in before:  # laid out, not changed
        assert any(np.array_equal(ids, c.neighbours.ids)
                   and np.array_equal(pos, c.neighbours.pos_ned_m) for c in followers)
    for _ in range(2):  # the edge index built, then reused
        assert np.array_equal(vector.controllers_setpoints(agents, followers, t_s), together)
    part = followers[1::2]
    alone_part = np.array([c.compute(t_s) for c in part])
    np.testing.assert_allclose(vector.controllers_setpoints(agents, part, t_s), alone_part,
                               rtol=0.0 if exact else 1e-12, atol=0.0 if exact else 1e-12)


def test_a_host_batches_only_what_the_vector_step_computes() -> None:
    sc = effective_scenario(load_scenario("dense_ten"), duration_s=1.0)
    flight = BatchFlight(BatchConfig(sc, "improved"))
    flight.run()

    class _Agent:  # what TickBatch reads of an agent.process.Agent
        def __init__(self, ctl: AgentController) -> None:
            self.ctl, self.scenario, self.deferred = ctl, ctl.scenario, None

    leader = next(c for c in flight.controllers if c.row.is_leader)
    follower = next(c for c in flight.controllers if not c.row.is_leader)
    batch = TickBatch()
    assert batch.takes(_Agent(follower))  # type: ignore[arg-type]
    assert not batch.takes(_Agent(leader))  # type: ignore[arg-type]  # its tracker keeps state
    orca = BatchFlight(BatchConfig(sc, "orca"))
    orca.run()
    assert not batch.takes(_Agent(orca.controllers[1]))  # type: ignore[arg-type]
    turns = BatchFlight(BatchConfig(effective_scenario(load_scenario("paper_turns"),
                                                       duration_s=0.5), "improved"))
    turns.run()
    assert not batch.takes(_Agent(turns.controllers[1]))  # type: ignore[arg-type]
