"""How an Agent adopts its vehicle's mission: same-mission test, leader vs follower, and the
item seq it reports for its leg (agent/process.py). Sockets: each Agent binds a free port."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from agent.mission import RouteTracker
from agent.mission_client import MissionUpdate
from agent.process import Agent, AgentConfig, same_mission
from scenarios import load_scenario
from scenarios import mission_items as mi
from scenarios.route import Route

SC = load_scenario("paper_turns")


@pytest.fixture
def make_agent() -> Iterator[Callable[[int], Agent]]:
    agents: list[Agent] = []

    def make(sysid: int) -> Agent:
        agent = Agent(AgentConfig(SC, sysid, port=0))
        agents.append(agent)
        return agent

    yield make
    for agent in agents:
        agent.link.close()


def _update(route: Route, generation: int = 1) -> MissionUpdate:
    items = mi.encode(route, SC.home)
    decoded, seqs = mi.decode_with_seqs(items, SC.home)
    return MissionUpdate(decoded, generation, mi.mission_id(items), None, len(items), seqs)


def _route(end: str = "hold", speeds: tuple[float, ...] = (math.nan,) * 3) -> Route:
    pts = np.array([[0.0, 0.0, 300.0], [1500.0, 0.0, 300.0], [1500.0, 1500.0, 320.0]])
    return Route(pts, np.array(speeds), end, 80.0)  # type: ignore[arg-type]


def test_same_mission_tolerates_the_items_quantization_only() -> None:
    route = Route.from_scenario(SC)
    round_trip = mi.decode(mi.encode(route, SC.home), SC.home)
    assert not np.array_equal(route.points_m, round_trip.points_m)  # 1e-7 deg rounding
    assert same_mission(route, round_trip)
    moved = round_trip.points_m.copy()
    moved[2, 1] += 0.5
    assert not same_mission(route, Route(moved, round_trip.speeds_mps, round_trip.end))
    faster = round_trip.speeds_mps.copy()
    faster[1] = 20.0
    assert not same_mission(route, Route(round_trip.points_m, faster, round_trip.end))
    assert not same_mission(route, Route(round_trip.points_m, round_trip.speeds_mps, "loop"))
    # the radius is carried only by a loiter end
    assert same_mission(_route(), Route(_route().points_m, _route().speeds_mps, "hold", 50.0))
    assert not same_mission(_route("loiter"), Route(_route().points_m, _route().speeds_mps,
                                                    "loiter", 50.0))


def test_leader_keeps_its_tracker_for_the_same_mission_and_switches_for_another(
        make_agent: Callable[[int], Agent]) -> None:
    leader = make_agent(SC.leader_id)
    tracker = RouteTracker(leader.guidance.route, SC.cruise_speed_mps, 0.2)
    leader.guidance.tracker = tracker
    leader.adopt_mission(_update(Route.from_scenario(SC)))  # an untouched vehicle's mission
    assert leader.guidance.tracker is tracker and leader.mission_switches == 0
    new = _route()
    leader.adopt_mission(_update(new, 2))
    assert leader.mission_switches == 1
    assert leader.guidance.tracker is None  # rebuilt on the new route at the next period
    assert same_mission(leader.guidance.route, new)
    # a cleared or unusable mission leaves the route flown alone
    leader.adopt_mission(MissionUpdate(None, 3, 0, None, 0))
    assert same_mission(leader.guidance.route, new) and leader.progress_seq() is None


def test_follower_does_not_fly_its_mission(make_agent: Callable[[int], Agent]) -> None:
    follower = make_agent(2)
    before = follower.guidance.route
    follower.adopt_mission(_update(_route()))
    assert follower.guidance.route is before and follower.mission_switches == 0


@pytest.mark.parametrize(("end", "speeds", "by_leg", "loiter_seq"), [
    # WP0 WP1 WP2: leg k flies to point k + 1
    ("hold", (math.nan,) * 3, {0: 1, 1: 2}, None),
    # SPEED WP0 WP1 SPEED WP2 JUMP: the speed items shift the seqs; the closing leg -> WP0
    ("loop", (15.0, math.nan, 20.0), {0: 2, 1: 4, 2: 1, 3: 2}, None),
    # WP0 WP1 WP2 LOITER (same point: no extra route point); loitering -> the LOITER item
    ("loiter", (math.nan,) * 3, {0: 1, 1: 2}, 3),
])
def test_progress_names_the_item_the_leg_flies_to(
        make_agent: Callable[[int], Agent], end: str, speeds: tuple[float, ...],
        by_leg: dict[int, int], loiter_seq: int | None) -> None:
    leader = make_agent(SC.leader_id)
    update = _update(_route(end, speeds))
    leader.adopt_mission(update)
    assert update.route is not None
    tracker = RouteTracker(update.route, SC.cruise_speed_mps, 0.2)
    leader.guidance.tracker = tracker
    for leg, seq in by_leg.items():
        tracker.leg = leg
        assert leader.progress_seq() == seq
    if loiter_seq is not None:
        tracker.loitering = True
        assert leader.progress_seq() == loiter_seq
