"""fdm.mission: the vehicle's mission protocol state machine, stepped in process (no sockets)."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from fdm.mission import ITEM_RETRIES, ITEM_TIMEOUT_S, MAX_ITEMS, MissionServer
from scenarios import load_scenario
from scenarios import mission_items as mi
from scenarios.route import Route

M = mavlink2
Message = Any
SC = load_scenario("paper_three_drones")
GCS = M.MAVLink(None, srcSystem=255, srcComponent=190)


def _wire(msg: Message) -> Message:
    """The message as the vehicle receives it: packed by the GCS, parsed (header included)."""
    return M.MAVLink(None).parse_char(msg.pack(GCS))


class Harness:
    def __init__(self) -> None:
        self.events: list[str] = []
        self.server: MissionServer[str] = MissionServer(
            1, SC.home, Route.from_scenario(SC), lambda _sev, text: self.events.append(text)
        )
        self.t_s = 0.0

    def send(self, msg: Message) -> list[Message]:
        return self.server.handle(_wire(msg), "gcs", self.t_s)

    def upload(self, items: list[mi.MissionItem]) -> Message:
        """Answer every request as a well-behaved GCS; returns the final MISSION_ACK."""
        replies = self.send(M.MAVLink_mission_count_message(1, 1, len(items), 0))
        while True:
            (reply,) = replies
            if reply.get_type() == "MISSION_ACK":
                return reply
            assert reply.get_type() == "MISSION_REQUEST_INT"
            assert (reply.target_system, reply.target_component) == (255, 190)
            replies = self.send(mi.to_item_int_message(items[reply.seq], 1, 1))

    def download(self) -> list[mi.MissionItem]:
        (count,) = self.send(M.MAVLink_mission_request_list_message(1, 1, 0))
        items = []
        for seq in range(count.count):
            (item,) = self.send(M.MAVLink_mission_request_int_message(1, 1, seq, 0))
            assert item.get_type() == "MISSION_ITEM_INT"
            items.append(mi.item_from_message(item))
        return items


def _new_route() -> Route:
    pts = np.array([[0.0, 0.0, 300.0], [2000.0, 0.0, 320.0], [2000.0, 2000.0, 310.0]])
    return Route(pts, np.array([math.nan, 20.0, math.nan]), "loiter", 120.0)


def test_download_serves_the_scenario_route() -> None:
    h = Harness()
    items = h.download()
    assert items == mi.encode(Route.from_scenario(SC), SC.home)
    (legacy,) = h.send(M.MAVLink_mission_request_message(1, 1, 1, 0))
    assert legacy.get_type() == "MISSION_ITEM"
    assert legacy.x == pytest.approx(items[1].x / 1e7, abs=1e-6)
    (bad,) = h.send(M.MAVLink_mission_request_int_message(1, 1, 7, 0))
    assert (bad.get_type(), bad.type) == ("MISSION_ACK", M.MAV_MISSION_INVALID_SEQUENCE)
    cur = h.server.mission_current()
    assert (cur.seq, cur.total, cur.mission_state) == (0, 2, M.MISSION_STATE_ACTIVE)
    assert cur.mission_id == mi.mission_id(items) != 0


def test_upload_replaces_the_mission_and_changes_its_id() -> None:
    h = Harness()
    old_id = h.server.mission_id
    items = mi.encode(_new_route(), SC.home)
    ack = h.upload(items)
    assert ack.type == M.MAV_MISSION_ACCEPTED
    assert h.server.route is not None
    assert h.server.items == items
    assert h.download() == items
    assert h.server.mission_id == mi.mission_id(items) != old_id
    assert (h.server.accepted, h.server.rejected) == (1, 0)
    assert any("accepted" in e for e in h.events)


def _bad(kind: str) -> list[mi.MissionItem]:
    items = mi.encode(_new_route(), SC.home)
    if kind == "one item":
        return items[:1]
    if kind == "nan":
        # items[1] is the DO_CHANGE_SPEED of point 1, items[2] that waypoint
        return [items[0], items[1], dataclasses.replace(items[2], z=math.nan), *items[3:]]
    assert kind == "frame"
    return [items[0], dataclasses.replace(items[1], frame=99), *items[2:]]


@pytest.mark.parametrize(
    ("kind", "result"),
    [("one item", M.MAV_MISSION_INVALID), ("nan", M.MAV_MISSION_INVALID_PARAM7),
     ("frame", M.MAV_MISSION_UNSUPPORTED_FRAME)],
)
def test_bad_upload_is_refused_counted_and_changes_nothing(kind: str, result: int) -> None:
    h = Harness()
    before = (h.server.route, h.server.items, h.server.mission_id)
    ack = h.upload(_bad(kind))
    assert ack.type == result
    assert (h.server.route, h.server.items, h.server.mission_id) == before
    assert h.server.rejected == 1
    assert not h.server.uploading
    assert sum("rejected" in e for e in h.events) == 1
    # and the next good upload still works
    assert h.upload(mi.encode(_new_route(), SC.home)).type == M.MAV_MISSION_ACCEPTED


def test_stalled_upload_is_re_requested_then_cancelled() -> None:
    h = Harness()
    before = h.server.items
    (req,) = h.send(M.MAVLink_mission_count_message(1, 1, 4, 0))
    assert req.seq == 0
    assert h.server.poll(ITEM_TIMEOUT_S / 2) == []
    for k in range(ITEM_RETRIES):
        h.t_s = (k + 1) * ITEM_TIMEOUT_S * 1.01
        ((origin, again),) = h.server.poll(h.t_s)
        assert (origin, again.get_type(), again.seq) == ("gcs", "MISSION_REQUEST_INT", 0)
    h.t_s += ITEM_TIMEOUT_S * 1.01
    ((_, ack),) = h.server.poll(h.t_s)
    assert ack.type == M.MAV_MISSION_OPERATION_CANCELLED
    assert not h.server.uploading
    assert h.server.items == before
    assert h.server.rejected == 1
    assert h.server.poll(h.t_s + 10.0) == []


def test_duplicates_restart_and_lost_ack() -> None:
    h = Harness()
    items = mi.encode(_new_route(), SC.home)
    h.send(M.MAVLink_mission_count_message(1, 1, len(items), 0))
    (req,) = h.send(mi.to_item_int_message(items[0], 1, 1))
    assert req.seq == 1
    assert h.send(mi.to_item_int_message(items[0], 1, 1)) == []  # duplicate: request stands
    assert h.send(mi.to_item_int_message(items[2], 1, 1)) == []  # out of order: ignored
    # the GCS starts over: a new MISSION_COUNT restarts the transfer
    ack = h.upload(items)
    assert ack.type == M.MAV_MISSION_ACCEPTED
    # the ACK was lost: the GCS resends its last item and gets the ACK again
    (again,) = h.send(mi.to_item_int_message(items[-1], 1, 1))
    assert (again.get_type(), again.type) == ("MISSION_ACK", M.MAV_MISSION_ACCEPTED)
    assert h.server.accepted == 1


def test_clear_set_current_and_limits() -> None:
    h = Harness()
    (cur,) = h.send(M.MAVLink_mission_set_current_message(1, 1, 1))
    assert (cur.get_type(), cur.seq) == ("MISSION_CURRENT", 1)
    assert h.server.current == 1
    (bad,) = h.send(M.MAVLink_mission_set_current_message(1, 1, 9))
    assert bad.type == M.MAV_MISSION_INVALID_SEQUENCE
    (full,) = h.send(M.MAVLink_mission_count_message(1, 1, MAX_ITEMS + 1, 0))
    assert full.type == M.MAV_MISSION_NO_SPACE
    (fence,) = h.send(M.MAVLink_mission_request_list_message(1, 1, M.MAV_MISSION_TYPE_FENCE))
    assert (fence.count, fence.mission_type) == (0, M.MAV_MISSION_TYPE_FENCE)
    (ack,) = h.send(M.MAVLink_mission_clear_all_message(1, 1, 0))
    assert ack.type == M.MAV_MISSION_ACCEPTED
    assert (h.server.route, h.server.items, h.server.mission_id) == (None, [], 0)
    cur = h.server.mission_current()
    assert (cur.total, cur.mission_state) == (0, M.MISSION_STATE_NO_MISSION)
    (count,) = h.send(M.MAVLink_mission_request_list_message(1, 1, 0))
    assert count.count == 0
    h.upload(mi.encode(_new_route(), SC.home))
    (ack,) = h.send(M.MAVLink_mission_count_message(1, 1, 0, 0))  # count 0 clears too
    assert ack.type == M.MAV_MISSION_ACCEPTED
    assert h.server.route is None
