"""Many agents' control step in one set of arrays: R copies of a scenario's fleet at once.

One concern: what ``AgentController.compute`` decides, for M = R x N agents per call, where
the fleets (runs of a sweep) never hear each other. It covers the field methods (improved,
traditional, no-weights, no-velocity-term) under ``guidance: consensus`` or ``slots`` with
velocity output, which is every paper-style scenario of Table 3 and the turning ones, and
ORCA and CBF, whose solvers answer one agent at a time (``PER_AGENT_METHODS``: the same
method objects as AgentController's, called on each agent's slice of the vectorized
neighbour states and guidance); ``unsupported(...)`` names what it does not cover
(attitude output), which AgentController flies.

The same pieces as the per-agent path, on arrays:
- the neighbour table (agent/neighbours.py's rule: the newest sample and the one before it
  in time, an older one ignored), one row per radio edge; ``fresh`` as there: dropped past
  the timeout, propagated along the arc by ``turn_rates_radps`` and ``propagate_arc``;
- consensus guidance (agent/guidance.py): the leader on the route carrot
  (``route_velocities``, bit for bit ``route_velocity``), followers the a_ij-weighted mean of
  the fresh neighbours' velocities plus the rejoin pull beyond r_max;
- slots guidance (FormationGuidance): the leaders on their route trackers, the followers
  hearing their leader in their slots, frozen from the converged shape when the scenario
  gives none, the others on consensus (agent/vector_slots.py, row by row the per-agent
  RouteTracker and SlotFollower);
- the method's correction (agent/methods.py FieldMethod): the pair field through
  agent/field.py's ``pair_vectors``, bounded per agent, plus ``batch_obstacle_corrections``;
- velocity -> (airspeed, heading, pitch) saturated as ``commands_from_velocity`` -> the
  velocity setpoint the agent sends.
The arithmetic is the per-agent code's, element by element, except one sum: the per-agent
weight sum over neighbours is numpy's pairwise sum, exact-order only up to 8 terms, where
the step's bincount adds in order. So setpoints are bit for bit the per-agent ones for up
to 8 neighbours, and equal to rounding beyond (tests/agent/test_vector.py); in flight the
GLOBAL_POSITION_INT integers have been identical in every case tested
(tests/batch/test_stack.py).

Interface:
    unsupported(scenario, method, output="velocity") -> str | None   # None: covered
    VectorAgents(scenario, method, runs, limits, params=None, topology=None)
        # params: YAW_KP, YAW_KD; topology: the method's rows when already built (a host's)
                        (the heading lag; needed for slots guidance)
        .radio_edges -> (E0, 2) (hearer index, source index) within one fleet, the fdm
                        radio's edge order (loss draws are made per edge in this order)
        .hear(delivered (R, E0) bool, t_s (R,), pos (R*N, 3), vel (R*N, 3))  # at sample time
        .setpoints(t_s, pos (R*N, 3), vel (R*N, 3), yaw (R*N,)) -> (R*N, 3) velocity NED
        .ticks, .compute_cpu_s, .avoidance_cpu_s   # CPU of all agents' steps / field part
        .method_stats() -> [dict] (M,)   # each agent's method counters (CBF's infeasible ticks)
        .step(t_s, pos, vel, yaw, table: EdgeTable, leader) -> (M, 3)   # any M agents' edges
    controllers_setpoints(agents, ctls, t_s) -> (M, 3)   # several AgentControllers at once
    host_eligible(agents, ctl) -> bool                   # (an agent host's followers)
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from agent.field import batch_obstacle_corrections, pair_vectors
from agent.guidance import FormationGuidance, GuidanceConfig, route_velocities
from agent.limits import Limits
from agent.methods import (
    CbfMethod,
    Envelope,
    FieldMethod,
    OrcaMethod,
    Others,
    cbf_filtered,
    get_method,
)
from agent.neighbours import HostNeighbours, NeighbourTable, propagate_arc, turn_rates_radps
from agent.slots import heading_time_constant_s, slot_offsets_frd
from agent.topology import Topology, topology_for
from agent.topology_row import TopologyRow
from agent.vector_slots import VectorSlotFollowers, VectorTracker
from scenarios import Scenario
from scenarios.frames import local_to_ned
from scenarios.kernels import jit
from scenarios.route import Route

if TYPE_CHECKING:
    from agent.controller import AgentController

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

# The per-agent field methods this module reproduces on arrays.
VECTOR_METHODS = ("improved", "traditional", "no-weights", "no-velocity-term")
# Methods whose answer is a solver's, one agent at a time (RVO2-3D, a QP): everything before
# it (neighbour table, guidance, CBF's field) is vectorized, and the solver runs per agent on
# that agent's rows (OrcaMethod.velocities, cbf_filtered), CBF with one instance per agent
# (its warm start and counters).
PER_AGENT_METHODS = ("orca", "cbf")


def unsupported(scenario: Scenario, method: str, output: str = "velocity") -> str | None:
    """Why these agents cannot fly ``scenario`` with ``method`` (None: they can)."""
    if method not in VECTOR_METHODS + PER_AGENT_METHODS:
        known = ", ".join(VECTOR_METHODS + PER_AGENT_METHODS)
        return f"method {method} (vectorized: {known})"
    if scenario.guidance not in ("consensus", "slots"):
        return f"guidance {scenario.guidance} (vectorized: consensus, slots)"
    if output != "velocity":
        return f"output {output} (vectorized: velocity)"
    if GuidanceConfig().slot_gain_per_s > 0.0:
        return "a slot gain in the consensus guidance"
    return None


@jit
def hear_edges(mask: BoolArray, t_run_s: FloatArray, e0: int, source: IntArray,
               pos: FloatArray, vel: FloatArray, t_s: FloatArray, prev_t_s: FloatArray,
               tab_pos: FloatArray, tab_vel: FloatArray, prev_vel: FloatArray) -> None:
    """NeighbourTable.update's rule on every delivered edge e (``mask``), in place: a newer
    sample moves the held one to prev; an equal time refreshes the sample and keeps prev.
    Edge e is of run e // e0, sampled at t_run_s[run], its source's row ``source[e]``."""
    for e in range(mask.size):
        if not mask[e]:
            continue
        t_new = t_run_s[e // e0]
        held = t_s[e]
        if t_new > held:
            prev_t_s[e] = held
            for a in range(3):
                prev_vel[e, a] = tab_vel[e, a]
        if t_new >= held:
            t_s[e] = t_new
            j = source[e]
            for a in range(3):
                tab_pos[e, a] = pos[j, a]
                tab_vel[e, a] = vel[j, a]


@dataclass
class EdgeTable:
    """Neighbour samples per (hearer, source) edge, NeighbourTable's fields as columns, with
    the hearer's topology row values for that source."""

    hearer: IntArray  # (E,) index of the hearing agent in the step's arrays
    hearer_id: IntArray  # (E,) its sysid (orients coincident pairs)
    source_id: IntArray  # (E,)
    w: FloatArray  # a_ij
    k: FloatArray  # k_ij
    desired_m: FloatArray  # d_ij
    t_s: FloatArray  # newest sample's time (-inf: never heard)
    pos: FloatArray  # (E, 3)
    vel: FloatArray  # (E, 3)
    prev_t_s: FloatArray  # the sample before it
    prev_vel: FloatArray  # (E, 3)


def _bincount3(index: IntArray, values: FloatArray, n: int) -> FloatArray:
    """Row sums of (P, 3) values into n bins."""
    return np.stack([np.bincount(index, weights=values[:, a], minlength=n) for a in range(3)],
                    axis=1)


def _bound_rows(v: FloatArray, max_norm: float) -> FloatArray:
    """Each row scaled down (direction kept) to |v| <= max_norm, as methods.bound_norm."""
    n = np.sqrt(np.einsum("ij,ij->i", v, v))
    scale = np.where(n <= max_norm, 1.0, max_norm / np.where(n > 0.0, n, 1.0))
    result: FloatArray = v * scale[:, None]
    return result


class VectorAgents:
    """R fleets of one scenario's agents, flying one field method (module doc)."""

    def __init__(self, scenario: Scenario, method: str, runs: int, limits: Limits,
                 params: Mapping[str, float] | None = None,
                 topology: Topology | None = None) -> None:
        why = unsupported(scenario, method)
        if why is not None:
            raise ValueError(f"vectorized agents do not fly {why}")
        self.scenario = sc = scenario
        self.method = m = get_method(method)
        assert isinstance(m, FieldMethod)
        params = params or {}
        self.limits = limits
        self.cfg = GuidanceConfig()
        self.runs = runs
        ids = sc.drone_ids
        n = self.n = len(ids)
        index = {s: k for k, s in enumerate(ids)}
        if topology is None or topology.method != m.name or topology.ids != tuple(ids):
            topology = topology_for(sc, m)
        rows = [topology.row(s) for s in ids]
        # The fdm radio's edges (fdm/radio.py radio_edges: i hears j, the scenario's rule),
        # in its order; the table keeps those the method's row hears (others are ignored by
        # the per-agent ``fresh`` too, but still cost a loss draw each).
        radio = [(index[i], index[j]) for i in ids for j in sc.neighbours(i)]
        self.radio_edges = np.array(radio, dtype=np.int64).reshape(-1, 2)
        used, w, k, d = [], [], [], []
        for e, (hi, sj) in enumerate(radio):
            row = rows[hi]
            pos = np.flatnonzero(row.ids == ids[sj])
            if pos.size:
                used.append(e)
                w.append(row.weights[pos[0]])
                k.append(row.k[pos[0]])
                d.append(row.desired_distances_m[pos[0]])
        self._used = np.array(used, dtype=np.int64)
        e0 = len(used)
        total = runs * e0
        ids_arr = np.array(ids, dtype=np.int64)
        offsets = (np.arange(runs, dtype=np.int64) * n)[:, None]  # (R, 1)
        self.table = EdgeTable(
            hearer=(self.radio_edges[self._used, 0][None, :] + offsets).ravel(),
            hearer_id=np.tile(ids_arr[self.radio_edges[self._used, 0]], runs),
            source_id=np.tile(ids_arr[self.radio_edges[self._used, 1]], runs),
            w=np.tile(np.array(w, dtype=np.float64), runs),
            k=np.tile(np.array(k, dtype=np.float64), runs),
            desired_m=np.tile(np.array(d, dtype=np.float64), runs),
            t_s=np.full(total, -math.inf), pos=np.zeros((total, 3)), vel=np.zeros((total, 3)),
            prev_t_s=np.full(total, -math.inf), prev_vel=np.zeros((total, 3)))
        self.source = (self.radio_edges[self._used, 1][None, :] + offsets).ravel()
        self.pair_params = rows[0].pair_params
        self.obstacle_params = rows[0].obstacle_params
        self.max_correction_mps = rows[0].max_correction_mps
        self.leader = np.tile(np.array([r.is_leader for r in rows]), runs)
        self.m = runs * n
        # CPU of setpoints() (all agents) and of its method part, for the runs' summaries
        self.compute_cpu_s = 0.0
        self.avoidance_cpu_s = 0.0
        self.ticks = 0
        self._rules = NeighbourTable()  # its bank, window and speed constants
        route = local_to_ned(np.array([p.as_array() for p in sc.route])).reshape(-1, 3)
        self.route_ned = route
        first_leg = route[1] - route[0]
        self.fallback = sc.cruise_speed_mps * first_leg / np.linalg.norm(first_leg)
        obs = sc.obstacles or []
        self._obstacle_radii = np.array([o.radius_m for o in obs])
        self._obstacle_vel = local_to_ned(np.array([
            o.velocity.as_array() if o.velocity is not None else np.zeros(3) for o in obs
        ]).reshape(-1, 3))
        self.slots = sc.guidance == "slots"
        self.per_agent = method in PER_AGENT_METHODS
        if self.slots or self.per_agent:
            missing = [p for p in ("YAW_KP", "YAW_KD") if p not in params]
            if missing:
                why = "slots guidance" if self.slots else f"method {method}"
                raise ValueError(f"{why} needs the parameter(s) {', '.join(missing)}")
            # AgentController._compute's heading lag (the slots' turn model, ORCA's bound)
            self.heading_tau_s = heading_time_constant_s(params["YAW_KP"], params["YAW_KD"],
                                                         sc.cruise_speed_mps)
        if self.slots:
            self._init_slots(rows, ids)
        self._rows = rows
        self._ids = ids_arr
        # one instance per agent, as each AgentController has its own (CBF's state; ORCA
        # keeps none)
        self._cbf = [CbfMethod() for _ in range(self.m)] if method == "cbf" else []

    def _init_slots(self, rows: list[TopologyRow], ids: list[int]) -> None:
        """The slots guidance's state: one tracker per leader, one slot per follower."""
        sc, n, runs = self.scenario, self.n, self.runs
        leader = ids.index(sc.leader_id)
        rate = FormationGuidance(sc, rows[leader], sc.leader_id)._turn_limit(self.limits)
        self.tracker = VectorTracker(Route.from_scenario(sc), sc.cruise_speed_mps, rate,
                                     int(self.leader.sum()))
        given = slot_offsets_frd(sc)
        offsets = np.array([given.get(i, np.full(3, np.nan)) for i in ids])
        has_slot = np.array([i in given and not r.is_leader for i, r in zip(ids, rows,
                                                                             strict=True)])
        self.followers = VectorSlotFollowers(np.tile(offsets, (runs, 1)),
                                             np.tile(has_slot, runs), self.limits,
                                             self.heading_tau_s)
        # each follower's table row of its leader (-1: it does not hear the leader)
        e0 = len(self._used)
        local = np.full(n, -1, dtype=np.int64)
        for e, u in enumerate(self._used):
            hi, sj = self.radio_edges[u]
            if sj == leader and hi != leader:
                local[hi] = e
        edge = np.where(local >= 0, np.arange(runs, dtype=np.int64)[:, None] * e0 + local,
                        -1).ravel()
        self._leader_edge = edge
        self._hear_leader = np.flatnonzero(edge >= 0)

    # -- the radio's deliveries -------------------------------------------------------------
    def hear(self, delivered: BoolArray, t_s: FloatArray, pos: FloatArray,
             vel: FloatArray) -> None:
        """States sampled at t_s[r] (the fleets' positions then), delivered on the radio
        edges marked (R, E0): NeighbourTable.update's rule, per edge."""
        mask = np.asarray(delivered, dtype=bool)[:, self._used].ravel()
        if not mask.any():
            return
        tab = self.table
        # one pass over the edges (the rule's five masked writes cost ~5 ms a tick at
        # 80,000 edges as numpy calls)
        hear_edges(mask, np.asarray(t_s, dtype=np.float64), len(self._used), self.source,
                   np.ascontiguousarray(pos, dtype=np.float64),
                   np.ascontiguousarray(vel, dtype=np.float64),
                   tab.t_s, tab.prev_t_s, tab.pos, tab.vel, tab.prev_vel)

    # -- the control step -----------------------------------------------------------------------
    def setpoints(self, t_s: float, pos: FloatArray, vel: FloatArray,
                  yaw: FloatArray) -> FloatArray:
        """Every agent's velocity setpoint at t_s from its own state and its table."""
        started = time.thread_time()
        try:
            return self.step(t_s, pos, vel, yaw, self.table, self.leader)
        finally:
            self.ticks += 1
            self.compute_cpu_s += time.thread_time() - started

    def step(self, t_s: float, pos: FloatArray, vel: FloatArray, yaw: FloatArray,
             tab: EdgeTable, leader: BoolArray) -> FloatArray:
        """Velocity setpoints of M agents (pos, vel, yaw: (M, ...)) whose neighbours are
        ``tab``'s edges (hearer indices into the M); ``leader`` (M,) marks the leaders."""
        radio = self.scenario.radio
        m = len(pos)
        age = t_s - tab.t_s
        keep = np.flatnonzero(age <= radio.neighbour_timeout_s)
        # every edge fresh (the usual tick): the columns themselves, not copies of them
        sel: slice | IntArray = slice(None) if keep.size == age.size else keep
        dt = np.clip(age[sel], -radio.max_extrapolation_s, radio.max_extrapolation_s)
        rules = self._rules
        omega = turn_rates_radps(tab.t_s[sel], tab.prev_t_s[sel], tab.vel[sel],
                                 tab.prev_vel[sel], max_bank_rad=rules.max_bank_rad,
                                 window_s=rules.turn_rate_window_s,
                                 min_speed_mps=rules.min_turn_speed_mps)
        n_pos, n_vel = propagate_arc(tab.pos[sel], tab.vel[sel], omega, dt)
        hearer = tab.hearer[sel]
        w = tab.w[sel]
        lead = np.flatnonzero(leader)
        if self.slots:
            # the trackers' and followers' state belongs to this object's own agents
            assert tab is self.table, "slots guidance steps only the stack's own agents"
            v_lead = self.tracker.update(pos[lead], t_s, self.heading_tau_s, vel[lead])
            slot_rows, v_slot = self._slot_followers(t_s, pos, hearer, n_pos, n_vel, keep)
            # consensus only for the agents flying it: a grid's frozen slot followers that
            # hear their leader are nearly all of them (each row's sums are its own edges',
            # in their order, so a subset's rows are the whole computation's bits)
            consensus = np.ones(m, dtype=bool)
            consensus[lead] = False
            consensus[slot_rows] = False
            v_nav = self._guidance(pos, vel, hearer, w, n_pos, n_vel, tab.desired_m[sel],
                                   consensus)
            v_nav[lead] = v_lead
            v_nav[slot_rows] = v_slot
        else:
            v_nav = self._guidance(pos, vel, hearer, w, n_pos, n_vel, tab.desired_m[sel])
            v_nav[lead] = route_velocities(pos[lead], self.route_ned,
                                           self.scenario.cruise_speed_mps, self.cfg)
        field_started = time.thread_time()
        centers = (local_to_ned(self.scenario.obstacle_center_at(t_s)).reshape(-1, 3)
                   if self._obstacle_radii.size else np.zeros((0, 3)))
        if self.method.name == "orca":  # ORCA replaces the field
            assert tab is self.table, "per-agent methods step only the stack's own agents"
            v_cmd = self._per_agent_velocities(pos, vel, v_nav, hearer, tab.source_id[sel],
                                               n_pos, n_vel, centers)
            self.avoidance_cpu_s += time.thread_time() - field_started
            return self._velocity_setpoint(v_cmd, yaw)
        # the field: pair part bounded per agent, then the obstacles' own bounded part
        pair = pair_vectors(pos[hearer] - n_pos, w, tab.k[sel], self.pair_params,
                            tab.hearer_id[sel], tab.source_id[sel])
        v_corr = _bound_rows(_bincount3(hearer, pair, m), self.max_correction_mps)
        if self._obstacle_radii.size:
            v_corr = v_corr + batch_obstacle_corrections(
                pos, vel, centers, self._obstacle_radii, self._obstacle_vel,
                self.obstacle_params, self.method.uses_velocity_term)
        v_cmd = v_nav + v_corr
        if self.per_agent:  # CBF: the field's velocity through each agent's filter
            assert tab is self.table, "per-agent methods step only the stack's own agents"
            v_cmd = self._per_agent_velocities(pos, vel, v_cmd, hearer, tab.source_id[sel],
                                               n_pos, n_vel, centers)
        self.avoidance_cpu_s += time.thread_time() - field_started
        return self._velocity_setpoint(v_cmd, yaw)

    def _per_agent_velocities(self, pos: FloatArray, vel: FloatArray, v_in: FloatArray,
                              hearer: IntArray, source_id: IntArray, n_pos: FloatArray,
                              n_vel: FloatArray, centers: FloatArray) -> FloatArray:
        """Each agent's solver on its own neighbour states, in the order NeighbourTable.fresh
        gives them (ids ascending), as AgentController._compute calls the method: ORCA's
        ``velocity`` on the navigation velocity ``v_in``, CBF's ``filtered`` on the field's
        (``v_in``: CbfMethod.velocity's nominal velocity, bit for bit up to 8 neighbours);
        ``centers`` the obstacles' at this tick."""
        m = len(pos)
        k = self._obstacle_radii.size
        owner, o_pos, o_vel = hearer, n_pos, n_vel
        key = source_id
        radius = np.full(len(hearer), np.nan)
        if k:  # every agent's obstacles after its neighbours
            owner = np.concatenate([hearer, np.repeat(np.arange(m, dtype=np.int64), k)])
            o_pos = np.concatenate([n_pos, np.tile(centers, (m, 1))])
            o_vel = np.concatenate([n_vel, np.tile(self._obstacle_vel, (m, 1))])
            key = np.concatenate([source_id, (1 << 40) + np.tile(np.arange(k), m)])
            radius = np.concatenate([radius, np.tile(self._obstacle_radii, m)])
        order = np.lexsort((key, owner))
        others = Others(owner[order], o_pos[order], o_vel[order], radius[order],
                        np.searchsorted(owner[order], np.arange(m + 1)).astype(np.int64))
        envelope = Envelope(self.limits, self.heading_tau_s)
        row = self._rows[0]  # the field parameters, the same in every row
        if self._cbf:
            return cbf_filtered(self._cbf, v_in, pos, vel, others, row, envelope)
        orca = self.method
        assert isinstance(orca, OrcaMethod)
        return orca.velocities(v_in, pos, vel, others, row, envelope)

    def method_stats(self) -> list[dict[str, float]]:
        """Each agent's method counters (AgentController's ``method.stats()``), (M,)."""
        if self._cbf:
            return [s.stats() for s in self._cbf]
        return [{} for _ in range(self.m)]

    def _guidance(self, pos: FloatArray, vel: FloatArray, hearer: IntArray, w: FloatArray,
                  n_pos: FloatArray, n_vel: FloatArray, desired_m: FloatArray,
                  rows: BoolArray | None = None) -> FloatArray:
        """Consensus guidance: followers consensus + rejoin (the leaders' rows are set by
        the caller). ``rows`` (M,): only these agents' rows are wanted (the others' are
        meaningless), so only their edges are summed."""
        m, cfg = len(pos), self.cfg
        if rows is not None and not rows.all():
            if not rows.any():
                return np.zeros((m, 3))
            e = np.flatnonzero(rows[hearer])
            hearer, w, n_pos, n_vel, desired_m = (hearer[e], w[e], n_pos[e], n_vel[e],
                                                  desired_m[e])
        w_sum = np.bincount(hearer, weights=w, minlength=m)
        mean = _bincount3(hearer, w[:, None] * n_vel, m) / np.where(w_sum > 0.0, w_sum,
                                                                     1.0)[:, None]
        own_moving = np.sqrt(np.einsum("ij,ij->i", vel, vel)) >= 1e-9
        alone = np.where(own_moving[:, None], vel, self.fallback[None, :])
        v = np.where((w_sum > 0.0)[:, None], mean, alone)
        if cfg.rejoin_gain_per_s > 0.0:
            r_max = self.pair_params.r_max_m
            to_j = n_pos - pos[hearer]
            r = np.sqrt(np.einsum("mi,mi->m", to_j, to_j))
            w_rejoin = w * (desired_m <= r_max)
            pull = np.where(r > r_max, r - r_max, 0.0) / np.maximum(r, 1e-9)
            total = np.bincount(hearer, weights=w_rejoin, minlength=m)
            rejoin = cfg.rejoin_gain_per_s * _bincount3(hearer, (w_rejoin * pull)[:, None]
                                                        * to_j, m)
            rejoin = rejoin / np.where(total > 0.0, total, 1.0)[:, None]
            v = v + _bound_rows(rejoin, cfg.max_rejoin_speed_mps)
        return v  # the leaders' rows: set by the caller

    def _slot_followers(self, t_s: float, pos: FloatArray, hearer: IntArray,
                        n_pos: FloatArray, n_vel: FloatArray,
                        keep: IntArray) -> tuple[IntArray, FloatArray]:
        """Slots guidance of the followers that hear their leader and hold a slot: their
        rows and velocities (the others fly consensus): FormationGuidance.velocity's
        follower branch."""
        cand = self._hear_leader
        edge = self._leader_edge[cand]
        heard = t_s - self.table.t_s[edge] <= self.scenario.radio.neighbour_timeout_s  # in keep
        rows = cand[heard]
        if not rows.size:
            return rows, np.zeros((0, 3))
        at = np.searchsorted(keep, edge[heard])
        lpos, lvel = n_pos[at], n_vel[at]
        f = self.followers
        f.observe(rows, lvel, t_s)
        open_ = ~f.frozen[rows]
        if open_.any():
            # each one's heard formation pairs' relative errors, the largest (-inf: none)
            d = np.linalg.norm(n_pos - pos[hearer], axis=1)
            desired = self.table.desired_m[keep]
            formation = desired <= self.pair_params.r_max_m
            worst = np.full(self.m, -np.inf)
            np.maximum.at(worst, hearer[formation],
                          (np.abs(d - desired) / desired)[formation])
            u = rows[open_]
            f.freeze(u, pos[u], lpos[open_], lvel[open_], worst[u], t_s)
        fly = f.frozen[rows]
        r = rows[fly]
        return r, f.velocity(r, pos[r], lpos[fly], lvel[fly], t_s)

    def _velocity_setpoint(self, v: FloatArray, yaw: FloatArray) -> FloatArray:
        """commands_from_velocity's saturation, then the velocity the agent sends."""
        lim = self.limits
        north, east, up = v[:, 0], v[:, 1], -v[:, 2]
        horizontal = np.hypot(north, east)
        heading = np.where(horizontal > 1e-9, np.arctan2(east, north), yaw)
        pitch = np.where(np.hypot(horizontal, up) > 1e-9, np.arctan2(up, horizontal), 0.0)
        pitch = np.clip(pitch, -lim.pitch_limit_rad, lim.pitch_limit_rad)
        speed = np.clip(np.sqrt(north * north + east * east + up * up), lim.airspeed_min_mps,
                        lim.airspeed_max_mps)
        flat = speed * np.cos(pitch)
        result: FloatArray = np.column_stack((flat * np.cos(heading), flat * np.sin(heading),
                                              -speed * np.sin(pitch)))
        return result


def controllers_setpoints(agents: VectorAgents, ctls: Sequence[AgentController],
                          t_s: float) -> FloatArray:
    """``ctl.compute(t_s)`` of several followers at once (an agent host's), from their own
    views and neighbour tables: (M, 3) velocity setpoints. Each controller's tick count and
    CPU get its share. Callers pass only followers flying velocity output with ``agents``'
    limits (``host_eligible``); a leader's route tracker keeps state, so it computes alone."""
    started = time.thread_time()
    m = len(ctls)
    tab = _host_edges(ctls)
    pos = np.array([c.own.pos_ned_m for c in ctls], dtype=np.float64).reshape(m, 3)
    vel = np.array([c.own.vel_ned_mps for c in ctls], dtype=np.float64).reshape(m, 3)
    yaw = np.array([c.own.yaw_rad for c in ctls], dtype=np.float64)
    avoidance0 = agents.avoidance_cpu_s
    out = agents.step(t_s, pos, vel, yaw, tab, np.zeros(m, dtype=bool))
    share = 1.0 / max(1, m)
    spent = time.thread_time() - started
    for ctl in ctls:
        ctl.times.ticks += 1
        ctl.times.compute_cpu_s += spent * share
        ctl.times.avoidance_cpu_s += (agents.avoidance_cpu_s - avoidance0) * share
    return out


_EdgeIndex = tuple[IntArray, IntArray, IntArray, IntArray, FloatArray, FloatArray, FloatArray]


def _edge_index(ctls: Sequence[AgentController], start: IntArray) -> _EdgeIndex:
    """Which rows of the tables' columns laid end to end (table a's from start[a]) are the
    edges of ``ctls``, in order, and what does not change between ticks: (edge rows,
    hearer, hearer_id, source_id, w, k, desired_m)."""
    rows: list[IntArray] = []
    idx: list[IntArray] = []  # each part's rows' places in its topology row
    hearer: list[IntArray] = []
    hearer_id: list[IntArray] = []
    source_id: list[IntArray] = []
    for a, ctl in enumerate(ctls):
        nb = ctl.neighbours
        if not len(nb.ids):
            continue
        # the table's rows the agent hears (ctl.hears is the set of its row's ids)
        at = ctl.row.index_of(nb.ids)
        heard = np.flatnonzero(at >= 0)
        rows.append(start[a] + heard)
        idx.append(at[heard])
        hearer.append(np.full(heard.size, a, dtype=np.int64))
        hearer_id.append(np.full(heard.size, ctl.sysid, dtype=np.int64))
        source_id.append(nb.ids[heard])
    if not rows:
        none, no_ids = np.zeros(0), np.zeros(0, dtype=np.int64)
        return no_ids, no_ids, no_ids, no_ids, none, none, none
    edge = np.concatenate(rows)
    with_row = [(c, i) for c, i in zip((c for c in ctls if len(c.neighbours.ids)), idx,
                                       strict=True)]
    return (edge, np.concatenate(hearer), np.concatenate(hearer_id),
            np.concatenate(source_id),
            np.concatenate([c.row.weights[i] for c, i in with_row]),
            np.concatenate([c.row.k[i] for c, i in with_row]),
            np.concatenate([c.row.desired_distances_m[i] for c, i in with_row]))


def _host_edges(ctls: Sequence[AgentController]) -> EdgeTable:
    """The edges of ``ctls`` (not empty; hearer = index in ctls) from their neighbour
    tables: gathered from their host's columns (HostNeighbours, which a host's agents
    share) with the edge index kept between ticks, else from the tables laid end to end."""
    host = ctls[0].neighbours._host if ctls else None
    if host is not None and all(c.neighbours._host is host for c in ctls):
        host.flush()
        cols: HostNeighbours | NeighbourTable = host
        start = host.start[[c.neighbours._host_index for c in ctls]]
        key = tuple(c.neighbours._host_index for c in ctls)
        index = host.edge_index.get(key)
        if index is None:  # (emptied by each re-layout)
            index = host.edge_index[key] = _edge_index(ctls, start)
    else:
        sizes = np.array([len(c.neighbours.ids) for c in ctls], dtype=np.int64)
        start = np.concatenate([np.zeros(1, dtype=np.int64), np.cumsum(sizes)])
        def cat(name: str) -> NDArray[Any]:
            return np.concatenate([getattr(c.neighbours, name) for c in ctls])

        cols = NeighbourTable(ids=cat("ids"), t_s=cat("t_s"), pos_ned_m=cat("pos_ned_m"),
                              vel_ned_mps=cat("vel_ned_mps"), prev_t_s=cat("prev_t_s"),
                              prev_vel_ned_mps=cat("prev_vel_ned_mps"))
        index = _edge_index(ctls, start)
    edge, hearer, hearer_id, source_id, w, k, desired_m = index
    return EdgeTable(hearer=hearer, hearer_id=hearer_id, source_id=source_id, w=w, k=k,
                     desired_m=desired_m, t_s=cols.t_s[edge], pos=cols.pos_ned_m[edge],
                     vel=cols.vel_ned_mps[edge], prev_t_s=cols.prev_t_s[edge],
                     prev_vel=cols.prev_vel_ned_mps[edge])


def host_eligible(agents: VectorAgents, ctl: AgentController) -> bool:
    """Whether ``controllers_setpoints`` computes what ``ctl.compute`` would."""
    return (not ctl.row.is_leader and ctl.output == "velocity" and ctl.limits == agents.limits
            and ctl.own.pos_ned_m is not None and ctl.method.name == agents.method.name
            and not agents.slots  # a slot follower's state lives in its controller
            and not agents.per_agent)  # so does a solver's (CBF's warm start)
