"""agent/vector_slots.py is the per-agent RouteTracker and SlotFollower row by row, bit for bit.

The vectorized agents (agent/vector.py) fly ``guidance: slots`` with these arrays; a run
stack must fly each run as it flies alone (tests/batch/test_stack.py), so the arrays must
not differ from the per-agent classes by one ulp, through leg switches, loops, loiter
entry, the first course from the velocity, the slotless freeze and gaps in hearing.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.limits import Limits
from agent.mission import RouteTracker
from agent.slots import SlotFollower
from agent.vector_slots import VectorSlotFollowers, VectorTracker
from scenarios.route import Route

LIMITS = Limits(12.0, 28.0, math.radians(20.0), math.radians(45.0))


@pytest.mark.parametrize("end", ["hold", "loop", "loiter"])
def test_vector_tracker_is_route_tracker_row_by_row(end: str) -> None:
    rng = np.random.default_rng({"hold": 1, "loop": 2, "loiter": 3}[end])
    count, dt = 6, 0.02
    for _ in range(3):
        k = int(rng.integers(3, 5))
        pts = np.cumsum(rng.normal(0.0, 120.0, (k, 3)) * [1.0, 1.0, 0.1], axis=0)
        speeds = np.where(rng.random(k) < 0.3, rng.uniform(15.0, 22.0, k), np.nan)
        route = Route(pts, speeds, end, 60.0)  # type: ignore[arg-type]
        rate = float(rng.uniform(0.1, 0.4))
        alone = [RouteTracker(route, 18.0, rate) for _ in range(count)]
        together = VectorTracker(route, 18.0, rate, count)
        # near the first waypoint (NED: x north, y east, down = -alt)
        pos = np.array([pts[0, 0], pts[0, 1], -pts[0, 2]]) + rng.normal(0.0, 20.0, (count, 3))
        vel = rng.normal(0.0, 10.0, (count, 3))
        vel[0] = 0.0  # the first course from the desired one, not the velocity
        t = 1.0
        switched = 0
        for _step in range(800):
            got = together.update(pos, t, 0.6, vel)
            for i, tr in enumerate(alone):
                want = tr.update(pos[i], t, 0.6, vel[i]).vel_ned_mps
                assert np.array_equal(want, got[i]), (i, _step)
                assert tr.leg == together.leg[i] and tr.loitering == together.loitering[i]
                assert tr.laps == together.laps[i]
            switched = max(switched, int(together.leg.max()))
            # fly roughly what was asked: legs switch, loops lap, loiters start
            vel = got + rng.normal(0.0, 0.3, got.shape)
            pos = pos + 5.0 * dt * vel
            t += dt if rng.random() > 0.05 else 0.0  # now and then the same time again
        assert switched >= 1
        if end == "loiter":
            assert together.loitering.any()


def test_vector_slot_followers_are_slot_followers_row_by_row() -> None:
    rng = np.random.default_rng(11)
    count, tau, dt = 8, 0.9, 0.02
    slots = rng.normal(0.0, 4.0, (count, 3))
    has_slot = np.arange(count) % 2 == 0  # odd rows: slotless, they freeze their shape
    alone = [SlotFollower() for _ in range(count)]
    for f, o, s in zip(alone, slots, has_slot, strict=True):
        if s:
            f.frozen_offset_frd = o.copy()
    together = VectorSlotFollowers(slots, has_slot, LIMITS, tau)
    leader_pos = np.zeros((count, 3))
    heading = rng.uniform(-math.pi, math.pi, count)
    own = leader_pos + rng.normal(0.0, 5.0, (count, 3))
    t = 0.5
    for step in range(1200):
        turn = 0.25 * math.sin(step / 150.0) if step > 300 else 0.0
        heading += turn * dt
        speed = 18.0 if step % 400 else 0.5  # now and then a leader too slow for a course
        leader_vel = np.column_stack((speed * np.cos(heading), speed * np.sin(heading),
                                      rng.normal(0.0, 0.3, count)))
        leader_pos = leader_pos + dt * leader_vel
        heard = rng.random(count) > 0.1  # the leader unheard now and then
        errors = [np.abs(rng.normal(0.0, 0.02 if step > 100 else 0.2, int(rng.integers(0, 3))))
                  for _ in range(count)]
        rows = np.flatnonzero(heard)
        want = {}
        for i in rows:
            f = alone[i]
            if f.frozen_offset_frd is None:
                f.observe_leader(leader_vel[i], t, LIMITS)
                if not f.freeze_check(own[i], leader_pos[i], leader_vel[i], errors[i], t):
                    continue
            assert f.frozen_offset_frd is not None
            want[int(i)] = f.velocity(own[i], leader_pos[i], leader_vel[i], t,
                                      f.frozen_offset_frd, tau, LIMITS)
        together.observe(rows, leader_vel[rows], t)
        open_ = rows[~together.frozen[rows]]
        worst = np.array([float(e.max()) if e.size else -np.inf for e in errors])
        together.freeze(open_, own[open_], leader_pos[open_], leader_vel[open_], worst[open_], t)
        fly = rows[together.frozen[rows]]
        got = together.velocity(fly, own[fly], leader_pos[fly], leader_vel[fly], t)
        assert sorted(want) == list(fly), step
        for k, i in enumerate(fly):
            assert np.array_equal(want[int(i)], got[k]), (step, i)
            assert alone[i].leader_turn_rate_radps == together.turn_rate[i]
        own = own + dt * (leader_vel + rng.normal(0.0, 1.0, (count, 3)))
        t += dt
    assert together.frozen.all()  # every slotless row froze (the turns start at 6 s)
