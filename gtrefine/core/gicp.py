"""Generalized ICP between two registration clouds, through small_gicp or Open3D.

A registration cloud is a scan's points (already cropped and voxelized in its own frame) with what
GICP needs: per-point covariances of the ``pose_covariance_neighbors`` nearest points and a search
tree. Both backends minimise the same plane-to-plane GICP cost. Whatever the backend, fitness,
inlier RMSE and the information matrix of a result are computed here the same way: fitness is
the share of source points with a target point within ``pose_max_correspondence``, the RMSE is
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
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from gtrefine.config import GtConfig
from gtrefine.core.filters import voxel_downsample
from gtrefine.core.geometry import transform_points


@dataclass(frozen=True)
class RegistrationCloud:
    points: np.ndarray  # (M, 3) float64
    tree: cKDTree  # of ``points``: correspondences for fitness, RMSE and information
    native: Any  # the backend's prepared cloud: (small_gicp.PointCloud, small_gicp.KdTree) or open3d PointCloud

    def __len__(self) -> int:
        return len(self.points)


@dataclass(frozen=True)
class Alignment:
    transform: np.ndarray  # (4, 4): maps source points into the target's frame
    fitness: float
    inlier_rmse: float
    inliers: int
    information: np.ndarray  # (6, 6), Open3D's convention (rotation first, in the target's frame)


@contextmanager
def _open3d_threads(threads: int) -> Iterator[None]:
    import open3d as o3d

    before = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(threads)
    try:
        yield
    finally:
        o3d.utility.set_max_threads(before)


def registration_cloud(points: np.ndarray, config: GtConfig, threads: int = 1) -> RegistrationCloud:
    """Prepares (M, 3) points, already voxelized, for GICP with the configured backend."""
    points = np.ascontiguousarray(points, dtype=np.float64)
    k = config.pose_covariance_neighbors
    if config.pose_backend == "small_gicp":
        import small_gicp

        cloud = small_gicp.PointCloud(points)
        tree = small_gicp.KdTree(cloud, num_threads=threads)
        small_gicp.estimate_covariances(cloud, tree, num_neighbors=k, num_threads=threads)
        native: Any = (cloud, tree)
    else:
        import open3d as o3d

        native = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        with _open3d_threads(threads):
            native.estimate_covariances(o3d.geometry.KDTreeSearchParamKNN(k))
    return RegistrationCloud(points, cKDTree(points), native)


def union_cloud(placed: list[np.ndarray], config: GtConfig, threads: int = 1) -> RegistrationCloud:
    """One registration cloud of several placed clouds, voxelized again so that overlapping scans
    do not put near-duplicate points into each other's covariance neighbourhoods."""
    return registration_cloud(voxel_downsample(np.concatenate(placed), config.pose_voxel), config, threads)


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def information_matrix(source: np.ndarray, target: RegistrationCloud, transform: np.ndarray, max_distance: float) -> tuple[np.ndarray, float, float, int]:
    """(information (6, 6), fitness, inlier RMSE, inliers) of ``source`` moved by ``transform`` onto ``target``."""
    if len(source) == 0 or len(target) == 0:
        return np.zeros((6, 6)), 0.0, 0.0, 0
    distance, index = target.tree.query(transform_points(source, transform), k=1, distance_upper_bound=max_distance)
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


def align(source: RegistrationCloud, target: RegistrationCloud, initial: np.ndarray, config: GtConfig) -> Alignment:
    """GICP of ``source`` onto ``target`` from ``initial`` (source frame -> target frame)."""
    initial = np.ascontiguousarray(initial, dtype=np.float64)
    if config.pose_backend == "small_gicp":
        import small_gicp

        result = small_gicp.align(
            target.native[0], source.native[0], target.native[1], init_T_target_source=initial,
            registration_type="GICP", max_correspondence_distance=config.pose_max_correspondence,
            max_iterations=config.pose_max_iterations, num_threads=1,
        )
        transform = np.array(result.T_target_source, dtype=np.float64)
    else:
        import open3d as o3d

        registration = o3d.pipelines.registration
        with _open3d_threads(1):
            result = registration.registration_generalized_icp(
                source.native, target.native, config.pose_max_correspondence, initial,
                registration.TransformationEstimationForGeneralizedICP(),
                registration.ICPConvergenceCriteria(max_iteration=config.pose_max_iterations),
            )
        transform = np.array(result.transformation, dtype=np.float64)
    information, fitness, rmse, inliers = information_matrix(source.points, target, transform, config.pose_max_correspondence)
    return Alignment(transform, fitness, rmse, inliers, information)
