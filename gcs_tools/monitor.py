"""`fsitl monitor`: a live terminal table of every MAVLink vehicle heard on a UDP port.

Interface:
- ``VehicleView`` (the latest state of one sysid), ``MonitorState.update(msg, now_s)``,
  ``MonitorState.neighbours() -> {sysid: (nearest sysid, distance m)}``.
- ``build_table(state, now_s, r_min_m) -> rich.table.Table``: a row per vehicle; rows whose
  nearest neighbour is closer than r_min are red and marked "<r_min". What was dropped is
  shown: per vehicle, what it refused as its SYS_STATUS reports it (signing / foreign /
  undecodable / rejected setpoints: errors_comm, errors_count1..3), and in the title what
  the monitor itself could not use (not MAVLink, or a position out of range).
- ``listen(host, port, state, stop, on_bound, on_tick)``: the receive loop (also sends GCS
  heartbeats once a second to the vehicles heard so they keep streaming).
- ``configure(parser)`` / ``run(args)``: rich Live view until Ctrl-C, or ``--once S``: listen
  S seconds, print the table once, exit 0.
- ``--mqtt BROKER`` (TLS and credentials as every fsitl MQTT client: scenarios/mqtt_session.py):
  also subscribe to the agents' radio states (``watch_radio``), which carry what each agent
  host's radio dropped (``VehicleState.dropped``); a column shows them per vehicle: unsigned
  / bad tag / replayed / dated ahead / bad (invalid, oversized, wrong topic). With the radio
  key (``--radio-key-file``...) only states whose tag verifies are believed; what the monitor
  itself dropped is in the title.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from types import FrameType
from typing import TYPE_CHECKING, Any

import numpy as np
from rich.console import Console
from rich.live import Live
from rich.table import Table

from gcs_tools.record import gcs_heartbeat
from gcs_tools.tlog import MAV_STATE_CRITICAL, MAV_TYPE_GCS, PacketDecoder, split_packets
from scenarios import frames
from scenarios.links import DEFAULT_HOST, GCS_PORT, MODE_FAILSAFE, listen_arg
from scenarios.modes import decode_heartbeat, mode_name
from scenarios.mqtt import RadioDrops

if TYPE_CHECKING:
    from scenarios.mqtt_session import MqttSettings

MAV_MODE_FLAG_SAFETY_ARMED = 128
MAX_PEERS = 64  # heartbeats go to senders of MAVLink; spoofed floods cannot grow this set


@dataclass
class VehicleView:
    sysid: int
    last_seen_s: float
    messages: int = 0
    custom_mode: int | None = None
    heartbeat: tuple[int, int, int, int] | None = None  # autopilot, base, custom, status
    armed: bool | None = None
    failsafe: bool | None = None
    lat_deg: float | None = None
    lon_deg: float | None = None
    alt_m: float | None = None
    airspeed_mps: float | None = None
    pitch_rad: float | None = None
    yaw_rad: float | None = None
    refused: tuple[int, int, int, int] | None = None  # SYS_STATUS: sig, foreign, bad, setpt

    @property
    def mode_name(self) -> str:
        if self.heartbeat is None:
            return "?"
        return mode_name(*self.heartbeat)  # in the encoding the heartbeat names (PX4 / generic)


@dataclass(frozen=True)
class _Origin:
    lat_deg: float
    lon_deg: float
    alt_m: float


@dataclass
class MonitorState:
    vehicles: dict[int, VehicleView] = field(default_factory=dict)
    gcs_sysids: set[int] = field(default_factory=set)
    invalid: int = 0  # received pieces the monitor dropped (not MAVLink, absurd positions)
    # --mqtt: each agent's radio drops, as its newest checked state says; None: not watched
    radio: dict[int, RadioDrops] | None = None
    radio_refused: int = 0  # radio states the monitor itself dropped (its StateCheck)

    def update(self, msg: Any, now_s: float) -> None:
        sysid = int(msg.get_srcSystem())
        name = msg.get_type()
        if name == "HEARTBEAT" and msg.type == MAV_TYPE_GCS:
            self.gcs_sysids.add(sysid)  # other ground stations are not vehicles
            return
        if sysid in self.gcs_sysids or name == "BAD_DATA":
            return
        v = self.vehicles.get(sysid)
        if v is None:
            v = self.vehicles[sysid] = VehicleView(sysid, now_s)
        v.last_seen_s = now_s
        v.messages += 1
        if name == "HEARTBEAT":
            v.custom_mode = int(msg.custom_mode)
            v.heartbeat = (int(msg.autopilot), int(msg.base_mode), v.custom_mode,
                           int(msg.system_status))
            v.armed = bool(msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
            v.failsafe = decode_heartbeat(*v.heartbeat) == MODE_FAILSAFE or (
                msg.system_status == MAV_STATE_CRITICAL)
        elif name == "GLOBAL_POSITION_INT":
            if abs(msg.lat) > 900_000_000 or abs(msg.lon) > 1_800_000_000:
                self.invalid += 1  # not a place on Earth: the distances need real ones
                return
            v.lat_deg, v.lon_deg, v.alt_m = msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3
        elif name == "SYS_STATUS":
            v.refused = (int(msg.errors_comm), int(msg.errors_count1), int(msg.errors_count2),
                         int(msg.errors_count3))
        elif name == "VFR_HUD":
            v.airspeed_mps = float(msg.airspeed)
        elif name == "ATTITUDE":
            v.pitch_rad, v.yaw_rad = float(msg.pitch), float(msg.yaw)

    def neighbours(self) -> dict[int, tuple[int, float]]:
        """Nearest other vehicle with a position, by 3-D distance."""
        placed = [v for v in sorted(self.vehicles.values(), key=lambda v: v.sysid)
                  if v.lat_deg is not None]
        if len(placed) < 2:
            return {}
        lla = np.array([[v.lat_deg, v.lon_deg, v.alt_m] for v in placed], dtype=np.float64)
        origin = _Origin(float(lla[0, 0]), float(lla[0, 1]), float(lla[0, 2]))
        local = frames.geodetic_to_local(lla, origin)
        d = np.linalg.norm(local[:, None, :] - local[None, :, :], axis=-1)
        np.fill_diagonal(d, np.inf)
        nearest = np.argmin(d, axis=1)
        return {
            v.sysid: (placed[int(k)].sysid, float(d[n, int(k)]))
            for n, (v, k) in enumerate(zip(placed, nearest, strict=True))
        }


def _fmt(value: float | None, spec: str, unit: str = "") -> str:
    return "-" if value is None else f"{value:{spec}}{unit}"


def _yes_no(value: bool | None) -> str:
    return "-" if value is None else ("yes" if value else "no")


def build_table(state: MonitorState, now_s: float, r_min_m: float) -> Table:
    title = (f"fsitl monitor: {len(state.vehicles)} vehicle(s), r_min {r_min_m:g} m, "
             f"{state.invalid} invalid received here")
    if state.radio is not None:
        title += f", {state.radio_refused} radio states refused here"
    table = Table(title=title)
    for col, justify in (("sysid", "right"), ("mode", "left"), ("armed", "left"),
                         ("failsafe", "left"), ("lat (deg)", "right"), ("lon (deg)", "right"),
                         ("alt (m)", "right"), ("V (m/s)", "right"), ("pitch (deg)", "right"),
                         ("yaw (deg)", "right"), ("nearest", "right"), ("dist (m)", "right"),
                         ("age (s)", "right"), ("refused sig/for/bad/sp", "right")):
        table.add_column(col, justify=justify)  # type: ignore[arg-type]
    if state.radio is not None:
        table.add_column("radio drops uns/tag/rep/fut/bad", justify="right")
    near = state.neighbours()
    for sysid in sorted(state.vehicles):
        v = state.vehicles[sysid]
        nb = near.get(sysid)
        close = nb is not None and nb[1] < r_min_m
        dist = "-" if nb is None else f"{nb[1]:.2f}" + (" <r_min" if close else "")
        radio: list[str] = []
        if state.radio is not None:
            d = state.radio.get(sysid)
            radio = ["-" if d is None else "/".join(map(str, (
                d.unsigned, d.bad_tag, d.replayed, d.future,
                d.invalid + d.oversized + d.wrong_topic)))]
        table.add_row(
            str(sysid), v.mode_name, _yes_no(v.armed), _yes_no(v.failsafe),
            _fmt(v.lat_deg, ".7f"), _fmt(v.lon_deg, ".7f"), _fmt(v.alt_m, ".1f"),
            _fmt(v.airspeed_mps, ".1f"),
            _fmt(None if v.pitch_rad is None else math.degrees(v.pitch_rad), ".1f"),
            _fmt(None if v.yaw_rad is None else math.degrees(v.yaw_rad), ".0f"),
            "-" if nb is None else str(nb[0]), dist, f"{now_s - v.last_seen_s:.1f}",
            "-" if v.refused is None else "/".join(map(str, v.refused)), *radio,
            style="bold red" if close else None,
        )
    return table


def listen(
    host: str,
    port: int,
    state: MonitorState,
    stop: threading.Event,
    on_bound: Callable[[tuple[str, int]], None] | None = None,
    on_tick: Callable[[], None] | None = None,
    tick_s: float = 0.25,
) -> None:
    decoder = PacketDecoder()
    hb = gcs_heartbeat()
    peers: set[tuple[str, int]] = set()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind((host, port))
        sock.settimeout(0.05)
        if on_bound is not None:
            on_bound(sock.getsockname())
        next_tick = next_hb = time.monotonic()
        while not stop.is_set():
            try:
                data, addr = sock.recvfrom(65535)
            except TimeoutError:
                data = b""
            now = time.monotonic()
            if data:
                heard = False
                for packet in split_packets(data):
                    msg = decoder.decode(packet)
                    if msg is None or msg.get_type() == "BAD_DATA":
                        state.invalid += 1
                        continue
                    heard = True
                    state.update(msg, now)
                if heard and len(peers) < MAX_PEERS:
                    peers.add(addr)
            if now >= next_hb:
                next_hb = now + 1.0
                for peer in peers:
                    with contextlib.suppress(OSError):
                        sock.sendto(hb, peer)
            if on_tick is not None and now >= next_tick:
                next_tick = now + tick_s
                on_tick()


def watch_radio(settings: MqttSettings, prefix: str, key: bytes | None, state: MonitorState,
                stop: threading.Event) -> threading.Thread:
    """A thread that keeps ``state.radio`` current from the agents' states on the broker
    (reconnecting as every fsitl client does) until ``stop``."""
    import asyncio

    from scenarios.mqtt_auth import StateCheck, Verdict
    from scenarios.mqtt_session import keep_connected

    state.radio = {}
    check = StateCheck(key)

    async def main() -> None:
        ended = asyncio.Event()

        async def serve(client: Any, connected: Callable[[], None]) -> None:
            await client.subscribe(f"{prefix}/+/state")
            connected()
            async for message in client.messages:
                payload = message.payload
                if not isinstance(payload, (bytes, bytearray)):
                    continue
                # no simulation clock here: any date; the tag and counter as an agent would
                verdict, got = check.check(str(message.topic), bytes(payload), math.inf)
                if verdict is Verdict.OK and got is not None and got.dropped is not None:
                    assert state.radio is not None
                    state.radio[got.sysid] = got.dropped
                elif verdict is not Verdict.OTHERS:
                    state.radio_refused += 1

        def lost(err: Exception, retry_s: float) -> None:
            print(f"fsitl monitor: MQTT {settings}: {err}; retrying in {retry_s:g} s",
                  file=sys.stderr, flush=True)

        async def stopper() -> None:
            while not stop.is_set():
                await asyncio.sleep(0.1)
            ended.set()

        task = asyncio.create_task(stopper())
        runner = asyncio.create_task(keep_connected(
            lambda: settings.client(f"fsitl-monitor-{os.getpid()}", max_queued_incoming=1000),
            serve, lost, ended))
        await asyncio.wait({task, runner}, return_when=asyncio.FIRST_COMPLETED)
        runner.cancel()

    thread = threading.Thread(target=lambda: asyncio.run(main()), name="monitor-mqtt",
                              daemon=True)
    thread.start()
    return thread


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--listen", type=listen_arg, default=(DEFAULT_HOST, GCS_PORT),
                        metavar="HOST:PORT",
                        help=f"address to bind (default {DEFAULT_HOST}:{GCS_PORT})")
    parser.add_argument("--once", type=float, default=None, metavar="SECONDS",
                        help="listen SECONDS, print the table once and exit")
    parser.add_argument("--r-min", type=float, default=2.0, metavar="M",
                        help="highlight pairs closer than this (default 2 m)")
    from scenarios.mqtt_auth import add_radio_client_arguments

    add_radio_client_arguments(parser, "--mqtt", "also show what each agent's MQTT radio "
                               "dropped, from its states on this broker", "--mqtt")


def run(args: argparse.Namespace) -> int:
    host, port = args.listen
    if args.once is not None and not (args.once > 0 and math.isfinite(args.once)):
        print(f"fsitl monitor: --once must be a positive number of seconds, got {args.once}",
              file=sys.stderr)
        return 2
    if not (args.r_min >= 0 and math.isfinite(args.r_min)):
        print(f"fsitl monitor: --r-min must be >= 0, got {args.r_min}", file=sys.stderr)
        return 2
    state = MonitorState()
    stop = threading.Event()
    console = Console()
    if args.mqtt is not None:
        from scenarios.mqtt_auth import radio_key_from_args
        from scenarios.mqtt_session import MqttSettings, auth_from_args

        try:
            radio_key, _ = radio_key_from_args(args)
            settings = MqttSettings(args.mqtt, auth_from_args(args))
        except ValueError as err:
            print(f"fsitl monitor: {err}", file=sys.stderr)
            return 2
        watch_radio(settings, args.mqtt_prefix, radio_key, state, stop)

    def on_signal(_sig: int, _frame: FrameType | None) -> None:
        stop.set()

    # SIGTERM and SIGINT stop the loop alike; SIGINT installed explicitly, since a
    # non-interactive shell starts a background job with it ignored
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)

    def on_bound(addr: tuple[str, int]) -> None:
        print(f"fsitl monitor: listening on {addr[0]}:{addr[1]}", file=sys.stderr, flush=True)

    try:
        if args.once is not None:
            deadline = time.monotonic() + args.once

            def tick() -> None:
                if time.monotonic() >= deadline:
                    stop.set()

            listen(host, port, state, stop, on_bound, tick, tick_s=0.05)
            out = console if console.is_terminal else Console(width=200)
            out.print(build_table(state, time.monotonic(), args.r_min))
            return 0
        with Live(build_table(state, time.monotonic(), args.r_min), console=console,
                  refresh_per_second=4) as live:
            listen(host, port, state, stop, on_bound,
                   lambda: live.update(build_table(state, time.monotonic(), args.r_min)))
    except OSError as err:
        print(f"fsitl monitor: cannot listen on {host}:{port}: {err.strerror}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 0
    return 0
