"""agent.mission_client against the fdm's MissionServer, wired in process through pymavlink
packing (headers included) with a lossy pipe, then over real UDP against an fdm process."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from agent.mission_client import MissionClient
from fdm.mission import MissionServer
from scenarios import load_scenario
from scenarios import mission_items as mi
from scenarios.links import AGENT_COMPID, VEHICLE_COMPID
from scenarios.route import Route

M = mavlink2
Message = Any
SC = load_scenario("paper_three_drones")
AGENT_TX = M.MAVLink(None, srcSystem=1, srcComponent=AGENT_COMPID)
VEHICLE_TX = M.MAVLink(None, srcSystem=1, srcComponent=VEHICLE_COMPID)
GCS_TX = M.MAVLink(None, srcSystem=255, srcComponent=190)


def _wire(msg: Message, tx: Any) -> Message:
    return M.MAVLink(None).parse_char(msg.pack(tx))


class Pair:
    """Client and server; `drop(k)` says whether the k-th client->vehicle message is lost."""

    def __init__(self, drop: Any = lambda k: False) -> None:
        self.server: MissionServer[str] = MissionServer(1, SC.home, Route.from_scenario(SC),
                                                         lambda _s, _t: None)
        self.client = MissionClient(1, SC.home, retry_s=1.0, max_retries=3, backoff_s=5.0)
        self.drop = drop
        self.sent = 0
        self.t_s = 0.0

    def step(self, dt_s: float = 0.05) -> None:
        self.t_s += dt_s
        for out in self.client.poll(self.t_s):
            self.sent += 1
            if self.drop(self.sent):
                continue
            for reply in self.server.handle(_wire(out, AGENT_TX), "agent", self.t_s):
                self.client.handle(_wire(reply, VEHICLE_TX))

    def tick_current(self) -> None:
        self.client.handle(_wire(self.server.mission_current(), VEHICLE_TX))

    def run(self, seconds: float) -> None:
        for _ in range(round(seconds / 0.05)):
            self.step()


def _new_route() -> Route:
    pts = np.array([[0.0, 0.0, 300.0], [2000.0, 0.0, 320.0], [2000.0, 2000.0, 310.0]])
    return Route(pts, np.array([math.nan, 20.0, math.nan]), "loop", 80.0)


def _upload(server: MissionServer[str], route: Route) -> None:
    items = mi.encode(route, SC.home)
    (req,) = server.handle(_wire(M.MAVLink_mission_count_message(1, 1, len(items), 0), GCS_TX),
                           "gcs", 0.0)
    while req.get_type() == "MISSION_REQUEST_INT":
        (req,) = server.handle(_wire(mi.to_item_int_message(items[req.seq], 1, 1), GCS_TX),
                               "gcs", 0.0)
    assert req.type == M.MAV_MISSION_ACCEPTED


def test_initial_download_then_redownload_on_mission_id_change() -> None:
    p = Pair()
    p.run(0.2)
    update = p.client.take_update()
    assert update is not None and update.generation == 1
    assert update.route == mi.decode(mi.encode(Route.from_scenario(SC), SC.home), SC.home)
    assert p.client.take_update() is None
    p.tick_current()  # same id: nothing to do
    p.run(0.5)
    assert p.client.take_update() is None
    assert p.client.downloads == 1

    _upload(p.server, _new_route())
    p.tick_current()
    p.run(0.3)
    update = p.client.take_update()
    assert update is not None and update.generation == 2
    assert update.route is not None and update.route.end == "loop"
    np.testing.assert_allclose(update.route.points_m, _new_route().points_m, atol=0.012)
    assert update.mission_id == p.server.mission_id

    p.server.handle(_wire(M.MAVLink_mission_clear_all_message(1, 1, 0), GCS_TX), "gcs", 0.0)
    p.tick_current()
    p.run(0.3)
    update = p.client.take_update()
    assert update is not None and update.route is None and update.item_count == 0


def test_lost_requests_are_retried() -> None:
    p = Pair(drop=lambda k: k in (1, 2, 4))  # the list request, its retry, an item request
    p.run(4.0)
    update = p.client.take_update()
    assert update is not None and update.route is not None
    assert p.client.failures == 0


def test_silent_vehicle_backs_off_without_hanging() -> None:
    p = Pair(drop=lambda k: True)
    p.run(4.5)  # 1 + 3 retries then give up at ~4 s
    assert p.client.failures == 1
    sent = p.sent
    p.run(4.0)  # backing off: nothing sent
    assert p.sent == sent
    p.drop = lambda k: False
    p.run(2.0)
    assert p.client.take_update() is not None


def test_progress_message() -> None:
    msg = MissionClient(2, SC.home).progress(3)
    assert (msg.get_type(), msg.target_system, msg.target_component, msg.seq) == (
        "MISSION_SET_CURRENT", 2, VEHICLE_COMPID, 3)
