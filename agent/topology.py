"""Who hears whom, with what weight and desired distance: the topology a method flies.

Interface
---------
- ``TopologyRow`` (in ``agent.topology_row``, which ``agent.methods`` imports): what agent i
  needs for its correction: neighbour ``ids`` (sorted), weights a_ij, desired distances
  d_ij, attraction constants k_ij, and the field parameters.
- ``Topology``: all rows; ``row(i)``, ``weight_matrix()``, ``k_matrix()`` (N x N in
  ``ids`` order, for ``field.batch_pair_corrections``).
- ``topology_for(scenario, method)``: ``method`` is a name or any object with ``name``,
  ``uses_weights`` and ``neighbours(scenario, i)`` (see ``agent.methods``).

k_ij comes from the scenario's apf.k_ij when given, else from the balance condition at d_ij.
A pair whose desired distance lies beyond r_max (far slots, heard only because a method hears
everyone) gets k = 0: it repels inside r_max but is never pulled in.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from agent.field import ObstacleFieldParams, PairFieldParams, k_balance
from agent.methods import get_method
from agent.topology_row import TopologyRow
from scenarios import Scenario

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


class TopologyRule(Protocol):
    """The part of a method that decides the topology."""

    @property
    def name(self) -> str: ...

    @property
    def uses_weights(self) -> bool: ...

    def neighbours(self, scenario: Scenario, i: int) -> list[int]: ...


@dataclass(frozen=True)
class Topology:
    method: str
    ids: tuple[int, ...]  # scenario order
    rows: tuple[TopologyRow, ...]  # aligned with ids

    def row(self, i: int) -> TopologyRow:
        index: dict[int, int] | None = self.__dict__.get("_index")
        if index is None:  # built once: a 10,000-drone fleet asks for every row
            index = {s: k for k, s in enumerate(self.ids)}
            object.__setattr__(self, "_index", index)
        try:
            return self.rows[index[i]]
        except KeyError:
            raise KeyError(f"no drone with id {i} (known: {list(self.ids)})") from None

    def _matrix(self, values: str) -> FloatArray:
        n = len(self.ids)
        out = np.zeros((n, n))
        col = {drone_id: c for c, drone_id in enumerate(self.ids)}
        for r, row in enumerate(self.rows):
            cols = [col[int(j)] for j in row.ids]
            out[r, cols] = getattr(row, values)
        return out

    def weight_matrix(self) -> FloatArray:
        """a_ij as an (N, N) matrix in ``ids`` order; 0 where i does not hear j."""
        return self._matrix("weights")

    def k_matrix(self) -> FloatArray:
        return self._matrix("k")


def pair_params_of(scenario: Scenario) -> PairFieldParams:
    apf = scenario.apf
    return PairFieldParams(
        r_min_m=apf.r_min_m,
        r_max_m=apf.r_max_m,
        b=apf.b,
        c=apf.c,
        max_separation_speed_mps=apf.max_separation_speed_mps,
    )


def obstacle_params_of(scenario: Scenario) -> ObstacleFieldParams:
    o = scenario.obstacle_field
    return ObstacleFieldParams(
        r_min_m=o.r_min_m,
        r_max_m=o.r_max_m,
        b=o.b,
        c=o.c,
        k_factor_max=o.k_factor_max,
        # Cruise speed: the strongest obstacle correction can cancel the approach, so the
        # drone turns away (up to 90 deg off its track) rather than flying on at min speed.
        max_repulsion_mps=scenario.cruise_speed_mps,
    )


def _k_for(d_m: float, scenario: Scenario, params: PairFieldParams) -> float:
    if scenario.apf.k_ij is not None:
        return scenario.apf.k_ij
    if d_m > params.r_max_m:
        return 0.0
    return k_balance(d_m, params)


def topology_for(scenario: Scenario, method: TopologyRule | str) -> Topology:
    """The rows of every drone as ``method`` flies the scenario."""
    if isinstance(method, str):
        method = get_method(method)
    pair = pair_params_of(scenario)
    obstacle = obstacle_params_of(scenario)
    leader = scenario.leader_id
    rows = []
    for i in scenario.drone_ids:
        nbrs = sorted(method.neighbours(scenario, i))
        d = scenario.desired_distances_m([i] * len(nbrs), nbrs)
        if method.uses_weights:
            w = np.array([scenario.weight(i, j) for j in nbrs], dtype=np.float64)
        else:
            w = np.ones(len(nbrs))
        rows.append(
            TopologyRow(
                own_id=i,
                is_leader=i == leader,
                ids=np.array(nbrs, dtype=np.int64),
                weights=w,
                desired_distances_m=d,
                k=np.array([_k_for(float(x), scenario, pair) for x in d], dtype=np.float64),
                pair_params=pair,
                obstacle_params=obstacle,
                max_correction_mps=scenario.apf.max_correction_mps,
            )
        )
    return Topology(method=method.name, ids=tuple(scenario.drone_ids), rows=tuple(rows))
