"""The batch engine: the fleet's engine core and every agent's controller in one process.

One concern: stepping fdm/core.py's FleetCore and agent/controller.py's AgentControllers
together with no socket, feeding each controller exactly what its MAVLink link would decode
in a lockstep flight, in the same order. It is the one place that wires fdm and agent
in-process; neither imports it.

What a lockstep MAVLink flight gives an agent, reproduced here (fdm/sim.py, fdm/vehicle.py,
agent/process.py):
- tick 0: the vehicle's default streams, then the agent's start-up (mission REQUEST_LIST,
  PARAM_REQUEST_READ, SET_MESSAGE_INTERVAL of GLOBAL_POSITION_INT, ATTITUDE and VFR_HUD to
  the control rate and of the streams it never reads to off, DO_SET_MODE GUIDED), then its
  first setpoint;
- every tick: the agent link's due streams in the vehicle's order (HEARTBEAT: armed and
  custom_mode; GLOBAL_POSITION_INT in integer units, decoded as the agent decodes it;
  ATTITUDE and VFR_HUD as float32, their wire type), then the radio's deliveries (fdm/radio.py
  itself, so its seeded loss and latency draws are the MAVLink flight's), then the tick: the
  controller's mission step, engage requests, setpoint (float32 on the wire) and, for the
  leader, MISSION_SET_CURRENT;
- the GCS link's streams built by fdm.telemetry's builders and packed by per-vehicle
  encoders, so the datagrams handed to ``gcs_sink`` are the bytes the fdm sends to
  ``fsitl run``'s recorder.
The leader's mission download goes through fdm/mission.py's MissionServer as packed MAVLink
(its items carry float32 fields); followers' downloads are skipped: a follower never flies
nor reports its mission, and the server keeps no download state, so they change nothing.

Profiles: it flies the fsitl and generic vehicles (BATCH_PROFILES). px4 and ardupilot
(position setpoints, refused or ignored velocities, guided-slew commands: fdm/vehicle.py's
and fdm/core.py's) are refused with one line rather than flown as something they are not.

Interface:
    BatchConfig(scenario, method="improved", output="velocity", duration_s=None)
    BATCH_PROFILES; batch_refusal(autopilot) -> str | None   # BatchFlight raises ValueError
    BatchFlight(cfg, gcs_sink=None, positions=None)   .core, .controllers
        .run(stop=lambda: False) -> BatchResult
        # gcs_sink(datagram) per vehicle per tick (sysids <= 255: MAVLink); positions.add(...)
        # with the fleet's GLOBAL_POSITION_INT fields whenever the GCS stream carries them
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Final, Protocol

import numpy as np
import numpy.typing as npt
from pymavlink.dialects.v20 import common as mavlink2

from agent.controller import AgentController
from agent.link import euler_to_quaternion
from agent.methods import get_method
from agent.process import STREAMS, UNUSED_STREAMS, position_ints_to_ned
from agent.topology import topology_for
from fdm import telemetry as tm
from fdm.core import AUTOPILOT_RULES, FleetCore
from fdm.mission import MissionServer
from fdm.streams import STREAM_IDS, StreamSchedule
from scenarios import Scenario
from scenarios.autopilots import DEFAULT_PROFILE as DEFAULT_AUTOPILOT
from scenarios.autopilots import PROFILES
from scenarios.links import AGENT_COMPID, CONTROL_PERIOD_S, MODE_GUIDED, VEHICLE_COMPID
from scenarios.route import Route
from scenarios.schema import MAVLINK_MAX_SYSID

M = mavlink2
FloatArray = npt.NDArray[np.float64]
GcsSink = Callable[[bytes], None]


class PositionSink(Protocol):
    def add(self, time_boot_ms: int, lat_e7: npt.NDArray[np.int64],
            lon_e7: npt.NDArray[np.int64], alt_mm: npt.NDArray[np.int64],
            vel_cms: npt.NDArray[np.int64]) -> None: ...


_GPI = M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
_ATT = M.MAVLINK_MSG_ID_ATTITUDE
_HUD = M.MAVLINK_MSG_ID_VFR_HUD
_HB = M.MAVLINK_MSG_ID_HEARTBEAT
_MC = M.MAVLINK_MSG_ID_MISSION_CURRENT
_SYSTEM_TIME = M.MAVLINK_MSG_ID_SYSTEM_TIME


@dataclass(frozen=True)
class BatchConfig:
    scenario: Scenario  # the scenario the method flies (scenarios.variants.scenario_for_rule)
    method: str = "improved"
    output: str = "velocity"  # velocity | attitude
    duration_s: float | None = None  # None: the scenario's
    autopilot: str = DEFAULT_AUTOPILOT  # the vehicles' convention, as fdm --autopilot
    threads: int = 1  # the physics' (fdm.loops InnerLoops.threads): >1 owning the cores


@dataclass(frozen=True)
class BatchResult:
    sim_time_s: float
    ticks: int
    wall_s: float
    stopped: bool


def _f32(x: npt.ArrayLike) -> FloatArray:
    """Values as a float32 MAVLink field carries them."""
    return np.asarray(x, dtype=np.float32).astype(np.float64)


class _Wire:
    """Packs a message as one side of a link and parses it as the other (rare messages:
    the leader's mission protocol), so field types and headers are the wire's."""

    def __init__(self, sysid: int, compid: int) -> None:
        self.tx = M.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.rx = M.MAVLink(None)

    def carry(self, msg: Any) -> Any:
        buf = bytes(msg.pack(self.tx))
        self.tx.seq = (self.tx.seq + 1) % 256
        return self.rx.parse_char(bytearray(buf))


class _GcsLinks:
    """Every vehicle's GCS link: one encoder each (own sequence), one fleet-wide schedule
    (no GCS in a batch run changes a rate), datagrams to the sink in vehicle order."""

    def __init__(self, sysids: Sequence[int], sink: GcsSink) -> None:
        self.encoders = [M.MAVLink(None, srcSystem=s, srcComponent=VEHICLE_COMPID)
                         for s in sysids]
        self.schedule = StreamSchedule()
        self.sink = sink

    def pack(self, k: int, msg: Any) -> bytes:
        enc = self.encoders[k]
        buf = bytes(msg.pack(enc))
        enc.seq = (enc.seq + 1) % 256
        return buf


# the profiles whose vehicle the batch engine's agents fly as the fdm does (velocity setpoints
# taken column-wise); px4 and ardupilot are the MAVLink engine's (their setpoints, position
# targets and guided-slew commands go through fdm/vehicle.py only)
BATCH_PROFILES: Final = ("fsitl", "generic")


def batch_refusal(autopilot: str) -> str | None:
    """The one line a batch flight of this profile is refused with; None: it flies."""
    if autopilot in BATCH_PROFILES:
        return None
    return (f"--autopilot {autopilot}: the batch engine flies the "
            f"{' and '.join(BATCH_PROFILES)} profiles; use --engine mavlink")


class BatchFlight:
    """A lockstep flight of fleet and agents, in process (module doc)."""

    def __init__(self, cfg: BatchConfig, gcs_sink: GcsSink | None = None,
                 positions: PositionSink | None = None) -> None:
        """``gcs_sink``: the GCS link's datagrams (needs sysids <= 255); ``positions``: the
        GCS link's GLOBAL_POSITION_INT fields of the whole fleet each time it is due."""
        sc = self.scenario = cfg.scenario
        self.cfg = cfg
        refusal = batch_refusal(cfg.autopilot)
        if refusal is not None:
            raise ValueError(refusal)
        self.encoding = PROFILES[cfg.autopilot].encoding
        self.core = core = FleetCore(sc, rules=AUTOPILOT_RULES[cfg.autopilot])
        core.loops.use_threads(cfg.threads)
        self.sysids = core.sysids
        self._sysid_array = np.asarray(self.sysids, dtype=np.int64)
        self.duration_us = round((cfg.duration_s or sc.duration_s) * 1e6)
        topology = topology_for(sc, get_method(cfg.method))
        self.controllers = [AgentController(sc, s, cfg.method, cfg.output, topology)
                            for s in self.sysids]
        self.leader = core.index_of[sc.leader_id]
        route = Route.from_scenario(sc)
        # followers' servers never change (no download state, no progress): one serves all
        self._server_of_followers: MissionServer[None] = MissionServer(
            0, sc.home, route, self._no_event)
        self.leader_server: MissionServer[None] = MissionServer(
            sc.leader_id, sc.home, route, lambda sev, text: core.event(self.leader, sev, text))
        # a leader beyond MAVLink's sysids has no mission protocol to speak (nor a tlog for
        # its MISSION_CURRENT): it flies the scenario's route, as a leader does until then
        self._leader_mission = sc.leader_id <= MAVLINK_MAX_SYSID
        self._to_vehicle = _Wire(min(sc.leader_id, MAVLINK_MAX_SYSID), AGENT_COMPID)
        self._to_agent = _Wire(min(sc.leader_id, MAVLINK_MAX_SYSID), VEHICLE_COMPID)
        self.agent_schedule = StreamSchedule()
        # lockstep: the tick marker carries SYSTEM_TIME on the agent link (fdm/vehicle.py)
        self.agent_schedule.set_interval(_SYSTEM_TIME, -1, 0)
        self.gcs = _GcsLinks(self.sysids, gcs_sink) if gcs_sink is not None else None
        self.gcs_schedule = self.gcs.schedule if self.gcs is not None else StreamSchedule()
        self.positions = positions
        self.ticks = 0

    @staticmethod
    def _no_event(_severity: int, _text: str) -> None:
        return None

    def _server(self, k: int) -> MissionServer[None]:
        return self.leader_server if k == self.leader else self._server_of_followers

    # ----- the leader's mission protocol ----------------------------------------------
    def _to_leader_vehicle(self, msgs: Sequence[Any]) -> None:
        if not self._leader_mission:
            return
        client = self.controllers[self.leader].mission
        for msg in msgs:
            wired = self._to_vehicle.carry(msg)
            for reply in self.leader_server.handle(wired, None, self.core.t_s):
                client.handle(self._to_agent.carry(reply))

    # ----- one tick ---------------------------------------------------------------------
    def _send_tick(self) -> None:
        """What sim._send_tick sends, as the controllers' inputs and the GCS datagrams."""
        core = self.core
        t_us = core.t_us
        tel = core.snapshot()
        t_ms = tel.time_boot_ms & 0xFFFFFFFF
        raw = np.empty((core.n, 6))  # GLOBAL_POSITION_INT's integers, as the agent has them
        raw[:, 0], raw[:, 1], raw[:, 2], raw[:, 3:] = (tel.lat_e7, tel.lon_e7, tel.alt_msl_mm,
                                                       tel.vel_cms)
        pos, vel = position_ints_to_ned(raw, self.scenario.home)
        agent_due = [STREAM_IDS[k] for k in self.agent_schedule.due(t_us)]
        gcs_due = [STREAM_IDS[k] for k in self.gcs_schedule.due(t_us)]
        if self.positions is not None and _GPI in gcs_due:
            self.positions.add(t_ms, tel.lat_e7, tel.lon_e7, tel.alt_msl_mm, tel.vel_cms)
        c = core.control
        # the due fields as Python numbers once (what each message's decode gives)
        if _HB in agent_due:
            armed, mode = c.armed.tolist(), c.mode.tolist()
        if _ATT in agent_due:
            roll, pitch, yaw = (_f32(tel.roll_rad).tolist(), _f32(tel.pitch_rad).tolist(),
                                _f32(tel.yaw_rad).tolist())
        if _HUD in agent_due:
            airspeed, throttle_pct = _f32(tel.airspeed_mps).tolist(), tel.throttle_pct.tolist()
        for k, ctl in enumerate(self.controllers):
            if self.gcs is not None:
                self._send_gcs(k, gcs_due, tel)
            for msgid in agent_due:
                if msgid == _HB:
                    # the heartbeat's mode, decoded: the core's own (FAILSAFE included)
                    ctl.own_status(armed[k], mode[k], self.encoding.mav_autopilot)
                elif msgid == _GPI:
                    ctl.own_position(t_ms, pos[k], vel[k])
                elif msgid == _ATT:
                    ctl.own_attitude(t_ms, roll[k], pitch[k], yaw[k])
                elif msgid == _HUD:
                    ctl.own_hud(airspeed[k], throttle_pct[k] / 100.0)
                elif msgid == _MC and k == self.leader and self._leader_mission:
                    ctl.mission.handle(self._to_agent.carry(self.leader_server.mission_current()))
            core.events[k].clear()  # sent on both links (GCS above); the agent ignores them
        intruders = core.intruders_due()
        if intruders is not None and self.gcs is not None:
            self.gcs.sink(b"".join(self.gcs.pack(0, tm.build_adsb(intruders, j))
                                   for j in range(len(intruders.icao))))
        t_s = t_ms * 1e-3
        radio = core.radio
        if radio.plain:
            # core.relay's draws and deliveries, the tick's states submitted as one payload
            radio.submit_batch(core.t_s, self._sysid_array, (t_s, pos, vel))
            index_of = core.index_of
            for b in radio.due_batches(core.t_s):
                sent_s, pos_b, vel_b = b.payload
                for to_sysid, src in zip(b.to_sysid.tolist(), b.from_sysid.tolist(),
                                         strict=True):
                    dest, k = index_of.get(to_sysid), index_of[src]
                    if dest is not None:
                        self.controllers[dest].neighbour(src, sent_s, pos_b[k], vel_b[k])
            return
        payloads = {s: (s, t_s, pos[k], vel[k]) for k, s in enumerate(self.sysids)}
        for to_sysid, (src, sent_s, p, v) in core.relay(payloads):
            dest = core.index_of.get(to_sysid)
            if dest is not None:
                self.controllers[dest].neighbour(src, sent_s, p, v)

    def _send_gcs(self, k: int, due: Sequence[int], tel: tm.FleetTelemetry) -> None:
        gcs = self.gcs
        assert gcs is not None
        core = self.core
        c = core.control
        status = tm.VehicleStatus(self.sysids[k], int(c.mode[k]), bool(c.armed[k]),
                                  int(c.foreign_count[k]), int(c.parse_errors[k]),
                                  int(c.rejected_setpoints[k]), 0,
                                  encoding=self.encoding)
        frames: list[bytes] = []
        for msgid in due:
            msg = (self._server(k).mission_current() if msgid == _MC
                   else tm.build(msgid, tel, k, status))
            if msg is not None:
                frames.append(gcs.pack(k, msg))
        for severity, text in core.events[k]:
            frames.append(gcs.pack(k, M.MAVLink_statustext_message(severity, text.encode(), 0, 0)))
        if frames:
            gcs.sink(b"".join(frames))

    def _engage(self, k: int, guided: bool = True) -> None:
        arm, wanted = self.controllers[k].engage_needed()
        if arm:
            self.core.set_armed(k, True)
        if guided and wanted:
            self.core.request_mode(k, MODE_GUIDED)

    def _start(self) -> None:
        """Tick 0's start-up of every agent, before its first setpoint (module doc)."""
        core = self.core
        self._to_leader_vehicle(self.controllers[self.leader].mission_step(0.0))
        for msgid in STREAMS:
            self.agent_schedule.set_interval(msgid, CONTROL_PERIOD_S * 1e6, core.t_us)
        for msgid in UNUSED_STREAMS:
            self.agent_schedule.set_interval(msgid, -1, core.t_us)
        for k, ctl in enumerate(self.controllers):
            for name in ctl.needed_params():
                found = core.params.index_of(name)
                assert found is not None, name
                ctl.set_param(name, float(np.float32(core.params.get(k, found))))
            self._engage(k)
            if not ctl.ready():
                raise ValueError(f"agent {self.sysids[k]}: the vehicle's limits are unusable")

    def _answer(self, time_boot_ms: int) -> None:
        """Every agent's tick: mission step, engage, setpoint, progress (agent/process.py).
        The velocity setpoints are flown together by one FleetCore.set_velocities, as the
        MAVLink fdm flies a read's (fdm/inbox.py): each aircraft's rows are its own, so only
        a mode or arming request waits for them (the ones before it flown first)."""
        core = self.core
        t_s = time_boot_ms * 1e-3
        velocity = self.cfg.output == "velocity"
        rows: list[int] = []
        setpoints: list[tuple[float, ...]] = []

        def fly_setpoints() -> None:
            if rows:  # float32 on the wire
                core.set_velocities(_f32(setpoints), np.array(rows, dtype=np.int64))
                rows.clear()
                setpoints.clear()

        for k, ctl in enumerate(self.controllers):
            if k == self.leader:
                self._to_leader_vehicle(ctl.mission_step(t_s))
            before, after = ctl.request_order()  # as agent/process.py orders them
            if any(ctl.engage_needed()):
                fly_setpoints()
                self._engage(k, guided=before)
            values = ctl.compute(t_s)
            progress = ctl.progress_message()
            if progress is not None:
                self._to_leader_vehicle([progress])
            if velocity:
                rows.append(k)
                setpoints.append(values[:3])
            else:
                q = _f32(euler_to_quaternion(values[0], values[1], values[2]))
                core.set_attitude(k, tuple(float(x) for x in q), float(np.float32(values[3])))
            if after and ctl.engage_needed()[1]:
                fly_setpoints()
                core.request_mode(k, MODE_GUIDED)
        fly_setpoints()

    def run(self, stop: Callable[[], bool] = lambda: False) -> BatchResult:
        wall0 = time.monotonic()
        while self.core.t_us < self.duration_us and not stop():
            self._send_tick()
            if self.ticks == 0:
                self._start()
            self._answer(self.core.time_boot_ms)
            self.core.step()
            self.ticks += 1
        return BatchResult(self.core.t_s, self.ticks, time.monotonic() - wall0, stop())
