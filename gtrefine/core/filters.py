"""Point filters on (N, 3) numpy arrays: range and crop masks, camera frustum, voxel grid, outliers.

The outlier filters follow Open3D 0.20's ``remove_statistical_outlier(nb_neighbors, std_ratio)``
and ``remove_radius_outlier(nb_points, radius)``, the calls the published pipeline made:
- SOR averages the distances to the ``k`` nearest points *counting the point itself* and keeps
  points whose average is below ``mean + std_ratio * std`` (sample std over all points);
- ROR keeps points that have at least ``min_points`` *other* points within ``radius``.
(Open3D also drops points whose ``k`` nearest all coincide with them; after voxelization no two
points coincide, so on our maps both agree exactly.)

``remove_outliers`` is the exact path (the same bits as cKDTree gives, every time);
``remove_outliers_fast`` is the opt-in fast mode's (``[speed] mode = "fast"``): the same
definitions on small_gicp's compiled KD-tree, whose distances are rounded differently.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from gtrefine.core.nearest import squared_distances


def range_mask(points: np.ndarray, min_range: float, max_range: float) -> np.ndarray:
    """True where min_range <= ||p|| <= max_range (distance from the origin of the points' frame)."""
    squared = np.einsum("ij,ij->i", points[:, :3], points[:, :3])
    return (squared >= min_range * min_range) & (squared <= max_range * max_range)


def frustum_mask(
    points: np.ndarray, lidar_to_image: np.ndarray, width: int, height: int
) -> np.ndarray:
    """True for LiDAR points in front of the camera whose projection lands inside the image.

    ``lidar_to_image`` is the (3, 4) matrix P2 @ Tr; pixel (u, v) = (x / w, y / w) must satisfy
    0 <= u < width, 0 <= v < height, with camera depth w > 0.
    """
    xyz = np.asarray(points[:, :3], dtype=np.float64)
    homogeneous = np.einsum("ij,nj->ni", lidar_to_image[:, :3], xyz) + lidar_to_image[:, 3]
    depth = homogeneous[:, 2]
    in_front = depth > 0
    safe_depth = np.where(in_front, depth, 1.0)
    u = homogeneous[:, 0] / safe_depth
    v = homogeneous[:, 1] / safe_depth
    return in_front & (u >= 0) & (u < width) & (v >= 0) & (v < height)


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Centroid of the points in each occupied cell of a grid aligned with the frame's origin.

    Cells are ``floor(p / voxel_size)``; the output is sorted by cell (x, then y, then z), so a
    permutation of the input changes nothing but the last bits of the sums. float64 out.

    Each cell's points are summed in input order by ``np.add.reduceat``, as in the first version
    (a stable argsort of the cell keys, then ``reduceat`` on the gathered rows): the bits are the
    same (tested). It works on contiguous coordinate columns, and gets the stable order from a
    plain sort of ``key * n + position`` (unique values, so any sort is stable), which is several
    times faster than a stable argsort of int64 keys.
    """
    if len(points) == 0:
        return np.zeros((0, 3))
    columns = np.ascontiguousarray(np.asarray(points[:, :3], dtype=np.float64).T)  # (3, n)
    count = columns.shape[1]
    cells = np.floor(columns / voxel_size).astype(np.int64)
    keys = np.zeros(count, dtype=np.int64)
    capacity = 1
    for axis in range(3):  # keys ordered by x, then y, then z
        cell = cells[axis]
        low = cell.min()
        extent = int(cell.max() - low) + 1
        keys *= extent
        keys += cell - low
        capacity *= extent
    if capacity * count < 2**62:
        composite = np.sort(keys * count + np.arange(count, dtype=np.int64))
        order = composite % count
        sorted_keys = composite // count
    else:  # a grid too large for the composite key: the stable argsort gives the same order
        order = np.argsort(keys, kind="stable")
        sorted_keys = keys[order]
    starts = np.flatnonzero(np.r_[True, sorted_keys[1:] != sorted_keys[:-1]])
    counts = np.diff(np.r_[starts, count])
    result = np.empty((len(starts), 3))
    for axis in range(3):
        result[:, axis] = np.add.reduceat(columns[axis].take(order), starts) / counts
    return result


def statistical_outlier_mask(
    points: np.ndarray, neighbors: int, std_ratio: float, workers: int = 1
) -> np.ndarray:
    """True for points kept by statistical outlier removal (Open3D's definition, see module doc)."""
    count = len(points)
    if count == 0:
        return np.zeros(0, dtype=bool)
    k = min(neighbors, count)
    distances, _ = cKDTree(points).query(points, k=k, workers=workers)
    mean_distance = distances.reshape(count, k).mean(axis=1)
    if count == 1:
        return np.ones(1, dtype=bool)
    threshold = mean_distance.mean() + std_ratio * mean_distance.std(ddof=1)
    return mean_distance < threshold


def radius_outlier_mask(
    points: np.ndarray, min_points: int, radius: float, workers: int = 1
) -> np.ndarray:
    """True for points with at least ``min_points`` other points within ``radius`` (inclusive).

    Asks for the ``min_points``-th nearest other point only, instead of counting every neighbour:
    the same answer at a third of the cost on dense maps.
    """
    count = len(points)
    if count == 0:
        return np.zeros(0, dtype=bool)
    if count <= min_points:
        return np.zeros(count, dtype=bool)
    bound = np.nextafter(radius, np.inf)
    distances, _ = cKDTree(points).query(
        points, k=min_points + 1, distance_upper_bound=bound, workers=workers
    )
    return distances[:, -1] <= radius


def remove_outliers(
    points: np.ndarray,
    neighbors: int,
    std_ratio: float,
    min_points: int,
    radius: float,
    workers: int = 1,
) -> np.ndarray:
    """SOR, then ROR on what SOR kept: the mask of points kept by both, from one KD-tree.

    Equal to ``statistical_outlier_mask`` followed by ``radius_outlier_mask`` on the survivors
    (tested). The SOR query's neighbour lists settle ROR for nearly every point: a point with at
    least ``min_points`` surviving neighbours within ``radius`` among them is kept, and one whose
    ``neighbors``-th neighbour lies beyond ``radius`` has all its candidates listed. Only the few
    others are looked up again: their neighbours within ``radius``, counted among the survivors.
    """
    count = len(points)
    if count == 0 or neighbors < min_points + 1:
        sor = statistical_outlier_mask(points, neighbors, std_ratio, workers)
        keep = np.zeros(count, dtype=bool)
        keep[np.flatnonzero(sor)[radius_outlier_mask(points[sor], min_points, radius, workers)]] = (
            True
        )
        return keep
    k = min(neighbors, count)
    # The result depends on the neighbours' distances only (SOR) or is exact whichever of several
    # equally near points a query lists (ROR: a point not settled is queried again), never on the
    # tree's shape, so the tree is built by sliding midpoints (balanced_tree=False), which is
    # faster.
    tree = cKDTree(points, balanced_tree=False)
    distances, index = tree.query(points, k=k, workers=workers)
    distances, index = distances.reshape(count, k), index.reshape(count, k)
    mean_distance = distances.mean(axis=1)
    sor = (
        mean_distance < mean_distance.mean() + std_ratio * mean_distance.std(ddof=1)
        if count > 1
        else np.ones(1, bool)
    )
    near_survivors = ((distances[:, 1:] <= radius) & sor[index[:, 1:]]).sum(axis=1)
    complete = (k == count) | (distances[:, -1] > radius)  # every neighbour within radius is listed
    keep = sor & (near_survivors >= min_points)
    unsettled = np.flatnonzero(sor & ~keep & ~complete)
    if len(unsettled):
        # Every point a little beyond ``radius`` from the few unsettled ones, from the same tree;
        # those within ``radius`` by cKDTree's own rounding of the distance (itself included) are
        # counted among the survivors, as a query of a tree of the survivors would count them.
        reach = radius * (1 + 1e-9) + 1e-300
        lists = tree.query_ball_point(points[unsettled], reach, workers=workers)
        lengths = np.fromiter((len(found) for found in lists), dtype=np.intp, count=len(lists))
        candidates = np.concatenate([np.asarray(found, dtype=np.intp) for found in lists])
        owner = np.repeat(np.arange(len(unsettled)), lengths)
        within = np.sqrt(squared_distances(points[unsettled[owner]], points[candidates])) <= radius
        counted = np.bincount(owner, weights=within & sor[candidates], minlength=len(unsettled))
        keep[unsettled] = counted >= min_points + 1
    return keep


# ---------------------------------------------------------------- opt-in fast mode ([speed] mode =
# "fast")


class FastNeighbours:
    """k-nearest-neighbour queries of one cloud on small_gicp's KD-tree (nanoflann's exact search,
    compiled, ``workers`` threads), for the opt-in fast mode.

    The same neighbours as a brute-force search, but small_gicp sums the squared distances in
    another order than ``cKDTree``, so a distance can differ from ``cKDTree``'s in the last bits
    (tested against brute force to 1e-12 m), and points at exactly equal distances may be listed in
    another order. About 1.6x ``cKDTree``'s 10-nearest query on one core (docs/scaling.md).
    """

    def __init__(self, points: np.ndarray, workers: int = 1):
        import small_gicp  # already a dependency (ICP correspondences)

        self.points = np.ascontiguousarray(np.asarray(points)[:, :3], dtype=np.float64)
        self.workers = workers
        self._tree = (
            small_gicp.KdTree(self.points, num_threads=workers) if len(self.points) else None
        )

    def query(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(distances, index), (M, min(k, N)) each, nearest first; a query point of the cloud lists
        itself."""
        k = min(k, len(self.points))
        if self._tree is None or k == 0 or len(queries) == 0:
            return np.zeros((len(queries), k)), np.zeros((len(queries), k), dtype=np.intp)
        queries = np.ascontiguousarray(np.asarray(queries)[:, :3], dtype=np.float64)
        index, squared = self._tree.batch_knn_search(queries, k, num_threads=self.workers)
        return np.sqrt(squared).reshape(len(queries), k), index.astype(np.intp).reshape(
            len(queries), k
        )


def remove_outliers_fast(
    points: np.ndarray,
    neighbors: int,
    std_ratio: float,
    min_points: int,
    radius: float,
    workers: int = 1,
) -> np.ndarray:
    """SOR then ROR as ``remove_outliers`` defines them, from ``FastNeighbours`` (opt-in fast mode).

    The same definitions on the same neighbours; only the rounding of the distances differs (see
    ``FastNeighbours``), so a point whose SOR statistic lies within a few units in the last place of
    the threshold, or one within as little of ``radius`` from its ``min_points``-th other neighbour,
    may be decided the other way. The few points the first query leaves unsettled for ROR are asked
    again for twice as many neighbours, until every neighbour within ``radius`` is listed.
    """
    count = len(points)
    if count == 0:
        return np.zeros(0, dtype=bool)
    search = FastNeighbours(points, workers)
    k = min(max(neighbors, min_points + 1), count)
    distances, index = search.query(search.points, k)
    sor_k = min(neighbors, count)
    mean_distance = distances[:, :sor_k].mean(axis=1)
    if count > 1:
        sor = mean_distance < mean_distance.mean() + std_ratio * mean_distance.std(ddof=1)
    else:
        sor = np.ones(1, dtype=bool)
    # Survivors within radius, the point itself included (it is a survivor wherever this matters).
    keep = sor & (((distances <= radius) & sor[index]).sum(axis=1) >= min_points + 1)
    complete = (k == count) | (distances[:, -1] > radius)  # every neighbour within radius is listed
    unsettled = np.flatnonzero(sor & ~keep & ~complete)
    while len(unsettled):
        k = min(2 * k, count)
        distances, index = search.query(search.points[unsettled], k)
        keep[unsettled] = ((distances <= radius) & sor[index]).sum(axis=1) >= min_points + 1
        complete = (k == count) | (distances[:, -1] > radius)
        unsettled = unsettled[~keep[unsettled] & ~complete]
    return keep
