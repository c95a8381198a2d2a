from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from gtrefine.core.filters import (
    frustum_mask,
    radius_outlier_mask,
    range_mask,
    statistical_outlier_mask,
    voxel_downsample,
)

# A camera looking along LiDAR x (KITTI axes: camera z = lidar x, x = -lidar y, y = -lidar z).
TR = np.array(
    [[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)
P2 = np.array([[700.0, 0.0, 600.0, 0.0], [0.0, 700.0, 180.0, 0.0], [0.0, 0.0, 1.0, 0.0]])


def test_frustum_against_hand_projected_points():
    projection = P2 @ TR
    points = np.array(
        [
            [
                10.0,
                2.0,
                1.0,
            ],  # camera (-2, -1, 10): u = 700 * -0.2 + 600 = 460, v = 700 * -0.1 + 180 = 110
            [10.0, 20.0, 0.0],  # u = 700 * -2 + 600 = -800: left of the image
            [-10.0, 0.0, 0.0],  # behind the camera
            [10.0, 0.0, -3.0],  # v = 700 * 0.3 + 180 = 390 >= 376: below the image
            [7.0, 6.0, 0.0],  # u = 700 * (-6 / 7) + 600 = 0: on the left edge, inside
        ]
    )
    np.testing.assert_array_equal(
        frustum_mask(points, projection, 1241, 376), [True, False, False, False, True]
    )


def test_range_mask_is_inclusive_euclidean():
    points = np.array([[3.0, 0, 0], [0, 3.4, 0], [0, 0, 15.0], [10.0, 11.2, 0.0]])
    np.testing.assert_array_equal(range_mask(points, 3.0, 15.0), [True, True, True, False])


def _brute_voxel(points, size):
    cells = {}
    for p in points:
        cells.setdefault(tuple(np.floor(p / size).astype(int)), []).append(p)
    return np.array([np.mean(cells[key], axis=0) for key in sorted(cells)])


def test_voxel_downsample_matches_brute_force_and_ignores_order():
    rng = np.random.default_rng(0)
    points = rng.uniform(-2, 2, size=(3000, 3))
    expected = _brute_voxel(points, 0.5)
    result = voxel_downsample(points, 0.5)
    np.testing.assert_allclose(result, expected, atol=1e-12)
    np.testing.assert_allclose(
        voxel_downsample(points[rng.permutation(len(points))], 0.5), result, atol=1e-12
    )


def _voxel_before_issue_14(points, voxel_size):
    """voxel_downsample as it was before issue 14: a stable argsort of the cell keys, reduceat on
    rows."""
    points = np.asarray(points[:, :3], dtype=np.float64)
    cells = np.floor(points / voxel_size).astype(np.int64)
    cells -= cells.min(axis=0)
    extent = cells.max(axis=0) + 1
    keys = (cells[:, 0] * extent[1] + cells[:, 1]) * extent[2] + cells[:, 2]
    order = np.argsort(keys, kind="stable")
    sorted_keys = keys[order]
    starts = np.flatnonzero(np.r_[True, sorted_keys[1:] != sorted_keys[:-1]])
    sums = np.add.reduceat(points[order], starts, axis=0)
    counts = np.diff(np.r_[starts, len(points)])
    return sums / counts[:, None]


@pytest.mark.parametrize("size", [0.1, 0.35, 2.0])
def test_voxel_downsample_is_bit_identical_to_the_version_it_replaced(size, mini_root):
    from gtrefine.datasets.semantickitti import Sequence

    rng = np.random.default_rng(4)
    scan = Sequence(mini_root, "00").scan(0)[:, :3].astype(np.float64)
    clouds = [
        scan,  # a real scan: a few points a cell at 0.1 m, hundreds at 2 m (pairwise sums in reduceat)
        np.vstack([scan, scan[::3] + 1e-3])
        - [30.0, -5.0, 2.0],  # negative coordinates, cells shared
        rng.normal(scale=3.0, size=(50_000, 3)).astype(np.float32),  # float32 in
    ]
    for cloud in clouds:
        np.testing.assert_array_equal(
            voxel_downsample(cloud, size), _voxel_before_issue_14(cloud, size)
        )


def test_voxel_downsample_on_a_grid_too_large_for_one_sort_key():
    rng = np.random.default_rng(5)
    points = np.vstack([rng.uniform(-1e6, 1e6, size=(2000, 3)), rng.normal(size=(2000, 3))])
    np.testing.assert_array_equal(
        voxel_downsample(points, 1e-3), _voxel_before_issue_14(points, 1e-3)
    )


def test_voxel_downsample_of_nothing_is_empty():
    assert voxel_downsample(np.zeros((0, 3)), 0.1).shape == (0, 3)


def _cloud_with_outliers(seed=1):
    rng = np.random.default_rng(seed)
    surface = np.column_stack(
        [rng.uniform(0, 5, 1500), rng.uniform(0, 5, 1500), rng.normal(0, 0.02, 1500)]
    )
    outliers = rng.uniform(-3, 8, size=(40, 3))
    return np.vstack([surface, outliers])


def test_sor_matches_brute_force_and_open3d():
    points = _cloud_with_outliers()
    distances = np.sqrt(((points[:, None] - points[None]) ** 2).sum(-1))
    mean_knn = np.sort(distances, axis=1)[:, :10].mean(
        axis=1
    )  # 10 nearest, the point itself included
    expected = mean_knn < mean_knn.mean() + 2.0 * mean_knn.std(ddof=1)
    kept = statistical_outlier_mask(points, 10, 2.0, workers=2)
    np.testing.assert_array_equal(kept, expected)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    _, index = cloud.remove_statistical_outlier(nb_neighbors=10, std_ratio=2.0)
    np.testing.assert_array_equal(np.flatnonzero(kept), np.sort(index))
    assert kept[:1500].mean() > 0.95 and kept[1500:].mean() < 0.5


def test_ror_matches_brute_force_and_open3d():
    points = _cloud_with_outliers(2)
    distances = np.sqrt(((points[:, None] - points[None]) ** 2).sum(-1))
    expected = (distances <= 0.5).sum(axis=1) - 1 >= 5  # at least 5 other points within 0.5 m
    kept = radius_outlier_mask(points, 5, 0.5, workers=2)
    np.testing.assert_array_equal(kept, expected)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    _, index = cloud.remove_radius_outlier(nb_points=5, radius=0.5)
    np.testing.assert_array_equal(np.flatnonzero(kept), np.sort(index))


@pytest.mark.parametrize("function", [statistical_outlier_mask, radius_outlier_mask])
def test_outlier_filters_accept_empty_clouds(function):
    assert function(np.zeros((0, 3)), 5, 0.5).shape == (0,)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_combined_outlier_removal_equals_sor_then_ror(seed):
    rng = np.random.default_rng(seed)
    points = _cloud_with_outliers(seed)
    points = np.vstack(
        [points, rng.normal(scale=0.15, size=(300, 3)) + [2.5, 2.5, 0.3]]
    )  # a dense blob
    sor = statistical_outlier_mask(points, 10, 2.0)
    expected = np.zeros(len(points), dtype=bool)
    expected[np.flatnonzero(sor)[radius_outlier_mask(points[sor], 5, 0.5)]] = True
    from gtrefine.core.filters import remove_outliers

    np.testing.assert_array_equal(remove_outliers(points, 10, 2.0, 5, 0.5, workers=2), expected)
    np.testing.assert_array_equal(
        remove_outliers(points, 10, 2.0, 5, 0.15), _separately(points, 5, 0.15)
    )
    np.testing.assert_array_equal(
        remove_outliers(points, 4, 2.0, 5, 0.5), _separately(points, 5, 0.5, 4)
    )
    # A harsh SOR and a wide radius leave points that the first query cannot settle (2-6 per seed).
    harsh = statistical_outlier_mask(points, 10, 0.0)
    expected = np.zeros(len(points), dtype=bool)
    expected[np.flatnonzero(harsh)[radius_outlier_mask(points[harsh], 5, 3.0)]] = True
    np.testing.assert_array_equal(remove_outliers(points, 10, 0.0, 5, 3.0), expected)


def _separately(points, min_points, radius, neighbors=10):
    sor = statistical_outlier_mask(points, neighbors, 2.0)
    keep = np.zeros(len(points), dtype=bool)
    keep[np.flatnonzero(sor)[radius_outlier_mask(points[sor], min_points, radius)]] = True
    return keep


def test_combined_outlier_removal_on_a_real_voxelized_scan_equals_sor_then_ror(mini_root):
    # What the pipeline filters: voxel centroids of real scans, no two points coincide.
    from gtrefine.core.filters import remove_outliers
    from gtrefine.datasets.semantickitti import Sequence

    sequence = Sequence(mini_root, "00")
    cloud = voxel_downsample(
        np.vstack([sequence.scan(i)[:, :3] for i in (0, 1)]).astype(np.float64), 0.1
    )
    for ror_radius in (0.5, 0.2):
        np.testing.assert_array_equal(
            remove_outliers(cloud, 10, 2.0, 5, ror_radius), _separately(cloud, 5, ror_radius)
        )


# ---------------------------------------------------------------- the opt-in fast mode


def _brute_force_knn(points, k):
    distances = np.sqrt(((points[:, None] - points[None]) ** 2).sum(-1))
    order = np.argsort(distances, axis=1, kind="stable")[:, :k]
    return np.take_along_axis(distances, order, axis=1), order


@pytest.mark.parametrize("k", [1, 10, 37])
def test_fast_neighbours_are_the_brute_force_neighbours(k):
    from gtrefine.core.filters import FastNeighbours

    points = _cloud_with_outliers(4)  # random floats: no two distances from a point are equal
    expected_distances, expected_index = _brute_force_knn(points, k)
    distances, index = FastNeighbours(points).query(points, k)
    np.testing.assert_array_equal(index, expected_index)  # the same neighbours, nearest first
    np.testing.assert_allclose(distances, expected_distances, rtol=0, atol=1e-12)
    queries = np.random.default_rng(5).uniform(-1, 6, size=(50, 3))
    distances, index = FastNeighbours(points).query(queries, k)
    brute = np.sqrt(((queries[:, None] - points[None]) ** 2).sum(-1))
    np.testing.assert_array_equal(index, np.argsort(brute, axis=1)[:, :k])
    assert FastNeighbours(points[:3]).query(points[:3], 10)[0].shape == (
        3,
        3,
    )  # k is capped at the cloud's size


def _brute_force_outliers(points, neighbors, std_ratio, min_points, radius):
    """SOR then ROR on its survivors by their definitions (module doc), from all pairwise distances;
    also how far each point's SOR statistic is from the threshold."""
    distances = np.sqrt(((points[:, None] - points[None]) ** 2).sum(-1))
    mean_knn = np.sort(distances, axis=1)[:, :neighbors].mean(axis=1)
    threshold = mean_knn.mean() + std_ratio * mean_knn.std(ddof=1)
    sor = mean_knn < threshold
    others = (distances[:, sor] <= radius).sum(axis=1) - 1  # other surviving points within radius
    return sor & (others >= min_points), np.abs(mean_knn - threshold) / threshold


@pytest.mark.parametrize("seed", [1, 2, 3])
@pytest.mark.parametrize("std_ratio, radius", [(2.0, 0.5), (2.0, 0.15), (0.0, 3.0)])
def test_fast_outlier_removal_equals_brute_force_sor_then_ror(seed, std_ratio, radius):
    # (0.0, 3.0): a harsh SOR and a wide radius leave points that the first query cannot settle,
    # asked again for more neighbours. Tolerance: only a point whose SOR statistic lies within 1e-12
    # (relative) of the threshold may be decided the other way (none does here).
    from gtrefine.core.filters import remove_outliers_fast

    rng = np.random.default_rng(seed)
    points = np.vstack(
        [_cloud_with_outliers(seed), rng.normal(scale=0.15, size=(300, 3)) + [2.5, 2.5, 0.3]]
    )
    expected, margin = _brute_force_outliers(points, 10, std_ratio, 5, radius)
    kept = remove_outliers_fast(points, 10, std_ratio, 5, radius)
    assert np.all((kept == expected) | (margin < 1e-12))
    assert (kept != expected).sum() == 0


def test_fast_outlier_removal_of_tiny_and_empty_clouds():
    from gtrefine.core.filters import remove_outliers_fast

    assert remove_outliers_fast(np.zeros((0, 3)), 10, 2.0, 5, 0.5).shape == (0,)
    assert not remove_outliers_fast(np.eye(3), 10, 2.0, 5, 0.5).any()  # 3 points: none has 5 others
    square = np.array(
        [[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0.1, 0.1, 0], [0.05, 0.05, 0], [0.05, 0, 0.05]]
    )
    assert remove_outliers_fast(
        square, 10, 2.0, 5, 0.5
    ).all()  # 6 points, each with 5 others within 0.5 m
