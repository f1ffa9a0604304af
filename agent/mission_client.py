"""The agent's side of the MAVLink mission protocol: download its vehicle's mission as a Route.

One concern: keep an up-to-date copy of the mission stored on the agent's own vehicle (a GCS
may upload a new one at any time, e.g. MAVProxy `wp load`). A small state machine without
sockets: ``handle`` takes every message from the vehicle, ``poll`` returns what to send.
Download: MISSION_REQUEST_LIST -> MISSION_COUNT, then MISSION_REQUEST_INT for each seq (up to
WINDOW outstanding; the vehicle answers each request on its own) -> MISSION_ITEM_INT, then
MISSION_ACK. A request unanswered for ``retry_s`` is sent again; after ``max_retries``
timeouts without progress the download is abandoned and tried again after ``backoff_s``, so
a silent vehicle costs a few messages, never a hang. It downloads once at start and again
whenever MISSION_CURRENT's mission_id changes (an autopilot that sends no mission_id: when
its MISSION_CURRENT.total differs from the items held). Items decode with
scenarios.mission_items (the conventions are there: no home item at seq 0, PX4's).

Interface:
    MissionClient(sysid, home, retry_s=1.0, max_retries=5, backoff_s=5.0)
        .handle(msg) -> None            # every message read from the vehicle's link
        .poll(now_s) -> list[Message]   # pymavlink messages to send to the vehicle, in order
        .take_update() -> MissionUpdate | None   # once per new download result, else None
        .route: Route | None            # the latest valid mission (None: none or unusable)
        .point_seqs: tuple[int, ...]    # the item seq of each route point (MISSION_SET_CURRENT)
        .generation: int                # +1 each time a different mission arrived
        .error: str | None              # why the latest mission is not a Route
        .mission_id: int | None         # the vehicle's id of the mission held
        .progress(seq) -> Message       # MISSION_SET_CURRENT: the leader reports its leg

now_s is the agent's clock for retries: agent/process.py passes the vehicle's simulation
time (the tick's time_boot_ms) in every clock mode, so lockstep retries land on the same ticks
every run; a caller without simulation time may pass monotonic time.

Wired into agent/process.py's Agent (see there: polled in the control tick, before the
setpoint, so lockstep round trips are tick-aligned). The pattern, per agent:

    mission = MissionClient(sysid, scenario.home)
    ...
    for msg in link.drain():                 # or receive(); before the tick's setpoint
        mission.handle(msg)
        ...                                  # the existing handling
    for out in mission.poll(now_s):          # now_s as above
        link.send_message(out)
    update = mission.take_update()
    if update is not None and update.route is not None:
        tracker = RouteTracker(update.route, ...)   # the leader flies the new mission
    # update.route None (cleared, or unusable: update.error says why): keep the route flown
    # when leg k starts (leader only): link.send_message(mission.progress(item_seq_of_leg_k))

Followers may use the same client: every fdm vehicle starts with the scenario's route.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from scenarios import mission_items as mi
from scenarios.frames import HomeLike
from scenarios.links import VEHICLE_COMPID
from scenarios.route import Route

M = mavlink2
Message = Any  # pymavlink is untyped
RECHECK_S = 1.5  # after a torn read: more than MISSION_CURRENT's 1 s period
WINDOW = 8  # item requests in flight at once: a 100-item mission in ~13 round trips


@dataclass(frozen=True)
class MissionUpdate:
    route: Route | None  # None: the vehicle holds no mission, or one that is not a Route
    generation: int
    mission_id: int | None
    error: str | None  # why route is None although items arrived (decode refusal)
    item_count: int
    point_seqs: tuple[int, ...] = ()  # per route point, the seq of its item (empty: no route)


class MissionClient:
    def __init__(self, sysid: int, home: HomeLike, retry_s: float = 1.0, max_retries: int = 5,
                 backoff_s: float = 5.0) -> None:
        self.sysid = sysid
        self.home = home
        self.retry_s = retry_s
        self.max_retries = max_retries
        self.backoff_s = backoff_s
        self.route: Route | None = None
        self.point_seqs: tuple[int, ...] = ()
        self.generation = 0
        self.error: str | None = None
        self.mission_id: int | None = None
        self.downloads = 0  # completed downloads
        self.failures = 0  # abandoned downloads (timeouts)
        self._items: list[mi.MissionItem] | None = None  # None: never downloaded
        self._torn: list[mi.MissionItem] | None = None  # a download whose CRC did not match
        self._recheck = False
        self._seen_id: int | None = None  # the latest MISSION_CURRENT.mission_id
        self._want = True
        self._state = "idle"  # idle | listing | fetching
        self._count = 0
        self._got: dict[int, mi.MissionItem] = {}
        self._asked_at: dict[int, float] = {}
        self._sent_at = 0.0
        self._timeouts = 0
        self._target_id: int | None = None
        self._not_before = -float("inf")
        self._outbox: list[Message] = []
        self._update: MissionUpdate | None = None

    # ----- incoming -----------------------------------------------------------------------
    def handle(self, msg: Message) -> None:
        if msg.get_srcSystem() != self.sysid or msg.get_srcComponent() != VEHICLE_COMPID:
            return  # radio relays of other vehicles, or another component
        mtype = msg.get_type()
        if mtype == "MISSION_CURRENT":
            self._current(msg)
            return
        if getattr(msg, "mission_type", M.MAV_MISSION_TYPE_MISSION) != M.MAV_MISSION_TYPE_MISSION:
            return
        if mtype == "MISSION_COUNT" and self._state == "listing":
            self._count = int(msg.count)
            self._got.clear()
            self._asked_at.clear()
            self._state = "fetching"
            self._timeouts = 0
            if self._count == 0:
                self._finish()
        elif mtype == "MISSION_ITEM_INT" and self._state == "fetching":
            seq = int(msg.seq)
            if 0 <= seq < self._count and seq not in self._got:
                self._got[seq] = mi.item_from_message(msg)
                self._timeouts = 0
                if len(self._got) == self._count:
                    self._finish()
        elif mtype == "MISSION_ACK" and self._state != "idle" and (
            int(msg.type) != M.MAV_MISSION_ACCEPTED
        ):
            # the vehicle refused a request of ours (e.g. the mission shrank meanwhile)
            self._state = "idle"
            self._want = True

    def _current(self, msg: Message) -> None:
        mid = mi.mission_id_of(msg)
        if mid is not None:
            self._seen_id = mid
            if (self.mission_id is None and self._items is not None
                    and self._state == "idle" and mid == mi.mission_id(self._items)):
                # downloaded before any MISSION_CURRENT: fsitl's id is the items' CRC32, so
                # this is the mission held (another autopilot's id costs one re-download)
                self.mission_id = mid
            elif mid != self.mission_id and mid != self._target_id:
                self._want = True
                if self._state != "idle" and self._target_id is not None:
                    self._state = "idle"  # changed under a download: start it over
        elif self._items is not None and int(msg.total) != len(self._items):
            self._want = True  # no mission_id from this autopilot: a changed count at least

    def _finish(self) -> None:
        items = [self._got[k] for k in range(self._count)]
        self._state = "idle"
        self._outbox.append(M.MAVLink_mission_ack_message(
            self.sysid, VEHICLE_COMPID, M.MAV_MISSION_ACCEPTED, M.MAV_MISSION_TYPE_MISSION))
        self.downloads += 1
        crc = mi.mission_id(items)
        if self._target_id is None and self._seen_id == crc:
            self._target_id = crc  # the first MISSION_CURRENT came during the download
        if self._seen_id is not None and self._seen_id != self._target_id:
            self._want = True  # it changed while we were reading it: read it again
            return
        if self._target_id is not None and crc != self._target_id and items != self._torn:
            # fsitl's mission_id is the items' CRC32: a mismatch means the mission changed
            # during the download (a torn read, or the new MISSION_CURRENT is still due).
            # Read again after a MISSION_CURRENT period; identical items twice are accepted
            # (another autopilot computes its id differently).
            self._torn = items
            self._want = True
            self._recheck = True
            return
        self._torn = None
        self.mission_id = self._target_id
        if items == self._items:
            return  # the same mission (a re-download): nothing new for the caller
        self._items = items
        route: Route | None = None
        error: str | None = None
        seqs: tuple[int, ...] = ()
        if items:
            try:
                route, seqs = mi.decode_with_seqs(items, self.home)
            except mi.MissionDecodeError as err:
                error = str(err)
        self.route, self.error, self.point_seqs = route, error, seqs
        self.generation += 1
        self._update = MissionUpdate(route, self.generation, self.mission_id, error, len(items),
                                     seqs)

    # ----- outgoing -----------------------------------------------------------------------
    def take_update(self) -> MissionUpdate | None:
        update, self._update = self._update, None
        return update

    def progress(self, seq: int) -> Message:
        return M.MAVLink_mission_set_current_message(self.sysid, VEHICLE_COMPID, seq)

    def poll(self, now_s: float) -> list[Message]:
        out, self._outbox = self._outbox, []
        if self._recheck:
            self._recheck = False
            self._not_before = now_s + RECHECK_S
        if self._state == "idle" and self._want and now_s >= self._not_before:
            self._want = False
            self._target_id = self._seen_id
            self._state = "listing"
            self._sent_at = now_s
            self._timeouts = 0
            out.append(self._request_list())
        elif self._state == "listing" and now_s - self._sent_at >= self.retry_s:
            if self._give_up(now_s):
                return out
            self._sent_at = now_s
            out.append(self._request_list())
        if self._state == "fetching":
            out.extend(self._item_requests(now_s))
        return out

    def _request_list(self) -> Message:
        return M.MAVLink_mission_request_list_message(self.sysid, VEHICLE_COMPID,
                                                       M.MAV_MISSION_TYPE_MISSION)

    def _item_requests(self, now_s: float) -> list[Message]:
        missing = [k for k in range(self._count) if k not in self._got]
        in_flight = [k for k in missing if k in self._asked_at
                     and now_s - self._asked_at[k] < self.retry_s]
        stale = [k for k in missing if k in self._asked_at and k not in in_flight]
        if stale and not in_flight and self._give_up(now_s):
            return []
        out = []
        for k in missing:
            if len(in_flight) >= WINDOW:
                break
            if k in in_flight:
                continue
            self._asked_at[k] = now_s
            in_flight.append(k)
            out.append(M.MAVLink_mission_request_int_message(
                self.sysid, VEHICLE_COMPID, k, M.MAV_MISSION_TYPE_MISSION))
        return out

    def _give_up(self, now_s: float) -> bool:
        """Count a timeout; after max_retries without progress abandon and back off."""
        self._timeouts += 1
        if self._timeouts <= self.max_retries:
            return False
        self._state = "idle"
        self._want = True
        self._not_before = now_s + self.backoff_s
        self.failures += 1
        return True
