"""Voxel deduplication of a point cloud: one point per occupied voxel, then a seeded cut.

The kept point of a voxel is the one nearest the voxel's centre (ties broken by its coordinates),
so the result is a subset of the measured points and does not depend on the input order.
"""

from __future__ import annotations

import numpy as np


def voxel_subsample_indices(points: np.ndarray, voxel_size: float, max_points: int | None = None, seed: int = 0) -> np.ndarray:
    """Indices into ``points`` (N, >=3) of one point per voxel, at most ``max_points``, in voxel order."""
    if not voxel_size > 0:
        raise ValueError(f"voxel_size = {voxel_size}: must be > 0")
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"points of shape {points.shape}: expected (N, 3) or more columns")
    xyz = points[:, :3].astype(np.float64)
    cells = np.floor(xyz / voxel_size).astype(np.int64)
    to_centre = np.square(xyz - (cells + 0.5) * voxel_size).sum(axis=1)
    # np.lexsort sorts by its last key first: voxel, then distance to the centre, then coordinates.
    order = np.lexsort((xyz[:, 2], xyz[:, 1], xyz[:, 0], to_centre, cells[:, 2], cells[:, 1], cells[:, 0]))
    sorted_cells = cells[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = (sorted_cells[1:] != sorted_cells[:-1]).any(axis=1)
    kept = order[first]
    if max_points is not None and len(kept) > max_points:
        chosen = np.random.default_rng(seed).choice(len(kept), size=max_points, replace=False)
        kept = kept[np.sort(chosen)]
    return kept


def voxel_subsample(points: np.ndarray, voxel_size: float, max_points: int | None = None, seed: int = 0) -> np.ndarray:
    """The rows of ``points`` that :func:`voxel_subsample_indices` keeps."""
    return points[voxel_subsample_indices(points, voxel_size, max_points, seed)]
