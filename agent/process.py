"""The formation agent process: vehicle state in, a setpoint per control period out.

One agent flies one vehicle (sysid S) over its MAVLink link (``AgentLink``). Each control
period (20 Hz of the vehicle's simulation time, or one lockstep tick marker) it
1. takes its own state and the fresh states of the neighbours it hears (older than
   ``radio.neighbour_timeout_s`` are dropped),
2. asks the selected method for the field correction and guidance for the navigation
   velocity, turns the sum into V / heading / pitch saturated to the vehicle's limits, and
3. sends SET_POSITION_TARGET_LOCAL_NED (velocity) or SET_ATTITUDE_TARGET (attitude + thrust).

Mission: every agent reads its vehicle's mission (``agent.mission_client``, downloaded at
start and again whenever the vehicle's MISSION_CURRENT mission_id changes, e.g. a GCS upload),
as an offboard companion does. It never waits for it: until a download completes the leader
flies the scenario's route, which is also what every fdm vehicle starts with. The leader flies
a downloaded mission only if it differs from the route flown by more than the items'
quantization (``same_mission``; so the initial download of an untouched vehicle leaves the
tracker alone and the flight is identical to not reading it); a new one is flown from its
first leg. An unusable or cleared mission leaves the route flown as it is. The leader reports
its progress with MISSION_SET_CURRENT: the seq of the item its active leg flies to (the
LOITER_UNLIM once loitering), sent when that changes, so MISSION_CURRENT shows what it flies;
before a download, or while the vehicle holds a mission other than the one flown, it reports
nothing. Followers download too but do not fly it: they keep their place about the leader,
and a follower's own mission would only steer it away from the formation.
The client runs inside the control tick, before the setpoint (not in housekeeping): in
lockstep the vehicle then reads every request before the setpoint that lets the tick advance
and replies before the next tick, so each round trip takes exactly one tick and a download
completes on the same tick in every run (MISSION_SET_CURRENT likewise, which keeps the GCS
link's MISSION_CURRENT stream, and so the tlog, deterministic).

All timing is simulation time from the vehicle's messages; only the heartbeat watchdog
uses the wall clock (a vanished vehicle stops sending simulation time).

One process may carry many agents (``run_agents``): one selector (epoll) over all their links,
each agent independent (own link, state and setpoints), so the bytes each vehicle receives
are the same as with one process per agent. What one loop pass reads on all its links is
decoded together (agent.link.receive: the GLOBAL_POSITION_INTs and the own streams
column-wise, the rest by pymavlink, each link's messages in arrival order, as drain gives
them), and the positions of every GLOBAL_POSITION_INT of the pass go through one vectorized
frame conversion (``PassStates``); a decoded row reaches the agent as ``Agent.position``,
what ``handle`` does with a GLOBAL_POSITION_INT message, an own stream's row as
``Agent.stream``, what ``handle`` does with the message. The host's agents' neighbour
tables are one set of columns (agent.neighbours.HostNeighbours): a run of neighbours'
rows is queued (``Agent.neighbour_rows``) and the pass's rows are written for all agents
at once before anything reads a table (a tick's compute, the gate, the pass's end). What an agent
sends in one pass leaves as one datagram at the end of the pass (``AgentLink.flush``).
The followers' setpoints of a pass are computed together (``TickBatch``, agent/vector.py)
where the method and guidance allow, and framed together (``agent.link.Setpoints``: one
column-wise framing, each frame in its place in its link's queue); each link's bytes are
those of one agent at a time.

With the MQTT radio (``agent.mqtt_radio``, ``run_agents(..., radio=...)``) neighbour states
come from beside the links instead of from them, and in lockstep a ``TickGate`` holds each
tick until the neighbours' states of that tick are in (or their timeout has passed).
"""

from __future__ import annotations

import math
import selectors
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from types import FrameType
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink

from agent import vector
from agent.controller import (  # noqa: F401 - re-exported: the names' home before the split
    ATTITUDE_PARAMS,
    LIMIT_PARAMS,
    ROUTE_MATCH_M,
    SPEED_MATCH_MPS,
    AgentController,
    OwnView,
    same_mission,
)
from agent.limits import GRAVITY_MPS2, Limits
from agent.link import AgentLink, Received, Setpoints, StreamRow, receive
from agent.methods import get_method
from agent.mission_client import MissionUpdate
from agent.neighbours import (
    LOCKSTEP_AHEAD_S,
    REALTIME_AHEAD_S,
    HostNeighbours,
    NeighbourTable,
)
from agent.slew import SlewCommands
from agent.summary import summary_line
from agent.topology import Topology, topology_for
from agent.vector import VectorAgents
from scenarios import Scenario
from scenarios.autopilots import (
    AUTO_OUTPUT,
    FSITL_PARAMS,
    VEL_SP_PARAM,
    Profile,
    identify,
)
from scenarios.frames import HomeLike, geodetic_to_ned
from scenarios.links import CONTROL_PERIOD_S, MODE_GUIDED, VEHICLE_COMPID
from scenarios.modes import MAV_AUTOPILOT_PX4, decode_heartbeat, mode_name
from scenarios.mqtt_auth import checks_off

# Streams the agent needs at the control rate, requested like any offboard program does.
STREAMS = (
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    mavlink.MAVLINK_MSG_ID_ATTITUDE,
    mavlink.MAVLINK_MSG_ID_VFR_HUD,
)
# ... and the streams it never reads, switched off (interval -1), as an offboard program asks
# for what it uses only: an autopilot's link then carries (and the agent decodes) a fifth less
UNUSED_STREAMS = (
    mavlink.MAVLINK_MSG_ID_SYS_STATUS,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT,
    mavlink.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT,
    mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW,
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS,
)
RETRY_WALL_S = 0.5
# A PX4 heartbeat is fsitl's permissive vehicle only if it answers FSITL_VEL_SP (a real PX4
# has no such parameter and does not answer): given up on after this long (wall s)
VEL_SP_WAIT_S = 3.0
# what the agent waits for is said once it has waited this long (wall s): not at every start
SAY_WAITING_AFTER_S = 2.0


@dataclass
class AgentConfig:
    scenario: Scenario
    sysid: int
    method: str = "improved"
    output: str = AUTO_OUTPUT  # auto: what the vehicle's profile accepts (scenarios.autopilots)
    lockstep: bool = False
    listen_host: str = "127.0.0.1"
    port: int = 14540
    heartbeat_timeout_s: float = 2.5  # a lost vehicle is reported within 3 s
    signing_key: bytes | None = None  # sign everything sent (MAVLink 2 signing)


# GLOBAL_POSITION_INT integer units -> degrees, degrees, metres; velocity cm/s -> m/s.
_GPI_LLA_SCALE = np.array([1e-7, 1e-7, 1e-3])
_GPI_VEL_SCALE = 0.01
StateNed = tuple[NDArray[np.float64], NDArray[np.float64]]


def position_ints_to_ned(raw: NDArray[np.float64], home: HomeLike) -> StateNed:
    """NED positions and velocities (n, 3) from GLOBAL_POSITION_INT's integer fields as
    float64 rows (lat e7, lon e7, alt mm, vx, vy, vz cm/s): what an agent decodes."""
    pos = geodetic_to_ned(raw[:, :3] * _GPI_LLA_SCALE, home)
    return pos, raw[:, 3:] * _GPI_VEL_SCALE


def global_positions_to_ned(msgs: Sequence[PositionFields], home: HomeLike) -> tuple[
        NDArray[np.float64], NDArray[np.float64]]:
    """NED positions and velocities (n, 3) of GLOBAL_POSITION_INT messages, in one conversion.

    pymap3d costs ~70 us a call whatever the size, so a host converts a whole batch at once;
    element by element the result is bit-identical to converting one message at a time.
    """
    raw = np.array([(m.lat, m.lon, m.alt, m.vx, m.vy, m.vz) for m in msgs],
                   dtype=np.float64).reshape(-1, 6)
    return position_ints_to_ned(raw, home)


def _global_position_to_ned(scenario: Scenario, msg: PositionFields) -> StateNed:
    pos, vel = global_positions_to_ned([msg], scenario.home)
    return pos[0], vel[0]


class PositionFields(Protocol):
    """A GLOBAL_POSITION_INT's fields (pymavlink's message, agent.link.GlobalPosition)."""

    @property
    def time_boot_ms(self) -> int: ...
    @property
    def lat(self) -> int: ...
    @property
    def lon(self) -> int: ...
    @property
    def alt(self) -> int: ...
    @property
    def vx(self) -> int: ...
    @property
    def vy(self) -> int: ...
    @property
    def vz(self) -> int: ...


class TickGate(Protocol):
    """Whether a lockstep tick may be answered yet (agent.mqtt_radio.LockstepGate)."""

    def ready(self, tick_ms: int, held_ms: dict[int, int], now_wall: float) -> bool: ...

    def heard(self, sysid: int) -> None: ...

    def deadline_wall(self) -> float: ...


class HostRadio(Protocol):
    """A radio beside the links (agent.mqtt_radio.MqttRadio), driven by ``run_agents``."""

    def fileno(self) -> int: ...

    def deliver(self, agents: Sequence[Agent]) -> None: ...

    def after_pass(self, agents: Sequence[Agent]) -> None: ...

    def timeout_s(self, agents: Sequence[Agent]) -> float: ...


class Agent:
    """The MAVLink link around one drone's AgentController (agent/controller.py): decodes the
    vehicle's messages into the controller's inputs, sends its requests and setpoints, and
    keeps the link's own state (lockstep markers, retries, watchdog)."""

    def __init__(self, cfg: AgentConfig, topology: Topology | None = None) -> None:
        """``topology``: the method's rows for this scenario, when a host shares one."""
        self.cfg = cfg
        self.scenario = cfg.scenario
        # the output is settled once the vehicle's profile is known (``_identify``)
        provisional = "velocity" if cfg.output == AUTO_OUTPUT else cfg.output
        self.ctl = AgentController(cfg.scenario, cfg.sysid, cfg.method, provisional, topology)
        self.profile: Profile | None = None
        self.raw_params: dict[str, float] = {}  # as the vehicle names them
        self._params_new = False  # raw_params changed since the controller was handed them
        self._vel_sp_asked_wall: float | None = None
        self._waiting_since_wall: float | None = None
        self._said_waiting: str | None = None
        self.refused: str | None = None  # the output this vehicle does not fly: exit 2
        self.slew: SlewCommands | None = None
        self._guided_seen = False
        self._mode_name = "?"  # the vehicle's mode by its autopilot's name (waiting_for)
        self.link = AgentLink(cfg.sysid, cfg.listen_host, cfg.port, cfg.signing_key)
        if not checks_off():  # (CHECKS_OFF_ENV: a test's control run only)
            self.ctl.neighbours.max_ahead_s = LOCKSTEP_AHEAD_S if cfg.lockstep \
                else REALTIME_AHEAD_S
        # Radio beside the link (agent.mqtt_radio.attach): neighbours' states come from it,
        # not from the link; in lockstep the gate holds a tick until they are in.
        self.external_radio = False
        self.gate: TickGate | None = None
        self._own_gpi: Callable[[], PositionFields] | None = None  # built when read
        self.own_gpi_fresh = False  # a new own GLOBAL_POSITION_INT since the radio last looked
        self.next_due_s = 0.0
        self.last_answered_ms = -1
        self.pending_marker_ms: int | None = None  # a tick marker seen before we were ready
        self.last_setpoint: tuple[int, tuple[float, ...]] | None = None
        self._last_retry_wall = -math.inf
        self._last_own_heartbeat_s = -math.inf
        self._streams_requested = False
        self._was_guided = False  # seen GUIDED once: a later HOLD is a pilot's (see _wants_guided)
        self.stop_reason: str | None = None
        self.bad_input = 0  # messages that raised in handle() (run_agents drops them)
        # a host's TickBatch computes its followers' setpoints together (see run_agents);
        # a tick begun but waiting for it is deferred (time_boot_ms, GUIDED-after flag)
        self.batch: TickBatch | None = None
        self.deferred: tuple[int, bool] | None = None

    @property
    def own_gpi(self) -> PositionFields | None:
        """The latest own GLOBAL_POSITION_INT's fields (the MQTT radio publishes them)."""
        return None if self._own_gpi is None else self._own_gpi()

    # -- the controller's state, under the names it had before the split ----------------
    @property
    def own(self) -> OwnView:
        return self.ctl.own

    @property
    def guidance(self) -> Any:
        return self.ctl.guidance

    @property
    def mission(self) -> Any:
        return self.ctl.mission

    @property
    def mission_switches(self) -> int:
        return self.ctl.mission_switches

    @property
    def limits(self) -> Any:
        return self.ctl.limits

    @property
    def params(self) -> dict[str, float]:
        return self.ctl.params

    @property
    def row(self) -> Any:
        return self.ctl.row

    @property
    def neighbours(self) -> NeighbourTable:
        return self.ctl.neighbours

    @property
    def hears(self) -> frozenset[int]:
        return self.ctl.hears

    def ready(self) -> bool:
        """The vehicle's profile and output are settled and its limits are known."""
        return self.profile is not None and self.refused is None and self.ctl.ready()

    def adopt_mission(self, update: MissionUpdate) -> None:
        self.ctl.adopt_mission(update)

    def progress_seq(self) -> int | None:
        return self.ctl.progress_seq()

    def compute(self, t_s: float) -> tuple[float, ...]:
        return self.ctl.compute(t_s)

    # -- inputs -------------------------------------------------------------------------
    def handle(self, msg: mavlink.MAVLink_message, state_ned: StateNed | None = None) -> None:
        """One message from the link; ``state_ned``: a GLOBAL_POSITION_INT already converted."""
        src = msg.get_srcSystem()
        kind = msg.get_type()
        if kind == "GLOBAL_POSITION_INT":
            self.position(src, msg.get_srcComponent(), msg.time_boot_ms, state_ned, lambda: msg)
            return
        if kind.startswith("MISSION_"):
            self._heard(src)
            self.ctl.mission.handle(msg)  # it keeps only its own vehicle's
            return
        self.stream(kind, src, msg.get_srcComponent(), msg)

    def stream(self, kind: str, src: int, compid: int, fields: Any) -> None:
        """A message other than GLOBAL_POSITION_INT and MISSION_*, by its type name, source
        and fields: pymavlink's message (``handle``) or agent.link's StreamRow.fields."""
        self._heard(src)
        if src != self.cfg.sysid or compid != VEHICLE_COMPID:
            return
        ctl = self.ctl
        if kind == "HEARTBEAT":
            self.own.last_heartbeat_wall = time.monotonic()
            mode = decode_heartbeat(fields.autopilot, fields.base_mode, fields.custom_mode,
                                    fields.system_status)
            ctl.own_status(bool(fields.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED),
                           mode, fields.autopilot)
            self._mode_name = mode_name(fields.autopilot, fields.base_mode,
                                        fields.custom_mode, fields.system_status)
            if mode == MODE_GUIDED and not self._guided_seen:
                self._guided_seen = True
                if self.profile is not None and self.profile.pilot_hands_over:
                    ctl.restart_loops()  # handed over: the loops start from what it flies
            self._identify()
        elif kind == "ATTITUDE":
            ctl.own_attitude(fields.time_boot_ms, fields.roll, fields.pitch, fields.yaw)
        elif kind == "VFR_HUD":
            ctl.own_hud(fields.airspeed, fields.throttle / 100.0)
        elif kind == "PARAM_VALUE":
            name = (fields.param_id if isinstance(fields.param_id, str)
                    else fields.param_id.decode())
            self.raw_params[name.rstrip("\x00")] = float(fields.param_value)
            self._params_new = True
            self._identify()
            if self.pending_marker_ms is not None and self.ready():
                self._tick(self.pending_marker_ms)  # answer now rather than at the resend
        elif kind == "SYSTEM_TIME":
            ctl.clock(fields.time_boot_ms)
            if self.cfg.lockstep:
                # A slow lockstep run may space heartbeats out in wall time; the tick
                # markers prove the vehicle is alive just as well.
                self.own.last_heartbeat_wall = time.monotonic()
                self._tick(fields.time_boot_ms)

    def position(self, src: int, compid: int, time_boot_ms: int, state_ned: StateNed | None,
                 gpi: Callable[[], PositionFields]) -> None:
        """A GLOBAL_POSITION_INT; ``state_ned``: already converted (else from its fields);
        ``gpi``: its fields (pymavlink's message, or agent.link's GlobalPosition of a row
        decoded column-wise), asked for only when needed."""
        self._heard(src)
        if compid != VEHICLE_COMPID:
            return
        pos, vel = state_ned if state_ned is not None else _global_position_to_ned(
            self.scenario, gpi())
        ctl = self.ctl
        if src == self.cfg.sysid:
            ctl.own_position(time_boot_ms, pos, vel)
            self._own_gpi, self.own_gpi_fresh = gpi, True
            if self.pending_marker_ms is not None and self.ready():
                self._tick(self.pending_marker_ms)
        elif not self.external_radio:
            ctl.neighbour(src, time_boot_ms * 1e-3, pos, vel)

    def neighbour_positions(self, sysids: Sequence[int], time_boot_ms: NDArray[np.int64],
                            pos: NDArray[np.float64], vel: NDArray[np.float64]) -> None:
        """Consecutive GLOBAL_POSITION_INTs of neighbours (component VEHICLE_COMPID, not our
        sysid) heard over the link: what ``position`` does with each, at once."""
        self._heard(sysids[0])  # (never our sysid)
        if not self.external_radio:
            t_s: NDArray[np.float64] = time_boot_ms.astype(np.float64) * 1e-3  # as int * 1e-3
            self.ctl.neighbours_heard(sysids, t_s, pos, vel)

    def neighbour_rows(self, first_sysid: int, rows: Sequence[int]) -> None:
        """``neighbour_positions`` of a host pass's rows (its HostNeighbours' source, which
        writes every agent's at once); ``first_sysid``: the first row's sender."""
        self._heard(first_sysid)  # (never our sysid)
        if not self.external_radio:
            host = self.ctl.neighbours._host
            assert host is not None, "rows of a host pass, for its agents"
            host.queue(self.ctl.neighbours, rows)

    def _heard(self, src: int) -> None:
        """What every message does first: a tick deferred to the host's batch is finished
        (the tick must see the state before the message), and our vehicle is alive."""
        if self.deferred is not None and self.batch is not None:
            self.batch.resolve()
        if src == self.cfg.sysid:
            # any message of our vehicle proves it alive: heartbeats alone (1 Hz) would let a
            # killed fdm go unnoticed for up to a second longer than the watchdog's timeout
            self.own.last_heartbeat_wall = time.monotonic()

    # -- set-up -------------------------------------------------------------------------
    def housekeeping(self) -> None:
        """Retries for what the vehicle has not confirmed yet; heartbeat at 1 Hz sim time."""
        if self.link.vehicle_addr is None:
            return
        if self.own.t_s - self._last_own_heartbeat_s >= 1.0:
            self._last_own_heartbeat_s = self.own.t_s
            self.link.send_heartbeat()
        now = time.monotonic()
        if now - self._last_retry_wall < RETRY_WALL_S:
            return
        self._last_retry_wall = now
        if self.own.autopilot is None:
            # which autopilot decides what it may be sent: a lockstep vehicle waiting for our
            # answer sends no next heartbeat, so ask for it (its first came before we listened)
            self.link.send_command(mavlink.MAV_CMD_REQUEST_MESSAGE,
                                   mavlink.MAVLINK_MSG_ID_HEARTBEAT)
        for name in self._wanted_params():
            if name not in self.raw_params:
                self.link.request_param(name)
        self._identify()
        self._say_waiting(now)
        if not self._streams_requested:
            for msg_id in STREAMS:
                self.link.send_command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id,
                                       CONTROL_PERIOD_S * 1e6)
            for msg_id in UNUSED_STREAMS:
                self.link.send_command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, -1)
            self._streams_requested = True
        self._engage()

    # -- the vehicle's profile --------------------------------------------------------
    def _wanted_params(self) -> tuple[str, ...]:
        """What to read of the vehicle: its profile's parameters; before the heartbeat says
        which, fsitl's (and whether it flies velocity setpoints)."""
        if self.profile is not None:
            return self.profile.params
        autopilot = self.own.autopilot
        if autopilot is None or autopilot == MAV_AUTOPILOT_PX4:
            if self._vel_sp_asked_wall is None:
                self._vel_sp_asked_wall = time.monotonic()
            return (*FSITL_PARAMS, VEL_SP_PARAM)
        found = identify(autopilot, None)
        return found.params if found is not None else ()

    def _identify(self) -> None:
        """Settle the vehicle's profile and the output flown, then hand the controller its
        parameters in fsitl's names (a PARAM_VALUE later, e.g. a GCS's PARAM_SET, too)."""
        if self.profile is None:
            autopilot = self.own.autopilot
            if autopilot is None:
                return
            vel_sp = self.raw_params.get(VEL_SP_PARAM)
            if autopilot == MAV_AUTOPILOT_PX4 and vel_sp is None:
                asked = self._vel_sp_asked_wall
                if asked is None or time.monotonic() - asked < VEL_SP_WAIT_S:
                    return
            profile = identify(autopilot, vel_sp)
            if profile is None:
                return
            self.profile = profile
            output = self.cfg.output
            if output == AUTO_OUTPUT:
                output = profile.default_output
            elif not profile.accepts(output):
                self.refused = f"agent {self.cfg.sysid}: {profile.refusal(output)}"
                print(self.refused, file=sys.stderr, flush=True)
                return
            self.ctl.output = output
            self.ctl.air_relative = profile.air_relative
            if output == "guided-slew":
                self.slew = SlewCommands(self.cfg.sysid)
            self._params_new = True  # those read before the profile was known
        if not self._params_new:
            return
        fsitl = self.profile.translate(self.raw_params)
        if fsitl is not None:
            self._params_new = False
            for name, value in fsitl.items():
                self.ctl.set_param(name, value)

    def waiting_for(self) -> str | None:
        """What keeps the agent from flying, in a line; None when nothing does."""
        if self.own.autopilot is None:
            return None  # no heartbeat yet: check_stop says it if none comes
        if self.profile is None:
            if identify(self.own.autopilot, None) is None:
                return (f"vehicle {self.cfg.sysid} reports autopilot {self.own.autopilot}, "
                        "which fsitl does not speak (PX4, ArduPilot, generic)")
            return "the vehicle's parameter FSITL_VEL_SP (PX4 or fsitl?)"
        missing = [n for n in self.profile.params if n not in self.raw_params]
        if missing and self.refused is None:
            return f"the vehicle's parameters {', '.join(missing)}"
        if self.profile.pilot_hands_over and self.own.mode != MODE_GUIDED:
            state = "armed" if self.own.armed else "disarmed"
            return (f"vehicle {self.cfg.sysid} is in {self._mode_name} "
                    f"({state}): waiting for the pilot to hand it over in GUIDED")
        return None

    def _say_waiting(self, now_wall: float) -> None:
        """A wait that lasts is said once, and again when what is awaited changes."""
        what = self.waiting_for()
        if what is None:
            self._waiting_since_wall = None
            return
        if self._waiting_since_wall is None:
            self._waiting_since_wall = now_wall
        if what != self._said_waiting and now_wall - self._waiting_since_wall \
                >= SAY_WAITING_AFTER_S:
            self._said_waiting = what
            print(f"agent {self.cfg.sysid}: waiting: {what}", file=sys.stderr, flush=True)

    def _engage(self, guided: bool = True) -> None:
        if self.profile is not None and self.profile.pilot_hands_over:
            return  # a pilot's vehicle: never armed or switched by the companion
        arm, wanted = self.ctl.engage_needed()
        if arm:
            self.link.send_command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        if guided and wanted:
            self.link.send_command(mavlink.MAV_CMD_DO_SET_MODE, *self.ctl.guided_request())

    # -- control ------------------------------------------------------------------------
    def poll_free_running(self) -> None:
        """Outside lockstep: a setpoint each time sim time passes the next control period."""
        if self.cfg.lockstep or self.own.t_s < self.next_due_s:
            return
        self._tick(round(self.own.t_s * 1000))
        periods = math.floor(self.own.t_s / CONTROL_PERIOD_S + 1e-9) + 1
        self.next_due_s = periods * CONTROL_PERIOD_S

    def retry_pending(self) -> None:
        """Answer a tick held back only by the gate, once it allows (a radio state came in
        or its wait ran out)."""
        if (self.gate is not None and self.pending_marker_ms is not None
                and self.own.pos_ned_m is not None and self.ready()):
            self._tick(self.pending_marker_ms)

    def _tick(self, time_boot_ms: int) -> None:
        if self.deferred is not None and self.batch is not None:
            self.batch.resolve()
        # the gate only once we could answer: an agent without its own state must first ask
        # for it (below), or its neighbours would wait for a state it cannot publish
        if (self.gate is not None and time_boot_ms != self.last_answered_ms
                and self.own.pos_ned_m is not None and self.ready()):
            nb = self.neighbours
            if nb._host is not None:
                nb._host.flush()  # the rows queued before this tick
            held = {int(j): round(float(t) * 1000)
                    for j, t in zip(nb.ids, nb.t_s, strict=True) if math.isfinite(t)}
            if not self.gate.ready(time_boot_ms, held, time.monotonic()):
                self.pending_marker_ms = time_boot_ms
                return
        for out in self.ctl.mission_step(time_boot_ms * 1e-3):
            self.link.send_message(out)
        if self.own.pos_ned_m is None or not self.ready():
            self.pending_marker_ms = time_boot_ms if self.cfg.lockstep else None
            if self.own.pos_ned_m is None and self.cfg.lockstep:
                # Started after the vehicle's burst for this tick: ask for the state again
                # (standard MAV_CMD_REQUEST_MESSAGE) instead of waiting for a tick that
                # cannot come until we answer.
                self.link.send_command(mavlink.MAV_CMD_REQUEST_MESSAGE,
                                       mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT)
            return
        self.pending_marker_ms = None
        if time_boot_ms == self.last_answered_ms and self.last_setpoint is not None:
            self._send(*self.last_setpoint)  # the marker was resent: answer it again
            return
        # the requests share the setpoint's datagram, in the order the vehicle needs
        before, after = self.ctl.request_order()
        if self.profile is not None and self.profile.pilot_hands_over:
            before = after = False  # the pilot hands it over (Profile.pilot_hands_over)
        if any(self.ctl.engage_needed()):
            self._engage(guided=before)
        if self.batch is not None and self.batch.takes(self):
            self.deferred = (time_boot_ms, after)  # finished by the host's batch
            return
        self.finish_tick(time_boot_ms, self.ctl.compute(time_boot_ms * 1e-3), after)

    def finish_tick(self, time_boot_ms: int, values: tuple[float, ...], after: bool,
                    setpoints: Setpoints | None = None) -> None:
        """The tick's setpoint computed: progress report, setpoint, GUIDED (PX4: after).
        ``setpoints``: a host's batch that frames the velocity setpoint with others'."""
        self.deferred = None
        progress = self.ctl.progress_message()  # before the setpoint: applied this tick
        if progress is not None:
            self.link.send_message(progress)
        self.last_answered_ms = time_boot_ms
        self.last_setpoint = (time_boot_ms, values)
        if setpoints is not None and self.ctl.output == "velocity":
            setpoints.send_velocity(self.link, time_boot_ms, (values[0], values[1], values[2]))
        else:
            self._send(time_boot_ms, values)
        if after and self.ctl.engage_needed()[1]:
            self.link.send_command(mavlink.MAV_CMD_DO_SET_MODE, *self.ctl.guided_request())

    def _send(self, time_boot_ms: int, values: tuple[float, ...]) -> None:
        output = self.ctl.output
        if output == "velocity":
            self.link.send_velocity(time_boot_ms, (values[0], values[1], values[2]))
        elif output == "attitude":
            roll, pitch, yaw, thrust = values
            if self.profile is not None and self.profile.yaw_is_rudder:
                yaw = 0.0  # ArduPlane reads the quaternion's yaw as a rudder demand
            self.link.send_attitude(time_boot_ms, roll, pitch, yaw, thrust)
        else:
            self._send_slew(time_boot_ms, values)

    def _send_slew(self, time_boot_ms: int, values: tuple[float, ...]) -> None:
        """Guided-slew commands (agent.slew): only in GUIDED, where ArduPlane takes them."""
        gpi = self.own_gpi
        if self.slew is None or self.own.mode != MODE_GUIDED or gpi is None:
            return
        limits = self.ctl.limits
        assert limits is not None
        airspeed, heading, pitch = values
        accel = GRAVITY_MPS2 * math.tan(limits.roll_limit_rad)  # its bank limit, as accel
        for msg in self.slew.commands(time_boot_ms * 1e-3, airspeed, heading, pitch,
                                      gpi.alt * 1e-3, accel):
            self.link.send_message(msg)

    # -- loop ---------------------------------------------------------------------------
    def summary(self) -> str:
        """The exit summary line (``agent.summary``): ticks, CPU per tick, method counters."""
        # neighbour samples dated past the agent's clock (agent/neighbours.py), when any: the
        # batch engine's agents, whose radio cannot date one ahead, keep the same records
        future = self.ctl.neighbours.future
        return summary_line(self.cfg.sysid, self.cfg.method, self.ctl.times,
                            self.ctl.method.stats()
                            | ({"neighbour_future": future} if future else {}))

    def heartbeat_lost(self, listened_wall: float) -> bool:
        """No message of our vehicle for the timeout, up to ``listened_wall``: the last time
        the host looked at the sockets (what arrived since waits unread in the socket: a host
        busy for seconds, say a first tick loading numba's kernels, has not lost anything)."""
        hb = self.own.last_heartbeat_wall
        return hb is not None and listened_wall - hb > self.cfg.heartbeat_timeout_s

    def check_stop(self, started_wall: float, wait_first_s: float,
                   listened_wall: float) -> int | None:
        """The agent's exit code once it must stop (message on stderr), else None;
        ``listened_wall``: when this pass's select() returned."""
        if self.refused is not None:
            self.stop_reason = self.refused
            return 2  # told to fly what this vehicle does not accept: a bad argument
        if self.heartbeat_lost(listened_wall):
            self.stop_reason = (f"agent {self.cfg.sysid}: vehicle heartbeat lost for "
                                f"{self.cfg.heartbeat_timeout_s:g} s, exiting")
            print(self.stop_reason, file=sys.stderr, flush=True)
            # non-zero: a lost vehicle is a failure to whoever started us (`fsitl run` stops
            # its agents by SIGTERM at the end of a flight, before their watchdog fires)
            return 1
        if self.own.last_heartbeat_wall is None and listened_wall - started_wall > wait_first_s:
            self.stop_reason = (f"agent {self.cfg.sysid}: no heartbeat from vehicle "
                                f"{self.cfg.sysid} on port {self.cfg.port} within "
                                f"{wait_first_s:g} s")
            print(self.stop_reason, file=sys.stderr, flush=True)
            return 1
        return None

class AgentBindError(Exception):
    """An agent's link could not listen on its address."""

    def __init__(self, cfg: AgentConfig, err: OSError) -> None:
        super().__init__(f"agent {cfg.sysid}: cannot listen on {cfg.listen_host}:{cfg.port}: "
                         f"{err.strerror or err}")
        self.cfg = cfg


class TickBatch:
    """An agent host's followers computed together (agent/vector.py), where they can be:
    the field methods under consensus guidance with velocity output (slot followers keep
    state in their controllers, so they compute one by one). Each such agent's tick
    begins as alone (gate, mission step, engage requests), defers its compute here, and is
    finished by ``resolve`` with the setpoint ``ctl.compute`` would give, before anything
    else of that agent happens (its next message, its housekeeping), so every link carries
    what it carried with the agents computed one by one (tests/batch/test_equivalence.py
    flies hosts of many agents against the batch engine's per-agent controllers)."""

    def __init__(self) -> None:
        self.pending: list[Agent] = []
        self._vectors: dict[tuple[int, str, Limits], VectorAgents] = {}
        self._setpoints = Setpoints()  # the resolved ticks' setpoints, framed together
        self._unsupported_of: dict[tuple[int, str, str], bool] = {}

    def takes(self, agent: Agent) -> bool:
        ctl = agent.ctl
        if ctl.limits is None or agent.scenario.guidance != "consensus" or self._unsupported(
                agent.scenario, ctl.method.name, ctl.output) \
                or ctl.method.name in vector.PER_AGENT_METHODS:
            # (a slot follower's state lives in its own controller, a solver's answer is
            # per agent anyway)
            return False
        if not vector.host_eligible(self._vector(agent, ctl.limits), ctl):
            return False
        self.pending.append(agent)
        return True

    def _unsupported(self, scenario: Scenario, method: str, output: str) -> bool:
        """vector.unsupported, once per (scenario, method, output): it is asked each tick."""
        key = (id(scenario), method, output)
        found = self._unsupported_of.get(key)
        if found is None:
            found = self._unsupported_of[key] = vector.unsupported(
                scenario, method, output) is not None
        return found

    def _vector(self, agent: Agent, limits: Limits) -> VectorAgents:
        key = (id(agent.scenario), agent.ctl.method.name, limits)
        vec = self._vectors.get(key)
        if vec is None:
            # the host's topology (build_agents): recomputing it costs ~1 s at N = 255
            vec = self._vectors[key] = VectorAgents(agent.scenario, agent.ctl.method.name, 1,
                                                    limits, topology=agent.ctl.topology)
        return vec

    def resolve(self) -> None:
        """Compute and finish every deferred tick (grouped by scenario, method, limits and
        tick time)."""
        pending, self.pending = self.pending, []
        groups: dict[tuple[int, str, Limits, int], list[Agent]] = {}
        for agent in pending:
            if agent.deferred is None:
                continue
            limits = agent.ctl.limits
            assert limits is not None
            groups.setdefault((id(agent.scenario), agent.ctl.method.name, limits,
                               agent.deferred[0]), []).append(agent)
        try:
            for (_, _, limits, time_boot_ms), agents in groups.items():
                if len(agents) == 1:  # alone: the per-agent path is cheaper
                    values: list[tuple[float, ...]] = [agents[0].ctl.compute(time_boot_ms * 1e-3)]
                else:
                    out = vector.controllers_setpoints(self._vector(agents[0], limits),
                                                       [a.ctl for a in agents],
                                                       time_boot_ms * 1e-3)
                    values = [(float(v[0]), float(v[1]), float(v[2])) for v in out]
                for agent, value in zip(agents, values, strict=True):
                    deferred = agent.deferred
                    assert deferred is not None
                    agent.finish_tick(deferred[0], value, deferred[1], self._setpoints)
        finally:
            self._setpoints.frame()  # every slot filled before anything flushes


def build_agents(cfgs: Sequence[AgentConfig]) -> list[Agent]:
    """Agents for ``cfgs``, sharing one topology per (scenario, method).

    A port that cannot be bound raises AgentBindError after closing the links already bound.
    """
    topologies: dict[tuple[int, str], Topology] = {}
    agents: list[Agent] = []
    for cfg in cfgs:
        key = (id(cfg.scenario), cfg.method)
        if key not in topologies:
            topologies[key] = topology_for(cfg.scenario, get_method(cfg.method))
        try:
            agents.append(Agent(cfg, topologies[key]))
        except OSError as err:
            for agent in agents:
                agent.link.close()
            raise AgentBindError(cfg, err) from err
    return agents


def _neighbour_run(agent: Agent, items: Sequence[mavlink.MAVLink_message | int | StreamRow],
                   j: int, got: Received) -> int:
    """The end of the run of rows from items[j] that are neighbours' positions for this
    agent (Agent.neighbour_positions), j itself if items[j] is not one."""
    own = agent.cfg.sysid
    end = j
    while end < len(items):
        r = items[end]
        if not isinstance(r, int) or got.sysid[r] == own or got.compid[r] != VEHICLE_COMPID:
            break
        end += 1
    return end


_NO_ROWS: StateNed = (np.zeros((0, 3)), np.zeros((0, 3)))


class PassStates:
    """The NED states of every GLOBAL_POSITION_INT one pass received: rows decoded
    column-wise (``rows``: positions and velocities by row) and pymavlink's messages
    (``of_message`` by (agent index, message index))."""

    def __init__(self, agents: Sequence[Agent], got: Received) -> None:
        self.rows: StateNed = _NO_ROWS
        n_rows = got.positions.size
        homes = {id(a.scenario.home): a.scenario.home for a in agents} if n_rows else {}
        if n_rows and len(homes) == 1:  # one scenario per host, as normally
            self.rows = position_ints_to_ned(_rows_raw(got.positions), next(iter(homes.values())))
        elif n_rows:  # agents of several homes: each row with its own agent's home
            pos, vel = np.zeros((n_rows, 3)), np.zeros((n_rows, 3))
            raw = _rows_raw(got.positions)
            for key, home in homes.items():
                rows = [r for agent, items in zip(agents, got.items, strict=True)
                        if id(agent.scenario.home) == key for r in items if isinstance(r, int)]
                pos[rows], vel[rows] = position_ints_to_ned(raw[rows], home)
            self.rows = (pos, vel)
        self.of_message = _convert_positions([
            (agent, [m for m in items if isinstance(m, mavlink.MAVLink_message)])
            for agent, items in zip(agents, got.items, strict=True)])


def _rows_raw(positions: NDArray[np.void]) -> NDArray[np.float64]:
    return np.stack([positions[name] for name in ("lat", "lon", "alt", "vx", "vy", "vz")],
                    axis=1).astype(np.float64)


def _convert_positions(inbox: Sequence[tuple[Agent, list[mavlink.MAVLink_message]]]) -> dict[
        tuple[int, int], StateNed]:
    """States of every GLOBAL_POSITION_INT in ``inbox`` keyed by (agent index, message index),
    converted in one call per home (agents of one host normally share a scenario)."""
    groups: dict[int, tuple[HomeLike, list[tuple[int, int]], list[mavlink.MAVLink_message]]] = {}
    for a, (agent, msgs) in enumerate(inbox):
        for m, msg in enumerate(msgs):
            if msg.get_msgId() == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
                home = agent.scenario.home
                group = groups.setdefault(id(home), (home, [], []))
                group[1].append((a, m))
                group[2].append(msg)
    out: dict[tuple[int, int], StateNed] = {}
    for group_home, where, group_msgs in groups.values():
        pos, vel = global_positions_to_ned(group_msgs, group_home)
        for k, key in enumerate(where):
            out[key] = (pos[k], vel[k])
    return out


def run_agents(agents: Sequence[Agent], wait_first_s: float = 60.0,
               radio: HostRadio | None = None) -> int:
    """Fly several independent agents from this process, one selector over all their links.

    Each pass drains every ready link, converts all positions drained at once, then hands
    each agent its own messages in arrival order and runs its housekeeping and watchdog
    exactly as a process of its own would. An agent that must stop closes its link; the
    others fly on. Returns when all have stopped or on SIGTERM / SIGINT: 1 if an agent never
    heard its vehicle or lost it, else 0. ``radio``: neighbour states from beside the links
    (the MQTT radio), handed over before each pass's link messages.
    """
    started = time.monotonic()
    stop = False

    def _stop(_sig: int, _frame: FrameType | None) -> None:
        nonlocal stop
        stop = True

    previous: dict[signal.Signals, Callable[[int, FrameType | None], Any] | int | None] = {}
    if threading.current_thread() is threading.main_thread():  # signal() works only there
        for signum in (signal.SIGTERM, signal.SIGINT):
            previous[signum] = signal.signal(signum, _stop)
    active = list(agents)
    batch = TickBatch() if len(agents) > 1 else None
    # one set of neighbour columns for the host: a pass writes all agents' rows at once
    shared = HostNeighbours([a.ctl.neighbours for a in agents]) if len(agents) > 1 else None
    for agent in agents:
        agent.batch = batch
    rc = 0
    # epoll where there is one: select() cannot watch descriptors above 1024
    selector = selectors.DefaultSelector()
    for agent in active:
        selector.register(agent.link.sock, selectors.EVENT_READ, agent)
    if radio is not None:
        selector.register(radio.fileno(), selectors.EVENT_READ, None)
    try:
        while active and not stop:
            wait_s = 0.1 if radio is None else min(0.1, radio.timeout_s(active))
            try:
                ready = [key.data for key, _ in selector.select(wait_s) if key.data is not None]
            except InterruptedError:
                ready = []
            listened = time.monotonic()  # every socket not ready was empty until now
            if radio is not None:
                radio.deliver(active)
            got = receive([(agent.link, agent.link.read()) for agent in ready])
            states = PassStates(ready, got)
            pos_rows, vel_rows = states.rows
            if shared is not None:
                shared.rows_from(np.array(got.sysid, dtype=np.int64),
                                 got.positions["time_boot_ms"], pos_rows, vel_rows)
            for a, agent in enumerate(ready):
                items = got.items[a]
                m = 0  # the message's index among the pymavlink-decoded ones
                j = 0
                while j < len(items):
                    item = items[j]
                    j += 1
                    try:
                        if isinstance(item, int):
                            end = _neighbour_run(agent, items, j - 1, got)
                            if end > j and shared is not None:  # neighbours' rows: queued
                                agent.neighbour_rows(got.sysid[item], items[j - 1:end])
                                j = end
                                continue
                            if end > j:  # neighbours' positions in a row: all at once
                                rows = np.array(items[j - 1:end], dtype=np.int64)
                                j = end
                                agent.neighbour_positions([got.sysid[r] for r in rows.tolist()],
                                                          got.positions["time_boot_ms"][rows],
                                                          pos_rows[rows], vel_rows[rows])
                                continue
                            agent.position(got.sysid[item], got.compid[item],
                                           got.time_boot_ms[item],
                                           (pos_rows[item], vel_rows[item]),
                                           partial(got.position, item))
                        elif isinstance(item, StreamRow):
                            agent.stream(item.kind, item.src, item.compid, item.fields)
                        else:
                            m += 1
                            agent.handle(item, states.of_message.get((a, m - 1)))
                    except Exception as err:  # hostile input (e.g. absurd values) never
                        agent.bad_input += 1   # stops the agent: counted, said once
                        if agent.bad_input == 1:
                            kind = ("GLOBAL_POSITION_INT" if isinstance(item, int)
                                    else item.kind if isinstance(item, StreamRow)
                                    else item.get_type())
                            print(f"agent {agent.cfg.sysid}: dropped a {kind} it "
                                  f"could not use ({err!r}); further ones only counted",
                                  file=sys.stderr, flush=True)
            if shared is not None:
                shared.flush()  # the pass's rows not yet read by a tick
            if radio is not None:
                radio.after_pass(active)
            if batch is not None:
                batch.resolve()  # the ticks of this pass, before any agent's housekeeping
            for agent in active:
                agent.housekeeping()
                agent.poll_free_running()
            if batch is not None:
                batch.resolve()  # free-running ticks (each agent's after its housekeeping)
            still: list[Agent] = []
            for agent in active:
                agent.link.flush()  # this pass's frames, one datagram
                code = agent.check_stop(started, wait_first_s, listened)
                if code is None:
                    still.append(agent)
                else:
                    rc = max(rc, code)
                    selector.unregister(agent.link.sock)
                    agent.link.close()
            active = still
    finally:
        selector.close()
        if shared is not None:
            shared.detach()  # the tables are the agents' own again (a later host may take them)
        for agent in agents:
            agent.link.close()
            print(agent.summary(), file=sys.stderr, flush=True)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return rc
