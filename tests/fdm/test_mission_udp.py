"""The mission protocol over real UDP: an fdm process, agent.mission_client on the agent link
(the agent's own view), a pymavlink GCS uploading on the GCS link."""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from agent.mission_client import MissionClient, MissionUpdate
from scenarios import load_scenario
from scenarios import mission_items as mi
from scenarios.route import Route

from .conftest import FdmHandle, MavClient

M = mavlink2
Start = Callable[..., FdmHandle]
SC = load_scenario("paper_three_drones")


def _pump(client: MissionClient, link: MavClient, timeout_s: float) -> MissionUpdate:
    """Run the client on the agent link until it reports an update (wall clock retries)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = link.recv(0.05)
        if msg is not None:
            client.handle(msg)
        for out in client.poll(time.monotonic()):
            link.send(out, 1)
        update = client.take_update()
        if update is not None:
            return update
    raise AssertionError(f"no mission update within {timeout_s} s")


def test_agent_downloads_then_follows_a_gcs_upload(fdm: Start) -> None:
    h = fdm(speedup=1.0)
    agent, gcs = h.agents[1], h.gcs
    agent.wait_type("HEARTBEAT", 1)
    gcs.wait_type("HEARTBEAT", 1)
    client = MissionClient(1, SC.home)
    first = _pump(client, agent, 10.0)
    assert first.route is not None
    np.testing.assert_allclose(first.route.points_m, Route.from_scenario(SC).points_m,
                               atol=0.012)

    new = Route(np.array([[0.0, 0.0, 300.0], [1500.0, 0.0, 320.0], [1500.0, 1500.0, 300.0]]),
                np.array([math.nan, 19.0, math.nan]), "loop", 80.0)
    items = mi.encode(new, SC.home)
    reply = gcs.upload_mission(1, items, 5.0)
    assert reply.type == M.MAV_MISSION_ACCEPTED

    second = _pump(client, agent, 10.0)  # MISSION_CURRENT's mission_id changed
    assert second.generation == first.generation + 1
    assert second.route is not None and second.route.end == "loop"
    assert second.mission_id == mi.mission_id(items)
    np.testing.assert_allclose(second.route.points_m, new.points_m, atol=0.012)
