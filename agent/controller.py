"""The formation agent's control part, without sockets: vehicle view in, a setpoint at t out.

One concern: what one agent decides. It holds the agent's own view of its vehicle, the
neighbour table, guidance, the method, the vehicle's limits (from its parameters) and the
mission tracking (the mission client's state machine and the leader's progress report). It
never touches a socket: agent/process.py's ``Agent`` is the thin MAVLink link around it, and
an engine without sockets (batch/) feeds it the same values the link would decode.

Interface:
    compile_kernels()                    # the agent's numba kernels, loaded or compiled once
    OwnView                              # the latest state of the agent's own vehicle
    AgentController(scenario, sysid, method="improved", output="velocity", topology=None)
        inputs:  .own_position(time_boot_ms, pos, vel), .own_attitude(time_boot_ms, r, p, y),
                 .own_hud(airspeed_mps, throttle), .own_status(armed, mode, autopilot),
                 .neighbour(sysid, t_s, pos, vel), .neighbours_heard(sysids, t_s, pos, vel),
                 .set_param(name, value), .clock(ms)
        set-up:  .needed_params(), .ready()
        control: .restart_loops()   # a hand-over: the companion loops start again, bumpless
                 .mission_step(now_s) -> [messages to the vehicle]  (adopts a download)
                 .engage_needed() -> (arm, guided)   # requests the vehicle still needs
                 .guided_request() -> DO_SET_MODE params; .request_order() -> (before, after)
                 .compute(t_s) -> setpoint values     # velocity NED, roll/pitch/yaw/thrust,
                                                      # or airspeed/heading/pitch (guided-slew)
                 .progress_message() -> MISSION_SET_CURRENT | None  (leader, when it changes)
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink

from agent.attitude import AttitudeController
from agent.guidance import FormationGuidance, commands_from_velocity
from agent.limits import Limits
from agent.methods import Envelope, Obstacles, OwnState, new_method
from agent.mission_client import MissionClient, MissionUpdate
from agent.neighbours import NeighbourTable
from agent.slots import heading_time_constant_s
from agent.summary import TickTimes
from agent.topology import Topology, topology_for
from agent.wind import WindEstimate
from scenarios import Scenario
from scenarios.frames import local_to_ned
from scenarios.links import CONTROL_PERIOD_S, MODE_FAILSAFE, MODE_GUIDED
from scenarios.modes import FLAG_GUIDED_ENABLED, Encoding, encoding_of
from scenarios.route import Route

# The yaw gains give the heading loop's lag, which sets the slot-keeping bandwidth.
LIMIT_PARAMS = ("ASPD_MIN", "ASPD_MAX", "ASPD_CRUISE", "LIM_ROLL_DEG", "LIM_PTCH_DEG", "YAW_KP",
                "YAW_KD")
ATTITUDE_PARAMS = ("SPD_KP", "SPD_KI", "SPD_KD", "YAW_KP", "YAW_KI", "YAW_KD")
# Mission items carry lat / lon in 1e-7 deg (1.1 cm: <= 0.6 cm of rounding per axis) and
# float32 altitude, speed and radius: a downloaded route within these of the one flown is the
# same mission. A real change of a waypoint is metres; comparing geometry rather than
# mission_id also keeps the leader on course when a GCS re-uploads the same route encoded
# differently (other item order, a relative-altitude frame).
ROUTE_MATCH_M = 0.05
SPEED_MATCH_MPS = 1e-3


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
    was_guided: bool = False  # seen GUIDED once: a later HOLD is a pilot's (engage_needed)
    last_heartbeat_wall: float | None = None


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


_compiled = False


def compile_kernels() -> None:
    """Compile (or load from numba's cache) the agent's kernels (agent.neighbours,
    agent.field, agent.guidance, scenarios.frame_kernels) by calling each once: a controller
    does it when built, before its link starts, so a first compile (seconds, once per install
    or source change) never stalls a tick."""
    global _compiled
    if _compiled:
        return
    from agent.field import PairFieldParams, pair_corrections, pair_vectors
    from agent.guidance import GuidanceConfig, _consensus_usual, route_velocities
    from agent.neighbours import propagate_arc, turn_rates_radps
    from scenarios.frames import geodetic_to_ned, ned_to_geodetic
    from scenarios.schema import Home

    one, row = np.ones(1), np.ones((1, 3))
    params = PairFieldParams(1.0, 2.0, 1.0, 1.0, 1.0)
    pair_corrections(np.zeros(3), row, one, one, params, own_id=1, nbr_ids=[2])
    pair_vectors(row, one, one, params, np.ones(1, dtype=np.int64), np.ones(1, dtype=np.int64))
    turn_rates_radps(one, one, row, row, max_bank_rad=0.5, window_s=1.0, min_speed_mps=1.0)
    propagate_arc(row, row, one, one)
    table = NeighbourTable()
    table.update(2, 0.0, np.zeros(3), np.zeros(3))
    table.fresh(0.0, 1.0, frozenset({2}), max_extrapolation_s=1.0)
    route_velocities(row, np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]), 1.0, GuidanceConfig())
    ids = np.ones(1, dtype=np.int64)
    _consensus_usual(ids, ids, one, row, row, np.zeros(3), 1.0, 1.0, np.empty(3))
    home = Home(lat_deg=0.0, lon_deg=0.0, alt_m=0.0)
    geodetic_to_ned(ned_to_geodetic(row, home), home)
    _compiled = True


class AgentController:
    """One drone's own view, neighbours, guidance, method, limits and mission tracking."""

    def __init__(self, scenario: Scenario, sysid: int, method: str = "improved",
                 output: str = "velocity", topology: Topology | None = None) -> None:
        """``topology``: the method's rows for this scenario, when a host shares one."""
        compile_kernels()
        self.scenario = scenario
        self.sysid = sysid
        self.output = output
        self.method = new_method(method)  # its own instance: CBF keeps state per agent
        self.topology = topology if topology is not None else topology_for(scenario, self.method)
        self.own = OwnView()
        self.neighbours = NeighbourTable()
        self.row = self.topology.row(sysid)
        self.hears = frozenset(int(i) for i in self.row.ids)
        self.guidance = FormationGuidance(scenario, self.row, sysid)
        self.params: dict[str, float] = {}
        self.limits: Limits | None = None
        self.attitude: AttitudeController | None = None
        # A companion closing the loops on a real airframe flies air-relative
        # (Profile.air_relative): the guidance's velocity less the wind (agent.wind), and the
        # pitch of the flight path plus the angle of attack flown (agent.attitude); fsitl's
        # own vehicles track the commanded flight path in still-air terms
        self.air_relative = False
        self.wind = WindEstimate()
        self.times = TickTimes()  # CPU per tick, for the exit summary (agent.summary)
        self.mission = MissionClient(sysid, scenario.home)
        self.mission_switches = 0  # downloads that changed the leader's route
        # Item seqs of the flown route's points on the vehicle (None: the vehicle's mission
        # is not known to be the one flown, so MISSION_CURRENT cannot name our leg).
        self._point_seqs: tuple[int, ...] | None = None
        self._loiter_seq: int | None = None
        self._reported_seq: int | None = None
        # Obstacle radii and velocities are the scenario's constants: built once, not per tick
        obs = scenario.obstacles or []
        self._no_obstacles = Obstacles.empty()  # its arrays are only read
        self._obstacle_radii_m = np.array([o.radius_m for o in obs])
        self._obstacle_vel_ned_mps = local_to_ned(np.array([
            o.velocity.as_array() if o.velocity is not None else np.zeros(3) for o in obs
        ]).reshape(-1, 3))

    # -- inputs -------------------------------------------------------------------------
    def clock(self, time_boot_ms: int) -> None:
        self.own.t_s = max(self.own.t_s, time_boot_ms * 1e-3)
        # the table's clock: no neighbour sample dated beyond it (agent/neighbours.py)
        self.neighbours.clock_s = max(self.own.t_s, 0.0)

    def own_position(self, time_boot_ms: int, pos_ned_m: NDArray[np.float64],
                     vel_ned_mps: NDArray[np.float64]) -> None:
        self.own.pos_ned_m, self.own.vel_ned_mps = pos_ned_m, vel_ned_mps
        self.clock(time_boot_ms)

    def own_attitude(self, time_boot_ms: int, roll_rad: float, pitch_rad: float,
                     yaw_rad: float) -> None:
        self.own.roll_rad, self.own.pitch_rad, self.own.yaw_rad = roll_rad, pitch_rad, yaw_rad
        self.clock(time_boot_ms)

    def own_hud(self, airspeed_mps: float, throttle: float) -> None:
        self.own.airspeed_mps, self.own.throttle = airspeed_mps, throttle

    def own_status(self, armed: bool, mode: int | None, autopilot: int | None = None) -> None:
        """A heartbeat: arming, the mode decoded (scenarios.modes), the autopilot it names."""
        self.own.armed, self.own.mode, self.own.autopilot = armed, mode, autopilot
        if mode == MODE_GUIDED:
            self.own.was_guided = True

    def neighbour(self, sysid: int, t_s: float, pos_ned_m: NDArray[np.float64],
                  vel_ned_mps: NDArray[np.float64]) -> None:
        self.neighbours.update(sysid, t_s, pos_ned_m, vel_ned_mps)

    def neighbours_heard(self, sysids: Sequence[int], t_s: NDArray[np.float64],
                         pos_ned_m: NDArray[np.float64], vel_ned_mps: NDArray[np.float64]) -> None:
        """``neighbour`` of each row, in order (a host's pass: many at once)."""
        self.neighbours.update_many(sysids, t_s, pos_ned_m, vel_ned_mps)

    def set_param(self, name: str, value: float) -> None:
        """A PARAM_VALUE: the vehicle announces a changed parameter on every link, so a
        ground station's PARAM_SET reaches the limits (and gains) flown from then on."""
        changed = self.params.get(name) != value
        self.params[name] = value
        if changed and self.limits is not None and name in self.needed_params():
            self._build_limits()

    # -- set-up -------------------------------------------------------------------------
    def needed_params(self) -> tuple[str, ...]:
        return LIMIT_PARAMS + (ATTITUDE_PARAMS if self.output == "attitude" else ())

    def ready(self) -> bool:
        """Limits known: the agent only commands what the airframe says it can fly."""
        if self.limits is not None:
            return True
        if any(p not in self.params for p in self.needed_params()):
            return False
        self._build_limits()
        return True

    def _build_limits(self) -> None:
        self.limits = Limits.from_params(self.params)
        if self.output == "attitude":
            previous = self.attitude
            self.attitude = self._attitude_controller(self.limits)
            if previous is not None and previous.initialised:
                # new gains and bank limit, the same trim: no thrust step at the change
                self.attitude.thrust_trim = previous.thrust_trim
                self.attitude.initialised = True

    def restart_loops(self) -> None:
        """The vehicle was just handed over: the attitude loops start from what it flies now
        (their integrators ran while the vehicle ignored them)."""
        if self.limits is not None and self.output == "attitude":
            self.attitude = self._attitude_controller(self.limits)

    def _attitude_controller(self, limits: Limits) -> AttitudeController:
        ctl = AttitudeController.from_params(self.params, limits.roll_limit_rad)
        ctl.estimate_pitch_trim = self.air_relative
        return ctl

    def engage_needed(self) -> tuple[bool, bool]:
        """(arm, guided): the requests its view of the vehicle says are still needed. GUIDED
        (OFFBOARD) at start and after a failsafe took the vehicle out of it; not when a
        pilot chose another mode after the agent flew (a GCS's HOLD, go-to or mission): an
        offboard program leaves a pilot's choice to the pilot."""
        mode = self.own.mode
        guided = mode != MODE_GUIDED and (mode == MODE_FAILSAFE or not self.own.was_guided)
        return (not self.own.armed, guided)

    def _encoding(self) -> Encoding | None:
        return None if self.own.autopilot is None else encoding_of(self.own.autopilot)

    def guided_request(self) -> tuple[float, float, float]:
        """DO_SET_MODE param1..3 for GUIDED in the encoding the vehicle's heartbeat names;
        before any heartbeat, the generic request (GUIDED_ENABLED, no custom mode), which
        fsitl reads either way."""
        enc = self._encoding()
        return enc.request(MODE_GUIDED) if enc is not None else (FLAG_GUIDED_ENABLED, 0.0, 0.0)

    def request_order(self) -> tuple[bool, bool]:
        """(before, after) the setpoint of its tick, where the GUIDED request goes: a generic
        vehicle is switched first and flies the setpoint; PX4 enters OFFBOARD only with a
        setpoint received, so after it (and flies that setpoint at once). Not knowing yet,
        both: either way the tick flies the same."""
        enc = self._encoding()
        return (enc is None or not enc.px4, enc is None or enc.px4)

    # -- mission ------------------------------------------------------------------------
    def mission_step(self, now_s: float) -> list[mavlink.MAVLink_message]:
        """What the mission client asks to send; adopts a completed download (see
        agent/process.py's module doc)."""
        out = self.mission.poll(now_s)
        update = self.mission.take_update()
        if update is not None:
            self.adopt_mission(update)
        return out

    def adopt_mission(self, update: MissionUpdate) -> None:
        """A completed download: the leader flies it if it is a different mission."""
        self._reported_seq = None  # a new mission on the vehicle restarts its current item
        if update.route is None:
            self._point_seqs = self._loiter_seq = None
            if update.error is not None:
                print(f"agent {self.sysid}: vehicle mission not flyable ({update.error}); "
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

    def progress_message(self) -> mavlink.MAVLink_message | None:
        """MISSION_SET_CURRENT when the leader's item changed since it last said so."""
        if not self.row.is_leader:
            return None
        seq = self.progress_seq()
        if seq is None or seq == self._reported_seq:
            return None
        self._reported_seq = seq
        return self.mission.progress(seq)

    # -- control ------------------------------------------------------------------------
    def compute(self, t_s: float) -> tuple[float, ...]:
        """The setpoint at t_s: velocity NED (m/s), or roll, pitch, yaw (rad) and thrust."""
        assert self.limits is not None and self.own.pos_ned_m is not None
        started_cpu = time.thread_time()
        try:
            return self._compute(t_s, self.limits, self.own.pos_ned_m)
        finally:
            self.times.ticks += 1
            self.times.compute_cpu_s += time.thread_time() - started_cpu

    def _compute(self, t_s: float, limits: Limits, pos_ned_m: NDArray[np.float64]
                 ) -> tuple[float, ...]:
        own = OwnState(self.sysid, pos_ned_m, self.own.vel_ned_mps)
        radio = self.scenario.radio
        nbrs = self.neighbours.fresh(t_s, radio.neighbour_timeout_s, self.hears,
                                     max_extrapolation_s=radio.max_extrapolation_s)
        obstacles = self._obstacles(t_s)
        tau = heading_time_constant_s(self.params["YAW_KP"], self.params["YAW_KD"],
                                      self.scenario.cruise_speed_mps)
        v_nav = self.guidance.velocity(own, nbrs, t_s, limits, tau)
        started_cpu = time.thread_time()
        v_cmd = self.method.velocity(v_nav, own, nbrs, obstacles, self.row, Envelope(limits, tau))
        self.times.avoidance_cpu_s += time.thread_time() - started_cpu
        course = None
        if self.air_relative and self.output != "velocity":
            # the loops fly air-relative: the guidance's ground velocity less the wind
            self.wind.update(self.own.vel_ned_mps, self.own.airspeed_mps, self.own.yaw_rad,
                             CONTROL_PERIOD_S)
            course = math.atan2(float(v_cmd[1]), float(v_cmd[0]))
            v_cmd = v_cmd - self.wind.ned_mps
        airspeed, heading, pitch = commands_from_velocity(v_cmd, limits,
                                                          fallback_heading_rad=self.own.yaw_rad)
        if self.output == "velocity":
            horizontal = airspeed * math.cos(pitch)
            return (horizontal * math.cos(heading), horizontal * math.sin(heading),
                    -airspeed * math.sin(pitch))
        if self.output == "guided-slew":  # the autopilot closes every loop (agent.slew)
            # ArduPlane's CHANGE_HEADING takes the course over the ground: it corrects for
            # the wind itself; CHANGE_SPEED takes the airspeed
            return (airspeed, heading if course is None else course, pitch)
        assert self.attitude is not None
        vel = self.own.vel_ned_mps
        flight_path = math.atan2(-float(vel[2]), math.hypot(float(vel[0]), float(vel[1])))
        out = self.attitude.update(airspeed, heading, pitch, self.own.airspeed_mps,
                                   self.own.yaw_rad, self.own.throttle, CONTROL_PERIOD_S,
                                   self.own.pitch_rad, flight_path)
        return (out.roll_rad, out.pitch_rad, out.yaw_rad, out.thrust)

    def _obstacles(self, t_s: float) -> Obstacles:
        """Obstacles are known from the scenario, as if sensed perfectly (positions at t)."""
        if not self.scenario.obstacles:
            return self._no_obstacles
        centers = local_to_ned(self.scenario.obstacle_center_at(t_s))
        return Obstacles(centers, self._obstacle_radii_m, self._obstacle_vel_ned_mps)
