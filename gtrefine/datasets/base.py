"""What every dataset reader provides: the ``LidarSequence`` protocol the pipeline reads through.

A sequence is ``len(seq)`` scans in their own LiDAR frames, their LiDAR poses in the frame of scan 0
(``poses``, None for a recording without poses), labels where present, and the camera that the
frustum filter projects into (``lidar_to_image`` and ``image_size``; None where there is no camera).
Pose files are read and written in the dataset's own convention (``read_poses`` / ``write_poses``),
so refined poses land beside the originals in the same format.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Protocol

import numpy as np


class LidarSequence(Protocol):
    name: str
    root: Path
    path: Path
    poses_file: Path
    poses: np.ndarray | None  # (N, 4, 4) LiDAR poses in the LiDAR frame of scan 0
    has_labels: bool

    def __len__(self) -> int: ...

    def scan(self, index: int) -> np.ndarray:
        """(N, 4) float32 x, y, z, remission (or intensity) of scan ``index``."""

    def labels(self, index: int, num_points: int) -> np.ndarray | None:
        """(N,) uint32 semantic labels of scan ``index`` (SemanticKITTI's ids), or None."""

    @property
    def lidar_to_image(self) -> np.ndarray | None:
        """(3, 4) projection of homogeneous LiDAR points to image pixels, None without a camera."""

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) of that camera's images."""

    def read_poses(self, path: str | os.PathLike) -> np.ndarray:
        """(N, 4, 4) LiDAR poses from a poses file in this dataset's convention."""

    def write_poses(self, path: str | os.PathLike, lidar_poses: np.ndarray) -> None:
        """Writes (N, 4, 4) LiDAR poses in this dataset's convention, atomically."""
