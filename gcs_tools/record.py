"""`fsitl record`: record every datagram of the GCS link to a tlog.

Interface:
- ``record_udp(listen_host, port, writer, stop_event, stamp="wall", heartbeat_s=1.0,
  on_bound=None) -> RecordStats``: the recorder loop (reusable by other tools). ``stamp`` is
  "wall" (Unix time now), "sim" (SIM_EPOCH_US + the newest time_boot_ms seen, see
  ``SimStamp``: one packet, or ``.stamped(datagrams)`` many at once) or a callable packet ->
  microseconds. Every ``heartbeat_s`` it sends a GCS
  HEARTBEAT (sysid 255) to each address it has heard, so vehicles keep streaming.
- ``configure(parser)`` / ``run(args)``: the command. Ctrl-C / SIGTERM close the file cleanly;
  a SIGKILL loses at most the last second (TlogWriter syncs every second).
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Literal

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs_tools.tlog import TlogWriter, split_packets
from scenarios import mavwire
from scenarios.links import DEFAULT_HOST, GCS_PORT, GCS_SYSID, listen_arg, sim_time_us

MAX_PEERS = 64  # senders that get GCS heartbeats

Stamp = Literal["wall", "sim"] | Callable[[bytes], int]
MAV_COMP_ID_MISSIONPLANNER = 190


@dataclass
class RecordStats:
    packets: int = 0
    datagrams: int = 0
    peers: set[tuple[str, int]] = field(default_factory=set)
    sysids: set[int] = field(default_factory=set)


_TIME_BOOT_MS = mavwire.U32Reader("time_boot_ms", mavlink.mavlink_map)
COLUMN_WISE_FROM_BYTES = 1024  # fewer bytes stamped at once: packet by packet is cheaper


class SimStamp:
    """Packet -> SIM_EPOCH_US + the newest time_boot_ms seen on the link (deterministic
    in lockstep: the stamps follow simulation time, not the wall clock)."""

    def __init__(self) -> None:
        self._mav = mavlink.MAVLink(None)
        self._mav.robust_parsing = True
        self.latest_ms = 0

    def __call__(self, packet: bytes) -> int:
        try:
            msg = self._mav.decode(bytearray(packet))
        except Exception:  # pymavlink raises several unrelated types on bad bytes
            msg = None
        t_ms = getattr(msg, "time_boot_ms", None)
        if isinstance(t_ms, int) and t_ms > self.latest_ms:
            self.latest_ms = t_ms
        return sim_time_us(self.latest_ms * 1e-3)

    def stamped(self, datagrams: Sequence[bytes]) -> list[tuple[int, bytes]]:
        """(stamp, packet) of every packet of the datagrams (split_packets), in order: what
        calling this on each gives, with the MAVLink 2 frames' time_boot_ms read column-wise
        (scenarios/mavwire.py U32Reader); MAVLink 1 and what does not frame go to pymavlink."""
        if sum(map(len, datagrams)) < COLUMN_WISE_FROM_BYTES:  # pymavlink is cheaper
            return [(self(p), p) for d in datagrams for p in split_packets(d)]
        frames = mavwire.split(datagrams)
        times = _TIME_BOOT_MS.read(frames).tolist()
        first = np.searchsorted(frames.datagram, np.arange(len(datagrams) + 1)).tolist()
        out: list[tuple[int, bytes]] = []
        for d, data in enumerate(datagrams):
            end = 0
            for k in range(first[d], first[d + 1]):
                packet = frames.frame_bytes(k)
                end += len(packet)
                t_ms = times[k]
                if t_ms == mavwire.UNDECIDED:
                    out.append((self(packet), packet))
                    continue
                if t_ms > self.latest_ms:
                    self.latest_ms = t_ms
                out.append((sim_time_us(self.latest_ms * 1e-3), packet))
            if end < len(data):  # what does not frame: one packet (split_packets)
                rest = data[end:]
                out.append((self(rest), rest))
        return out


def _wall_stamp(_packet: bytes) -> int:
    return time.time_ns() // 1000


def gcs_heartbeat() -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=GCS_SYSID, srcComponent=MAV_COMP_ID_MISSIONPLANNER)
    msg = mav.heartbeat_encode(
        mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE
    )
    return bytes(msg.pack(mav))


def _sysid(packet: bytes) -> int | None:
    if len(packet) > 5 and packet[0] == mavlink.PROTOCOL_MARKER_V2:
        return packet[5]
    if len(packet) > 3 and packet[0] == mavlink.PROTOCOL_MARKER_V1:
        return packet[3]
    return None


def record_udp(
    listen_host: str,
    port: int,
    writer: TlogWriter,
    stop_event: threading.Event,
    stamp: Stamp = "wall",
    heartbeat_s: float | None = 1.0,
    on_bound: Callable[[tuple[str, int]], None] | None = None,
) -> RecordStats:
    """Bind ``listen_host:port`` (0 = any free port; ``on_bound`` gets the real address) and
    write every MAVLink packet received until ``stop_event`` is set."""
    if stamp == "wall":
        stamp_fn: Callable[[bytes], int] = _wall_stamp
    elif stamp == "sim":
        stamp_fn = SimStamp()
    elif callable(stamp):
        stamp_fn = stamp
    else:
        raise ValueError(f"stamp must be 'wall', 'sim' or a callable, got {stamp!r}")
    stats = RecordStats()
    hb = gcs_heartbeat()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        sock.bind((listen_host, port))
        sock.settimeout(0.1)  # wake to flush and to notice stop_event
        if on_bound is not None:
            on_bound(sock.getsockname())
        next_hb = time.monotonic()
        while not stop_event.is_set():
            try:
                data, addr = sock.recvfrom(65535)
            except TimeoutError:
                data = b""
            if data:
                stats.datagrams += 1
                if len(stats.peers) < MAX_PEERS:  # a spoofed flood cannot grow it
                    stats.peers.add(addr)
                for packet in split_packets(data):
                    writer.write(stamp_fn(packet), packet)
                    stats.packets += 1
                    sid = _sysid(packet)
                    if sid is not None:
                        stats.sysids.add(sid)
            else:
                writer.poll()
            now = time.monotonic()
            if heartbeat_s is not None and now >= next_hb:
                next_hb = now + heartbeat_s
                for peer in stats.peers:
                    with contextlib.suppress(OSError):  # a vehicle gone away is not an error
                        sock.sendto(hb, peer)
    return stats


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out", metavar="OUT.tlog", type=Path, help="tlog file to write")
    parser.add_argument(
        "--listen", type=listen_arg, default=(DEFAULT_HOST, GCS_PORT), metavar="HOST:PORT",
        help=f"address to bind (default {DEFAULT_HOST}:{GCS_PORT}; port 0 = any free port)",
    )
    parser.add_argument("--no-heartbeat", action="store_true",
                        help="do not send GCS heartbeats to the vehicles heard")


def run(args: argparse.Namespace) -> int:
    host, port = args.listen
    out: Path = args.out
    if not out.parent.is_dir():
        print(f"fsitl record: {out}: directory {out.parent} does not exist", file=sys.stderr)
        return 2
    stop = threading.Event()

    def on_term(_sig: int, _frame: FrameType | None) -> None:
        stop.set()

    # SIGINT too, explicitly: a non-interactive shell starts a background job with SIGINT
    # ignored, and Python then leaves it ignored (no KeyboardInterrupt would ever come)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_term)

    def on_bound(addr: tuple[str, int]) -> None:
        print(f"fsitl record: listening on {addr[0]}:{addr[1]}, writing {out}", flush=True)

    try:
        writer = TlogWriter(out)
    except OSError as err:
        print(f"fsitl record: {out}: {err.strerror}", file=sys.stderr)
        return 2
    try:
        record_udp(host, port, writer, stop, "wall",
                           None if args.no_heartbeat else 1.0, on_bound)
    except KeyboardInterrupt:
        pass
    except OSError as err:
        print(f"fsitl record: cannot listen on {host}:{port}: {err.strerror}", file=sys.stderr)
        return 2
    finally:
        writer.close()
    print(f"fsitl record: {writer.records} packets written to {out}", file=sys.stderr)
    return 0
