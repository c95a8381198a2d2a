"""The nearest point within reach, equal bit for bit to scipy's ``cKDTree.query(k=1,
distance_upper_bound)``.

ICP asks, at every iteration, for each source point's nearest reference point closer than
``max_correspondence``. ``cKDTree`` answers with the point of least squared distance
``dx*dx + dy*dy + dz*dz`` (summed in that order), keeps it where that squared distance is below
``bound * bound`` (strictly), and returns its square root; ``inf`` and index ``n`` otherwise.

``NearestInReach`` gets the same answer faster on ICP-sized clouds (1.1-2x a query on a shared
machine; the ICP stage 1.3x, docs/scaling.md): small_gicp's KD-tree (single-threaded,
deterministic) lists each query's two nearest points with their squared distances. small_gicp
rounds those differently from ``cKDTree`` (by a few units in the last place), so where the second
is farther than the first by more than a relative 1e-12, the first is ``cKDTree``'s nearest point
too, and no other point comes within that margin: its distance is recomputed exactly as
``cKDTree`` computes it. Where the two are within 1e-12 of each other (an
exact tie, or a near one) the query is answered by ``cKDTree`` itself, which settles ties its own
way. So the result equals ``cKDTree``'s in every case (tested, ties included).
"""

from __future__ import annotations

import numpy as np
import small_gicp
from scipy.spatial import cKDTree

TIE_TOLERANCE = 1e-12  # relative; small_gicp's and cKDTree's squared distances differ by ~1e-16


def squared_distances(queries: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Row-wise squared distances, rounded as ``cKDTree`` rounds them (x, then y, then z)."""
    difference = queries - points
    return (
        difference[..., 0] * difference[..., 0]
        + difference[..., 1] * difference[..., 1]
        + difference[..., 2] * difference[..., 2]
    )


class NearestInReach:
    """Nearest point of ``target`` (N, 3) closer than ``max_distance``, for many queries at once."""

    def __init__(self, target: np.ndarray, max_distance: float):
        self.target = np.ascontiguousarray(target, dtype=np.float64)
        self.max_distance = float(max_distance)
        self._bound = (
            self.max_distance * self.max_distance
        )  # cKDTree compares squared distances with bound ** 2
        self._fast = (
            small_gicp.KdTree(self.target, num_threads=1) if len(self.target) >= 2 else None
        )
        self._exact: cKDTree | None = None

    def _exact_query(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self._exact is None:
            self._exact = cKDTree(self.target)
        return self._exact.query(points, k=1, distance_upper_bound=self.max_distance)

    def query(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(distance, index) of each point's nearest target point as ``cKDTree`` gives them:
        ``inf`` and ``len(target)`` where none is closer than ``max_distance``."""
        points = np.ascontiguousarray(points, dtype=np.float64)
        if self._fast is None or len(points) == 0:
            return self._exact_query(points)
        pair, fast_squared = self._fast.batch_knn_search(points, 2, num_threads=1)
        nearest = pair[:, 0].astype(np.intp)
        best = squared_distances(points, self.target[nearest])  # as cKDTree rounds it
        inside = best < self._bound
        distance = np.where(inside, np.sqrt(best), np.inf)
        index = np.where(inside, nearest, len(self.target))
        tie = fast_squared[:, 1] - fast_squared[:, 0] <= TIE_TOLERANCE * fast_squared[:, 1]
        if tie.any():
            distance[tie], index[tie] = self._exact_query(points[tie])
        return distance, index


class NearestInReachFast:
    """The opt-in fast mode's ``NearestInReach``: small_gicp's single nearest point, its own squared
    distance, no tie check (half the query time of the exact class's two-nearest query).

    The same nearest point as a brute-force search except between points at equal distances (ties),
    which it may settle another way than ``cKDTree``; distances can differ from ``cKDTree``'s in the
    last bits (small_gicp sums the squares in another order), so a point exactly at ``max_distance``
    may be counted the other way (tested against brute force).
    """

    def __init__(self, target: np.ndarray, max_distance: float):
        self.target = np.ascontiguousarray(target, dtype=np.float64)
        self.max_distance = float(max_distance)
        self._bound = self.max_distance * self.max_distance
        self._tree = small_gicp.KdTree(self.target, num_threads=1) if len(self.target) else None

    def query(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(distance, index) of each point's nearest target point: ``inf`` and ``len(target)`` where
        none is closer than ``max_distance``."""
        points = np.ascontiguousarray(points, dtype=np.float64)
        if self._tree is None or len(points) == 0:
            return np.full(len(points), np.inf), np.full(
                len(points), len(self.target), dtype=np.intp
            )
        nearest, squared = self._tree.batch_knn_search(points, 1, num_threads=1)
        nearest, squared = nearest[:, 0].astype(np.intp), squared[:, 0]
        inside = squared < self._bound
        return np.where(inside, np.sqrt(squared), np.inf), np.where(
            inside, nearest, len(self.target)
        )
