"""The report's pair metrics through the KD-tree path equal the all-pairs definition."""

from __future__ import annotations

import numpy as np
import pytest

from gcs_tools.metrics import all_pairs, count_events, pair_distances, separation


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_kdtree_separation_equals_all_pairs(seed: int) -> None:
    rng = np.random.default_rng(seed)
    t_n, n = 40, 80
    start = rng.uniform(0.0, 30.0, size=(n, 3))
    drift = rng.normal(0.0, 0.3, size=(t_n, n, 3)).cumsum(axis=0)
    pos = start[None] + drift
    pos[5:9, 3] = pos[5:9, 7] + 0.4  # a collision that starts and ends
    d_all = pair_distances(pos, *all_pairs(n))
    kd = separation(pos, 2.0, 1.5, brute_force_max_n=10)
    brute = separation(pos, 2.0, 1.5)
    np.testing.assert_array_equal(kd.min_m, d_all.min(axis=1))
    np.testing.assert_array_equal(kd.below_rmin, np.any(d_all < 2.0, axis=1))
    assert kd.collisions == count_events(d_all < 1.5) >= 1
    np.testing.assert_array_equal(brute.min_m, kd.min_m)
    assert brute.collisions == kd.collisions


@pytest.mark.parametrize("seed", range(6))
def test_perturbation_check_without_the_pair_matrix_agrees(seed: int) -> None:
    from scenarios.variants import all_apart

    rng = np.random.default_rng(seed)
    pts = rng.uniform(0.0, 40.0, size=(300, 3))
    iu = np.triu_indices(len(pts), 1)
    for floor_m in (0.2, 0.5, 1.0, 1.5):
        assert all_apart(pts, floor_m, None) == all_apart(pts, floor_m, iu)
