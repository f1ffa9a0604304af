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


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_separation_bounded_by_some_pairs_equals_all_pairs(seed: int) -> None:
    """The bounded query (the report passes the closest formation pair's distance) gives
    the same minimum, time below r_min and collisions as all pairs, with a loose bound
    (far pairs) as with a tight one."""
    rng = np.random.default_rng(seed)
    t_n, n = 40, 80
    pos = rng.uniform(0.0, 30.0, size=(n, 3))[None] + rng.normal(
        0.0, 0.3, size=(t_n, n, 3)).cumsum(axis=0)
    pos[5:9, 3] = pos[5:9, 7] + 0.4
    d_all = pair_distances(pos, *all_pairs(n))
    for some in (rng.choice(len(d_all[0]), 50, replace=False), np.argsort(d_all[0])[:3]):
        bound = d_all[:, some].min(axis=1)
        kd = separation(pos, 2.0, 1.5, brute_force_max_n=10, closest_bound_m=bound)
        np.testing.assert_array_equal(kd.min_m, d_all.min(axis=1))
        np.testing.assert_array_equal(kd.below_rmin, np.any(d_all < 2.0, axis=1))
        assert kd.collisions == count_events(d_all < 1.5) >= 1


def test_pair_distances_and_follower_deviation_equal_their_old_arithmetic() -> None:
    """pair_distances is np.linalg.norm of the differences, and followers_deviation_m each
    follower's own mean distance_to_track_m, bit for bit (the report's numbers)."""
    from gcs_tools.metrics import distance_to_track_m, followers_deviation_m

    rng = np.random.default_rng(3)
    pos = rng.normal(0.0, 40.0, size=(57, 30, 3))
    ii, jj = rng.integers(0, 30, 200), rng.integers(0, 30, 200)
    expected = np.linalg.norm(pos[:, ii, :] - pos[:, jj, :], axis=-1)
    got = pair_distances(pos, ii, jj, chunk_elements=1000)  # several blocks
    assert got.flags.c_contiguous and np.array_equal(got, expected)
    route = np.array([[0.0, 0.0, 100.0], [300.0, 20.0, 110.0], [350.0, 400.0, 90.0]])
    cols = [4, 0, 17, 29, 8]
    offsets = rng.normal(0.0, 5.0, size=(5, 3))
    old = [float(np.mean(distance_to_track_m(pos[:, c] - off[None], route)))
           for c, off in zip(cols, offsets, strict=True)]
    for chunk in (57, 200, 10_000):  # one follower per block, a few, all
        assert followers_deviation_m(pos, cols, offsets, route, chunk).tolist() == old
