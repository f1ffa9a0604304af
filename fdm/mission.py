"""The vehicle's side of the MAVLink mission protocol, as a state machine without sockets.

One concern: store one mission per vehicle and serve it. Download is stateless
(MISSION_REQUEST_LIST -> MISSION_COUNT; MISSION_REQUEST_INT -> MISSION_ITEM_INT, legacy
MISSION_REQUEST -> MISSION_ITEM), so any number of clients may read at once. Upload
(MISSION_COUNT -> MISSION_REQUEST_INT for each seq -> MISSION_ACK) is transactional: items are
checked as they arrive and the whole list is decoded to a Route at the end
(scenarios.mission_items); only then does it replace the stored mission. Any refusal answers
MISSION_ACK with the MAV_MISSION_RESULT of the reason, counts it in `rejected`, reports it as
a STATUSTEXT and keeps the old mission. MISSION_COUNT 0 and MISSION_CLEAR_ALL clear it.
MISSION_SET_CURRENT moves `current` (answered with MISSION_CURRENT); `mission_current()` is
the 1 Hz MISSION_CURRENT with mission_id = CRC32 of the items (changes with the mission).

Timeouts run on the caller's clock (the vehicle passes time.monotonic(): they are about the
link, not the simulation, and fire only on a stalled upload): an item not arriving within
ITEM_TIMEOUT_S is requested again, up to ITEM_RETRIES times, then the upload is cancelled
(MISSION_ACK MAV_MISSION_OPERATION_CANCELLED, counted). Nothing waits: a silent uploader
costs one check per `poll`.

Interface:
    MissionServer(sysid, home, route, event)     # event(severity, text) queues a STATUSTEXT
        .handle(msg, origin, now_s) -> list[Message]   # replies to msg's sender
        .poll(now_s) -> list[tuple[origin, Message]]   # re-requests / cancel of an upload
        .mission_current() -> Message
        .route, .items, .mission_id, .current, .rejected, .uploading
        .point_seqs                     # item seq of each route point (None: no mission)
`origin` is whatever the caller needs to reply later (fdm/vehicle.py: the link and address).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

from pymavlink.dialects.v20 import common as mavlink2

from scenarios import mission_items as mi
from scenarios.frames import HomeLike
from scenarios.route import Route

M = mavlink2
Message = Any  # pymavlink is untyped
O = TypeVar("O")  # noqa: E741  # the caller's reply-to token

MAX_ITEMS = 1000  # more than any formation route needs; beyond: MAV_MISSION_NO_SPACE
ITEM_TIMEOUT_S = 1.0
ITEM_RETRIES = 5
MISSION_TYPES_EMPTY = (M.MAV_MISSION_TYPE_FENCE, M.MAV_MISSION_TYPE_RALLY)  # served as empty
_MISSION_MESSAGES = frozenset({
    "MISSION_REQUEST_LIST", "MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_COUNT",
    "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT",
    "MISSION_ACK",
})


def is_mission_message(mtype: str) -> bool:
    return mtype in _MISSION_MESSAGES


@dataclass
class _Upload(Generic[O]):
    peer: tuple[int, int]  # (sysid, compid) of the uploader
    origin: O
    count: int
    items: list[mi.MissionItem]
    requested_at_s: float
    retries: int = 0

    @property
    def next_seq(self) -> int:
        return len(self.items)


class MissionServer(Generic[O]):
    def __init__(self, sysid: int, home: HomeLike, route: Route | None,
                 event: Callable[[int, str], None]) -> None:
        self.sysid = sysid
        self.home = home
        self._event = event
        self.route: Route | None = None
        self.point_seqs: tuple[int, ...] | None = None
        self.items: list[mi.MissionItem] = []
        self.mission_id = 0
        self.current = 0
        self.rejected = 0  # uploads refused or cancelled
        self.accepted = 0  # uploads (and clears) that replaced the mission
        self._upload: _Upload[O] | None = None
        self._last_ack: tuple[tuple[int, int], int, int] | None = None  # peer, last seq, type
        if route is not None:
            self._store(route, mi.encode(route, home))

    @property
    def uploading(self) -> bool:
        return self._upload is not None

    # ----- stored mission -----------------------------------------------------------------
    def _store(self, route: Route | None, items: list[mi.MissionItem]) -> None:
        self.route = route
        self.items = items
        self.mission_id = mi.mission_id(items)
        self.current = 0
        # the item seq of each route point: what MISSION_CURRENT names while MISSION flies it
        self.point_seqs = None if route is None else mi.decode_with_seqs(items, self.home)[1]

    def mission_current(self) -> Message:
        state = M.MISSION_STATE_ACTIVE if self.items else M.MISSION_STATE_NO_MISSION
        return mi.mission_current_message(self.current, len(self.items), state, self.mission_id)

    # ----- messages -----------------------------------------------------------------------
    def _ack(self, peer: tuple[int, int], result: int,
             mission_type: int = M.MAV_MISSION_TYPE_MISSION) -> Message:
        return M.MAVLink_mission_ack_message(peer[0], peer[1], result, mission_type)

    def handle(self, msg: Message, origin: O, now_s: float) -> list[Message]:
        mtype = msg.get_type()
        peer = (int(msg.get_srcSystem()), int(msg.get_srcComponent()))
        mission_type = int(getattr(msg, "mission_type", M.MAV_MISSION_TYPE_MISSION))
        if mtype == "MISSION_SET_CURRENT":
            if not 0 <= int(msg.seq) < len(self.items):
                return [self._ack(peer, M.MAV_MISSION_INVALID_SEQUENCE)]
            self.current = int(msg.seq)
            return [self.mission_current()]
        if mtype == "MISSION_ACK":
            return []  # the end of a download: the server keeps no download state
        if mission_type != M.MAV_MISSION_TYPE_MISSION:
            return self._other_type(mtype, peer, mission_type)
        if mtype == "MISSION_REQUEST_LIST":
            return [M.MAVLink_mission_count_message(peer[0], peer[1], len(self.items),
                                                     M.MAV_MISSION_TYPE_MISSION)]
        if mtype in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            seq = int(msg.seq)
            if not 0 <= seq < len(self.items):
                return [self._ack(peer, M.MAV_MISSION_INVALID_SEQUENCE)]
            build = mi.to_item_int_message if mtype == "MISSION_REQUEST_INT" else mi.to_item_message
            return [build(self.items[seq], peer[0], peer[1])]
        if mtype == "MISSION_CLEAR_ALL":
            self._upload = None
            self._store(None, [])
            self.accepted += 1
            self._event(M.MAV_SEVERITY_INFO, "Mission cleared")
            return [self._ack(peer, M.MAV_MISSION_ACCEPTED)]
        if mtype == "MISSION_COUNT":
            return self._begin_upload(peer, origin, int(msg.count), now_s)
        if mtype in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            return self._item(msg, peer, now_s)
        return []

    def _other_type(self, mtype: str, peer: tuple[int, int], mission_type: int) -> list[Message]:
        """Fence and rally: the vehicle has none (clients such as MAVProxy ask)."""
        if mission_type not in MISSION_TYPES_EMPTY:
            return [self._ack(peer, M.MAV_MISSION_UNSUPPORTED, mission_type)]
        if mtype == "MISSION_REQUEST_LIST":
            return [M.MAVLink_mission_count_message(peer[0], peer[1], 0, mission_type)]
        if mtype == "MISSION_CLEAR_ALL":
            return [self._ack(peer, M.MAV_MISSION_ACCEPTED, mission_type)]
        if mtype == "MISSION_COUNT":
            return [self._ack(peer, M.MAV_MISSION_UNSUPPORTED, mission_type)]
        if mtype in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            return [self._ack(peer, M.MAV_MISSION_INVALID_SEQUENCE, mission_type)]
        return []

    # ----- upload -------------------------------------------------------------------------
    def _request(self, up: _Upload[O]) -> Message:
        return M.MAVLink_mission_request_int_message(up.peer[0], up.peer[1], up.next_seq,
                                                     M.MAV_MISSION_TYPE_MISSION)

    def _refuse(self, peer: tuple[int, int], result: int, why: str) -> Message:
        self._upload = None
        self.rejected += 1
        self._event(M.MAV_SEVERITY_WARNING, f"Mission rejected: {why}")
        return self._ack(peer, result)

    def _begin_upload(self, peer: tuple[int, int], origin: O, count: int,
                      now_s: float) -> list[Message]:
        # a new MISSION_COUNT restarts any upload in progress (the client started over)
        self._upload = None
        self._last_ack = None
        if count == 0:  # the protocol's other way to clear
            self._store(None, [])
            self.accepted += 1
            self._event(M.MAV_SEVERITY_INFO, "Mission cleared")
            return [self._ack(peer, M.MAV_MISSION_ACCEPTED)]
        if count > MAX_ITEMS:
            return [self._refuse(peer, M.MAV_MISSION_NO_SPACE, f"{count} items > {MAX_ITEMS}")]
        up = _Upload(peer, origin, count, [], now_s)
        self._upload = up
        return [self._request(up)]

    def _item(self, msg: Message, peer: tuple[int, int], now_s: float) -> list[Message]:
        up = self._upload
        seq = int(msg.seq)
        if up is None or up.peer != peer:
            last = self._last_ack
            if last is not None and last[0] == peer and last[1] == seq:
                # our final MISSION_ACK was lost and the client resent its last item
                return [self._ack(peer, last[2])]
            return []  # not uploading (or someone else is): nothing asked for this item
        if seq != up.next_seq:
            return []  # a duplicate or out of order: the request for next_seq stands
        try:
            item = mi.item_from_message(msg)
            mi.check_item(item)
        except mi.MissionDecodeError as err:
            return [self._refuse(peer, err.result, str(err))]
        up.items.append(item)
        up.retries = 0
        up.requested_at_s = now_s
        if up.next_seq < up.count:
            return [self._request(up)]
        self._upload = None
        try:
            route = mi.decode(up.items, self.home)
        except mi.MissionDecodeError as err:
            self._last_ack = (peer, seq, err.result)
            return [self._refuse(peer, err.result, str(err))]
        # served back exactly as uploaded (frames, flags, ignored params), as PX4 and
        # ArduPilot do, so a client's `wp list` shows the file it loaded
        self._store(route, up.items)
        self.accepted += 1
        self._last_ack = (peer, seq, M.MAV_MISSION_ACCEPTED)
        self._event(M.MAV_SEVERITY_INFO, f"Mission accepted: {len(up.items)} items")
        return [self._ack(peer, M.MAV_MISSION_ACCEPTED)]

    def poll(self, now_s: float) -> list[tuple[O, Message]]:
        up = self._upload
        if up is None or now_s - up.requested_at_s < ITEM_TIMEOUT_S:
            return []
        if up.retries >= ITEM_RETRIES:
            why = f"upload timed out at item {up.next_seq} of {up.count}"
            return [(up.origin, self._refuse(up.peer, M.MAV_MISSION_OPERATION_CANCELLED, why))]
        up.retries += 1
        up.requested_at_s = now_s
        return [(up.origin, self._request(up))]

