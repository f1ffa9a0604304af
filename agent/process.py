"""The formation agent process: vehicle state in, a setpoint per control period out.

One agent flies one vehicle (sysid S) over its MAVLink link (``AgentLink``). Each control
period (20 Hz of the vehicle's simulation time, or one lockstep tick marker) it
1. takes its own state and the fresh states of the neighbours it hears (older than
   ``radio.neighbour_timeout_s`` are dropped),
2. asks the selected method for the field correction and guidance for the navigation
   velocity, turns the sum into V / heading / pitch saturated to the vehicle's limits, and
3. sends SET_POSITION_TARGET_LOCAL_NED (velocity) or SET_ATTITUDE_TARGET (attitude + thrust).

All timing is simulation time from the vehicle's messages; only the heartbeat watchdog
uses the wall clock (a vanished vehicle stops sending simulation time).
"""

from __future__ import annotations

import math
import signal
import sys
import time
from dataclasses import dataclass, field
from types import FrameType

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink

from agent.attitude import AttitudeController
from agent.guidance import Limits, commands_from_velocity, navigation_velocity
from agent.link import AgentLink
from agent.methods import NeighbourStates, Obstacles, OwnState, get_method
from agent.topology import topology_for
from scenarios import Scenario
from scenarios.frames import geodetic_to_ned, local_to_ned
from scenarios.links import CONTROL_PERIOD_S, MODE_GUIDED, VEHICLE_COMPID

LIMIT_PARAMS = ("ASPD_MIN", "ASPD_MAX", "ASPD_CRUISE", "LIM_ROLL_DEG", "LIM_PTCH_DEG")
ATTITUDE_PARAMS = ("SPD_KP", "SPD_KI", "SPD_KD", "YAW_KP", "YAW_KI", "YAW_KD")
# Streams the agent needs at the control rate, requested like any offboard program does.
STREAMS = (
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    mavlink.MAVLINK_MSG_ID_ATTITUDE,
    mavlink.MAVLINK_MSG_ID_VFR_HUD,
)
RETRY_WALL_S = 0.5


@dataclass
class AgentConfig:
    scenario: Scenario
    sysid: int
    method: str = "improved"
    output: str = "velocity"
    lockstep: bool = False
    listen_host: str = "127.0.0.1"
    port: int = 14540
    heartbeat_timeout_s: float = 3.0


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
    custom_mode: int = -1
    last_heartbeat_wall: float | None = None


@dataclass
class NeighbourTable:
    """Latest state heard of each neighbour, stamped with its own simulation time."""

    t_s: dict[int, float] = field(default_factory=dict)
    pos_ned_m: dict[int, NDArray[np.float64]] = field(default_factory=dict)
    vel_ned_mps: dict[int, NDArray[np.float64]] = field(default_factory=dict)

    def update(self, sysid: int, t_s: float, pos: NDArray[np.float64],
               vel: NDArray[np.float64]) -> None:
        if t_s >= self.t_s.get(sysid, -math.inf):
            self.t_s[sysid], self.pos_ned_m[sysid], self.vel_ned_mps[sysid] = t_s, pos, vel

    def fresh(self, now_s: float, timeout_s: float, allowed: set[int]) -> NeighbourStates:
        ids = sorted(i for i, t in self.t_s.items() if i in allowed and now_s - t <= timeout_s)
        if not ids:
            return NeighbourStates.empty()
        return NeighbourStates(
            np.array(ids, dtype=np.int64),
            np.array([self.pos_ned_m[i] for i in ids]),
            np.array([self.vel_ned_mps[i] for i in ids]),
        )


def _global_position_to_ned(scenario: Scenario, msg: mavlink.MAVLink_message) -> tuple[
        NDArray[np.float64], NDArray[np.float64]]:
    pos = geodetic_to_ned((msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3), scenario.home)
    vel = np.array([msg.vx, msg.vy, msg.vz], dtype=np.float64) * 0.01
    return np.asarray(pos, dtype=np.float64), vel


class Agent:
    """Wires link, vehicle view, neighbours, method and guidance for one drone."""

    def __init__(self, cfg: AgentConfig) -> None:
        self.cfg = cfg
        self.scenario = cfg.scenario
        self.link = AgentLink(cfg.sysid, cfg.listen_host, cfg.port)
        self.own = OwnView()
        self.neighbours = NeighbourTable()
        self.method = get_method(cfg.method)
        self.topology = topology_for(self.scenario, self.method)
        self.row = self.topology.row(cfg.sysid)
        self.hears = set(int(i) for i in self.row.ids)
        self.params: dict[str, float] = {}
        self.limits: Limits | None = None
        self.attitude: AttitudeController | None = None
        self.next_due_s = 0.0
        self.last_answered_ms = -1
        self.pending_marker_ms: int | None = None  # a tick marker seen before we were ready
        self.last_setpoint: tuple[int, tuple[float, ...]] | None = None
        self.setpoints_sent = 0
        self._last_retry_wall = -math.inf
        self._last_own_heartbeat_s = -math.inf
        self._streams_requested = False
        self.stop_reason: str | None = None

    # -- inputs -------------------------------------------------------------------------
    def handle(self, msg: mavlink.MAVLink_message) -> None:
        src = msg.get_srcSystem()
        kind = msg.get_type()
        if kind == "GLOBAL_POSITION_INT":
            pos, vel = _global_position_to_ned(self.scenario, msg)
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
            self.own.custom_mode = msg.custom_mode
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
        self._engage()

    def _engage(self) -> None:
        if not self.own.armed:
            self.link.send_command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        if self.own.custom_mode != MODE_GUIDED:
            base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
            self.link.send_command(mavlink.MAV_CMD_DO_SET_MODE, base, MODE_GUIDED)

    # -- control ------------------------------------------------------------------------
    def poll_free_running(self) -> None:
        """Outside lockstep: a setpoint each time sim time passes the next control period."""
        if self.cfg.lockstep or self.own.t_s < self.next_due_s:
            return
        self._tick(round(self.own.t_s * 1000))
        periods = math.floor(self.own.t_s / CONTROL_PERIOD_S + 1e-9) + 1
        self.next_due_s = periods * CONTROL_PERIOD_S

    def _tick(self, time_boot_ms: int) -> None:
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
        if self.own.custom_mode != MODE_GUIDED or not self.own.armed:
            self._engage()  # precedes the setpoint on the same socket, so it is applied first
        values = self.compute(time_boot_ms * 1e-3)
        self.last_answered_ms = time_boot_ms
        self.last_setpoint = (time_boot_ms, values)
        self._send(time_boot_ms, values)

    def compute(self, t_s: float) -> tuple[float, ...]:
        assert self.limits is not None and self.own.pos_ned_m is not None
        own = OwnState(self.cfg.sysid, self.own.pos_ned_m, self.own.vel_ned_mps)
        nbrs = self.neighbours.fresh(t_s, self.scenario.radio.neighbour_timeout_s, self.hears)
        obstacles = self._obstacles(t_s)
        v_nav = navigation_velocity(self.scenario, own, nbrs, self.row)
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
        obs = self.scenario.obstacles or []
        if not obs:
            return Obstacles.empty()
        centers = local_to_ned(self.scenario.obstacle_center_at(t_s))
        radii = np.array([o.radius_m for o in obs])
        vel = local_to_ned(np.array([
            o.velocity.as_array() if o.velocity is not None else np.zeros(3) for o in obs
        ]))
        return Obstacles(centers, radii, vel)

    def _send(self, time_boot_ms: int, values: tuple[float, ...]) -> None:
        if self.cfg.output == "velocity":
            self.link.send_velocity(time_boot_ms, (values[0], values[1], values[2]))
        else:
            self.link.send_attitude(time_boot_ms, *values)
        self.setpoints_sent += 1

    # -- loop ---------------------------------------------------------------------------
    def heartbeat_lost(self) -> bool:
        hb = self.own.last_heartbeat_wall
        return hb is not None and time.monotonic() - hb > self.cfg.heartbeat_timeout_s

    def run(self, wait_first_s: float = 60.0) -> int:
        started = time.monotonic()
        stop = False

        def _stop(_sig: int, _frame: FrameType | None) -> None:
            nonlocal stop
            stop = True

        signal.signal(signal.SIGTERM, _stop)
        signal.signal(signal.SIGINT, _stop)
        try:
            while not stop:
                for msg in self.link.receive(0.1):
                    self.handle(msg)
                self.housekeeping()
                self.poll_free_running()
                if self.heartbeat_lost():
                    self.stop_reason = (f"agent {self.cfg.sysid}: vehicle heartbeat lost for "
                                        f"{self.cfg.heartbeat_timeout_s:g} s, exiting")
                    break
                if (self.own.last_heartbeat_wall is None
                        and time.monotonic() - started > wait_first_s):
                    self.stop_reason = (f"agent {self.cfg.sysid}: no heartbeat from vehicle "
                                        f"{self.cfg.sysid} on port {self.cfg.port} within "
                                        f"{wait_first_s:g} s")
                    print(self.stop_reason, file=sys.stderr)
                    return 1
        finally:
            self.link.close()
        if self.stop_reason:
            print(self.stop_reason, file=sys.stderr)
        return 0
