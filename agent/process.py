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
are the same as with one process per agent. Positions of every GLOBAL_POSITION_INT that one
loop pass drains, over all agents, go through one vectorized frame conversion. What an agent
sends in one pass leaves as one datagram at the end of the pass (``AgentLink.flush``).
"""

from __future__ import annotations

import math
import selectors
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from types import FrameType
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink

from agent.attitude import AttitudeController
from agent.guidance import FormationGuidance, commands_from_velocity
from agent.limits import Limits
from agent.link import AgentLink
from agent.methods import Obstacles, OwnState, get_method
from agent.mission_client import MissionClient, MissionUpdate
from agent.neighbours import NeighbourTable
from agent.slots import heading_time_constant_s
from agent.topology import Topology, topology_for
from scenarios import Scenario
from scenarios.frames import HomeLike, geodetic_to_ned, local_to_ned
from scenarios.links import CONTROL_PERIOD_S, MODE_FAILSAFE, MODE_GUIDED, VEHICLE_COMPID
from scenarios.modes import FLAG_GUIDED_ENABLED, decode_heartbeat, encoding_of
from scenarios.route import Route

# The yaw gains give the heading loop's lag, which sets the slot-keeping bandwidth.
LIMIT_PARAMS = ("ASPD_MIN", "ASPD_MAX", "ASPD_CRUISE", "LIM_ROLL_DEG", "LIM_PTCH_DEG", "YAW_KP",
                "YAW_KD")
ATTITUDE_PARAMS = ("SPD_KP", "SPD_KI", "SPD_KD", "YAW_KP", "YAW_KI", "YAW_KD")
# Streams the agent needs at the control rate, requested like any offboard program does.
STREAMS = (
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    mavlink.MAVLINK_MSG_ID_ATTITUDE,
    mavlink.MAVLINK_MSG_ID_VFR_HUD,
)
RETRY_WALL_S = 0.5
# Mission items carry lat / lon in 1e-7 deg (1.1 cm: <= 0.6 cm of rounding per axis) and
# float32 altitude, speed and radius: a downloaded route within these of the one flown is the
# same mission. A real change of a waypoint is metres; comparing geometry rather than
# mission_id also keeps the leader on course when a GCS re-uploads the same route encoded
# differently (other item order, a relative-altitude frame).
ROUTE_MATCH_M = 0.05
SPEED_MATCH_MPS = 1e-3


@dataclass
class AgentConfig:
    scenario: Scenario
    sysid: int
    method: str = "improved"
    output: str = "velocity"
    lockstep: bool = False
    listen_host: str = "127.0.0.1"
    port: int = 14540
    heartbeat_timeout_s: float = 2.5  # a lost vehicle is reported within 3 s


@dataclass
class OwnView:
    """The latest state of the agent's own vehicle, from its telemetry."""

    t_s: float = -1.0
    pos_ned_m: NDArray[np.float64] | None = None
    vel_ned_mps: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    yaw_rad: float = 0.0
    airspeed_mps: float = 0.0
    throttle: float = 0.5
    armed: bool = False
    autopilot: int | None = None  # HEARTBEAT.autopilot: which mode encoding it speaks
    mode: int | None = None  # scenarios.links MODE_*, decoded; None: unknown / another mode
    last_heartbeat_wall: float | None = None


# GLOBAL_POSITION_INT integer units -> degrees, degrees, metres; velocity cm/s -> m/s.
_GPI_LLA_SCALE = np.array([1e-7, 1e-7, 1e-3])
_GPI_VEL_SCALE = 0.01
StateNed = tuple[NDArray[np.float64], NDArray[np.float64]]


def global_positions_to_ned(msgs: Sequence[mavlink.MAVLink_message], home: HomeLike) -> tuple[
        NDArray[np.float64], NDArray[np.float64]]:
    """NED positions and velocities (n, 3) of GLOBAL_POSITION_INT messages, in one conversion.

    pymap3d costs ~70 us a call whatever the size, so a host converts a whole batch at once;
    element by element the result is bit-identical to converting one message at a time.
    """
    raw = np.array([(m.lat, m.lon, m.alt, m.vx, m.vy, m.vz) for m in msgs],
                   dtype=np.float64).reshape(-1, 6)
    pos = geodetic_to_ned(raw[:, :3] * _GPI_LLA_SCALE, home)
    return pos, raw[:, 3:] * _GPI_VEL_SCALE


def _global_position_to_ned(scenario: Scenario, msg: mavlink.MAVLink_message) -> StateNed:
    pos, vel = global_positions_to_ned([msg], scenario.home)
    return pos[0], vel[0]


def same_mission(a: Route, b: Route, tol_m: float = ROUTE_MATCH_M) -> bool:
    """Whether two routes are one mission up to the mission items' quantization (see
    ROUTE_MATCH_M); the loiter radius counts only for a loiter end (elsewhere no item
    carries it)."""
    if a.points_m.shape != b.points_m.shape or a.end != b.end:
        return False
    if float(np.max(np.abs(a.points_m - b.points_m))) > tol_m:
        return False
    unset_a, unset_b = np.isnan(a.speeds_mps), np.isnan(b.speeds_mps)
    if not np.array_equal(unset_a, unset_b):
        return False
    if np.any(np.abs(a.speeds_mps[~unset_a] - b.speeds_mps[~unset_b]) > SPEED_MATCH_MPS):
        return False
    return a.end != "loiter" or abs(a.loiter_radius_m - b.loiter_radius_m) <= tol_m


class Agent:
    """Wires link, vehicle view, neighbours, method and guidance for one drone."""

    def __init__(self, cfg: AgentConfig, topology: Topology | None = None) -> None:
        """``topology``: the method's rows for this scenario, when a host shares one."""
        self.cfg = cfg
        self.scenario = cfg.scenario
        self.method = get_method(cfg.method)
        self.topology = topology if topology is not None else topology_for(self.scenario,
                                                                           self.method)
        self.link = AgentLink(cfg.sysid, cfg.listen_host, cfg.port)
        self.own = OwnView()
        self.neighbours = NeighbourTable()
        self.row = self.topology.row(cfg.sysid)
        self.hears = set(int(i) for i in self.row.ids)
        self.guidance = FormationGuidance(self.scenario, self.row, cfg.sysid)
        self.params: dict[str, float] = {}
        self.limits: Limits | None = None
        self.attitude: AttitudeController | None = None
        self.next_due_s = 0.0
        self.last_answered_ms = -1
        self.pending_marker_ms: int | None = None  # a tick marker seen before we were ready
        self.last_setpoint: tuple[int, tuple[float, ...]] | None = None
        self._last_retry_wall = -math.inf
        self._last_own_heartbeat_s = -math.inf
        self._streams_requested = False
        self._was_guided = False  # seen GUIDED once: a later HOLD is a pilot's (see _wants_guided)
        self.stop_reason: str | None = None
        self.mission = MissionClient(cfg.sysid, self.scenario.home)
        self.mission_switches = 0  # downloads that changed the leader's route
        # Item seqs of the flown route's points on the vehicle (None: the vehicle's mission
        # is not known to be the one flown, so MISSION_CURRENT cannot name our leg).
        self._point_seqs: tuple[int, ...] | None = None
        self._loiter_seq: int | None = None
        self._reported_seq: int | None = None
        # Obstacle radii and velocities are the scenario's constants: built once, not per tick
        obs = self.scenario.obstacles or []
        self._obstacle_radii_m = np.array([o.radius_m for o in obs])
        self._obstacle_vel_ned_mps = local_to_ned(np.array([
            o.velocity.as_array() if o.velocity is not None else np.zeros(3) for o in obs
        ]).reshape(-1, 3))

    # -- inputs -------------------------------------------------------------------------
    def handle(self, msg: mavlink.MAVLink_message, state_ned: StateNed | None = None) -> None:
        """One message from the link; ``state_ned``: a GLOBAL_POSITION_INT already converted."""
        src = msg.get_srcSystem()
        kind = msg.get_type()
        if src == self.cfg.sysid:
            # any message of our vehicle proves it alive: heartbeats alone (1 Hz) would let a
            # killed fdm go unnoticed for up to a second longer than the watchdog's timeout
            self.own.last_heartbeat_wall = time.monotonic()
        if kind.startswith("MISSION_"):
            self.mission.handle(msg)  # it keeps only its own vehicle's
            return
        if kind == "GLOBAL_POSITION_INT":
            pos, vel = state_ned if state_ned is not None else _global_position_to_ned(
                self.scenario, msg)
            if src == self.cfg.sysid:
                self.own.pos_ned_m, self.own.vel_ned_mps = pos, vel
                self._clock(msg.time_boot_ms)
                if self.pending_marker_ms is not None and self.ready():
                    self._tick(self.pending_marker_ms)
            else:
                self.neighbours.update(src, msg.time_boot_ms * 1e-3, pos, vel)
            return
        if src != self.cfg.sysid or msg.get_srcComponent() != VEHICLE_COMPID:
            return
        if kind == "HEARTBEAT":
            self.own.last_heartbeat_wall = time.monotonic()
            self.own.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            self.own.autopilot = msg.autopilot
            self.own.mode = decode_heartbeat(msg.autopilot, msg.base_mode, msg.custom_mode,
                                             msg.system_status)
            if self.own.mode == MODE_GUIDED:
                self._was_guided = True
        elif kind == "ATTITUDE":
            self.own.roll_rad, self.own.pitch_rad, self.own.yaw_rad = msg.roll, msg.pitch, msg.yaw
            self._clock(msg.time_boot_ms)
        elif kind == "VFR_HUD":
            self.own.airspeed_mps, self.own.throttle = msg.airspeed, msg.throttle / 100.0
        elif kind == "PARAM_VALUE":
            name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
            self.params[name.rstrip("\x00")] = float(msg.param_value)
            if self.pending_marker_ms is not None and self.ready():
                self._tick(self.pending_marker_ms)  # answer now rather than at the resend
        elif kind == "SYSTEM_TIME":
            self._clock(msg.time_boot_ms)
            if self.cfg.lockstep:
                # A slow lockstep run may space heartbeats out in wall time; the tick
                # markers prove the vehicle is alive just as well.
                self.own.last_heartbeat_wall = time.monotonic()
                self._tick(msg.time_boot_ms)

    def _clock(self, time_boot_ms: int) -> None:
        self.own.t_s = max(self.own.t_s, time_boot_ms * 1e-3)

    # -- set-up -------------------------------------------------------------------------
    def _needed_params(self) -> tuple[str, ...]:
        return LIMIT_PARAMS + (ATTITUDE_PARAMS if self.cfg.output == "attitude" else ())

    def ready(self) -> bool:
        """Limits known: the agent only commands what the airframe says it can fly."""
        if self.limits is not None:
            return True
        missing = [p for p in self._needed_params() if p not in self.params]
        if missing:
            return False
        p = self.params
        self.limits = Limits.from_params(p)
        if self.cfg.output == "attitude":
            self.attitude = AttitudeController.from_params(p, self.limits.roll_limit_rad)
        return True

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
        for name in self._needed_params():
            if name not in self.params:
                self.link.request_param(name)
        if not self._streams_requested:
            for msg_id in STREAMS:
                self.link.send_command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id,
                                       CONTROL_PERIOD_S * 1e6)
            self._streams_requested = True
        if not self.own.armed:
            self.link.send_command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        if self._wants_guided():
            self._request_guided()

    def _wants_guided(self) -> bool:
        """Ask for GUIDED (OFFBOARD) at start, and after a failsafe took the vehicle out of
        it; not when a pilot chose another mode after we flew (a GCS's HOLD or go-to), as an
        offboard program leaves a pilot's choice to the pilot."""
        mode = self.own.mode
        return mode != MODE_GUIDED and (mode == MODE_FAILSAFE or not self._was_guided)

    def _request_guided(self) -> None:
        """DO_SET_MODE in the encoding the vehicle's heartbeat names; before any heartbeat,
        the generic request (GUIDED_ENABLED, no custom mode), which fsitl reads either way."""
        enc = encoding_of(self.own.autopilot) if self.own.autopilot is not None else None
        params = enc.request(MODE_GUIDED) if enc is not None else (FLAG_GUIDED_ENABLED, 0, 0)
        self.link.send_command(mavlink.MAV_CMD_DO_SET_MODE, *params)

    # -- control ------------------------------------------------------------------------
    def poll_free_running(self) -> None:
        """Outside lockstep: a setpoint each time sim time passes the next control period."""
        if self.cfg.lockstep or self.own.t_s < self.next_due_s:
            return
        self._tick(round(self.own.t_s * 1000))
        periods = math.floor(self.own.t_s / CONTROL_PERIOD_S + 1e-9) + 1
        self.next_due_s = periods * CONTROL_PERIOD_S

    def _tick(self, time_boot_ms: int) -> None:
        self._mission_step(time_boot_ms * 1e-3)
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
        if not self.own.armed:
            self.link.send_command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        # The request shares the setpoint's datagram, in the order the vehicle needs: a
        # generic vehicle is switched first and flies the setpoint; PX4 enters OFFBOARD only
        # with a setpoint received, so it goes after (and the vehicle flies that setpoint at
        # once). Not knowing yet, both: either way the tick flies the same.
        engage = self._wants_guided()
        enc = encoding_of(self.own.autopilot) if self.own.autopilot is not None else None
        if engage and (enc is None or not enc.px4):
            self._request_guided()
        values = self.compute(time_boot_ms * 1e-3)
        self._report_progress()  # before the setpoint: the vehicle applies it this tick
        self.last_answered_ms = time_boot_ms
        self.last_setpoint = (time_boot_ms, values)
        self._send(time_boot_ms, values)
        if engage and (enc is None or enc.px4):
            self._request_guided()

    # -- mission ------------------------------------------------------------------------
    def _mission_step(self, now_s: float) -> None:
        """Send what the mission client asks for; adopt a completed download (module doc)."""
        for out in self.mission.poll(now_s):
            self.link.send_message(out)
        update = self.mission.take_update()
        if update is not None:
            self.adopt_mission(update)

    def adopt_mission(self, update: MissionUpdate) -> None:
        """A completed download: the leader flies it if it is a different mission."""
        self._reported_seq = None  # a new mission on the vehicle restarts its current item
        if update.route is None:
            self._point_seqs = self._loiter_seq = None
            if update.error is not None:
                print(f"agent {self.cfg.sysid}: vehicle mission not flyable ({update.error}); "
                      "keeping the route flown", file=sys.stderr, flush=True)
            return
        self._point_seqs = update.point_seqs
        self._loiter_seq = update.item_count - 1 if update.route.end == "loiter" else None
        if not self.row.is_leader:
            return  # followers keep their place about the leader (module doc)
        if not same_mission(update.route, self.guidance.route):
            self.guidance.set_route(update.route)
            self.mission_switches += 1

    def progress_seq(self) -> int | None:
        """The vehicle's item seq the leader flies to now (None: not known, see module doc)."""
        tracker = self.guidance.tracker
        seqs = self._point_seqs
        if tracker is None or seqs is None or len(seqs) != len(tracker.route.points_m):
            return None
        if tracker.loitering:
            return self._loiter_seq
        if tracker.route.end == "loop":
            return seqs[(tracker.leg + 1) % len(seqs)]
        return seqs[min(tracker.leg + 1, len(seqs) - 1)]

    def _report_progress(self) -> None:
        if not self.row.is_leader:
            return
        seq = self.progress_seq()
        if seq is not None and seq != self._reported_seq:
            self.link.send_message(self.mission.progress(seq))
            self._reported_seq = seq

    def compute(self, t_s: float) -> tuple[float, ...]:
        assert self.limits is not None and self.own.pos_ned_m is not None
        own = OwnState(self.cfg.sysid, self.own.pos_ned_m, self.own.vel_ned_mps)
        nbrs = self.neighbours.fresh(
            t_s, self.scenario.radio.neighbour_timeout_s, self.hears,
            max_extrapolation_s=self.scenario.radio.max_extrapolation_s)
        obstacles = self._obstacles(t_s)
        tau = heading_time_constant_s(self.params["YAW_KP"], self.params["YAW_KD"],
                                      self.scenario.cruise_speed_mps)
        v_nav = self.guidance.velocity(own, nbrs, t_s, self.limits, tau)
        v_corr = self.method.correction(own, nbrs, obstacles, self.row)
        v_cmd = np.asarray(v_nav, dtype=np.float64) + np.asarray(v_corr, dtype=np.float64)
        airspeed, heading, pitch = commands_from_velocity(v_cmd, self.limits,
                                                          fallback_heading_rad=self.own.yaw_rad)
        if self.cfg.output == "velocity":
            horizontal = airspeed * math.cos(pitch)
            return (horizontal * math.cos(heading), horizontal * math.sin(heading),
                    -airspeed * math.sin(pitch))
        assert self.attitude is not None
        out = self.attitude.update(airspeed, heading, pitch, self.own.airspeed_mps,
                                   self.own.yaw_rad, self.own.throttle, CONTROL_PERIOD_S)
        return (out.roll_rad, out.pitch_rad, out.yaw_rad, out.thrust)

    def _obstacles(self, t_s: float) -> Obstacles:
        """Obstacles are known from the scenario, as if sensed perfectly (positions at t)."""
        if not self.scenario.obstacles:
            return Obstacles.empty()
        centers = local_to_ned(self.scenario.obstacle_center_at(t_s))
        return Obstacles(centers, self._obstacle_radii_m, self._obstacle_vel_ned_mps)

    def _send(self, time_boot_ms: int, values: tuple[float, ...]) -> None:
        if self.cfg.output == "velocity":
            self.link.send_velocity(time_boot_ms, (values[0], values[1], values[2]))
        else:
            self.link.send_attitude(time_boot_ms, *values)

    # -- loop ---------------------------------------------------------------------------
    def heartbeat_lost(self) -> bool:
        hb = self.own.last_heartbeat_wall
        return hb is not None and time.monotonic() - hb > self.cfg.heartbeat_timeout_s

    def check_stop(self, started_wall: float, wait_first_s: float) -> int | None:
        """The agent's exit code once it must stop (message on stderr), else None."""
        if self.heartbeat_lost():
            self.stop_reason = (f"agent {self.cfg.sysid}: vehicle heartbeat lost for "
                                f"{self.cfg.heartbeat_timeout_s:g} s, exiting")
            print(self.stop_reason, file=sys.stderr, flush=True)
            # non-zero: a lost vehicle is a failure to whoever started us (`fsitl run` stops
            # its agents by SIGTERM at the end of a flight, before their watchdog fires)
            return 1
        if self.own.last_heartbeat_wall is None and time.monotonic() - started_wall > wait_first_s:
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


def run_agents(agents: Sequence[Agent], wait_first_s: float = 60.0) -> int:
    """Fly several independent agents from this process, one selector over all their links.

    Each pass drains every ready link, converts all positions drained at once, then hands
    each agent its own messages in arrival order and runs its housekeeping and watchdog
    exactly as a process of its own would. An agent that must stop closes its link; the
    others fly on. Returns when all have stopped or on SIGTERM / SIGINT: 1 if an agent never
    heard its vehicle or lost it, else 0.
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
    rc = 0
    # epoll where there is one: select() cannot watch descriptors above 1024
    selector = selectors.DefaultSelector()
    for agent in active:
        selector.register(agent.link.sock, selectors.EVENT_READ, agent)
    try:
        while active and not stop:
            try:
                ready = [key.data for key, _ in selector.select(0.1)]
            except InterruptedError:
                ready = []
            inbox = [(agent, agent.link.drain()) for agent in ready]
            states = _convert_positions(inbox)
            for a, (agent, msgs) in enumerate(inbox):
                for m, msg in enumerate(msgs):
                    agent.handle(msg, states.get((a, m)))
            still: list[Agent] = []
            for agent in active:
                agent.housekeeping()
                agent.poll_free_running()
                agent.link.flush()  # this pass's frames, one datagram
                code = agent.check_stop(started, wait_first_s)
                if code is None:
                    still.append(agent)
                else:
                    rc = max(rc, code)
                    selector.unregister(agent.link.sock)
                    agent.link.close()
            active = still
    finally:
        selector.close()
        for agent in agents:
            agent.link.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return rc
