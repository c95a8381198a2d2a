"""Per-scan preparation, done once per scan and reused by every window that contains it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gtrefine.config import GtConfig, ScanConfig
from gtrefine.core.filters import frustum_mask, range_mask, voxel_downsample
from gtrefine.datasets.base import LidarSequence
from gtrefine.datasets.semantickitti import moving_mask
from gtrefine.errors import DatasetError
from gtrefine.io.dynamic_masks import DynamicMasks


@dataclass(frozen=True)
class PreparedScan:
    """A scan in its own LiDAR frame after preparation (float64)."""

    index: int
    points: (
        np.ndarray
    )  # (N, 3): moving classes, ego-car returns, far points and out-of-frustum points removed
    icp_points: np.ndarray  # (M, 3): ``points`` voxel-downsampled at ``icp.voxel`` for registration
    raw_count: int
    moving_removed: int


def prepared_mask(
    scan: np.ndarray,
    labels: np.ndarray | None,
    lidar_to_image: np.ndarray | None,
    image_size: tuple[int, int],
    config: ScanConfig,
) -> tuple[np.ndarray, int]:
    """The per-scan filters (docs/method.md section 2, step 1) as a mask of an (N, 4) scan's points,
    and the number of moving points they removed. ``image_size`` is (width, height) of the camera
    behind ``lidar_to_image``; both are unused when ``config.use_frustum`` is off."""
    keep = range_mask(scan, config.min_range, config.crop_radius)
    moving_removed = 0
    if labels is not None and config.drop_moving:
        moving = moving_mask(labels)
        moving_removed = int((moving & keep).sum())
        keep &= ~moving
    if config.use_frustum:
        keep &= frustum_mask(scan, lidar_to_image, *image_size)
    return keep, moving_removed


def prepare_points(
    scan: np.ndarray,
    labels: np.ndarray | None,
    lidar_to_image: np.ndarray | None,
    image_size: tuple[int, int],
    config: ScanConfig,
    dynamic: np.ndarray | None = None,
) -> tuple[np.ndarray, int]:
    """Applies the per-scan filters to an (N, 4) scan: (kept (K, 3) float64, moving points removed
    by label). ``dynamic`` (N,) bool, where given, drops the points judged dynamic by free space."""
    keep, moving_removed = prepared_mask(scan, labels, lidar_to_image, image_size, config)
    if dynamic is not None:
        keep &= ~dynamic
    return scan[keep, :3].astype(np.float64), moving_removed


def _camera(sequence: LidarSequence, config: ScanConfig) -> np.ndarray | None:
    if config.use_frustum and sequence.lidar_to_image is None:
        raise DatasetError(
            f"{sequence.path}: no camera calibration, so no camera frustum to crop to: set [scan] "
            "use_frustum = false "
            "in a --config file, or add the sequence's calib.txt"
        )
    return sequence.lidar_to_image


def prepare_scan(
    sequence: LidarSequence, index: int, config: GtConfig, dynamic: DynamicMasks | None = None
) -> PreparedScan:
    """Scan ``index`` prepared; ``dynamic``, where given, holds the free-space masks to apply."""
    scan = sequence.scan(index)
    labels = sequence.labels(index, len(scan))
    points, moving_removed = prepare_points(
        scan,
        labels,
        _camera(sequence, config.scan),
        config.scan.image_size(sequence.image_size),
        config.scan,
        dynamic.mask(index, len(scan)) if dynamic is not None else None,
    )
    return PreparedScan(
        index, points, voxel_downsample(points, config.icp.voxel), len(scan), moving_removed
    )


class ScanCache:
    """Prepared scans of one worker's contiguous run of anchors: each scan is read and prepared
    once.

    Scans below the current window are dropped as the anchors advance, so memory stays at about
    one window of scans.
    """

    def __init__(
        self, sequence: LidarSequence, config: GtConfig, dynamic: DynamicMasks | None = None
    ):
        self.sequence = sequence
        self.config = config
        self.dynamic = dynamic
        self._scans: dict[int, PreparedScan] = {}
        self.prepared = 0

    def get(self, index: int) -> PreparedScan:
        if index not in self._scans:
            self._scans[index] = prepare_scan(self.sequence, index, self.config, self.dynamic)
            self.prepared += 1
        return self._scans[index]

    def window(self, indices: range) -> dict[int, PreparedScan]:
        for stale in [i for i in self._scans if i < indices.start]:
            del self._scans[stale]
        return {i: self.get(i) for i in indices}


def full_scan_points(
    sequence: LidarSequence,
    index: int,
    config: ScanConfig,
    crop_radius: float,
    dynamic: DynamicMasks | None = None,
) -> np.ndarray:
    """Scan ``index`` for pose refinement: moving classes (and, with ``dynamic``, the points judged
    dynamic by free space) and ego-car returns removed as for the window, but the full 360 degrees
    (no frustum) within ``crop_radius``: (K, 3) float64."""
    scan = sequence.scan(index)
    labels = sequence.labels(index, len(scan))
    settings = config.replace(crop_radius=crop_radius, use_frustum=False)
    points, _ = prepare_points(
        scan,
        labels,
        None,
        sequence.image_size,
        settings,
        dynamic.mask(index, len(scan)) if dynamic is not None else None,
    )
    return points
