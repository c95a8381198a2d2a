"""Generalized ICP between two registration clouds, through a registered backend (small_gicp,
Open3D).

A backend is a small class with ``prepare`` (covariances and a search structure of voxelized points)
and ``align`` (GICP from an initial guess); ``BACKENDS`` maps its name (``[poses] backend``) to it,
so another library is one class and one line here.

A registration cloud is a scan's points (already cropped and voxelized in its own frame) with what
GICP needs: per-point covariances of the ``covariance_neighbors`` nearest points and a search
tree. Both backends minimise the same plane-to-plane GICP cost. Whatever the backend, fitness,
inlier RMSE and the information matrix of a result are computed here the same way: fitness is
the share of source points with a target point within ``max_correspondence``, the RMSE is
over those, and the information matrix is Open3D's ``get_information_matrix_from_point_clouds``
(sum of G^T G over the correspondences, G = [-skew(q) | I] at the target point q), the weight
that Open3D's pose-graph optimisation expects.

Determinism: the covariance and tree builds may use several threads (each point's result does not
depend on the thread count); the alignment itself always runs on one thread, because both
libraries sum their normal equations in a thread-dependent order, which changes the last bits of
the result from run to run.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from scipy.spatial import cKDTree

from gtrefine.config import PoseConfig
from gtrefine.core.filters import voxel_downsample
from gtrefine.core.geometry import transform_points


@dataclass(frozen=True)
class RegistrationCloud:
    points: np.ndarray  # (M, 3) float64
    tree: cKDTree  # of ``points``: correspondences for fitness, RMSE and information
    # the backend's prepared cloud: (small_gicp.PointCloud, small_gicp.KdTree) or open3d PointCloud
    native: Any

    def __len__(self) -> int:
        return len(self.points)


@dataclass(frozen=True)
class Alignment:
    transform: np.ndarray  # (4, 4): maps source points into the target's frame
    fitness: float
    inlier_rmse: float
    inliers: int
    information: np.ndarray  # (6, 6), Open3D's convention (rotation first, in the target's frame)


class GicpBackend(Protocol):
    def prepare(self, points: np.ndarray, neighbors: int, threads: int) -> Any:
        """The backend's cloud of (M, 3) float64 points with per-point covariances of ``neighbors``
        points."""

    def align(
        self,
        source: Any,
        target: Any,
        initial: np.ndarray,
        max_correspondence: float,
        max_iterations: int,
    ) -> np.ndarray:
        """(4, 4) source -> target transform found by GICP from ``initial``, on one thread."""


@contextmanager
def _open3d_threads(threads: int) -> Iterator[None]:
    import open3d as o3d

    before = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(threads)
    try:
        yield
    finally:
        o3d.utility.set_max_threads(before)


class SmallGicp:
    def prepare(self, points: np.ndarray, neighbors: int, threads: int) -> Any:
        import small_gicp

        cloud = small_gicp.PointCloud(points)
        tree = small_gicp.KdTree(cloud, num_threads=threads)
        small_gicp.estimate_covariances(cloud, tree, num_neighbors=neighbors, num_threads=threads)
        return cloud, tree

    def align(
        self,
        source: Any,
        target: Any,
        initial: np.ndarray,
        max_correspondence: float,
        max_iterations: int,
    ) -> np.ndarray:
        import small_gicp

        result = small_gicp.align(
            target[0],
            source[0],
            target[1],
            init_T_target_source=initial,
            registration_type="GICP",
            max_correspondence_distance=max_correspondence,
            max_iterations=max_iterations,
            num_threads=1,
        )
        return np.array(result.T_target_source, dtype=np.float64)


class Open3dGicp:
    def prepare(self, points: np.ndarray, neighbors: int, threads: int) -> Any:
        import open3d as o3d

        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        with _open3d_threads(threads):
            cloud.estimate_covariances(o3d.geometry.KDTreeSearchParamKNN(neighbors))
        return cloud

    def align(
        self,
        source: Any,
        target: Any,
        initial: np.ndarray,
        max_correspondence: float,
        max_iterations: int,
    ) -> np.ndarray:
        import open3d as o3d

        registration = o3d.pipelines.registration
        with _open3d_threads(1):
            result = registration.registration_generalized_icp(
                source,
                target,
                max_correspondence,
                initial,
                registration.TransformationEstimationForGeneralizedICP(),
                registration.ICPConvergenceCriteria(max_iteration=max_iterations),
            )
        return np.array(result.transformation, dtype=np.float64)


BACKENDS: dict[str, GicpBackend] = {"small_gicp": SmallGicp(), "open3d": Open3dGicp()}


def registration_cloud(
    points: np.ndarray, config: PoseConfig, threads: int = 1
) -> RegistrationCloud:
    """Prepares (M, 3) points, already voxelized, for GICP with the configured backend."""
    points = np.ascontiguousarray(points, dtype=np.float64)
    native = BACKENDS[config.backend].prepare(points, config.covariance_neighbors, threads)
    return RegistrationCloud(points, cKDTree(points), native)


def union_cloud(
    placed: list[np.ndarray], config: PoseConfig, threads: int = 1
) -> RegistrationCloud:
    """One registration cloud of several placed clouds, voxelized again so that overlapping scans
    do not put near-duplicate points into each other's covariance neighbourhoods."""
    return registration_cloud(
        voxel_downsample(np.concatenate(placed), config.voxel), config, threads
    )


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def information_matrix(
    source: np.ndarray, target: RegistrationCloud, transform: np.ndarray, max_distance: float
) -> tuple[np.ndarray, float, float, int]:
    """(information (6, 6), fitness, inlier RMSE, inliers) of ``source`` moved by ``transform`` onto
    ``target``."""
    if len(source) == 0 or len(target) == 0:
        return np.zeros((6, 6)), 0.0, 0.0, 0
    distance, index = target.tree.query(
        transform_points(source, transform), k=1, distance_upper_bound=max_distance
    )
    inlier = np.isfinite(distance)
    count = int(inlier.sum())
    if count == 0:
        return np.zeros((6, 6)), 0.0, 0.0, 0
    q = target.points[index[inlier]]
    # sum over q of G^T G with G = [skew(q)^T | I]: the closed form of Open3D's loop
    total = q.sum(axis=0)
    information = np.zeros((6, 6))
    information[:3, :3] = np.einsum("ij,ij->", q, q) * np.eye(3) - q.T @ q
    information[:3, 3:] = _skew(total)
    information[3:, :3] = _skew(total).T
    information[3:, 3:] = count * np.eye(3)
    rmse = float(np.sqrt(np.mean(distance[inlier] ** 2)))
    return information, count / len(source), rmse, count


def align(
    source: RegistrationCloud,
    target: RegistrationCloud,
    initial: np.ndarray,
    config: PoseConfig,
    max_correspondence: float | None = None,
) -> Alignment:
    """GICP of ``source`` onto ``target`` from ``initial`` (source frame -> target frame), pairs
    within ``max_correspondence`` (default ``config.max_correspondence``)."""
    distance = config.max_correspondence if max_correspondence is None else max_correspondence
    initial = np.ascontiguousarray(initial, dtype=np.float64)
    transform = BACKENDS[config.backend].align(
        source.native, target.native, initial, distance, config.max_iterations
    )
    information, fitness, rmse, inliers = information_matrix(
        source.points, target, transform, distance
    )
    return Alignment(transform, fitness, rmse, inliers, information)
