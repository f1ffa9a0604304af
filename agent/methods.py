"""Avoidance methods: one small interface, a registry, and the four methods compared.

Interface
---------
- ``OwnState``, ``NeighbourStates``, ``Obstacles``: the agent's inputs (NED metres, m/s).
- ``Method`` protocol: ``name``, ``uses_weights``, ``uses_velocity_term``,
  ``neighbours(scenario, i) -> list[int]`` (who i hears), ``correction(own, nbrs, obstacles,
  row) -> (3,)`` (the field's velocity correction: pair part |.| <= row.max_correction_mps,
  plus the obstacle part, |.| <= row.obstacle_params.max_repulsion_mps).
- ``METHODS`` (name -> method) and ``get_method(name)`` (``UnknownMethodError`` lists names).

Methods:
- ``improved``: the scenario's topology and weights a_ij, obstacle velocity term on.
- ``traditional``: every drone hears every drone, uniform weights 1, no velocity term
  (the article's baseline).
- ``no-weights``: the scenario's topology, uniform weights (ablation of a_ij).
- ``no-velocity-term``: the scenario's topology and weights, k(V_o) = 0 (ablation).

Adding a method = one new ``FieldMethod`` subclass setting its class attributes (or
overriding ``neighbours`` / ``correction``) plus one line in ``METHODS``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from agent.field import obstacle_corrections, pair_corrections
from agent.topology import TopologyRow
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
        idx = row.index_of(nbrs.ids)
        heard = idx >= 0  # states from drones outside this row are ignored
        idx = idx[heard]
        weights = row.weights[idx] if self.uses_weights else np.ones(idx.size)
        v = pair_corrections(
            own.pos_ned_m,
            nbrs.pos_ned_m[heard],
            weights,
            row.k[idx],
            row.pair_params,
            own_id=own.id,
            nbr_ids=nbrs.ids[heard],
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


METHODS: dict[str, Method] = {
    m.name: m
    for m in (FieldMethod(), TraditionalMethod(), NoWeightsMethod(), NoVelocityTermMethod())
}


class UnknownMethodError(ValueError):
    pass


def get_method(name: str) -> Method:
    try:
        return METHODS[name]
    except KeyError:
        known = ", ".join(sorted(METHODS))
        raise UnknownMethodError(f"unknown method {name!r}; choose one of: {known}") from None
