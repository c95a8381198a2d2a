from __future__ import annotations

import numpy as np
import pytest

from cdmodels.voxel import voxel_subsample, voxel_subsample_indices


def test_one_point_per_voxel_nearest_the_centre() -> None:
    points = np.array(
        [[0.01, 0.01, 0.01], [0.026, 0.024, 0.025], [0.04, 0.04, 0.04], [0.07, 0.0, 0.0], [-0.01, 0.0, 0.0]]
    )
    kept = voxel_subsample(points, 0.05)
    # voxel (0,0,0) holds three points: the one at its centre wins; (1,0,0) and (-1,0,0) one each
    expected = {(0.026, 0.024, 0.025), (0.07, 0.0, 0.0), (-0.01, 0.0, 0.0)}
    assert {tuple(row) for row in kept} == expected
    assert len(kept) == 3


def test_brute_force_voxel_count_and_subset() -> None:
    rng = np.random.default_rng(0)
    points = rng.uniform(-2, 2, size=(5000, 4)).astype(np.float32)
    kept = voxel_subsample(points, 0.5)
    cells = {tuple(np.floor(p[:3].astype(np.float64) / 0.5).astype(int)) for p in points}
    assert len(kept) == len(cells)
    assert {tuple(np.floor(p[:3].astype(np.float64) / 0.5).astype(int)) for p in kept} == cells
    assert kept.shape[1] == 4  # extra columns travel with their point
    as_rows = {tuple(row) for row in points}
    assert all(tuple(row) in as_rows for row in kept)


def test_independent_of_input_order_and_deterministic_cut() -> None:
    rng = np.random.default_rng(1)
    points = rng.uniform(-10, 10, size=(30000, 3))
    first = voxel_subsample(points, 0.05, max_points=20000, seed=3)
    again = voxel_subsample(points, 0.05, max_points=20000, seed=3)
    shuffled = voxel_subsample(points[rng.permutation(len(points))], 0.05, max_points=20000, seed=3)
    other_seed = voxel_subsample(points, 0.05, max_points=20000, seed=4)
    assert len(first) == 20000
    np.testing.assert_array_equal(first, again)
    np.testing.assert_array_equal(first, shuffled)
    assert not np.array_equal(first, other_seed)


def test_indices_and_errors() -> None:
    points = np.zeros((3, 3))
    assert list(voxel_subsample_indices(points, 1.0)) in ([0], [1], [2])
    with pytest.raises(ValueError, match="voxel_size"):
        voxel_subsample(points, 0.0)
    with pytest.raises(ValueError, match="expected"):
        voxel_subsample(np.zeros((3, 2)), 0.1)
