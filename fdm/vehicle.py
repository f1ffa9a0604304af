"""One MAVLink 2 endpoint per aircraft: its links, telemetry schedule, commands and setpoints.

One concern: the vehicle's side of the MAVLink protocol. A Vehicle owns one non-blocking UDP
socket per link (GCS, agent), parses whatever arrives (garbage is counted, never fatal),
answers commands / parameters to the sender, streams telemetry to the link's configured
address and to every address that has talked to it, and turns accepted setpoints, mode and
arming requests into calls on the fleet's engine core (fdm/core.py FleetCore), which owns
what they do. Telemetry values come precomputed from the core's snapshot.

Outgoing frames of a link are queued and leave as one datagram per link when the sim flushes
it (MAVLink frames may share a UDP datagram; every parser reads them in order); a reply to a
request first flushes what is queued, so each socket's byte stream keeps its order.

Interface:
    Link(name, sock, default_dest, sysid, lockstep, schedule_rows=None)
        .send(msg) queues; .send_frames(buf, lengths) queues packed frames; .flush();
        .reply(msg, addr)
    VehicleContext(core, wall_s, signing_key=None, link_faults=None, seed=0)
    Vehicle(index, sysid, gcs: Link, agent: Link, ctx)
        .poll(link) -> int                # read (at most MAX_READS_PER_POLL datagrams) and
        .datagram(link, data, addr)       # handle each: parse, admit (fdm/auth.py), act
        .read(link) -> iterator of (data, addr)    # poll's reading, bounds included
        .arrived(link, addr, bad, decoded) -> bool # datagram's bookkeeping; .receive(msg, ...)
        .plain_setpoints, .velocity_arrived(link, t_ms, sender) -> bool   # for fdm/inbox.py
    velocity_as_sent(frame, type_mask)    # a setpoint's velocity flown as it is (ints, arrays)
        .release_uplink()                 # end of period: the faulted agent link delivers
        .send_due(t_us, tel)              # streamed telemetry due now, then queued STATUSTEXTs
        .needs_announcement(), .stream_message(msgid, tel), .send_protocol()
                                          # send_due's parts, for fdm/outbox.py's fleet path
        .send_marker(tel)                 # lockstep tick marker (SYSTEM_TIME) on the agent link
        .send_heartbeat()                 # HEARTBEAT on the agent link (lockstep keep-alive)
        .send_adsb(messages)              # ADSB_VEHICLE for the intruders (vehicle 1)
        .set_mode(mode, why), .status()
        .mission                          # fdm/mission.py MissionServer (None without home)
Mission protocol messages go to the vehicle's MissionServer; its replies go to the sender,
its upload re-requests to the uploader; MISSION_CURRENT is streamed like telemetry (1 Hz).

Receive path: scenarios/datagrams.py drops and counts what is not MAVLink (a datagram not
starting with a magic byte goes unparsed, cheap under a flood); with a signing key, only
admitted messages act (refusals in SYS_STATUS errors_comm, the first one by STATUSTEXT); with
link faults the agent link's setpoints go through fdm/linkfaults.py first. What a setpoint
does depends on the profile (fdm.core ModeRules): velocity flown, refused or ignored; a
position flown (px4) or not; ArduPlane's guided-slew commands served (ardupilot) or
UNSUPPORTED. A setpoint older
(time_boot_ms) than the last one applied from the same sender is ignored and counted
(SYS_STATUS errors_count3).
"""

from __future__ import annotations

import contextlib
import math
import socket
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from pymavlink.dialects.v20 import common as mavlink2

from fdm import commands
from fdm import telemetry as tm
from fdm.auth import Authoriser
from fdm.core import VELOCITY_FLOWN, FleetControl, FleetCore
from fdm.linkfaults import LinkFaults, UplinkFaults
from fdm.mission import MissionServer, is_mission_message
from fdm.streams import STREAM_IDS, STREAM_INDEX, StreamSchedule
from scenarios.datagrams import DatagramParser
from scenarios.frames import HomeLike
from scenarios.links import VEHICLE_COMPID
from scenarios.modes import ENCODINGS, Encoding
from scenarios.route import Route

M = mavlink2
FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]
Address = tuple[str, int]

# A datagram of queued frames stays well below loopback's 64 KiB and a typical 1500 byte
# MTU's fragmentation cost matters little on loopback; a real network would want <= 1472.
MAX_DATAGRAM_BYTES = 8192
MAX_READS_PER_POLL = 512  # a flooded socket yields to the others and to the clock:
MAX_POLL_S = 0.005  # after this many datagrams or this long, whichever comes first
_SETPOINTS = ("SET_POSITION_TARGET_LOCAL_NED", "SET_ATTITUDE_TARGET")
# commands that change the mode or the point flown to (fdm/commands.py), LONG or INT alike
_MODE_COMMANDS = (M.MAV_CMD_DO_SET_MODE, M.MAV_CMD_DO_REPOSITION, M.MAV_CMD_NAV_RETURN_TO_LAUNCH)
MAX_PROTOCOL_EVENTS = 16  # queued STATUSTEXTs a vehicle's protocol may add before a send
MAX_PEERS = 8  # telemetry fan-out to senders is capped: a flood of spoofed senders cannot
# turn every telemetry packet into hundreds of sends

# type_mask bits of SET_POSITION_TARGET_LOCAL_NED
_IGNORE_POS = 1 | 2 | 4
_IGNORE_VEL = 8 | 16 | 32
# forward / right / down, rotated by the heading as PX4 reads them (MAVProxy's `velocity`)
_BODY_FRAMES = (M.MAV_FRAME_BODY_NED, M.MAV_FRAME_BODY_OFFSET_NED, M.MAV_FRAME_BODY_FRD)
_IGNORE_THRUST = 64
_IGNORE_ATTITUDE = 128


def velocity_as_sent(frame: Any, type_mask: Any) -> Any:
    """Whether a SET_POSITION_TARGET_LOCAL_NED's velocity is flown as it is (a local NED
    frame, velocity not ignored): for ints, or element-wise for arrays (fdm/inbox.py)."""
    local = (frame == M.MAV_FRAME_LOCAL_NED) | (frame == M.MAV_FRAME_LOCAL_OFFSET_NED)
    return local & ((type_mask & _IGNORE_VEL) == 0)


@dataclass
class VehicleContext:
    """What every vehicle shares: the fleet's engine core, and the wall clock of its links."""

    core: FleetCore
    home: HomeLike | None = None  # None: no mission protocol (MISSION_* ignored)
    route: Route | None = None  # every vehicle's initial mission (the scenario's route)
    wall_s: Callable[[], float] = time.monotonic  # mission protocol timeouts (link time)
    signing_key: bytes | None = None  # MAVLink 2 signing required for commands (fdm/auth.py)
    link_faults: LinkFaults | None = None  # on every agent link (fdm/linkfaults.py)
    seed: int = 0  # of the link faults
    encoding: Encoding = ENCODINGS["generic"]  # the autopilot convention (fdm --autopilot)


class HeldDatagrams:
    """Datagrams that links' flush() holds back, in order, until release() sends them.

    A lockstep tick holds its GCS-link datagrams while the agents compute, and sends them
    once every agent has answered (Sim._send_tick / run): the ground station's wake-up and
    its reading then use the core the agents left idle, not one they need. Any other send
    on a holding link first releases what is held, so the link's order never changes.
    """

    def __init__(self) -> None:
        self._held: list[tuple[Link, bytes]] = []

    def hold(self, link: Link, buf: bytes) -> None:
        self._held.append((link, buf))

    def release(self) -> None:
        if not self._held:  # the usual case on every send of a holding link
            return
        held, self._held = self._held, []
        for link, buf in held:
            link.send_datagram(buf)


class Link(StreamSchedule):
    """One UDP socket of one vehicle: parser, encoder (own sequence), destinations, rates
    (its StreamSchedule: due, set_interval, interval_of)."""

    def __init__(
        self, name: str, sock: socket.socket, default_dest: Address, sysid: int, lockstep: bool,
        schedule_rows: tuple[IntArray, IntArray] | None = None,
        seq_slot: tuple[IntArray, int] | None = None,
    ) -> None:
        self.name = name
        self.sock = sock
        self.sock.setblocking(False)
        self.parser = DatagramParser()  # drops (and counts) what is not MAVLink
        self.encoder = M.MAVLink(None, srcSystem=sysid, srcComponent=VEHICLE_COMPID)
        # the link's next sequence number lives in seq_slot's array (fdm/outbox.py's, one
        # entry per link: the fleet path frames with them all at once), not in the encoder
        self._seq, self._seq_row = seq_slot or (np.zeros(1, dtype=np.int64), 0)
        self.dests: list[Address] = [default_dest]
        super().__init__(schedule_rows)
        if lockstep and name == "agent":
            # the tick marker already carries SYSTEM_TIME every tick on the agent link
            self.interval_us[STREAM_INDEX[M.MAVLINK_MSG_ID_SYSTEM_TIME]] = -1
        # setpoints on it answer tick markers (Vehicle.late_answer)
        self.answers_ticks = lockstep and name == "agent"
        self._queued: list[bytes] = []  # frames for self.dests, sent as one datagram by flush()
        self._queued_len = 0
        self.held: HeldDatagrams | None = None  # set: flush() holds its datagrams there

    @property
    def seq(self) -> int:
        """The sequence number of the link's next frame."""
        return int(self._seq[self._seq_row])

    def pack(self, msg: tm.Message) -> bytes:
        enc = self.encoder
        enc.seq = int(self._seq[self._seq_row])
        buf = bytes(msg.pack(enc))
        self._seq[self._seq_row] = (enc.seq + 1) % 256
        return buf

    def _sendto(self, buf: bytes, addr: Address) -> None:
        if self.held is not None:
            self.held.release()  # what the link holds leaves first
        # nobody listening (ICMP refused) or buffer full: UDP semantics, drop it
        with contextlib.suppress(OSError):
            self.sock.sendto(buf, addr)

    def send(self, msg: tm.Message) -> None:
        """Queue msg for the link's destinations (it leaves at the next flush)."""
        self.send_raw(self.pack(msg))

    def send_raw(self, buf: bytes) -> None:
        if self._queued_len + len(buf) > MAX_DATAGRAM_BYTES:
            self.flush()
        self._queued.append(buf)
        self._queued_len += len(buf)

    def send_frames(self, buf: bytes, lengths: IntArray) -> None:
        """Queue frames already packed back to back (``lengths``: each one's), exactly as
        send_raw() of each in turn would."""
        if self._queued_len + len(buf) <= MAX_DATAGRAM_BYTES:
            if buf:
                self._queued.append(buf)
                self._queued_len += len(buf)
            return
        start = 0
        for n in lengths.tolist():
            self.send_raw(buf[start:start + n])
            start += n

    def flush(self) -> None:
        """Send what is queued as one datagram to each destination."""
        if not self._queued:
            return
        buf = b"".join(self._queued)
        self._queued.clear()
        self._queued_len = 0
        if self.held is not None:
            self.held.hold(self, buf)
        else:
            self.send_datagram(buf)

    def send_datagram(self, buf: bytes) -> None:
        """buf now, as one datagram to each destination."""
        for addr in self.dests:
            self._sendto(buf, addr)

    def reply(self, msg: tm.Message, addr: Address) -> None:
        self.flush()  # what was queued first leaves first
        self._sendto(self.pack(msg), addr)

    def send_now(self, msg: tm.Message, skip: Address | None = None) -> None:
        """msg now to every destination but ``skip`` (who already had it as a reply)."""
        self.flush()  # what was queued first leaves first
        buf = self.pack(msg)
        for addr in self.dests:
            if addr != skip:
                self._sendto(buf, addr)

    def note_sender(self, addr: Address) -> None:
        if addr not in self.dests and len(self.dests) < MAX_PEERS:
            self.dests.append(addr)


@dataclass
class Vehicle:
    """The MAVLink identity of aircraft `index` (sysid, compid 1) on its two links."""

    index: int
    sysid: int
    gcs: Link
    agent: Link
    ctx: VehicleContext
    mission: MissionServer[tuple[Link, Address]] | None = field(init=False, default=None)

    def __post_init__(self) -> None:
        self.core = self.ctx.core
        self.control: FleetControl = self.core.control
        # queued STATUSTEXTs: the core's own queue for this aircraft, so events of the core
        # (failsafe, modes) and of the protocol (missions, parameters) keep their order
        self.events = self.core.events[self.index]
        if self.ctx.home is not None:
            self.mission = MissionServer(self.sysid, self.ctx.home, self.ctx.route, self.event)
        self.auth = Authoriser(self.ctx.signing_key)
        faults = self.ctx.link_faults
        self.uplink: UplinkFaults[tuple[tm.Message, Address]] | None = (
            UplinkFaults(faults, self.sysid, self.ctx.seed)
            if faults is not None and faults.active else None)
        # time_boot_ms of the last setpoint applied, per sender (sysid, compid): each sender
        # stamps with its own clock
        self._setpoint_ms: dict[tuple[int, int], int] = {}
        self.events_dropped = 0  # protocol STATUSTEXTs not queued (MAX_PROTOCOL_EVENTS)
        # parameter values as last announced, and the table's change count then
        params = self.core.params
        self._params_seen = params.changes
        self._announced = [params.get(self.index, k) for k in range(params.count)]

    @property
    def links(self) -> tuple[Link, Link]:
        return (self.gcs, self.agent)

    def status(self) -> tm.VehicleStatus:
        c = self.control
        i = self.index
        return tm.VehicleStatus(
            self.sysid,
            int(c.mode[i]),
            bool(c.armed[i]),
            int(c.foreign_count[i]),
            int(c.parse_errors[i]),
            int(c.rejected_setpoints[i]),
            self.mission.rejected if self.mission is not None else 0,
            self.auth.rejected,
            self.ctx.encoding,
        )

    # ----- outgoing -----------------------------------------------------------------------
    def event(self, severity: int, text: str) -> None:
        """Queue a STATUSTEXT: sent on both links at the next telemetry send (deterministic
        order in lockstep, whatever the arrival order of the commands that caused it).
        At most MAX_PROTOCOL_EVENTS wait at once: a flood of bad requests cannot turn into
        a flood of STATUSTEXTs (the rest are counted in .events_dropped)."""
        if len(self.events) >= MAX_PROTOCOL_EVENTS:
            self.events_dropped += 1
            return
        self.core.event(self.index, severity, text)

    def send_due(self, t_us: int, tel: tm.FleetTelemetry) -> None:
        if self.core.params.changes != self._params_seen:
            self.announce_params()  # a PARAM_SET on another vehicle (the fleet shares them)
        built: dict[int, tm.Message | None] = {}
        st = self.status()
        for link in self.links:
            for k in link.due(t_us):
                msgid = STREAM_IDS[k]
                if msgid not in built:
                    built[msgid] = (
                        self._mission_current() if msgid == M.MAVLINK_MSG_ID_MISSION_CURRENT
                        else tm.build(msgid, tel, self.index, st)
                    )
                msg = built[msgid]
                if msg is not None:
                    link.send(msg)
        self.send_protocol()

    def needs_announcement(self) -> bool:
        """A parameter changed since this vehicle last announced them (send_due will)."""
        return self.core.params.changes != self._params_seen

    def stream_message(self, msgid: int, tel: tm.FleetTelemetry) -> tm.Message | None:
        """The streamed message msgid of this vehicle now, as send_due builds it."""
        if msgid == M.MAVLINK_MSG_ID_MISSION_CURRENT:
            return self._mission_current()
        return tm.build(msgid, tel, self.index, self.status())

    def send_protocol(self) -> None:
        """After the streams: mission upload timeouts, then the queued STATUSTEXTs."""
        self.poll_mission()
        for severity, text in self.events:
            msg = M.MAVLink_statustext_message(severity, text.encode(), 0, 0)
            for link in self.links:
                link.send(msg)
        self.events.clear()

    def _mission_current(self) -> tm.Message | None:
        if self.mission is None:
            return None
        k = self.core.mission_index(self.index)
        seqs = self.mission.point_seqs
        if k is not None and seqs is not None and k < len(seqs):
            self.mission.current = seqs[k]  # MISSION: the item the vehicle flies to
        return self.mission.mission_current()

    def poll_mission(self) -> None:
        """Upload timeouts: re-request a missing item or cancel; never waits."""
        if self.mission is None or not self.mission.uploading:
            return
        for (link, addr), msg in self.mission.poll(self.ctx.wall_s()):
            link.reply(msg, addr)

    def send_marker(self, tel: tm.FleetTelemetry) -> None:
        self.agent.send(M.MAVLink_system_time_message(tel.time_usec, tel.time_boot_ms))

    def send_heartbeat(self) -> None:
        """A HEARTBEAT now on the agent link (lockstep keep-alive while the fleet waits)."""
        msg = tm.build(M.MAVLINK_MSG_ID_HEARTBEAT, self.core.telemetry, self.index, self.status())
        assert msg is not None
        self.agent.send(msg)

    def send_adsb(self, messages: list[tm.Message]) -> None:
        for msg in messages:
            for link in self.links:
                link.send(msg)

    # ----- incoming -----------------------------------------------------------------------
    def poll(self, link: Link) -> int:
        """Read the datagrams waiting on the link (at most MAX_READS_PER_POLL, for at most
        MAX_POLL_S: the selector reports the rest) and handle their messages."""
        handled = 0
        for data, addr in self.read(link):
            handled += 1
            self.datagram(link, data, addr)
        return handled

    @staticmethod
    def read(link: Link) -> Iterator[tuple[bytes, Address]]:
        """The datagrams waiting on the link, as they are taken (poll's bounds: at most
        MAX_READS_PER_POLL, none after MAX_POLL_S once one was taken, the time spent between
        them included)."""
        until = time.monotonic() + MAX_POLL_S
        taken = 0
        for _ in range(MAX_READS_PER_POLL):
            if taken and time.monotonic() > until:
                return
            try:
                data, addr = link.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                # e.g. ICMP port unreachable reported on the next recv: not our input
                continue
            taken += 1
            yield data, (str(addr[0]), int(addr[1]))

    def datagram(self, link: Link, data: bytes, addr: Address) -> None:
        """One datagram received on ``link`` from ``addr``: parsed, admitted, acted on. Never
        raises: whatever cannot be used is counted (SYS_STATUS) and dropped."""
        msgs, bad = link.parser.parse(data)
        if self.arrived(link, addr, bad, len(msgs)):
            for msg in msgs:
                self.receive(msg, link, addr)

    def arrived(self, link: Link, addr: Address, bad: int, decoded: int) -> bool:
        """A datagram's bookkeeping before its messages: its bad pieces counted; the sender
        of anything decodable becomes a peer, and mission timeouts are served. False:
        nothing decodable (its sender is not a peer to stream to)."""
        self.control.parse_errors[self.index] += bad
        if not decoded:
            return False
        link.note_sender(addr)
        self.poll_mission()
        return True

    def receive(self, msg: tm.Message, link: Link, addr: Address) -> None:
        try:
            self._receive(msg, link, addr)
        except Exception:  # a well-formed but absurd message must not stop the fleet
            self.control.parse_errors[self.index] += 1

    @property
    def plain_setpoints(self) -> bool:
        """Whether fdm/inbox.py may take this vehicle's plain velocity setpoints column-wise:
        no signing to check, no link faults to delay them, a profile that flies velocity
        setpoints (and no position ones)."""
        rules = self.core.rules
        return (not self.auth.signing and self.uplink is None
                and rules.velocity == VELOCITY_FLOWN and not rules.positions)

    def velocity_arrived(self, link: Link, t_ms: int, sender: tuple[int, int]) -> bool:
        """What _receive and _handle do with an admitted SET_POSITION_TARGET_LOCAL_NED
        addressed to this vehicle, short of flying it, for fdm/inbox.py: a late answer
        dropped, the lockstep answer, then the sender's time order. True: its velocity is to
        be flown as sent (the caller has checked velocity_as_sent)."""
        if self.late_answer(link, t_ms):
            return False
        self.control.answer_ms[self.index] = t_ms
        return self._in_order(sender, t_ms)

    def late_answer(self, link: Link, t_ms: int) -> bool:
        """Lockstep: a setpoint on the agent link stamped before the tick now waited for
        repeats an answer already taken (an agent answers a resent marker again, and a loaded
        host may send that repeat late). It is dropped whole: not the answer, not flown, not
        counted. Whether it lands before or after the next answer depends on wall time, so
        taking it (answer_ms set back, a rejection counted in SYS_STATUS) would make a
        lockstep flight's GCS stream depend on the machine's load."""
        return link.answers_ticks and t_ms < self.core.time_boot_ms

    def _in_order(self, sender: tuple[int, int], t_ms: int) -> bool:
        if t_ms < self._setpoint_ms.get(sender, -1):
            self.core.reject(self.index)  # older than the one applied: never fly back in time
            return False
        self._setpoint_ms[sender] = t_ms
        return True

    def _receive(self, msg: tm.Message, link: Link, addr: Address) -> None:
        """Admit (signing), note a lockstep answer, then act now or after the link faults."""
        if self.auth.admit(msg) is not None:
            first = self.auth.first_refusal()
            if first is not None:
                self.event(M.MAV_SEVERITY_WARNING, first)
            return
        setpoint = msg.get_type() in _SETPOINTS
        if setpoint and getattr(msg, "target_system", None) == self.sysid:
            if self.late_answer(link, int(msg.time_boot_ms)):
                return
            # the lockstep answer: taken on arrival, before any simulated link fault
            self.control.answer_ms[self.index] = int(msg.time_boot_ms)
        if setpoint and self.uplink is not None and link is self.agent:
            self.uplink.arrive((msg, addr))
        else:
            self._handle(msg, link, addr)

    def release_uplink(self) -> None:
        """End of a control period: act on what the faulted agent link delivers now."""
        if self.uplink is None:
            return
        for msg, addr in self.uplink.release(self.core.t_s):
            try:
                self._handle(msg, self.agent, addr)
            except Exception:  # as in poll: absurd input never stops the fleet
                self.control.parse_errors[self.index] += 1

    def _handle(self, msg: tm.Message, link: Link, addr: Address) -> None:
        c = self.control
        i = self.index
        mtype = msg.get_type()
        target = getattr(msg, "target_system", None)
        if mtype in _SETPOINTS:
            if target != self.sysid:
                c.foreign_count[i] += 1
                return
            if not self._in_order((msg.get_srcSystem(), msg.get_srcComponent()),
                                  int(msg.time_boot_ms)):
                return
            if mtype == "SET_POSITION_TARGET_LOCAL_NED":
                self._position_target(msg)
            else:
                self._attitude_setpoint(msg)
            return
        if target is not None and target not in (0, self.sysid):
            c.foreign_count[i] += 1
            return
        if self.mission is not None and is_mission_message(mtype):
            # replies to the requester only, like PARAM_VALUE (deterministic GCS stream)
            for reply in self.mission.handle(msg, (link, addr), self.ctx.wall_s()):
                link.reply(reply, addr)
        elif mtype == "COMMAND_LONG":
            self._command(msg, link, addr)
        elif mtype == "COMMAND_INT":
            self._command_int(msg, link, addr)
        elif mtype == "SET_MODE":
            # no ACK is due for SET_MODE, but PX4 answers it as a DO_SET_MODE: clients that
            # wait for one (or log it) see the truth
            result = commands.set_mode(self.core, self.index, self.ctx.encoding,
                                       int(msg.base_mode), int(msg.custom_mode),
                                       mission=self._stored_route())
            link.reply(self._ack(M.MAV_CMD_DO_SET_MODE, result, msg), addr)
        elif mtype == "PARAM_REQUEST_LIST":
            for k in range(self.core.params.count):
                link.reply(self._param_value(k), addr)
        elif mtype == "PARAM_REQUEST_READ":
            k = int(msg.param_index)
            if k < 0:
                found = self.core.params.index_of(_param_name(msg.param_id))
                k = -1 if found is None else found
            if 0 <= k < self.core.params.count:
                link.reply(self._param_value(k), addr)
        elif mtype == "PARAM_SET":
            self._param_set(msg, link, addr)

    def _ack(self, command: int, result: int, msg: tm.Message) -> tm.Message:
        return M.MAVLink_command_ack_message(
            command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )

    def _command(self, msg: tm.Message, link: Link, addr: Address) -> None:
        cmd = int(msg.command)
        result = M.MAV_RESULT_ACCEPTED
        followups: list[tm.Message] = []
        t_us = self.core.t_us
        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            self.set_armed(msg.param1 >= 0.5)
        elif cmd in _MODE_COMMANDS:
            result = self._mode_command(cmd, commands.CommandArgs.of(msg))
        elif cmd in commands.GUIDED_SLEW_COMMANDS and self.ctx.encoding.ardupilot:
            result = commands.guided_slew(self.core, self.index, cmd, commands.CommandArgs.of(msg))
        elif cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            if not math.isfinite(msg.param2) or not link.set_interval(
                int(msg.param1), float(msg.param2), t_us
            ):
                result = M.MAV_RESULT_DENIED
        elif cmd == M.MAV_CMD_GET_MESSAGE_INTERVAL:
            followups.append(
                M.MAVLink_message_interval_message(
                    int(msg.param1), link.interval_of(int(msg.param1))
                )
            )
        elif cmd == M.MAV_CMD_REQUEST_MESSAGE:
            reply = (
                self._mission_current() if int(msg.param1) == M.MAVLINK_MSG_ID_MISSION_CURRENT
                else tm.build(int(msg.param1), self.core.telemetry, self.index, self.status())
            )
            if reply is None:
                result = M.MAV_RESULT_UNSUPPORTED
            else:
                followups.append(reply)
        elif cmd == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            reply = tm.build(
                M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, self.core.telemetry, self.index,
                self.status(),
            )  # fmt: skip
            assert reply is not None
            followups.append(reply)
        elif cmd == M.MAV_CMD_GET_HOME_POSITION:
            reply = tm.build(
                M.MAVLINK_MSG_ID_HOME_POSITION, self.core.telemetry, self.index, self.status()
            )
            assert reply is not None
            followups.append(reply)
        else:
            result = M.MAV_RESULT_UNSUPPORTED
        link.reply(self._ack(cmd, result, msg), addr)
        for f in followups:
            link.reply(f, addr)

    def _command_int(self, msg: tm.Message, link: Link, addr: Address) -> None:
        """COMMAND_INT: the commands that take a position or a mode; the rest are COMMAND_LONG
        only (UNSUPPORTED here, as MAVLink has it)."""
        cmd = int(msg.command)
        result = M.MAV_RESULT_UNSUPPORTED
        if cmd in _MODE_COMMANDS:
            result = self._mode_command(cmd, commands.CommandArgs.of(msg))
        elif cmd in commands.GUIDED_SLEW_COMMANDS and self.ctx.encoding.ardupilot:
            result = commands.guided_slew(self.core, self.index, cmd, commands.CommandArgs.of(msg))
        link.reply(self._ack(cmd, result, msg), addr)

    # ----- mode / arming ------------------------------------------------------------------
    def _mode_command(self, cmd: int, args: commands.CommandArgs) -> int:
        if cmd == M.MAV_CMD_DO_REPOSITION:
            return commands.reposition(self.core, self.index, args)
        if cmd == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return commands.return_to_launch(self.core, self.index)
        if not all(math.isfinite(p) for p in (args.param1, args.param2, args.param3)):
            return int(M.MAV_RESULT_DENIED)
        return commands.set_mode(self.core, self.index, self.ctx.encoding, int(args.param1),
                                 int(args.param2), int(args.param3), self._stored_route())

    def _stored_route(self) -> Route | None:
        return None if self.mission is None else self.mission.route

    def set_mode(self, mode: int, why: str) -> None:
        self.core.set_mode(self.index, mode, why)

    def set_armed(self, armed: bool) -> None:
        self.core.set_armed(self.index, armed)

    # ----- setpoints ----------------------------------------------------------------------
    def _position_target(self, msg: tm.Message) -> None:
        """SET_POSITION_TARGET_LOCAL_NED: a position (with the velocity as its path's
        tangent) where the profile flies positions (PX4 fixed wing: local NED frame, all of
        x, y, z), else its velocity (fdm.core ModeRules.velocity says what that does)."""
        frame, mask = int(msg.coordinate_frame), int(msg.type_mask)
        if self.core.rules.positions and mask & _IGNORE_POS != _IGNORE_POS:
            if mask & _IGNORE_POS or frame != M.MAV_FRAME_LOCAL_NED:
                self.core.reject(self.index)
                return
            tangent = None if mask & _IGNORE_VEL else (float(msg.vx), float(msg.vy),
                                                       float(msg.vz))
            self.core.set_position(self.index, (float(msg.x), float(msg.y), float(msg.z)),
                                   tangent)
            return
        self._velocity_setpoint(msg, frame, mask)

    def _velocity_setpoint(self, msg: tm.Message, frame: int, mask: int) -> None:
        vx, vy = float(msg.vx), float(msg.vy)
        if not velocity_as_sent(frame, mask):
            if mask & _IGNORE_VEL or frame not in _BODY_FRAMES:
                self.core.reject(self.index)
                return
            yaw = float(self.core.telemetry.yaw_rad[self.index])
            vx, vy = (vx * math.cos(yaw) - vy * math.sin(yaw),
                      vx * math.sin(yaw) + vy * math.cos(yaw))
        self.core.set_velocity(self.index, (vx, vy, msg.vz))

    def _attitude_setpoint(self, msg: tm.Message) -> None:
        mask = int(msg.type_mask)
        if mask & _IGNORE_ATTITUDE:
            self.core.reject(self.index)
            return
        thrust = None if mask & _IGNORE_THRUST else float(msg.thrust)
        self.core.set_attitude(self.index, msg.q, thrust)

    # ----- parameters ---------------------------------------------------------------------
    def _param_value(self, k: int) -> tm.Message:
        p = self.core.params
        return M.MAVLink_param_value_message(
            p.spec(k).name.encode(), p.get(self.index, k), M.MAV_PARAM_TYPE_REAL32, p.count, k
        )

    def _param_set(self, msg: tm.Message, link: Link, addr: Address) -> None:
        name = _param_name(msg.param_id)
        k = self.core.params.index_of(name)
        if k is None:
            self.event(M.MAV_SEVERITY_WARNING, f"PARAM_SET: unknown {name}")
            return
        result = self.core.params.set(self.index, name, float(msg.param_value))
        if not result.accepted:
            self.event(M.MAV_SEVERITY_WARNING, f"Rejected {result.reason}")
        link.reply(self._param_value(k), addr)
        self.announce_params(now_from=(link, addr))


    def announce_params(self, now_from: tuple[Link, Address] | None = None) -> None:
        """PARAM_VALUE of every parameter changed since the last announcement, on every
        link, as the parameter protocol and ArduPilot do: the agent and other ground
        stations then fly the new value. ``now_from``: the PARAM_SET's requester, who has
        had the reply; the others get it now rather than with the next telemetry."""
        params = self.core.params
        self._params_seen = params.changes
        for k in range(params.count):
            value = params.get(self.index, k)
            if value == self._announced[k]:
                continue
            self._announced[k] = value
            msg = self._param_value(k)
            for link in self.links:
                if now_from is None:
                    link.send(msg)
                else:
                    link.send_now(msg, skip=now_from[1] if link is now_from[0] else None)


def _param_name(raw: str | bytes) -> str:
    text = raw.decode(errors="replace") if isinstance(raw, bytes) else str(raw)
    return text.split("\x00", 1)[0]

