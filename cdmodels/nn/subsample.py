"""Subsampling of scans and targets: gtrefine's voxel grid (one centroid a cell), then a seeded cut.

The voxelizer is ``gtrefine.core.filters.voxel_downsample``, the project's one; its output is sorted
by cell, so the cut picks the same cells whatever the order of the input points.
"""

from __future__ import annotations

import numpy as np

from gtrefine.api import voxel_downsample


def seeded_cut(points: np.ndarray, max_points: int | None, seed: int = 0) -> np.ndarray:
    """At most ``max_points`` rows, chosen without replacement by a seeded RNG, in their order."""
    if max_points is None or len(points) <= max_points:
        return points
    chosen = np.random.default_rng(seed).choice(len(points), size=max_points, replace=False)
    return points[np.sort(chosen)]


def voxel_subsample(
    points: np.ndarray, voxel_size: float, max_points: int | None = None, seed: int = 0
) -> np.ndarray:
    """(M, 3) float32: one point (the centroid) a ``voxel_size`` cell of ``points[:, :3]``, then the
    cut."""
    if not voxel_size > 0:
        raise ValueError(f"voxel_size = {voxel_size}: must be > 0")
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"points of shape {points.shape}: expected (N, 3) or more columns")
    return seeded_cut(voxel_downsample(points[:, :3], voxel_size), max_points, seed).astype(
        np.float32
    )
