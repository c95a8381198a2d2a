"""A folder of scans, for a user's own recording: ``ROOT/<seq>/`` with one scan a file.

Scans are ``*.bin`` (float32 x, y, z, intensity, as KITTI) or ``*.npy`` ((N, 3) or (N, 4) floats),
taken in the numeric order of their names (``0.bin``, ``1.bin``, ..., ``10.bin``; or zero-padded).
Optional beside them:
- ``poses.txt``: one line a scan, 12 numbers (the top three rows of the 4 x 4 LiDAR pose, row by
  row), in the LiDAR frame of the first scan. Without it, ``gtrefine poses --method kiss-icp``
  estimates them.
- ``calib.txt``: KITTI's calibration (``P2`` and ``Tr``), which enables the camera-frustum crop;
  without it there is no camera, and ``[scan] use_frustum`` must be false.
No labels: moving objects cannot be removed.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from gtrefine.datasets.semantickitti import (
    check_scan_files,
    read_calib,
    read_camera_poses,
    read_scan,
    scans_digest,
    write_camera_poses,
)
from gtrefine.errors import DatasetError

SCAN_SUFFIXES = (".bin", ".npy")
NUMBER = re.compile(r"(\d+)")


def _scan_order(path: Path) -> tuple:
    digits = NUMBER.findall(path.stem)
    return (int(digits[-1]) if digits else -1, path.name)


def _unique_numbers(paths: list[Path]) -> None:
    """Two scans of one number (``000001.bin`` and ``1.bin``) would shift every later scan by
    one."""
    seen: dict[int, Path] = {}
    for path in paths:
        number = _scan_order(path)[0]
        if number >= 0 and number in seen:
            raise DatasetError(
                f"{path}: has the number {number} of {seen[number].name} too; scans are "
                "ordered by the number in their names, so each number must be used once"
            )
        seen[number] = path


def read_npy_scan(path: Path) -> np.ndarray:
    check_scan_files([path])
    try:
        points = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as error:
        raise DatasetError(f"{path}: not a readable .npy array ({error})") from None
    if (
        points.ndim != 2
        or points.shape[1] not in (3, 4)
        or not np.issubdtype(points.dtype, np.floating)
    ):
        raise DatasetError(
            f"{path}: expected an (N, 3) or (N, 4) float array, got {points.dtype} {points.shape}"
        )
    if points.shape[1] == 3:
        points = np.column_stack([points, np.zeros(len(points))])
    points = points.astype(np.float32)
    if not np.isfinite(points).all():
        raise DatasetError(f"{path}: holds NaN or infinite values; the scan is corrupt")
    return points


class FolderSequence:
    """The scans of ``ROOT/<seq>/`` in name order; see the module docstring for the layout."""

    def __init__(
        self,
        root: str | os.PathLike,
        seq: str,
        poses_file: str | os.PathLike | None = None,
        require_poses: bool = True,
    ):
        self.root = Path(root)
        self.name = str(seq)
        if not self.name or Path(self.name).name != self.name or self.name in (".", ".."):
            raise DatasetError(
                f"--seq {seq!r}: a sequence of the folder dataset is a plain folder name under "
                f"{self.root}"
            )
        self.path = self.root / self.name
        if not self.path.is_dir():
            raise DatasetError(
                f"{self.path}: no such folder of scans (the folder dataset reads ROOT/<seq>/*.bin "
                "or *.npy)"
            )
        self.scan_paths = sorted(
            (p for p in self.path.iterdir() if p.suffix in SCAN_SUFFIXES), key=_scan_order
        )
        if not self.scan_paths:
            raise DatasetError(f"{self.path}: holds no .bin or .npy scans")
        _unique_numbers(self.scan_paths)
        self.scans_digest = scans_digest(self.scan_paths, check_scan_files(self.scan_paths))
        calib = self.path / "calib.txt"
        self._calib = read_calib(calib) if calib.is_file() else None
        self.poses_file = Path(poses_file) if poses_file is not None else self.path / "poses.txt"
        self.poses: np.ndarray | None = None
        if require_poses or poses_file is not None or self.poses_file.is_file():
            poses = self.read_poses(self.poses_file)
            if len(poses) != len(self.scan_paths):
                raise DatasetError(
                    f"{self.poses_file}: {len(poses)} poses but {self.path} holds "
                    f"{len(self.scan_paths)} scans; "
                    "poses and scans must correspond one to one"
                )
            self.poses = poses
        self.has_labels = False

    def __len__(self) -> int:
        return len(self.scan_paths)

    def scan(self, index: int) -> np.ndarray:
        path = self.scan_paths[index]
        return read_scan(path) if path.suffix == ".bin" else read_npy_scan(path)

    def labels(self, index: int, num_points: int) -> None:
        return None

    @property
    def lidar_to_image(self) -> np.ndarray | None:
        return None if self._calib is None else self._calib.lidar_to_image

    @property
    def image_size(self) -> tuple[int, int]:
        return (
            1241,
            376,
        )  # KITTI's, for a calib.txt taken from KITTI; set [scan] image_width/height otherwise

    def read_poses(self, path: str | os.PathLike) -> np.ndarray:
        return read_camera_poses(path)  # the same 12-number lines, here already in the LiDAR frame

    def write_poses(self, path: str | os.PathLike, lidar_poses: np.ndarray) -> None:
        write_camera_poses(path, lidar_poses)
