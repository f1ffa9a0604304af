"""Many runs of one scenario in one set of arrays: the sweep engine behind 1,000-run tables.

One concern: flying R runs (the same scenario, each with its own seeded start perturbation
and radio seed) as one fleet of R x N aircraft in fdm/core.py's FleetCore, their agents as
agent/vector.py's VectorAgents, with no socket and no per-aircraft Python on the hot path.
Runs never interact: the core's aircraft are independent, and each run's agents hear only
their own fleet.

What it reproduces of a lockstep flight (batch/engine.py feeds the same things one agent at
a time): every tick the agents decode their own GLOBAL_POSITION_INT (integer units) and hear
their neighbours' through the radio model of fdm/radio.py, with each run's own seeded loss
draws (numpy default_rng(seed), one draw per edge per tick in the radio's edge order, as
there) and its constant latency; tick 0 arms and engages each vehicle as an agent does
(GUIDED before the first setpoint, or after it for PX4's OFFBOARD rule); setpoints are
float32 as on the wire. The GCS link's GLOBAL_POSITION_INT, VFR_HUD and SERVO_OUTPUT_RAW
streams are kept as arrays at their rates, and each run is reported from them (FlightLog via
gcs_tools' flight_from_arrays, in the caller). It is not bit for bit the per-run flight:
agent/vector.py sums a neighbourhood's weights in another order above 8 neighbours, so in
general runs agree to rounding and then to whatever the flight's dynamics make of it; in
every case tests/batch/test_stack.py flies, the integers are identical.

ORCA and CBF fly too: their solvers answer per agent (agent/vector.py PER_AGENT_METHODS),
on the vectorized neighbour states and guidance. Not covered, by ``unsupported``: what
agent/vector.py does not fly (attitude output), radio duplication or jitter (not scenario
options), mission uploads (a stacked leader flies the scenario's route, which is what the
vehicle's mission is unless a GCS uploads another).

Interface:
    unsupported(scenario, method, output="velocity") -> str | None
    RunStack(scenarios, method, duration_s, autopilot=DEFAULT_AUTOPILOT)   # R scenarios
        .agent_times() -> TickTimes   # each agent's share, after run()
        .agent_stats(k) -> [dict] (N,)  # run k's agents' method counters (CBF), after run()
        .run() -> StackResult(t_s, gpi (T, R, N, 6) int32, hud_t_s, hud (T', R, N, 4),
                              servo_t_s, servo (T'', R, N, 3), messages (R, N),
                              wall_s, agent_wall_s, ticks)
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from pymavlink.dialects.v20 import common as mavlink2

from agent import vector
from agent.limits import Limits
from agent.process import position_ints_to_ned
from agent.summary import TickTimes
from agent.vector import VectorAgents
from batch.engine import batch_refusal
from fdm.core import AUTOPILOT_RULES, FleetCore
from fdm.streams import STREAM_IDS, StreamSchedule
from scenarios import Scenario
from scenarios.autopilots import DEFAULT_PROFILE as DEFAULT_AUTOPILOT
from scenarios.autopilots import PROFILES
from scenarios.links import CONTROL_PERIOD_S, MODE_GUIDED

M = mavlink2
FloatArray = npt.NDArray[np.float64]
_GPI = M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
_HUD = M.MAVLINK_MSG_ID_VFR_HUD
_SERVO = M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW
_LIMIT_PARAMS = ("ASPD_MIN", "ASPD_MAX", "LIM_ROLL_DEG", "LIM_PTCH_DEG", "YAW_KP", "YAW_KD")
_SLACK_S = 1e-6  # fdm/radio.py's: a latency of k periods lands exactly k periods later


def unsupported(scenario: Scenario, method: str, output: str = "velocity") -> str | None:
    """Why a stack cannot fly these runs (None: it can)."""
    return vector.unsupported(scenario, method, output)


def _same_but_starts(a: Scenario, b: Scenario) -> bool:
    """Runs of one stack may differ only in their drones' starts and their seed."""
    da = a.model_dump(mode="json", exclude_none=True)
    db = b.model_dump(mode="json", exclude_none=True)
    for d in (da, db):
        d.pop("seed", None)
        for drone in d["drones"]:
            drone.pop("start", None)
    return da == db


@dataclass
class StackResult:
    t_s: FloatArray  # GCS GLOBAL_POSITION_INT sample times
    gpi: npt.NDArray[np.int32]  # (T, R, N, 6): lat e7, lon e7, alt mm, vx, vy, vz cm/s
    hud_t_s: FloatArray
    hud: npt.NDArray[np.float32]  # (T', R, N, 4): airspeed, groundspeed, throttle %, climb
    servo_t_s: FloatArray
    servo: npt.NDArray[np.int32]  # (T'', R, N, 3): aileron, elevator, throttle (us)
    messages: npt.NDArray[np.int64]  # (R, N): GCS messages each vehicle would have sent
    ticks: int
    wall_s: float
    agent_wall_s: float  # of which the agents' step (all R x N agents together)


class RunStack:
    """R runs of one scenario and method, flown together (module doc)."""

    def __init__(self, scenarios: Sequence[Scenario], method: str, duration_s: float,
                 autopilot: str = DEFAULT_AUTOPILOT, threads: int = 1) -> None:
        """``threads``: the physics' (fdm.loops InnerLoops.threads): more than 1 only where
        this stack has the process's cores to itself."""
        if not scenarios:
            raise ValueError("a run stack needs at least one run")
        base = scenarios[0]
        why = unsupported(base, method)
        if why is not None:
            raise ValueError(f"a run stack does not fly {why}")
        for k, sc in enumerate(scenarios[1:], start=1):
            if not _same_but_starts(base, sc):
                raise ValueError(f"run {k} differs from run 0 in more than starts and seed")
        self.scenarios = list(scenarios)
        self.method = method
        self.runs = r = len(scenarios)
        self.n = len(base.drone_ids)
        self.duration_us = round(duration_s * 1e6)
        refusal = batch_refusal(autopilot)
        if refusal is not None:
            raise ValueError(refusal)
        self.encoding = PROFILES[autopilot].encoding
        self.core = core = FleetCore(self._merged(), loss=0.0, latency_ms=0.0,
                                     rules=AUTOPILOT_RULES[autopilot])
        core.loops.use_threads(threads)
        params = {p: float(np.float32(core.params.get(0, found)))
                  for p in _LIMIT_PARAMS if (found := core.params.index_of(p)) is not None}
        self.agents = VectorAgents(base, method, r, Limits.from_params(params), params)
        radio = base.radio
        self.loss = float(radio.loss)
        # fdm/radio.py: delivered at the first tick t with t_sent + latency <= t + slack
        latency_s = radio.latency_ms / 1000.0
        self.delay_ticks = max(0, math.ceil((latency_s - _SLACK_S) / CONTROL_PERIOD_S - 1e-9))
        self.rngs = [np.random.default_rng(sc.seed) for sc in scenarios]
        self.n_radio_edges = len(self.agents.radio_edges)

    def agent_times(self) -> TickTimes:
        """One agent's tick count and its share of the vectorized step's CPU (the step over
        every agent of every run), for the runs' exit summaries (agent.summary)."""
        a = self.agents
        share = 1.0 / (self.runs * self.n)
        return TickTimes(a.ticks, a.compute_cpu_s * share, a.avoidance_cpu_s * share)

    def agent_stats(self, run: int) -> list[dict[str, float]]:
        """Run ``run``'s agents' method counters (``method.stats()``), in drone order."""
        return self.agents.method_stats()[run * self.n:(run + 1) * self.n]

    def _merged(self) -> Scenario:
        """One scenario holding every run's drones (ids 1..R*N), for the core only: the
        core's own radio is not used (the runs' radios are drawn here) and no topology."""
        base = self.scenarios[0]
        slot = {s: k for k, s in enumerate(base.drone_ids)}
        drones = []
        for k, sc in enumerate(self.scenarios):
            for d in sc.drones:
                drones.append(d.model_copy(update={"id": k * self.n + slot[d.id] + 1}))
        topology = base.topology.model_copy(update={"edges": [], "range_m": None,
                                                    "edge_weights": None})
        return base.model_copy(update={"drones": drones, "topology": topology})

    def run(self) -> StackResult:
        core, agents = self.core, self.agents
        r, n = self.runs, self.n
        wall0 = time.monotonic()
        agent_wall = 0.0
        gcs = StreamSchedule()
        gpi_t: list[float] = []
        gpi_rows: list[npt.NDArray[np.int32]] = []
        hud_t: list[float] = []
        hud_rows: list[npt.NDArray[np.float32]] = []
        servo_t: list[float] = []
        servo_rows: list[npt.NDArray[np.int32]] = []
        messages = np.zeros(r * n, dtype=np.int64)
        sent: list[tuple[float, FloatArray, FloatArray, npt.NDArray[np.bool_]]] = []
        home = self.scenarios[0].home
        ticks = 0
        while core.t_us < self.duration_us:
            tel = core.snapshot()
            t_s = (tel.time_boot_ms & 0xFFFFFFFF) * 1e-3
            ints = np.concatenate((np.stack((tel.lat_e7, tel.lon_e7, tel.alt_msl_mm), axis=1),
                                   tel.vel_cms), axis=1)
            pos, vel = position_ints_to_ned(ints.astype(np.float64), home)
            due = [STREAM_IDS[k] for k in gcs.due(core.t_us)]
            messages += len(due)
            for i in core.eventful:  # the STATUSTEXTs each would have sent
                messages[i] += len(core.events[i])
                core.events[i].clear()
            core.eventful.clear()
            now = tel.time_boot_ms * 1e-3
            if _GPI in due:
                gpi_t.append(now)
                gpi_rows.append(ints.astype(np.int32).reshape(r, n, 6))
            if _HUD in due:
                hud_t.append(now)
                hud_rows.append(np.stack((tel.airspeed_mps, tel.groundspeed_mps,
                                          tel.throttle_pct, tel.climb_mps), axis=1)
                                .astype(np.float32).reshape(r, n, 4))
            if _SERVO in due:
                servo_t.append(now)
                servo_rows.append(tel.servo_us.astype(np.int32).reshape(r, n, 3))
            started = time.monotonic()
            self._radio(sent, t_s, pos, vel)
            yaw = np.asarray(tel.yaw_rad, dtype=np.float32).astype(np.float64)
            v = agents.setpoints(t_s, pos, vel, yaw)
            v = v.astype(np.float32).astype(np.float64)  # SET_POSITION_TARGET's floats
            agent_wall += time.monotonic() - started
            if ticks == 0:
                self._engage_and_fly(v)
            else:
                core.set_velocities(v)
            core.step()
            ticks += 1

        def stacked(rows: list[npt.NDArray[np.generic]], shape: tuple[int, ...],
                    dtype: type) -> npt.NDArray[np.generic]:
            return np.stack(rows) if rows else np.zeros((0, r, n, *shape), dtype=dtype)

        return StackResult(
            t_s=np.array(gpi_t), gpi=stacked(gpi_rows, (6,), np.int32),  # type: ignore[arg-type]
            hud_t_s=np.array(hud_t), hud=stacked(hud_rows, (4,), np.float32),  # type: ignore[arg-type]
            servo_t_s=np.array(servo_t),
            servo=stacked(servo_rows, (3,), np.int32),  # type: ignore[arg-type]
            messages=messages.reshape(r, n), ticks=ticks, wall_s=time.monotonic() - wall0,
            agent_wall_s=agent_wall)

    def _radio(self, sent: list[tuple[float, FloatArray, FloatArray, npt.NDArray[np.bool_]]],
               t_s: float, pos: FloatArray, vel: FloatArray) -> None:
        """Submit this tick's states on every edge (each run's loss draws), deliver what
        the constant latency makes due now (fdm/radio.py's model)."""
        e0 = self.n_radio_edges
        if e0 == 0:
            return
        if self.loss > 0.0:
            kept = np.stack([g.random(e0) >= self.loss for g in self.rngs])
        else:  # fdm/radio.py draws even then, but nothing depends on those draws
            kept = np.ones((self.runs, e0), dtype=bool)
        sent.append((t_s, pos, vel, kept))
        if len(sent) > self.delay_ticks:
            t_sent, p, v, mask = sent.pop(0)
            self.agents.hear(mask, np.full(self.runs, t_sent), p, v)

    def _engage_and_fly(self, v: FloatArray) -> None:
        """Tick 0 as each agent does it: arm, GUIDED (OFFBOARD after the setpoint, for PX4:
        it needs one received first), the first setpoint."""
        core = self.core
        px4 = self.encoding.px4
        for i in range(core.n):
            core.set_armed(i, True)
            if not px4:
                core.request_mode(i, MODE_GUIDED)
        core.set_velocities(v)
        if px4:
            for i in range(core.n):
                core.request_mode(i, MODE_GUIDED)
