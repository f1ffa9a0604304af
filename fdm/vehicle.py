"""One MAVLink 2 endpoint per aircraft: its links, telemetry schedule, commands and setpoints.

One concern: the vehicle's side of the MAVLink protocol. A Vehicle owns one non-blocking UDP
socket per link (GCS, agent), parses whatever arrives (garbage is counted, never fatal),
answers commands / parameters to the sender, streams telemetry to the link's configured
address and to every address that has talked to it, and writes accepted setpoints and mode
changes into its row of the fleet-wide FleetControl arrays, which fdm/sim.py turns into
inner-loop commands. Telemetry values come precomputed from fdm/telemetry.py.

Interface:
    FleetControl.create(heading_rad, alt_m, cruise_mps)     # arrays over aircraft
    Link(name, sock, default_dest, sysid, lockstep)
    VehicleContext(control, params, wind_ned_mps, now_s, telemetry)
    Vehicle(index, sysid, gcs: Link, agent: Link, ctx)
        .poll(link) -> int                # read and handle everything waiting on a link
        .send_due(t_us, tel)              # streamed telemetry due now, then queued STATUSTEXTs
        .send_marker(tel)                 # lockstep tick marker (SYSTEM_TIME) on the agent link
        .send_adsb(messages)              # ADSB_VEHICLE for the intruders (vehicle 1)
        .set_mode(mode, why), .status()
        .mission                          # fdm/mission.py MissionServer (None without home)
Mission protocol messages go to the vehicle's MissionServer; its replies go to the sender,
its upload re-requests to the uploader; MISSION_CURRENT is streamed like telemetry (1 Hz).
"""

from __future__ import annotations

import math
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from pymavlink.dialects.v20 import common as mavlink2

from fdm import telemetry as tm
from fdm.mission import MissionServer, is_mission_message
from fdm.params import ParamTable
from scenarios.frames import HomeLike
from scenarios.links import (
    MODE_FAILSAFE,
    MODE_GUIDED,
    MODE_HOLD,
    MODE_NAMES,
    VEHICLE_COMPID,
)
from scenarios.route import Route

M = mavlink2
FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]
Address = tuple[str, int]

MAX_PEERS = 8  # telemetry fan-out to senders is capped: a flood of spoofed senders cannot
# turn every telemetry packet into hundreds of sends
STREAM_IDS: tuple[int, ...] = tuple(m for m, _ in tm.STREAMED)
DEFAULT_INTERVAL_US = np.array(
    [round(1e6 / hz) if hz > 0 else -1 for _, hz in tm.STREAMED], dtype=np.int64
)
_STREAM_INDEX = {m: k for k, m in enumerate(STREAM_IDS)}

# type_mask bits of SET_POSITION_TARGET_LOCAL_NED
_IGNORE_VEL = 8 | 16 | 32
_VELOCITY_FRAMES = (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_OFFSET_NED)
_IGNORE_THRUST = 64
_IGNORE_ATTITUDE = 128


@dataclass
class FleetControl:
    """Per-aircraft mode, arming and latest setpoint, as arrays the sim reads in one go."""

    mode: IntArray
    armed: BoolArray
    sp_attitude: BoolArray  # latest setpoint was SET_ATTITUDE_TARGET
    sp_airspeed_mps: FloatArray
    sp_heading_rad: FloatArray
    sp_pitch_rad: FloatArray
    sp_roll_rad: FloatArray
    sp_throttle: FloatArray  # NaN: thrust ignored, keep the speed loop
    sp_time_s: FloatArray  # sim time of the latest accepted setpoint
    answer_ms: IntArray  # time_boot_ms of the latest setpoint received (lockstep answer)
    hold_heading_rad: FloatArray
    hold_alt_m: FloatArray
    foreign_count: IntArray
    parse_errors: IntArray
    rejected_setpoints: IntArray

    @classmethod
    def create(cls, heading_rad: FloatArray, alt_m: FloatArray, cruise_mps: float) -> FleetControl:
        n = len(heading_rad)

        def zeros() -> IntArray:
            return np.zeros(n, dtype=np.int64)

        return cls(
            mode=np.full(n, MODE_HOLD, dtype=np.int64),
            armed=np.ones(n, dtype=bool),
            sp_attitude=np.zeros(n, dtype=bool),
            sp_airspeed_mps=np.full(n, cruise_mps),
            sp_heading_rad=np.array(heading_rad, dtype=np.float64),
            sp_pitch_rad=np.zeros(n),
            sp_roll_rad=np.zeros(n),
            sp_throttle=np.full(n, np.nan),
            sp_time_s=np.zeros(n),
            answer_ms=np.full(n, -1, dtype=np.int64),
            hold_heading_rad=np.array(heading_rad, dtype=np.float64),
            hold_alt_m=np.array(alt_m, dtype=np.float64),
            foreign_count=zeros(),
            parse_errors=zeros(),
            rejected_setpoints=zeros(),
        )


@dataclass
class VehicleContext:
    """What every vehicle shares: the fleet arrays, the parameters, the clock, the wind."""

    control: FleetControl
    params: ParamTable
    wind_ned_mps: FloatArray
    now_s: Callable[[], float]
    telemetry: Callable[[], tm.FleetTelemetry]
    home: HomeLike | None = None  # None: no mission protocol (MISSION_* ignored)
    route: Route | None = None  # every vehicle's initial mission (the scenario's route)
    wall_s: Callable[[], float] = time.monotonic  # mission protocol timeouts (link time)


class Link:
    """One UDP socket of one vehicle: parser, encoder (own sequence), destinations, rates."""

    def __init__(
        self, name: str, sock: socket.socket, default_dest: Address, sysid: int, lockstep: bool
    ) -> None:
        self.name = name
        self.sock = sock
        self.sock.setblocking(False)
        self.parser = M.MAVLink(None)
        self.parser.robust_parsing = True  # bad bytes become BAD_DATA messages, not exceptions
        self.encoder = M.MAVLink(None, srcSystem=sysid, srcComponent=VEHICLE_COMPID)
        self.dests: list[Address] = [default_dest]
        self.interval_us = DEFAULT_INTERVAL_US.copy()
        self.next_due_us = np.zeros(len(STREAM_IDS), dtype=np.int64)
        if lockstep and name == "agent":
            # the tick marker already carries SYSTEM_TIME every tick on the agent link
            self.interval_us[_STREAM_INDEX[M.MAVLINK_MSG_ID_SYSTEM_TIME]] = -1
        self.bytes_sent = 0
        self.send_errors = 0

    def pack(self, msg: tm.Message) -> bytes:
        buf = bytes(msg.pack(self.encoder))
        self.encoder.seq = (self.encoder.seq + 1) % 256
        return buf

    def _sendto(self, buf: bytes, addr: Address) -> None:
        try:
            self.sock.sendto(buf, addr)
            self.bytes_sent += len(buf)
        except OSError:
            # nobody listening (ICMP refused) or buffer full: UDP semantics, drop it
            self.send_errors += 1

    def send(self, msg: tm.Message) -> None:
        buf = self.pack(msg)
        for addr in self.dests:
            self._sendto(buf, addr)

    def send_raw(self, buf: bytes) -> None:
        for addr in self.dests:
            self._sendto(buf, addr)

    def reply(self, msg: tm.Message, addr: Address) -> None:
        self._sendto(self.pack(msg), addr)

    def note_sender(self, addr: Address) -> None:
        if addr not in self.dests and len(self.dests) < MAX_PEERS:
            self.dests.append(addr)

    def due(self, t_us: int) -> list[int]:
        """Stream indices due at t_us; advances their schedule."""
        mask = (self.interval_us > 0) & (self.next_due_us <= t_us)
        if not mask.any():
            return []
        nxt = self.next_due_us[mask] + self.interval_us[mask]
        # after a long gap (or a new, faster rate) restart from now rather than bursting
        self.next_due_us[mask] = np.where(nxt <= t_us, t_us + self.interval_us[mask], nxt)
        return [int(k) for k in np.flatnonzero(mask)]

    def set_interval(self, msgid: int, interval_us: float, t_us: int) -> bool:
        k = _STREAM_INDEX.get(msgid)
        if k is None:
            return False
        if interval_us == 0:
            self.interval_us[k] = DEFAULT_INTERVAL_US[k]
        elif interval_us < 0:
            self.interval_us[k] = -1
        else:
            self.interval_us[k] = max(1, round(interval_us))
        self.next_due_us[k] = t_us
        return True

    def interval_of(self, msgid: int) -> int:
        k = _STREAM_INDEX.get(msgid)
        return -1 if k is None else int(self.interval_us[k])


@dataclass
class Vehicle:
    """The MAVLink identity of aircraft `index` (sysid, compid 1) on its two links."""

    index: int
    sysid: int
    gcs: Link
    agent: Link
    ctx: VehicleContext
    events: list[tuple[int, str]] = field(default_factory=list)  # queued STATUSTEXTs
    mission: MissionServer[tuple[Link, Address]] | None = field(init=False, default=None)

    def __post_init__(self) -> None:
        if self.ctx.home is not None:
            self.mission = MissionServer(self.sysid, self.ctx.home, self.ctx.route, self.event)

    @property
    def links(self) -> tuple[Link, Link]:
        return (self.gcs, self.agent)

    def status(self) -> tm.VehicleStatus:
        c = self.ctx.control
        i = self.index
        return tm.VehicleStatus(
            self.sysid,
            int(c.mode[i]),
            bool(c.armed[i]),
            int(c.foreign_count[i]),
            int(c.parse_errors[i]),
            int(c.rejected_setpoints[i]),
            self.mission.rejected if self.mission is not None else 0,
        )

    # ----- outgoing -----------------------------------------------------------------------
    def event(self, severity: int, text: str) -> None:
        """Queue a STATUSTEXT: sent on both links at the next telemetry send (deterministic
        order in lockstep, whatever the arrival order of the commands that caused it)."""
        self.events.append((severity, text[:50]))

    def send_due(self, t_us: int, tel: tm.FleetTelemetry) -> None:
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
        self.poll_mission()
        for severity, text in self.events:
            msg = M.MAVLink_statustext_message(severity, text.encode(), 0, 0)
            for link in self.links:
                link.send(msg)
        self.events.clear()

    def _mission_current(self) -> tm.Message | None:
        return None if self.mission is None else self.mission.mission_current()

    def poll_mission(self) -> None:
        """Upload timeouts: re-request a missing item or cancel; never waits."""
        if self.mission is None or not self.mission.uploading:
            return
        for (link, addr), msg in self.mission.poll(self.ctx.wall_s()):
            link.reply(msg, addr)

    def send_marker(self, tel: tm.FleetTelemetry) -> None:
        self.agent.send(M.MAVLink_system_time_message(tel.time_usec, tel.time_boot_ms))

    def send_adsb(self, messages: list[tm.Message]) -> None:
        for msg in messages:
            for link in self.links:
                link.send(msg)

    # ----- incoming -----------------------------------------------------------------------
    def poll(self, link: Link) -> int:
        """Read every datagram waiting on the link and handle its messages."""
        handled = 0
        while True:
            try:
                data, addr = link.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return handled
            except OSError:
                # e.g. ICMP port unreachable reported on the next recv: not our input
                continue
            handled += 1
            try:
                msgs = link.parser.parse_buffer(data) or []
            except Exception:  # pymavlink raises assorted errors on hostile input
                self.ctx.control.parse_errors[self.index] += 1
                msgs = []
            if link.parser.buf_len() > 0:
                # UDP never splits a MAVLink packet across datagrams: a leftover is a
                # truncated packet, and keeping it would swallow the next good one
                self.ctx.control.parse_errors[self.index] += 1
                _reset_parser(link.parser)
            link.note_sender((str(addr[0]), int(addr[1])))
            self.poll_mission()
            for msg in msgs:
                try:
                    self._handle(msg, link, (str(addr[0]), int(addr[1])))
                except Exception:  # a well-formed but absurd message must not stop the fleet
                    self.ctx.control.parse_errors[self.index] += 1

    def _handle(self, msg: tm.Message, link: Link, addr: Address) -> None:
        c = self.ctx.control
        i = self.index
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            c.parse_errors[i] += 1
            return
        target = getattr(msg, "target_system", None)
        if mtype in ("SET_POSITION_TARGET_LOCAL_NED", "SET_ATTITUDE_TARGET"):
            if target != self.sysid:
                c.foreign_count[i] += 1
                return
            c.answer_ms[i] = int(msg.time_boot_ms)
            if mtype == "SET_POSITION_TARGET_LOCAL_NED":
                self._velocity_setpoint(msg)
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
            link.reply(self._ack(int(msg.command), M.MAV_RESULT_UNSUPPORTED, msg), addr)
        elif mtype == "SET_MODE":
            self._mode_request(int(msg.base_mode), int(msg.custom_mode))
        elif mtype == "PARAM_REQUEST_LIST":
            for k in range(self.ctx.params.count):
                link.reply(self._param_value(k), addr)
        elif mtype == "PARAM_REQUEST_READ":
            k = int(msg.param_index)
            if k < 0:
                found = self.ctx.params.index_of(_param_name(msg.param_id))
                k = -1 if found is None else found
            if 0 <= k < self.ctx.params.count:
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
        t_us = round(self.ctx.now_s() * 1e6)
        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            self.set_armed(msg.param1 >= 0.5)
        elif cmd == M.MAV_CMD_DO_SET_MODE:
            if not self._mode_request(int(msg.param1), int(msg.param2)):
                result = M.MAV_RESULT_DENIED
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
                else tm.build(int(msg.param1), self.ctx.telemetry(), self.index, self.status())
            )
            if reply is None:
                result = M.MAV_RESULT_UNSUPPORTED
            else:
                followups.append(reply)
        elif cmd == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            reply = tm.build(
                M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, self.ctx.telemetry(), self.index,
                self.status(),
            )  # fmt: skip
            assert reply is not None
            followups.append(reply)
        elif cmd == M.MAV_CMD_GET_HOME_POSITION:
            reply = tm.build(
                M.MAVLINK_MSG_ID_HOME_POSITION, self.ctx.telemetry(), self.index, self.status()
            )
            assert reply is not None
            followups.append(reply)
        else:
            result = M.MAV_RESULT_UNSUPPORTED
        link.reply(self._ack(cmd, result, msg), addr)
        for f in followups:
            link.reply(f, addr)

    # ----- mode / arming ------------------------------------------------------------------
    def _mode_request(self, base: int, custom: int) -> bool:
        """DO_SET_MODE / SET_MODE: custom_mode HOLD / GUIDED selects directly; otherwise
        GUIDED_ENABLED in base_mode means GUIDED, else HOLD. FAILSAFE cannot be requested."""
        if base & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and custom in (MODE_HOLD, MODE_GUIDED):
            target = custom
        elif base & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and custom == MODE_FAILSAFE:
            return False
        else:
            target = MODE_GUIDED if base & M.MAV_MODE_FLAG_GUIDED_ENABLED else MODE_HOLD
        if target == MODE_GUIDED and int(self.ctx.control.mode[self.index]) == MODE_FAILSAFE:
            return True  # already guided; the next setpoint ends the failsafe
        self.set_mode(target, "request")
        return True

    def set_mode(self, mode: int, why: str) -> None:
        c = self.ctx.control
        i = self.index
        old = int(c.mode[i])
        if old == mode:
            return
        tel = self.ctx.telemetry()
        now = self.ctx.now_s()
        if mode in (MODE_HOLD, MODE_FAILSAFE):
            c.hold_heading_rad[i] = tel.yaw_rad[i]
            c.hold_alt_m[i] = -tel.pos_ned_m[i, 2]  # local altitude, up
        if mode == MODE_GUIDED and old == MODE_HOLD:
            # until the first setpoint arrives, guided keeps the current course and speed
            c.sp_attitude[i] = False
            c.sp_heading_rad[i] = tel.yaw_rad[i]
            c.sp_airspeed_mps[i] = tel.airspeed_mps[i]
            c.sp_pitch_rad[i] = 0.0
            c.sp_time_s[i] = now
        c.mode[i] = mode
        if mode == MODE_FAILSAFE:
            self.event(M.MAV_SEVERITY_CRITICAL, "FAILSAFE on: setpoint stream lost, holding")
        elif old == MODE_FAILSAFE and mode == MODE_GUIDED:
            self.event(M.MAV_SEVERITY_NOTICE, "FAILSAFE off: setpoint stream resumed")
        else:
            self.event(M.MAV_SEVERITY_INFO, f"Mode {MODE_NAMES[mode]} ({why})")

    def set_armed(self, armed: bool) -> None:
        c = self.ctx.control
        if bool(c.armed[self.index]) != armed:
            c.armed[self.index] = armed
            self.event(M.MAV_SEVERITY_NOTICE, "Armed" if armed else "Disarmed: throttle cut")

    # ----- setpoints ----------------------------------------------------------------------
    def _reject(self) -> None:
        self.ctx.control.rejected_setpoints[self.index] += 1

    def _accept_common(self) -> bool:
        c = self.ctx.control
        mode = int(c.mode[self.index])
        if mode not in (MODE_GUIDED, MODE_FAILSAFE):
            self._reject()
            return False
        c.sp_time_s[self.index] = self.ctx.now_s()
        if mode == MODE_FAILSAFE:
            self.set_mode(MODE_GUIDED, "stream resumed")
        return True

    def _velocity_setpoint(self, msg: tm.Message) -> None:
        v = np.array([msg.vx, msg.vy, msg.vz], dtype=np.float64)
        if (
            int(msg.type_mask) & _IGNORE_VEL
            or int(msg.coordinate_frame) not in _VELOCITY_FRAMES
            or not np.isfinite(v).all()
        ):
            self._reject()
            return
        if not self._accept_common():
            return
        air = v - self.ctx.wind_ned_mps  # the loops track airspeed: make it air-relative
        c = self.ctx.control
        i = self.index
        horizontal = math.hypot(air[0], air[1])
        c.sp_attitude[i] = False
        c.sp_airspeed_mps[i] = float(np.linalg.norm(air))
        if horizontal > 1e-6:
            c.sp_heading_rad[i] = math.atan2(air[1], air[0])
        # else: a vertical-only (or zero) vector has no heading: keep the last one
        c.sp_pitch_rad[i] = math.atan2(-air[2], horizontal)

    def _attitude_setpoint(self, msg: tm.Message) -> None:
        q = np.array(msg.q, dtype=np.float64)
        thrust = float(msg.thrust)
        mask = int(msg.type_mask)
        norm = float(np.linalg.norm(q)) if np.isfinite(q).all() else math.nan
        if (
            mask & _IGNORE_ATTITUDE
            or not math.isfinite(norm)
            or norm < 1e-6
            or (not mask & _IGNORE_THRUST and not math.isfinite(thrust))
        ):
            self._reject()
            return
        if not self._accept_common():
            return
        w, x, y, z = q / norm
        c = self.ctx.control
        i = self.index
        c.sp_attitude[i] = True
        c.sp_roll_rad[i] = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
        c.sp_pitch_rad[i] = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
        c.sp_throttle[i] = math.nan if mask & _IGNORE_THRUST else min(1.0, max(0.0, thrust))

    # ----- parameters ---------------------------------------------------------------------
    def _param_value(self, k: int) -> tm.Message:
        p = self.ctx.params
        return M.MAVLink_param_value_message(
            p.spec(k).name.encode(), p.get(self.index, k), M.MAV_PARAM_TYPE_REAL32, p.count, k
        )

    def _param_set(self, msg: tm.Message, link: Link, addr: Address) -> None:
        name = _param_name(msg.param_id)
        k = self.ctx.params.index_of(name)
        if k is None:
            self.event(M.MAV_SEVERITY_WARNING, f"PARAM_SET: unknown {name}")
            return
        result = self.ctx.params.set(self.index, name, float(msg.param_value))
        if not result.accepted:
            self.event(M.MAV_SEVERITY_WARNING, f"Rejected {result.reason}")
        link.reply(self._param_value(k), addr)


def _param_name(raw: str | bytes) -> str:
    text = raw.decode(errors="replace") if isinstance(raw, bytes) else str(raw)
    return text.split("\x00", 1)[0]


def _reset_parser(parser: mavlink2.MAVLink) -> None:
    parser.buf = bytearray()
    parser.buf_index = 0
    parser.expected_length = M.HEADER_LEN_V1 + 2
    parser.have_prefix_error = False
