"""One agent's row of the topology, apart from how topologies are built.

``agent.methods`` needs the row's shape to compute corrections, and ``agent.topology`` needs
the methods to build rows; holding the row here lets both import it without a cycle.
"""

from __future__ import annotations

from dataclasses import dataclass, field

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
    # index_of's answers by the ids asked (an agent asks with the same few each tick)
    _index_cache: dict[bytes, IntArray] = field(default_factory=dict, compare=False,
                                                repr=False)
    _heard_cache: dict[bytes, tuple[IntArray, NDArray[np.bool_] | None]] = field(
        default_factory=dict, compare=False, repr=False)

    def index_of(self, nbr_ids: NDArray[np.int64]) -> IntArray:
        """Positions of ``nbr_ids`` in ``ids``; -1 for an id this row does not hear (a
        read-only array: answers are shared between calls)."""
        nbr = np.asarray(nbr_ids, dtype=np.int64)
        key = nbr.tobytes()
        cached = self._index_cache.get(key)
        if cached is not None and cached.shape == nbr.shape:
            return cached
        result = self._index_of(nbr)
        result.flags.writeable = False
        if len(self._index_cache) >= 64:
            self._index_cache.clear()
        self._index_cache[key] = result
        return result

    def heard(self, nbr_ids: NDArray[np.int64]) -> tuple[IntArray, NDArray[np.bool_] | None]:
        """(positions in ``ids`` of the heard ones of the 1-D ``nbr_ids``, in their order;
        which of ``nbr_ids`` are heard, None when all are): index_of's answer without its
        -1s, cached as it is (read-only arrays)."""
        nbr = np.asarray(nbr_ids, dtype=np.int64).reshape(-1)
        key = nbr.tobytes()  # a 1-D int64 array's bytes are the array
        cached = self._heard_cache.get(key)
        if cached is None:
            idx = self.index_of(nbr)
            mask = idx >= 0
            if mask.all():
                cached = (idx, None)
            else:
                mask.flags.writeable = False
                cached = (idx[mask], mask)
                cached[0].flags.writeable = False
            if len(self._heard_cache) >= 64:
                self._heard_cache.clear()
            self._heard_cache[key] = cached
        return cached

    def _index_of(self, nbr: NDArray[np.int64]) -> IntArray:
        if self.ids.size == 0:
            return np.full(nbr.shape, -1, dtype=np.int64)
        # (searchsorted is never negative; np.minimum, not np.clip: its wrapper costs ~5 us)
        pos = np.minimum(np.searchsorted(self.ids, nbr), self.ids.size - 1)
        result: IntArray = np.where(self.ids[pos] == nbr, pos, -1).astype(np.int64)
        return result
