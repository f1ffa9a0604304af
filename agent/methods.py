"""Avoidance methods: one small interface, a registry, and the methods compared.

Interface
---------
- ``OwnState``, ``NeighbourStates``, ``Obstacles``: the agent's inputs (NED metres, m/s);
  ``Envelope``: what the vehicle can fly now (its limits, its heading loop's lag).
- ``Method`` protocol: ``name``, ``uses_weights``, ``uses_velocity_term``,
  ``neighbours(scenario, i) -> list[int]`` (who i hears), ``correction(own, nbrs, obstacles,
  row) -> (3,)`` (the field's velocity correction: pair part |.| <= row.max_correction_mps,
  plus the obstacle part, |.| <= row.obstacle_params.max_repulsion_mps),
  ``velocity(v_nav, own, nbrs, obstacles, row, envelope) -> (3,)`` (the velocity the agent
  commands: for the field methods v_nav + correction; ORCA and CBF replace or filter it) and
  ``stats() -> dict`` (the method's own counters, for the agent's exit summary).
- ``METHODS`` (name -> method) and ``get_method(name)`` (``UnknownMethodError`` lists names);
  ``new_method(name)``: a fresh instance, for a method that keeps state per agent (CBF's warm
  start and counters).

Methods:
- ``improved``: the scenario's topology and weights a_ij, obstacle velocity term on.
- ``traditional``: every drone hears every drone, uniform weights 1, no velocity term
  (the article's baseline).
- ``no-weights``: the scenario's topology, uniform weights (ablation of a_ij).
- ``no-velocity-term``: the scenario's topology and weights, k(V_o) = 0 (ablation).
- ``orca``: no field; ORCA (RVO2-3D) on the navigation velocity, bounded to the fixed wing
  (``agent.orca``). The scenario's topology and weights (the latter only for guidance).
- ``cbf``: the improved APF's velocity through a control-barrier-function safety filter
  (``agent.cbf``): h = |p|^2 - d^2 against neighbours (d = r_min) and obstacles (d = radius
  + the obstacle field's r_min).

Adding a method = one new ``FieldMethod`` subclass setting its class attributes (or
overriding ``neighbours`` / ``correction`` / ``velocity``) plus one line in ``METHODS``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from agent.cbf import CbfConfig, CbfFilter, barriers, filter_many
from agent.field import obstacle_corrections, pair_corrections
from agent.limits import Limits
from agent.orca import OrcaConfig, bound_to_fixed_wing, orca_velocities
from agent.topology_row import TopologyRow
from scenarios import Scenario

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class OwnState:
    id: int
    pos_ned_m: FloatArray  # (3,)
    vel_ned_mps: FloatArray  # (3,)


@dataclass(frozen=True)
class NeighbourStates:
    """The fresh neighbour states an agent has heard (any order)."""

    ids: NDArray[np.int64]  # (M,)
    pos_ned_m: FloatArray  # (M, 3)
    vel_ned_mps: FloatArray  # (M, 3)

    @staticmethod
    def empty() -> NeighbourStates:
        return NeighbourStates(np.zeros(0, dtype=np.int64), np.zeros((0, 3)), np.zeros((0, 3)))


@dataclass(frozen=True)
class Obstacles:
    centers_ned_m: FloatArray  # (K, 3)
    radii_m: FloatArray  # (K,)
    vel_ned_mps: FloatArray  # (K, 3)

    @staticmethod
    def empty() -> Obstacles:
        return Obstacles(np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3)))


@dataclass(frozen=True)
class Others:
    """What M agents avoid, as rows: agent a's neighbours (ids ascending, as
    NeighbourTable.fresh gives them) then the obstacles are rows bounds[a]:bounds[a + 1]."""

    owner: NDArray[np.int64]  # (P,) the agent of each row
    pos_ned_m: FloatArray  # (P, 3)
    vel_ned_mps: FloatArray  # (P, 3)
    obstacle_radius_m: FloatArray  # (P,) NaN: a neighbour
    bounds: NDArray[np.int64]  # (M + 1,)

    @property
    def is_obstacle(self) -> NDArray[np.bool_]:
        result: NDArray[np.bool_] = ~np.isnan(self.obstacle_radius_m)
        return result

    @staticmethod
    def of(nbrs: NeighbourStates, obstacles: Obstacles) -> Others:
        """One agent's."""
        m, k = nbrs.ids.size, obstacles.radii_m.size
        return Others(np.zeros(m + k, dtype=np.int64),
                      np.vstack([nbrs.pos_ned_m, obstacles.centers_ned_m]).reshape(-1, 3),
                      np.vstack([nbrs.vel_ned_mps, obstacles.vel_ned_mps]).reshape(-1, 3),
                      np.concatenate([np.full(m, np.nan), obstacles.radii_m]),
                      np.array([0, m + k], dtype=np.int64))


@dataclass(frozen=True)
class Envelope:
    """What the vehicle can fly now, for methods that shape the whole velocity."""

    limits: Limits
    heading_tau_s: float  # the heading loop's time constant (agent.slots)


class Method(Protocol):
    @property
    def name(self) -> str: ...

    @property
    def uses_weights(self) -> bool: ...

    @property
    def uses_velocity_term(self) -> bool: ...

    def neighbours(self, scenario: Scenario, i: int) -> list[int]: ...

    def correction(
        self, own: OwnState, nbrs: NeighbourStates, obstacles: Obstacles, row: TopologyRow
    ) -> FloatArray: ...

    def velocity(self, v_nav: FloatArray, own: OwnState, nbrs: NeighbourStates,
                 obstacles: Obstacles, row: TopologyRow, envelope: Envelope) -> FloatArray: ...

    def stats(self) -> dict[str, float]: ...


def bound_norm(v: FloatArray, max_norm: float) -> FloatArray:
    """v scaled down (direction kept) so that |v| <= max_norm."""
    n = float(np.linalg.norm(v))
    if n <= max_norm:
        return v
    result: FloatArray = v * (max_norm / n)
    return result


class FieldMethod:
    """The improved-APF correction; subclasses switch its parts off via class attributes."""

    name = "improved"
    uses_weights = True
    uses_velocity_term = True
    hears_everyone = False

    def neighbours(self, scenario: Scenario, i: int) -> list[int]:
        if self.hears_everyone:
            return [j for j in scenario.drone_ids if j != i]
        return scenario.neighbours(i)

    def correction(
        self, own: OwnState, nbrs: NeighbourStates, obstacles: Obstacles, row: TopologyRow
    ) -> FloatArray:
        """Pair field (bounded by row.max_correction_mps) + obstacle field (its own bound).

        The obstacle term is not squeezed into the pair field's bound: with one shared bound
        a sphere dead ahead could never do more than trim the speed of a fixed-wing that
        cannot brake, and the velocity term k(V_o) would be clipped away.
        """
        idx, heard = row.heard(nbrs.ids)  # states from drones outside this row are ignored
        weights = row.weights[idx] if self.uses_weights else np.ones(idx.size)
        v = pair_corrections(
            own.pos_ned_m,
            nbrs.pos_ned_m if heard is None else nbrs.pos_ned_m[heard],
            weights,
            row.k[idx],
            row.pair_params,
            own_id=own.id,
            nbr_ids=nbrs.ids if heard is None else nbrs.ids[heard],
        )
        v = bound_norm(v, row.max_correction_mps)
        if obstacles.radii_m.size:
            v = v + obstacle_corrections(
                own.pos_ned_m,
                own.vel_ned_mps,
                obstacles.centers_ned_m,
                obstacles.radii_m,
                obstacles.vel_ned_mps,
                row.obstacle_params,
                self.uses_velocity_term,
            )
        return v

    def velocity(self, v_nav: FloatArray, own: OwnState, nbrs: NeighbourStates,
                 obstacles: Obstacles, row: TopologyRow, envelope: Envelope) -> FloatArray:
        """The commanded velocity: navigation velocity + the field's correction."""
        v_corr = self.correction(own, nbrs, obstacles, row)
        result: FloatArray = (np.asarray(v_nav, dtype=np.float64)
                              + np.asarray(v_corr, dtype=np.float64))
        return result

    def stats(self) -> dict[str, float]:
        return {}


class TraditionalMethod(FieldMethod):
    name = "traditional"
    uses_weights = False
    uses_velocity_term = False
    hears_everyone = True


class NoWeightsMethod(FieldMethod):
    name = "no-weights"
    uses_weights = False


class NoVelocityTermMethod(FieldMethod):
    name = "no-velocity-term"
    uses_velocity_term = False


class OrcaMethod(FieldMethod):
    """ORCA replaces the field: preferred velocity = v_nav, bounded to the fixed wing.

    Radii: r_min / 2 per drone (a pair keeps r_min between centres); an obstacle's radius
    plus the obstacle field's r_min, less the drone's own half.
    """

    name = "orca"
    uses_velocity_term = False
    cfg = OrcaConfig()

    def velocity(self, v_nav: FloatArray, own: OwnState, nbrs: NeighbourStates,
                 obstacles: Obstacles, row: TopologyRow, envelope: Envelope) -> FloatArray:
        out: FloatArray = self.velocities(
            np.asarray(v_nav, dtype=np.float64)[None, :], own.pos_ned_m[None, :],
            own.vel_ned_mps[None, :], Others.of(nbrs, obstacles), row, envelope)[0]
        return out

    def velocities(self, v_nav: FloatArray, pos: FloatArray, vel: FloatArray, others: Others,
                   row: TopologyRow, envelope: Envelope) -> FloatArray:
        """``velocity`` of M agents ((M, 3) each) sharing ``row``'s field parameters."""
        own_radius = 0.5 * row.pair_params.r_min_m
        radii = np.where(others.is_obstacle, np.maximum(
            others.obstacle_radius_m + row.obstacle_params.r_min_m - own_radius, 1e-3),
            own_radius)
        limits = envelope.limits
        v = orca_velocities(v_nav, vel, others.pos_ned_m - pos[others.owner],
                            others.vel_ned_mps, radii, others.bounds, own_radius,
                            limits.airspeed_max_mps, self.cfg)
        return bound_to_fixed_wing(v, vel, limits, envelope.heading_tau_s)


class CbfMethod(FieldMethod):
    """The improved APF's velocity, filtered by the CBF-QP (state: one filter per agent)."""

    name = "cbf"

    def __init__(self, cfg: CbfConfig | None = None) -> None:
        self.filter = CbfFilter(cfg)

    def velocity(self, v_nav: FloatArray, own: OwnState, nbrs: NeighbourStates,
                 obstacles: Obstacles, row: TopologyRow, envelope: Envelope) -> FloatArray:
        v_nom = super().velocity(v_nav, own, nbrs, obstacles, row, envelope)
        return self.filtered(v_nom, own, nbrs, obstacles, row, envelope)

    def filtered(self, v_nom: FloatArray, own: OwnState, nbrs: NeighbourStates,
                 obstacles: Obstacles, row: TopologyRow, envelope: Envelope) -> FloatArray:
        """The filter's part alone, on the nominal velocity."""
        out: FloatArray = cbf_filtered(
            [self], np.asarray(v_nom, dtype=np.float64)[None, :], own.pos_ned_m[None, :],
            own.vel_ned_mps[None, :], Others.of(nbrs, obstacles), row, envelope)[0]
        return out

    def stats(self) -> dict[str, float]:
        f = self.filter
        return {"cbf_ticks": float(f.ticks), "cbf_infeasible_ticks": float(f.infeasible_ticks),
                "cbf_max_violation_mps": f.max_violation_mps}


def cbf_filtered(methods: Sequence[CbfMethod], v_nom: FloatArray, pos: FloatArray,
                 vel: FloatArray, others: Others, row: TopologyRow,
                 envelope: Envelope) -> FloatArray:
    """M agents' CBF filters (agent a: ``methods[a]``'s, its state) on their nominal
    velocities ((M, 3); the field's, computed for all at once by agent/vector.py): h against
    neighbours with d = r_min, obstacles with d = radius + the obstacle field's r_min."""
    safe = np.where(others.is_obstacle, others.obstacle_radius_m + row.obstacle_params.r_min_m,
                    row.pair_params.r_min_m)
    alpha = methods[0].filter.cfg.alpha_per_s if methods else 0.0
    barrier = barriers(pos[others.owner], others.pos_ned_m, others.vel_ned_mps, safe, alpha)
    return filter_many([m.filter for m in methods], v_nom, vel, barrier, others.bounds,
                       envelope.limits)


METHODS: dict[str, Method] = {
    m.name: m
    for m in (FieldMethod(), TraditionalMethod(), NoWeightsMethod(), NoVelocityTermMethod(),
              OrcaMethod(), CbfMethod())
}


class UnknownMethodError(ValueError):
    pass


def get_method(name: str) -> Method:
    try:
        return METHODS[name]
    except KeyError:
        known = ", ".join(sorted(METHODS))
        raise UnknownMethodError(f"unknown method {name!r}; choose one of: {known}") from None


def new_method(name: str) -> Method:
    """A fresh instance of method ``name``: its own state, not shared with other agents."""
    method: Method = type(get_method(name))()
    return method
