"""One agent's row of the topology, apart from how topologies are built.

``agent.methods`` needs the row's shape to compute corrections, and ``agent.topology`` needs
the methods to build rows; holding the row here lets both import it without a cycle.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agent.field import ObstacleFieldParams, PairFieldParams

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True)
class TopologyRow:
    """Agent ``own_id``'s view: arrays aligned with the sorted neighbour ``ids``."""

    own_id: int
    is_leader: bool
    ids: IntArray  # (M,) neighbours this agent hears, sorted
    weights: FloatArray  # (M,) a_ij
    desired_distances_m: FloatArray  # (M,)
    k: FloatArray  # (M,) k_ij
    pair_params: PairFieldParams
    obstacle_params: ObstacleFieldParams
    max_correction_mps: float

    def index_of(self, nbr_ids: NDArray[np.int64]) -> IntArray:
        """Positions of ``nbr_ids`` in ``ids``; -1 for an id this row does not hear."""
        nbr = np.asarray(nbr_ids, dtype=np.int64)
        if self.ids.size == 0:
            return np.full(nbr.shape, -1, dtype=np.int64)
        # (searchsorted is never negative; np.minimum, not np.clip: its wrapper costs ~5 us)
        pos = np.minimum(np.searchsorted(self.ids, nbr), self.ids.size - 1)
        result: IntArray = np.where(self.ids[pos] == nbr, pos, -1).astype(np.int64)
        return result
