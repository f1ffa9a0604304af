"""The agent's MAVLink I/O: one UDP socket, the vehicle's messages in, commands and setpoints out.

Speaks only standard MAVLink 2 (common dialect), so the same agent can sit behind PX4 SITL,
ArduPlane or the fsitl fdm. The agent identifies itself as the vehicle's onboard computer:
sysid = the vehicle's sysid, compid MAV_COMP_ID_ONBOARD_COMPUTER.

Interface: ``AgentLink(sysid, listen_host, port, signing_key=None)``; ``drain() -> list[message]``
(no wait; ``fileno()`` lets a host wait on many links), or ``read()`` its datagrams and
``receive([(link, datagrams)...]) -> Received`` for many links at once, the same messages
with the GLOBAL_POSITION_INTs decoded column-wise (rows, ``GlobalPosition``) and the own
streams as ``StreamRow`` (type, source, fields by name); ``send_*``
helpers and ``send_message(msg)`` (``Setpoints``: many links' velocity setpoints framed at
once into their queues, then ``frame()``)
queue frames that ``flush()`` sends as one datagram (MAVLink frames may share a UDP datagram:
the vehicle parses them in order, and one send per control tick instead of one per message
is most of the link's cost); ``vehicle_addr`` is learnt from the first packet of the vehicle.
With a signing key every frame sent is MAVLink 2 signed (link id SIGNING_LINK_ID), its
timestamp kept on the wall clock (scenarios/signing.py); what arrives is not checked (the
vehicle's telemetry may stay unsigned, as ArduPilot's does).
"""

from __future__ import annotations

import contextlib
import errno
import math
import socket
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt
from pymavlink.dialects.v20 import common as mavlink

from scenarios import mavwire, wire
from scenarios.datagrams import DatagramParser
from scenarios.links import AGENT_COMPID, VEHICLE_COMPID
from scenarios.signing import refresh_timestamp, sign_outgoing

SIGNING_LINK_ID = 1  # the agent's one link to its vehicle

# SET_POSITION_TARGET_LOCAL_NED: track velocity only (position, acceleration, yaw ignored).
VELOCITY_TYPE_MASK = (
    mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
)
# SET_ATTITUDE_TARGET: attitude and thrust only, body rates ignored.
ATTITUDE_TYPE_MASK = (
    mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
    | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
    | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
)


def euler_to_quaternion(roll_rad: float, pitch_rad: float, yaw_rad: float) -> list[float]:
    """ZYX (yaw, pitch, roll) Euler angles to a MAVLink [w, x, y, z] quaternion."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return [
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ]


BIND_RETRY_S = 0.5  # how long a busy port is retried before the agent gives up on it


def _bind(sock: socket.socket, addr: tuple[str, int]) -> None:
    """sock.bind(addr), retried while the port is busy for up to BIND_RETRY_S: a launcher
    that checks whether a port is listening by binding it itself (`fsitl run`'s, or any
    port scan of that kind) holds it for microseconds, and a bind at that moment must not
    end the agent. A port that stays taken still fails, with the bind's error."""
    deadline = time.monotonic() + BIND_RETRY_S
    while True:
        try:
            sock.bind(addr)
            return
        except OSError as err:
            if err.errno != errno.EADDRINUSE or time.monotonic() >= deadline:
                raise
        time.sleep(0.005)


class AgentLink:
    def __init__(self, sysid: int, listen_host: str, port: int,
                 signing_key: bytes | None = None) -> None:
        self.sysid = sysid
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        try:
            _bind(self.sock, (listen_host, port))
        except OSError:
            self.sock.close()
            raise
        self.sock.setblocking(False)
        self.vehicle_addr: tuple[str, int] | None = None
        self._rx = DatagramParser()  # .dropped: what was not MAVLink (hostile input)
        self._tx = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=AGENT_COMPID)
        self._signing = signing_key is not None
        if signing_key is not None:
            sign_outgoing(self._tx, signing_key, SIGNING_LINK_ID)
        self._queued: list[bytes] = []

    def close(self) -> None:
        self.sock.close()

    @property
    def dropped(self) -> int:
        """Received pieces that were not MAVLink, dropped (hostile input)."""
        return self._rx.dropped

    def fileno(self) -> int:
        """The socket's descriptor, so a host can select() over many links at once."""
        return self.sock.fileno()

    def drain(self, max_datagrams: int = 4096,
              max_s: float = 0.005) -> list[mavlink.MAVLink_message]:
        """Every message already queued on the socket, without waiting, each decoded by
        pymavlink (the reference ``receive`` is tested against; what ``read`` bounds)."""
        out: list[mavlink.MAVLink_message] = []
        for data, addr in self.read(max_datagrams, max_s):
            self._parse(data, addr, out)
        return out

    def _parse(self, data: bytes, addr: tuple[str, int],
               out: list[mavlink.MAVLink_message]) -> None:
        msgs, _ = self._rx.parse(data)  # every frame of the datagram; garbage dropped
        for msg in msgs:
            self._heard(msg.get_srcSystem(), msg.get_srcComponent(), addr)
            out.append(msg)

    def read(self, max_datagrams: int = 4096,
             max_s: float = 0.005) -> list[tuple[bytes, tuple[str, int]]]:
        """The datagrams already queued on the socket, without waiting.

        ``max_datagrams`` and ``max_s`` bound one call so a flooded link cannot starve the
        other links of a host or the agent's own control tick; what is left stays queued for
        the next call (or is dropped by the kernel when the socket's buffer is full).
        """
        out: list[tuple[bytes, tuple[str, int]]] = []
        until = time.monotonic() + max_s
        for k in range(max_datagrams):
            if k and time.monotonic() > until:
                break
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break  # ICMP unreachable bounced from an earlier send: not fatal
            out.append((data, addr))
        return out

    def _heard(self, src: int, compid: int, addr: tuple[str, int]) -> None:
        if src == self.sysid and compid == VEHICLE_COMPID:
            self.vehicle_addr = addr

    def _send(self, msg: mavlink.MAVLink_message) -> None:
        if self.vehicle_addr is None:
            return
        if self._signing:
            refresh_timestamp(self._tx)
        self._queued.append(msg.pack(self._tx))
        # pack() does not advance the sequence (send() would): a vehicle counts lost frames
        # from its gaps, so every frame gets the next one, as an autopilot link's would
        self._tx.seq = (self._tx.seq + 1) % 256

    def flush(self) -> None:
        """Send the queued frames, in order, as one datagram to the vehicle."""
        if not self._queued or self.vehicle_addr is None:
            self._queued.clear()
            return
        buf = b"".join(self._queued)
        self._queued.clear()
        # the vehicle is gone: the heartbeat watchdog ends the agent
        with contextlib.suppress(OSError):
            self.sock.sendto(buf, self.vehicle_addr)

    def send_message(self, msg: mavlink.MAVLink_message) -> None:
        """Any prepared message (e.g. agent.mission_client's requests) to the vehicle."""
        self._send(msg)

    def send_heartbeat(self) -> None:
        self._send(
            self._tx.heartbeat_encode(
                mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                mavlink.MAV_STATE_ACTIVE,
            )
        )

    def send_command(self, command: int, *params: float) -> None:
        p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        self._send(
            self._tx.command_long_encode(self.sysid, VEHICLE_COMPID, command, 0, *p)
        )

    def request_param(self, name: str) -> None:
        self._send(self._tx.param_request_read_encode(self.sysid, VEHICLE_COMPID,
                                                       name.encode(), -1))

    def send_velocity(self, time_boot_ms: int, v_ned_mps: tuple[float, float, float]) -> None:
        """One velocity setpoint, packed by pymavlink (``Setpoints``: many links at once)."""
        self._send(
            self._tx.set_position_target_local_ned_encode(
                time_boot_ms, self.sysid, VEHICLE_COMPID, mavlink.MAV_FRAME_LOCAL_NED,
                VELOCITY_TYPE_MASK, 0.0, 0.0, 0.0, *v_ned_mps, 0.0, 0.0, 0.0, 0.0, 0.0,
            )
        )

    def send_attitude(self, time_boot_ms: int, roll_rad: float, pitch_rad: float,
                      yaw_rad: float, thrust: float) -> None:
        q = euler_to_quaternion(roll_rad, pitch_rad, yaw_rad)
        self._send(
            self._tx.set_attitude_target_encode(
                time_boot_ms, self.sysid, VEHICLE_COMPID, ATTITUDE_TYPE_MASK, q,
                0.0, 0.0, 0.0, thrust,
            )
        )


_SETPOINT = wire.FrameKind(mavlink.MAVLink_set_position_target_local_ned_message)
_FLOAT32_MAX = float(np.finfo(np.float32).max)


class Setpoints:
    """Velocity setpoints of many links (an agent host's tick) framed at once.

    ``send_velocity(link, ...)`` does what ``link.send_velocity`` does, except that an
    unsigned link's frame is left as a slot in its queue, in its place among the link's
    other frames; ``frame()`` fills every slot with one column-wise framing
    (scenarios/wire.py), before any flush. The bytes are pymavlink's (tests/agent/
    test_link_setpoints.py): the link's next sequence number (taken, and advanced, when
    the slot is queued, as ``send_velocity`` does), sysid, AGENT_COMPID, float32 fields
    rounded as struct does. A signed link (the signature needs pymavlink's per-message
    path), a link with no vehicle address yet, or a value beyond float32 (pymavlink
    raises) takes ``link.send_velocity``.
    """

    def __init__(self) -> None:
        self._clear()

    def _clear(self) -> None:
        self._links: list[AgentLink] = []
        self._slots: list[int] = []
        self._seqs: list[int] = []
        self._time_boot_ms: list[int] = []
        self._v_ned_mps: list[tuple[float, float, float]] = []

    def send_velocity(self, link: AgentLink, time_boot_ms: int,
                      v_ned_mps: tuple[float, float, float]) -> None:
        if link._signing or link.vehicle_addr is None or not all(
                abs(v) <= _FLOAT32_MAX for v in v_ned_mps):
            link.send_velocity(time_boot_ms, v_ned_mps)
            return
        self._links.append(link)
        self._seqs.append(link._tx.seq)
        link._tx.seq = (link._tx.seq + 1) % 256
        self._slots.append(len(link._queued))
        link._queued.append(b"")  # this frame's place; filled by frame()
        self._time_boot_ms.append(time_boot_ms)
        self._v_ned_mps.append(v_ned_mps)

    def frame(self) -> None:
        """Frame every setpoint queued since the last call into its link's slot."""
        links = self._links
        if not links:
            return
        n = len(links)
        payload = _SETPOINT.payloads(n)
        payload["time_boot_ms"] = self._time_boot_ms
        v = np.array(self._v_ned_mps, dtype=np.float64).reshape(n, 3)
        payload["vx"], payload["vy"], payload["vz"] = v[:, 0], v[:, 1], v[:, 2]
        payload["type_mask"] = VELOCITY_TYPE_MASK
        payload["target_system"] = sysids = [link.sysid for link in links]
        payload["target_component"] = VEHICLE_COMPID
        payload["coordinate_frame"] = mavlink.MAV_FRAME_LOCAL_NED
        rows, lengths = _SETPOINT.frames(payload, self._seqs, sysids,
                                         AGENT_COMPID)
        for link, slot, row, length in zip(links, self._slots, rows, lengths.tolist(),
                                           strict=True):
            link._queued[slot] = row[:length].tobytes()
        self._clear()


class GlobalPosition(NamedTuple):
    """A GLOBAL_POSITION_INT decoded column-wise, with the fields pymavlink's message has."""

    time_boot_ms: int
    lat: int
    lon: int
    alt: int
    relative_alt: int
    vx: int
    vy: int
    vz: int
    hdg: int


_GPI = mavwire.Decoder(mavlink.MAVLink_global_position_int_message)
# below this many bytes in a pass, pymavlink frame by frame costs less than the ~30 array
# operations of the column-wise decode (an agent alone hears ~6 frames a tick)
COLUMN_WISE_FROM_BYTES = 1024
_NO_POSITIONS = np.zeros(0, dtype=_GPI.dtype)
assert _GPI.dtype.names == GlobalPosition._fields  # wire order is the message's order
# the vehicle's own streams on an agent link (fdm/telemetry.py STREAMED, plain layouts):
# decoded column-wise into StreamRows (their fields, what an agent reads of them)
_OWN_STREAMS = tuple(mavwire.Decoder(cls) for cls in (
    mavlink.MAVLink_attitude_message, mavlink.MAVLink_vfr_hud_message,
    mavlink.MAVLink_system_time_message, mavlink.MAVLink_heartbeat_message,
    mavlink.MAVLink_local_position_ned_message, mavlink.MAVLink_nav_controller_output_message,
    mavlink.MAVLink_servo_output_raw_message, mavlink.MAVLink_gps_raw_int_message,
    mavlink.MAVLink_sys_status_message))
# ... but as pymavlink's objects (mavwire.Decoder.messages): agent.mission_client's input
_OWN_MESSAGES = (mavwire.Decoder(mavlink.MAVLink_mission_current_message),)
# each stream's fields by name, as a pymavlink message has them (its type name: .kind)
_STREAM_FIELDS = tuple(NamedTuple(
    f"{d.cls.msgname.title().replace('_', '')}Fields",
    [(name, Any) for name in d.dtype.names or ()]) for d in _OWN_STREAMS)


class StreamRow(NamedTuple):
    """An own-stream message (ATTITUDE, VFR_HUD, SYSTEM_TIME, HEARTBEAT, ...) decoded
    column-wise: its type name, source, and its fields (attributes named and valued as
    pymavlink's message's, tests/agent/test_link_receive.py)."""

    kind: str
    src: int
    compid: int
    fields: Any


@dataclass
class Received:
    """What a host's links received in one pass (``receive``): per link, its messages in
    arrival order, where a GLOBAL_POSITION_INT decoded column-wise stands as its row (an
    int) of ``positions`` (the payloads), ``sysid`` and ``compid``, and an own stream's
    message decoded column-wise as its StreamRow."""

    items: list[list[mavlink.MAVLink_message | int | StreamRow]]
    positions: npt.NDArray[np.void]
    sysid: list[int]
    compid: list[int]
    time_boot_ms: list[int]

    def position(self, row: int) -> GlobalPosition:
        return GlobalPosition._make(self.positions[row].tolist())


def receive(reads: Sequence[tuple[AgentLink, list[tuple[bytes, tuple[str, int]]]]]) -> Received:
    """The messages of many links' datagrams (``AgentLink.read``), what ``drain`` would give
    each link (and its vehicle address, its dropped count), with the GLOBAL_POSITION_INTs
    that need no pymavlink (unsigned MAVLink 2, good CRC) decoded at once (scenarios/
    mavwire.py): an agent host hears ~20 neighbours' positions per agent per tick. The own
    streams of that kind (ATTITUDE, VFR_HUD, SYSTEM_TIME, HEARTBEAT and the others the fdm
    streams) are decoded column-wise too, as StreamRows (~5 an agent a tick: a pymavlink
    object costs ~8 us to build, a row well under 1); MISSION_CURRENT as the very object
    pymavlink's decode gives (mavwire.Decoder.messages)."""
    datagrams = [data for _, got in reads for data, _ in got]
    if sum(map(len, datagrams)) < COLUMN_WISE_FROM_BYTES:  # drain's path is cheaper
        items: list[list[mavlink.MAVLink_message | int | StreamRow]] = []
        for link, got in reads:
            msgs: list[mavlink.MAVLink_message] = []
            for data, addr in got:
                link._parse(data, addr, msgs)
            items.append(list(msgs))
        return Received(items, _NO_POSITIONS, [], [], [])
    split = mavwire.split(datagrams)
    take, payload, sysid_a, compid_a = _GPI.decode(split)
    n = split.start.size
    # per frame: its item (a row's index, a StreamRow, a built message; None: pymavlink's
    # to decode, or garbage) and its source (-1: not known yet)
    known = np.full(n, None, dtype=object)
    known[take] = np.arange(take.size)  # (as Python ints)
    item_of: list[mavlink.MAVLink_message | int | StreamRow | None] = known.tolist()
    src_of, comp_of = np.full(n, -1, dtype=np.int64), np.full(n, -1, dtype=np.int64)
    src_of[take], comp_of[take] = sysid_a, compid_a
    for decoder, fields in zip(_OWN_STREAMS, _STREAM_FIELDS, strict=True):
        at, values, src, comp = decoder.decode(split)
        if at.size:
            src_of[at], comp_of[at] = src, comp
            kind, make = decoder.cls.msgname, fields._make
            for k, s, c, v in zip(at.tolist(), src.tolist(), comp.tolist(), values.tolist(),
                                  strict=True):
                item_of[k] = StreamRow(kind, s, c, make(v))
    for decoder in _OWN_MESSAGES:
        at, msgs = decoder.messages(split)
        for k, msg in zip(at.tolist(), msgs, strict=True):
            item_of[k] = msg
            src_of[k], comp_of[k] = msg.get_srcSystem(), msg.get_srcComponent()
    # whether each datagram has a frame of its link's own vehicle (AgentLink._heard)
    link_sysid = np.array([link.sysid for link, got in reads for _ in got], dtype=np.int64)
    own = (src_of == link_sysid[split.datagram]) & (comp_of == VEHICLE_COMPID)
    own_in = (np.bincount(split.datagram[own], minlength=len(datagrams)) > 0).tolist()
    complete = (np.bincount(split.datagram[src_of < 0], minlength=len(datagrams)) == 0).tolist()
    first = np.searchsorted(split.datagram, np.arange(len(datagrams) + 1)).tolist()
    bad_pieces = split.bad.tolist()
    items = []
    d = 0
    for link, got in reads:
        out: list[mavlink.MAVLink_message | int | StreamRow] = []
        for _, addr in got:
            bad = bad_pieces[d]
            seg = item_of[first[d]:first[d + 1]]
            if complete[d]:  # every frame known (the usual datagram): at once
                out.extend(seg)
                if own_in[d]:
                    link.vehicle_addr = addr
            else:
                for k, item in zip(range(first[d], first[d + 1]), seg, strict=True):
                    if item is None:
                        msg = link._rx.decode(split.frame_bytes(k))
                        if msg is None:
                            bad += 1
                            continue
                        link._heard(msg.get_srcSystem(), msg.get_srcComponent(), addr)
                        out.append(msg)
                    else:
                        link._heard(int(src_of[k]), int(comp_of[k]), addr)
                        out.append(item)
            link._rx.dropped += bad
            d += 1
        items.append(out)
    sysid, compid = sysid_a.tolist(), compid_a.tolist()
    return Received(items, payload, sysid, compid, payload["time_boot_ms"].tolist())
