"""Scan-to-local-map odometry by small_gicp, for recordings without poses.

Each scan (already cropped and voxelized in its own frame) is registered onto a local map, the
union of the last ``map_scans`` registered scans placed by their estimated poses and voxelized
again, starting from a constant-velocity guess (the last motion repeated). Each registration runs
twice: first with a wide correspondence distance (``coarse_correspondence``: the guess of the
first scans, standing still, is a whole frame's motion off), then from that result with the fine
one. ``cost`` is small_gicp's registration type: ``GICP`` (plane-to-plane, per-point covariances)
or ``ICP`` (point-to-point), the latter kept to measure what the covariances change.

The poses are in the frame of the first scan (the identity). Covariances and trees use
``threads``; the alignment itself runs on one thread, so that the result does not depend on the
thread count (small_gicp sums its normal equations in a thread-dependent order).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from gtrefine.core.filters import voxel_downsample
from gtrefine.core.geometry import transform_points

COSTS = ("GICP", "ICP")


@dataclass(frozen=True)
class OdometrySettings:
    voxel: float = 0.3  # of the local map, voxelized again after each union
    covariance_neighbors: int = 10
    max_correspondence: float = 0.6  # the fine registration
    coarse_correspondence: float = 2.0  # the first registration, from the constant-velocity guess
    max_iterations: int = 30
    map_scans: int = 10
    cost: str = "GICP"


@dataclass(frozen=True)
class OdometryStep:
    pose: np.ndarray  # (4, 4) the scan's pose in the frame of the first scan
    prediction: np.ndarray  # (4, 4) the constant-velocity guess it started from
    map_points: int  # points of the local map it was registered onto (0 for the first scan)
    converged: bool


def _prepared(points: np.ndarray, settings: OdometrySettings, threads: int):
    import small_gicp

    cloud = small_gicp.PointCloud(np.ascontiguousarray(points, dtype=np.float64))
    tree = small_gicp.KdTree(cloud, num_threads=threads)
    if settings.cost == "GICP":
        small_gicp.estimate_covariances(
            cloud, tree, num_neighbors=settings.covariance_neighbors, num_threads=threads
        )
    return cloud, tree


class ScanToMapOdometry:
    """``register(points)`` once a scan, in order; see the module docstring."""

    def __init__(self, settings: OdometrySettings, threads: int = 1):
        if settings.cost not in COSTS:
            raise ValueError(f"cost {settings.cost!r}: choose one of {', '.join(COSTS)}")
        self.settings = settings
        self.threads = threads
        self.poses: list[np.ndarray] = []
        self.placed: deque[np.ndarray] = deque(maxlen=settings.map_scans)

    def prediction(self) -> np.ndarray:
        if not self.poses:
            return np.eye(4)
        if len(self.poses) == 1:
            return self.poses[0].copy()
        previous, last = self.poses[-2], self.poses[-1]
        return last @ np.linalg.inv(previous) @ last

    def _align(self, source, target, initial: np.ndarray, distance: float):
        import small_gicp

        return small_gicp.align(
            target[0],
            source[0],
            target[1],
            init_T_target_source=initial,
            registration_type=self.settings.cost,
            max_correspondence_distance=distance,
            max_iterations=self.settings.max_iterations,
            num_threads=1,
        )

    def register(self, points: np.ndarray) -> OdometryStep:
        """The pose of the next scan, given its (M, 3) points in its own frame."""
        settings, prediction = self.settings, self.prediction()
        if not self.placed:
            pose, map_points, converged = prediction, 0, True
        else:
            union = voxel_downsample(np.concatenate(list(self.placed)), settings.voxel)
            target = _prepared(union, settings, self.threads)
            source = _prepared(points, settings, self.threads)
            coarse = self._align(source, target, prediction, settings.coarse_correspondence)
            initial = np.array(coarse.T_target_source, dtype=np.float64)
            fine = self._align(source, target, initial, settings.max_correspondence)
            pose = np.array(fine.T_target_source, dtype=np.float64)
            map_points, converged = len(union), bool(fine.converged)
        self.poses.append(pose)
        self.placed.append(transform_points(points, pose))
        return OdometryStep(pose, prediction, map_points, converged)
