"""The fdm process: the fleet's engine core behind MAVLink vehicles, sockets and a clock.

One concern: the control-period loop around fdm/core.py's FleetCore (which owns modes,
failsafe, setpoints -> commands, loops, physics, the radio schedule and the snapshot). Each
tick k at simulation time t_k it (1) sends every vehicle's telemetry due at t_k on both links,
then the radio deliveries due at t_k, then in lockstep the tick marker last on each agent
link, one datagram per link (in lockstep the GCS links' datagrams are held, fdm/vehicle.py
HeldDatagrams, and leave once every agent has answered: the agents start first, and the GCS's
reading takes the core they leave idle); (2) waits — for the wall moment of t_k+1 (realtime /
speedup, serving sockets meanwhile) or, in lockstep, for one setpoint per agent stamped t_k;
(3) steps the core to t_k+1.

The frames of (1) are built for the whole fleet at once (fdm/outbox.py: every link's due
streams, scenarios/wire.py's vectorised framing; fdm/radio.py relay_frames and index-array
deliveries; the markers), the same bytes each Vehicle packs through pymavlink on its own
(tests/fdm/test_wire.py holds the two paths equal); a tick with PARAM_VALUEs to announce, or
a radio that duplicates or reorders, takes the per-vehicle path. What arrives in (2) is read
for every ready link at once (fdm/inbox.py): the agents' plain velocity setpoints decoded
column-wise and flown by one FleetCore.set_velocities call, everything else through each
Vehicle's own parser and handlers (tests/fdm/test_inbox.py holds the two paths equal).

Interface:
    SimConfig(scenario, clock_mode, speedup, gcs, agent_host, agent_base_port, bind_host,
              duration_s, loss, latency_ms, seed, gains, lockstep_timeout_s,
              signing_key, link_faults, radio, autopilot)
    Sim(config)      .core; .run(stop=lambda: False) -> SimResult; .close()
                     .fleet_frames (default True): the tick's frames built for the whole
                     fleet at once (fdm/outbox.py, fdm/radio.py relay_frames); False: each
                     vehicle packs its own through pymavlink, the same bytes
                     .fleet_inbox (default True): what the ready links received handled
                     together (fdm/inbox.py: plain setpoints decoded column-wise, flown by
                     one FleetCore.set_velocities); False: each vehicle polls its own
    LockstepTimeoutError(silent_sysids)
    ALT_HOLD_KP, ALT_HOLD_PITCH_MAX_RAD   # the hold-course-and-altitude law (fdm.core)
"""

from __future__ import annotations

import contextlib
import selectors
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from pymavlink.dialects.v20 import common as mavlink2

from fdm import telemetry as tm
from fdm.airframe import Airframe
from fdm.clock import Clock
from fdm.core import ALT_HOLD_KP, ALT_HOLD_PITCH_MAX_RAD, AUTOPILOT_RULES, FleetCore
from fdm.inbox import Inbox
from fdm.linkfaults import LinkFaults
from fdm.outbox import Outbox
from fdm.outbox import kind as outbox_kind
from fdm.radio import deliveries_by_destination, packets_from_telemetry, relay_frames
from fdm.radio import load_kernels as radio_kernels
from fdm.vehicle import HeldDatagrams, Link, Vehicle, VehicleContext
from scenarios import Scenario, wire
from scenarios.autopilots import DEFAULT_PROFILE as DEFAULT_AUTOPILOT
from scenarios.autopilots import PROFILES
from scenarios.links import CONTROL_PERIOD_S, VEHICLE_COMPID
from scenarios.route import Route

Address = tuple[str, int]
IntArray = npt.NDArray[np.int64]
M = mavlink2
MARKER_RESEND_S = 0.5  # lockstep wait: wall s between marker resends (silent agents) and
# keepalive heartbeats (agents that answered)
__all__ = ["ALT_HOLD_KP", "ALT_HOLD_PITCH_MAX_RAD", "LockstepTimeoutError", "Sim", "SimConfig",
           "SimResult"]


@dataclass(frozen=True)
class SimConfig:
    scenario: Scenario
    clock_mode: str = "realtime"  # realtime | speedup | lockstep
    speedup: float = 1.0
    gcs: Address = ("127.0.0.1", 14550)
    agent_host: str = "127.0.0.1"
    agent_base_port: int = 14540
    bind_host: str = "127.0.0.1"
    duration_s: float | None = None  # None: the scenario's
    loss: float | None = None  # None: the scenario's radio settings
    latency_ms: float | None = None
    seed: int | None = None
    gains: str | None = None  # table2 | tuned; None: the scenario's vehicle.gains
    lockstep_timeout_s: float = 30.0
    signing_key: bytes | None = None  # commands must be MAVLink 2 signed (fdm/auth.py)
    link_faults: LinkFaults | None = None  # on every agent -> vehicle link
    radio: bool = True  # False: agents hear each other elsewhere (MQTT); relay nothing
    autopilot: str = DEFAULT_AUTOPILOT  # a scenarios.autopilots profile: identity, rules


@dataclass(frozen=True)
class SimResult:
    sim_time_s: float
    ticks: int
    wall_s: float
    stopped: bool  # True when stopped by signal before the end


class LockstepTimeoutError(Exception):
    def __init__(self, silent_sysids: list[int], t_s: float, waited_s: float) -> None:
        self.silent_sysids = silent_sysids
        ids = ", ".join(map(str, silent_sysids))
        super().__init__(
            f"lockstep: no setpoint for t={t_s:.2f} s from sysid {ids} after {waited_s:.0f} s"
        )


class Sim:
    """The MAVLink layer: a FleetCore, one Vehicle (two sockets) per aircraft, and the clock."""

    def __init__(self, config: SimConfig) -> None:
        self.config = cfg = config
        sc = cfg.scenario
        self.scenario = sc
        encoding = PROFILES[cfg.autopilot].encoding
        self.core = core = FleetCore(sc, gains=cfg.gains, loss=cfg.loss,
                                     latency_ms=cfg.latency_ms, seed=cfg.seed,
                                     rules=AUTOPILOT_RULES[cfg.autopilot])
        self.sysids = core.sysids
        self.n = core.n
        self.duration_us = round((cfg.duration_s or sc.duration_s) * 1e6)
        self.lockstep = cfg.clock_mode == "lockstep"
        self.clock = Clock(cfg.clock_mode, cfg.speedup, sleep=self._serve_for)
        self._stop: Callable[[], bool] = lambda: False
        # epoll where there is one: select() cannot watch descriptors above 1024 (two per
        # aircraft, so about 500 aircraft)
        self.selector = selectors.DefaultSelector()
        ctx = VehicleContext(
            core=core,
            home=sc.home,
            # every vehicle starts with the scenario's route: a follower's agent can read the
            # formation's route from its own vehicle, as from an autopilot loaded before flight
            route=Route.from_scenario(sc),
            signing_key=cfg.signing_key,
            link_faults=cfg.link_faults,
            seed=sc.seed if cfg.seed is None else cfg.seed,
            encoding=encoding,
        )
        self.vehicles: list[Vehicle] = []
        # lockstep: a tick's GCS-link datagrams wait until the agents have answered it
        # (fdm/vehicle.py HeldDatagrams): the agents' compute, not the GCS's, goes first
        self.gcs_held = HeldDatagrams() if self.lockstep else None
        # every link's streams framed at once (rows 2k, 2k + 1: aircraft k's GCS, agent link)
        self.outbox = Outbox(self.sysids, VEHICLE_COMPID)
        try:
            for k, sysid in enumerate(self.sysids):
                gcs = Link("gcs", self._socket(), cfg.gcs, sysid, self.lockstep,
                           self.outbox.schedule_rows(2 * k), self.outbox.seq_slot(2 * k))
                gcs.held = self.gcs_held
                agent_dest = (cfg.agent_host, cfg.agent_base_port + sysid - 1)
                agent = Link("agent", self._socket(), agent_dest, sysid, self.lockstep,
                             self.outbox.schedule_rows(2 * k + 1),
                             self.outbox.seq_slot(2 * k + 1))
                v = Vehicle(k, sysid, gcs, agent, ctx)
                self.vehicles.append(v)
                for link in (gcs, agent):
                    self.selector.register(link.sock, selectors.EVENT_READ, (v, link))
        except OSError:
            self.close()
            raise
        self.ticks = 0
        # False: every vehicle packs its own frames through pymavlink (the reference the
        # fleet path is tested against, byte for byte)
        self.fleet_frames = True
        # False: every vehicle parses and applies its own datagrams one by one (the reference
        # the fleet's receive path, fdm/inbox.py, is tested against)
        self.fleet_inbox = True
        self.inbox = Inbox(self.vehicles)
        self.links = [link for v in self.vehicles for link in v.links]  # outbox row order
        self._agent_rows = 2 * np.arange(self.n, dtype=np.int64) + 1
        self._sysid_array = np.asarray(self.sysids, dtype=np.int64)
        # vehicle index by sysid (-1: none), for the radio's index arrays
        self._index_of_sysid = np.full(max(256, max(self.sysids, default=0) + 1), -1,
                                       dtype=np.int64)
        self._index_of_sysid[self._sysid_array] = np.arange(self.n)
        # the framing and relay kernels from numba's cache now, not in a first tick
        wire.load_kernels()
        radio_kernels()

    def _socket(self) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            s.bind((self.config.bind_host, 0))
        except OSError:
            s.close()
            raise
        return s

    @property
    def airframe(self) -> Airframe:
        return self.core.airframe

    # ----- telemetry ----------------------------------------------------------------------
    def _messages(self, msgid: int, aircraft: IntArray) -> list[tm.Message | None]:
        tel = self.core.telemetry
        return [self.vehicles[k].stream_message(msgid, tel) for k in aircraft.tolist()]

    def _send_streams(self, t_us: int, tel: tm.FleetTelemetry) -> None:
        """Every vehicle's send_due, with the streams of all links framed at once."""
        if not self.fleet_frames or any(v.needs_announcement() for v in self.vehicles):
            # a PARAM_SET: PARAM_VALUEs go first on every link (rare): the per-vehicle path
            for v in self.vehicles:
                v.send_due(t_us, tel)
                v.gcs.flush()  # the GCS stream (the tlog) keeps vehicle order
            return
        frames = self.outbox.streams(t_us, tel, self._messages)
        for k, v in enumerate(self.vehicles):
            v.gcs.send_frames(*frames.row(2 * k))
            v.agent.send_frames(*frames.row(2 * k + 1))
            v.send_protocol()
            v.gcs.flush()  # the GCS stream (the tlog) keeps vehicle order

    def _send_tick(self) -> None:
        core = self.core
        t_us = core.t_us
        tel = core.snapshot()
        self._send_streams(t_us, tel)
        intruders = core.intruders_due()
        if intruders is not None:
            v0 = self.vehicles[0]
            v0.send_adsb([tm.build_adsb(intruders, k) for k in range(len(intruders.icao))])
            v0.gcs.flush()
        if self.config.radio:
            if core.radio.plain and self.fleet_frames:
                self._relay(tel)
            else:
                for to_sysid, packet in core.relay(packets_from_telemetry(self.sysids, tel)):
                    k = core.index_of.get(to_sysid)
                    if k is not None:
                        self.vehicles[k].agent.send_raw(packet)
        if self.lockstep and self.fleet_frames:
            self._send_markers(tel)  # last: the agent answers the tick once it has read it
        for v in self.vehicles:
            if self.lockstep and not self.fleet_frames:
                v.send_marker(tel)
            v.agent.flush()

    def _relay(self, tel: tm.FleetTelemetry) -> None:
        """core.relay of packets_from_telemetry, the radio's deliveries as index arrays: each
        agent link gets its sources' frames (already built, once per tick) in one datagram."""
        radio = self.core.radio
        radio.submit_batch(self.core.t_s, self._sysid_array, relay_frames(self._sysid_array, tel))
        batches = radio.due_batches(self.core.t_s)
        if not batches:
            return
        got = deliveries_by_destination(batches, self._index_of_sysid, self.n)
        first, byte_at = got.first, got.byte_at
        for k in np.flatnonzero(np.diff(first)).tolist():
            self.vehicles[k].agent.send_frames(got.data[byte_at[k]:byte_at[k + 1]],
                                               got.lengths[first[k]:first[k + 1]])

    def _send_markers(self, tel: tm.FleetTelemetry) -> None:
        """Every vehicle's send_marker at once: SYSTEM_TIME on each agent link."""
        kind = outbox_kind(M.MAVLINK_MSG_ID_SYSTEM_TIME)
        payloads = kind.payloads(self.n)
        payloads["time_unix_usec"] = tel.time_usec
        payloads["time_boot_ms"] = tel.time_boot_ms
        rows = self._agent_rows
        frames = self.outbox.frames_of(M.MAVLINK_MSG_ID_SYSTEM_TIME, payloads, rows)
        for k, v in enumerate(self.vehicles):
            v.agent.send_frames(*frames.row(2 * k + 1))

    # ----- waiting ------------------------------------------------------------------------
    def serve(self, timeout_s: float) -> None:
        """Handle whatever arrives within timeout_s (0: only what is already waiting)."""
        ready = [key.data for key, _ in self.selector.select(max(0.0, timeout_s))]
        if self.fleet_inbox:
            self.inbox.receive(ready)
            return
        for v, link in ready:
            v.poll(link)

    def _serve_for(self, duration_s: float) -> None:
        """Clock's sleep: serve sockets until the wall deadline instead of sleeping blind."""
        deadline = time.monotonic() + duration_s
        while not self._stop():
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                return
            self.serve(min(remaining, 0.2))

    def _wait_lockstep(self) -> None:
        t_ms = self.core.time_boot_ms
        start = last_marker = time.monotonic()
        while not self._stop():
            self.serve(0.0)
            silent = self.core.silent(t_ms)
            if silent.size == 0:
                return
            now = time.monotonic()
            if now - start > self.config.lockstep_timeout_s:
                raise LockstepTimeoutError(
                    [self.sysids[k] for k in silent], self.core.t_s, now - start
                )
            if now - last_marker >= MARKER_RESEND_S:
                last_marker = now
                waiting = set(silent.tolist())
                for k, v in enumerate(self.vehicles):
                    if k in waiting:
                        v.send_marker(self.core.telemetry)
                    else:
                        # the agents that answered hear their vehicle alive (HEARTBEAT), so
                        # while one agent hangs the others' watchdogs stay quiet and the
                        # timeout names the silent one alone
                        v.send_heartbeat()
                    v.agent.flush()
            self.serve(min(0.05, MARKER_RESEND_S))

    # ----- main loop ----------------------------------------------------------------------
    def run(self, stop: Callable[[], bool] = lambda: False) -> SimResult:
        self._stop = stop
        wall0 = time.monotonic()
        self.clock.restart()
        try:
            while self.clock.sim_time_us < self.duration_us and not stop():
                self._send_tick()
                if self.gcs_held is not None:
                    self._wait_lockstep()
                    self.gcs_held.release()
                else:
                    self.clock.sleep_until_next(CONTROL_PERIOD_S)
                    self.serve(0.0)  # behind schedule the clock does not sleep: read input
                if stop():
                    break
                for v in self.vehicles:
                    v.release_uplink()
                self.core.step()
                self.clock.advance(CONTROL_PERIOD_S)
                self.ticks += 1
        finally:
            if self.gcs_held is not None:
                self.gcs_held.release()  # a stopped run's last tick still reaches the GCS
        return SimResult(self.clock.sim_time_s, self.ticks, time.monotonic() - wall0, stop())

    def close(self) -> None:
        for v in self.vehicles:
            for link in v.links:
                with contextlib.suppress(KeyError, ValueError):
                    self.selector.unregister(link.sock)
                link.sock.close()
        self.selector.close()
