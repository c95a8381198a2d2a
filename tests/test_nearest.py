"""NearestInReach against the cKDTree query it replaces in ICP: the same distances and indices, bit
for bit."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from gtrefine.core.nearest import NearestInReach, squared_distances


def _ckdtree(target, points, bound):
    return cKDTree(target).query(points, k=1, distance_upper_bound=bound)


def _assert_same(target, points, bound):
    expected = _ckdtree(target, points, bound)
    result = NearestInReach(target, bound).query(points)
    np.testing.assert_array_equal(result[0], expected[0])
    np.testing.assert_array_equal(result[1], expected[1])
    assert result[1].dtype == expected[1].dtype


@pytest.mark.parametrize("bound", [1.0, 0.6, 0.35, 0.07])
def test_equals_ckdtree_on_scattered_points(bound):
    rng = np.random.default_rng(0)
    target = rng.uniform(-10, 10, size=(3000, 3))
    points = rng.uniform(-11, 11, size=(1500, 3))
    _assert_same(target, points, bound)


def test_equals_ckdtree_where_neighbours_tie_exactly():
    # A lattice target and queries at cell centres and edge midpoints: every query has 2 to 8
    # nearest points at exactly the same distance, which cKDTree settles its own way.
    axis = np.arange(-2.0, 2.01, 0.5)
    target = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
    centres = target[:200] + 0.25
    edges = target[:200] + [0.25, 0.0, 0.0]
    duplicates = np.vstack([target, target[:50]])  # coincident target points
    _assert_same(target, np.vstack([centres, edges]), 1.0)
    _assert_same(duplicates, target[:80] + 1e-3, 1.0)


def test_equals_ckdtree_at_the_bound():
    # Points whose distance is the bound to the last bit and a few units either side of it.
    rng = np.random.default_rng(1)
    for bound in (0.6, 1.0, 0.35):
        directions = rng.normal(size=(4000, 3))
        directions /= np.linalg.norm(directions, axis=1)[:, None]
        target = directions * bound * (1 + rng.integers(-3, 4, size=(4000, 1)) * 1e-16)
        for row in range(0, 4000, 400):  # one target point at a time: the query point is the origin
            _assert_same(target[row : row + 400 : 40], np.zeros((1, 3)), bound)
        _assert_same(target, rng.normal(scale=0.01, size=(300, 3)), bound)


def test_small_targets_and_empty_queries():
    rng = np.random.default_rng(2)
    _assert_same(np.array([[0.0, 0.0, 0.0]]), rng.normal(size=(20, 3)), 1.0)
    _assert_same(rng.normal(size=(2, 3)), rng.normal(size=(20, 3)), 1.0)
    _assert_same(rng.normal(size=(50, 3)), np.zeros((0, 3)), 1.0)
    _assert_same(
        rng.normal(size=(50, 3)), rng.normal(size=(20, 3)) + 100.0, 1.0
    )  # nothing within reach


def test_squared_distances_round_as_ckdtree():
    rng = np.random.default_rng(3)
    target, points = rng.normal(size=(2000, 3)), rng.normal(size=(500, 3))
    distance, index = cKDTree(target).query(points, k=1)
    np.testing.assert_array_equal(np.sqrt(squared_distances(points, target[index])), distance)


@pytest.mark.parametrize("bound", [1.0, 0.35, 0.07])
def test_fast_mode_nearest_is_the_brute_force_nearest(bound):
    # The fast mode's correspondences: the nearest target point within reach, as a brute-force
    # search finds it (random floats: no ties), distances to 1e-12 m.
    from gtrefine.core.nearest import NearestInReachFast

    rng = np.random.default_rng(1)
    target = rng.uniform(-5, 5, size=(800, 3))
    points = np.vstack(
        [target[:400] + rng.normal(scale=0.05, size=(400, 3)), rng.uniform(-6, 6, size=(200, 3))]
    )
    brute = np.sqrt(((points[:, None] - target[None]) ** 2).sum(-1))
    nearest = brute.argmin(axis=1)
    best = brute[np.arange(len(points)), nearest]
    inside = best < bound
    assert 0 < inside.sum() < len(points)
    distance, index = NearestInReachFast(target, bound).query(points)
    np.testing.assert_array_equal(index, np.where(inside, nearest, len(target)))
    np.testing.assert_allclose(distance[inside], best[inside], rtol=0, atol=1e-12)
    assert np.isinf(distance[~inside]).all()
    empty = NearestInReachFast(np.zeros((0, 3)), bound).query(points[:4])
    assert np.isinf(empty[0]).all() and (empty[1] == 0).all()
