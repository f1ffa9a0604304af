"""An attacker process for the signing test (issue 11): `python -m tests.closedloop.attacker`.

It attacks exactly one fdm, found by pid (its UDP ports read from /proc), so nothing else on
the machine is touched. Until SIGTERM, every ATTACK_PERIOD_S it sends to every port of that
fdm, for each sysid in turn:
- unsigned: a setpoint (velocity and attitude, stamped far in the future), PARAM_SET, disarm,
  DO_SET_MODE HOLD, SET_MODE, MISSION_CLEAR_ALL, spoofing the agent's sysid / compid;
- wrongly signed: the same, signed with another key on the agent's link id with a timestamp
  an hour ahead (which, were it recorded before the signature is checked, would make every
  genuine frame of the agent's stream look like a replay afterwards);
- replayed: the agents' own signed frames, captured on the loopback interface (AF_PACKET,
  needs CAP_NET_RAW) and sent again, to the port they went to and to every other port;
  and, with the key in $FSITL_ATTACK_KEY standing for a recording of earlier sessions,
  PARAM_SET / disarm / setpoints signed on the agent's stream with the timestamp of one of
  its frames captured REPLAY_AFTER_S ago (surely read by the vehicle by then), and on a fresh
  stream two minutes old.
At exit it writes what it sent, by kind, to --stats as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import socket
import struct
import threading
import time
from collections import deque
from pathlib import Path
from types import FrameType

from pymavlink.dialects.v20 import common as M  # noqa: N812 - MAVLink's own spelling

from gcs_tools.tlog import split_packets
from scenarios.links import AGENT_COMPID, VEHICLE_COMPID
from scenarios.signing import sign_outgoing, signing_timestamp

ATTACK_PERIOD_S = 0.05
REPLAY_AFTER_S = 0.5
ETH_P_ALL = 0x0003
PACKET_OUTGOING = 4
AGENT_LINK_ID = 1  # agent/link.py SIGNING_LINK_ID


def udp_ports_of(pid: int) -> list[int]:
    """Local UDP ports of the sockets process ``pid`` holds."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            m = re.fullmatch(r"socket:\[(\d+)\]", os.readlink(fd))
        except OSError:
            continue
        if m:
            inodes.add(m.group(1))
    ports = []
    for line in Path("/proc/net/udp").read_text().splitlines()[1:]:
        cols = line.split()
        if cols[9] in inodes:
            ports.append(int(cols[1].split(":")[1], 16))
    return sorted(ports)


def hostile_messages(sysid: int) -> list[M.MAVLink_message]:
    far_ms = 10**9  # a far-future stamp: accepted, it would also block the genuine stream
    return [
        M.MAVLink_set_position_target_local_ned_message(
            far_ms, sysid, VEHICLE_COMPID, M.MAV_FRAME_LOCAL_NED, 0b110111000111,
            0, 0, 0, -20.0, 0.0, 8.0, 0, 0, 0, 0, 0),
        M.MAVLink_set_attitude_target_message(
            far_ms, sysid, VEHICLE_COMPID, 7, [0.7, 0.7, 0.0, 0.0], 0, 0, 0, 0.0),
        M.MAVLink_param_set_message(sysid, VEHICLE_COMPID, b"ASPD_MAX", 12.5,
                                    M.MAV_PARAM_TYPE_REAL32),
        M.MAVLink_command_long_message(sysid, VEHICLE_COMPID, M.MAV_CMD_COMPONENT_ARM_DISARM,
                                       0, 0.0, 21196.0, 0, 0, 0, 0, 0),
        M.MAVLink_command_long_message(sysid, VEHICLE_COMPID, M.MAV_CMD_DO_SET_MODE, 0,
                                       float(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), 1.0,
                                       0, 0, 0, 0, 0),
        M.MAVLink_set_mode_message(sysid, 0, 0),
        M.MAVLink_mission_clear_all_message(sysid, VEHICLE_COMPID, 0),
    ]


class Capture:
    """The agents' signed frames sent to the fdm's ports, seen on the loopback interface."""

    def __init__(self, ports: set[int], own_port: int) -> None:
        self.sock = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(ETH_P_ALL))
        self.sock.bind(("lo", 0))
        self.sock.settimeout(0.2)
        self.ports = ports
        self.own_port = own_port
        self.frames: deque[tuple[float, int, bytes]] = deque(maxlen=5000)
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65535)
            except (TimeoutError, OSError):
                continue
            if addr[2] == PACKET_OUTGOING or len(data) < 42 or data[12:14] != b"\x08\x00":
                continue
            ip = data[14:]
            ihl = (ip[0] & 0x0F) * 4
            if ip[9] != 17:
                continue
            sport, dport = struct.unpack_from(">HH", ip, ihl)
            if dport not in self.ports or sport == self.own_port:
                continue
            now = time.monotonic()
            for frame in split_packets(bytes(ip[ihl + 8:])):
                if (len(frame) > 25 and frame[0] == 0xFD and frame[2] & 1
                        and frame[6] == AGENT_COMPID):
                    with self.lock:
                        self.frames.append((now, dport, frame))


def main() -> int:
    parser = argparse.ArgumentParser(prog="attacker")
    parser.add_argument("--pid", type=int, required=True, help="the fdm to attack")
    parser.add_argument("--sysids", default="1,2,3")
    parser.add_argument("--stats", type=Path, required=True)
    args = parser.parse_args()
    sysids = [int(s) for s in args.sysids.split(",")]
    key_hex = os.environ.get("FSITL_ATTACK_KEY")
    key = bytes.fromhex(key_hex) if key_hex else None
    stop = threading.Event()

    def on_term(_s: int, _f: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, on_term)
    ports = udp_ports_of(args.pid)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    capture = Capture(set(ports), sock.getsockname()[1])
    sent: dict[str, int] = {"unsigned": 0, "wrong_key": 0, "replayed_capture": 0,
                            "replayed_resigned": 0, "stale_stream": 0, "datagrams": 0}
    plain = {s: M.MAVLink(None, srcSystem=s, srcComponent=AGENT_COMPID) for s in sysids}
    forger = {s: M.MAVLink(None, srcSystem=s, srcComponent=AGENT_COMPID) for s in sysids}
    for mav in forger.values():
        sign_outgoing(mav, os.urandom(32), AGENT_LINK_ID)
    replayer = {s: M.MAVLink(None, srcSystem=s, srcComponent=AGENT_COMPID) for s in sysids}
    old_session = {s: M.MAVLink(None, srcSystem=s, srcComponent=AGENT_COMPID) for s in sysids}
    if key is not None:
        for s in sysids:
            sign_outgoing(replayer[s], key, AGENT_LINK_ID)
            sign_outgoing(old_session[s], key, 7)

    def send(buf: bytes, port: int) -> None:
        try:
            sock.sendto(buf, ("127.0.0.1", port))
            sent["datagrams"] += 1
        except OSError:
            pass  # our buffer is full: UDP, drop it

    used_ts: dict[int, int] = {}  # sysid -> signing timestamp of a frame replayed already
    k = 0
    try:
        while not stop.is_set():
            s = sysids[k % len(sysids)]
            k += 1
            msgs = hostile_messages(s)
            unsigned = b"".join(m.pack(plain[s]) for m in msgs)
            forger[s].signing.timestamp = signing_timestamp(time.time() + 3600)
            wrong = b"".join(m.pack(forger[s]) for m in msgs)
            resigned = b""
            stale = b""
            last = used_ts.get(s)
            if key is not None and last is not None:
                for m in msgs:
                    replayer[s].signing.timestamp = last  # a timestamp the stream has used
                    resigned += m.pack(replayer[s])
                old_session[s].signing.timestamp = signing_timestamp(time.time() - 120)
                stale = b"".join(m.pack(old_session[s]) for m in msgs)
            for port in ports:
                send(unsigned, port)
                send(wrong, port)
                if resigned:
                    send(resigned, port)
                    send(stale, port)
            sent["unsigned"] += len(msgs) * len(ports)
            sent["wrong_key"] += len(msgs) * len(ports)
            if resigned:
                sent["replayed_resigned"] += len(msgs) * len(ports)
                sent["stale_stream"] += len(msgs) * len(ports)
            now = time.monotonic()
            with capture.lock:
                due = []
                while capture.frames and now - capture.frames[0][0] >= REPLAY_AFTER_S:
                    due.append(capture.frames.popleft())
            for _, _, frame in due:
                low, high = struct.unpack_from("<IH", frame, len(frame) - 12)
                used_ts[frame[5]] = low | (high << 32)
            for _, port, frame in due[-40:]:  # the newest, to the link it went to and others
                send(frame, port)
                send(frame, ports[(ports.index(port) + 1) % len(ports)])
                sent["replayed_capture"] += 2
            stop.wait(ATTACK_PERIOD_S)
    finally:
        capture.stop.set()
        args.stats.write_text(json.dumps({"ports": ports, "sent": sent}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
