from __future__ import annotations

import numpy as np
import pytest

from cdmodels.nn.subsample import seeded_cut, voxel_subsample


def test_one_centroid_per_occupied_voxel() -> None:
    points = np.array([[0.01, 0.01, 0.01], [0.03, 0.03, 0.03], [0.07, 0.0, 0.0], [-0.01, 0.0, 0.0]])
    kept = voxel_subsample(points, 0.05)
    expected = {(0.02, 0.02, 0.02), (0.07, 0.0, 0.0), (-0.01, 0.0, 0.0)}
    assert kept.dtype == np.float32 and len(kept) == 3
    assert {tuple(np.round(row.astype(np.float64), 6)) for row in kept} == expected


def test_count_is_the_number_of_occupied_cells() -> None:
    rng = np.random.default_rng(0)
    points = rng.uniform(-2, 2, size=(5000, 4))
    kept = voxel_subsample(points, 0.5)
    cells = {tuple(np.floor(p[:3] / 0.5).astype(int)) for p in points}
    assert kept.shape == (len(cells), 3)


def test_independent_of_input_order_and_deterministic_cut() -> None:
    rng = np.random.default_rng(1)
    points = rng.uniform(-10, 10, size=(30000, 3))
    first = voxel_subsample(points, 0.05, max_points=20000, seed=3)
    shuffled = voxel_subsample(points[rng.permutation(len(points))], 0.05, max_points=20000, seed=3)
    assert first.shape == (20000, 3)
    np.testing.assert_array_equal(first, voxel_subsample(points, 0.05, max_points=20000, seed=3))
    np.testing.assert_allclose(
        first, shuffled, rtol=0, atol=1e-6
    )  # the same cells; sums in another order
    assert not np.array_equal(first, voxel_subsample(points, 0.05, max_points=20000, seed=4))


def test_seeded_cut_keeps_order_and_small_inputs() -> None:
    rows = np.arange(100)[:, None]
    cut = seeded_cut(rows, 10, seed=0)
    assert len(cut) == 10 and (np.diff(cut[:, 0]) > 0).all()
    assert seeded_cut(rows, 200) is rows and seeded_cut(rows, None) is rows


def test_errors() -> None:
    with pytest.raises(ValueError, match="voxel_size"):
        voxel_subsample(np.zeros((3, 3)), 0.0)
    with pytest.raises(ValueError, match="expected"):
        voxel_subsample(np.zeros((3, 2)), 0.1)
