"""Neighbour search over points with a KD-tree (scipy's cKDTree): nothing O(N^2).

One concern: which pairs of points lie within a distance, for formations of thousands of
drones (range topologies, slot checks, formation pairs, the report's pair metrics).

Interface:
    pairs_within(points (n, k), r) -> (ii, jj)      # index pairs i < j with |p_i - p_j| <= r,
                                                    # sorted by (i, j)
    neighbour_lists(points, r) -> list[IntArray]    # per point, the others within r, sorted
    row_distances(a (P, k), b (P, k)) -> (P,)       # |a_p - b_p|, np.linalg.norm's arithmetic
                                                    # for one vector, row by row
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]
# The tree's own distance arithmetic may round a pair at exactly r either way: query a hair
# wider, then keep the pairs whose distance, computed as numpy computes it, is within r.
_WIDEN = 1.0 + 1e-9


def pairs_within(points: npt.ArrayLike, r: float) -> tuple[IntArray, IntArray]:
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 2:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty.copy()
    from scipy.spatial import cKDTree  # here: scipy.spatial costs every process ~0.4 s

    pairs = cKDTree(pts).query_pairs(r * _WIDEN, output_type="ndarray").astype(np.int64)
    if len(pairs) == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty.copy()
    ii, jj = np.minimum(pairs[:, 0], pairs[:, 1]), np.maximum(pairs[:, 0], pairs[:, 1])
    keep = np.linalg.norm(pts[ii] - pts[jj], axis=1) <= r
    ii, jj = ii[keep], jj[keep]
    order = np.lexsort((jj, ii))
    return ii[order], jj[order]


def neighbour_lists(points: npt.ArrayLike, r: float) -> list[IntArray]:
    pts = np.asarray(points, dtype=np.float64)
    ii, jj = pairs_within(pts, r)
    src = np.concatenate((ii, jj))
    dst = np.concatenate((jj, ii))
    order = np.lexsort((dst, src))
    src, dst = src[order], dst[order]
    bounds = np.searchsorted(src, np.arange(len(pts) + 1))
    return [dst[bounds[k]:bounds[k + 1]] for k in range(len(pts))]


def row_distances(a: npt.ArrayLike, b: npt.ArrayLike) -> FloatArray:
    """|a_p - b_p| per row as sqrt(d . d), the dot product of each row with itself: what
    ``np.linalg.norm(a_p - b_p)`` computes for one vector (``x.dot(x)``, then sqrt), bit for
    bit, whatever dot the BLAS does (a (1, k) @ (k, 1) matmul per row is that same dot)."""
    d = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    sq: FloatArray = np.matmul(d[:, None, :], d[:, :, None])[:, 0, 0]
    out: FloatArray = np.sqrt(sq)
    return out
