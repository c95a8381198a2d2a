"""SemanticKITTI reader (dataset ``semantickitti``): scans, labels, calibration and LiDAR poses of
one sequence.

Layout: ``ROOT/sequences/SS/{velodyne/NNNNNN.bin, labels/NNNNNN.label, poses.txt, calib.txt}``.
Poses in ``poses.txt`` are camera poses in the camera frame of scan 0; the LiDAR pose of scan j
is ``G_j = inv(Tr) @ P_j @ Tr`` with ``Tr`` (velodyne -> camera) from ``calib.txt``.
"""

from __future__ import annotations

import hashlib
import os
import re
import stat
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gtrefine.errors import DatasetError
from gtrefine.io.atomic import atomic_write_text

MOVING_CLASSES = np.arange(252, 260)
SCAN_NAME = re.compile(r"^(\d{6})\.bin$")


@dataclass(frozen=True)
class Calibration:
    P2: np.ndarray  # (3, 4) left colour camera projection
    Tr: np.ndarray  # (4, 4) velodyne -> camera (rectified camera 0 frame)

    @property
    def lidar_to_image(self) -> np.ndarray:
        """(3, 4) projection of homogeneous LiDAR points to image pixels: P2 @ Tr."""
        return self.P2 @ self.Tr


def normalize_sequence(seq: str | int) -> str:
    text = str(seq).strip()
    if not re.fullmatch(
        r"[0-9]{1,6}", text
    ):  # ASCII digits: str.isdigit() also takes '²', int() does not
        raise DatasetError(f"sequence {seq!r} is not a number; sequences are named 00..21")
    return f"{int(text):02d}"


def image_size(seq: str) -> tuple[int, int]:
    """(width, height) of KITTI's colour images: 1241x376 on sequences 00-02, 1226x370 after."""
    return (1241, 376) if int(seq) <= 2 else (1226, 370)


def read_scan(path: str | os.PathLike) -> np.ndarray:
    """(N, 4) float32 rows x, y, z, remission of one ``.bin`` scan."""
    path = Path(path)
    size = check_scan_files([path])[0]
    if size % 16 != 0:
        raise DatasetError(
            f"{path}: {size} bytes is not a multiple of 16 (4 float32 a point); "
            "the scan is truncated or corrupt, download it again"
        )
    points = np.fromfile(path, dtype=np.float32).reshape(-1, 4)
    if not np.isfinite(points).all():
        bad = int((~np.isfinite(points).all(axis=1)).sum())
        raise DatasetError(f"{path}: {bad} points hold NaN or infinite values; the scan is corrupt")
    return points


def read_labels(path: str | os.PathLike, num_points: int) -> np.ndarray:
    """(N,) uint32 labels of one scan: semantic = v & 0xFFFF, instance = v >> 16."""
    path = Path(path)
    size = check_scan_files([path])[0]  # a regular file, checked before anything opens it
    if size != 4 * num_points:
        raise DatasetError(
            f"{path}: {size} bytes holds {size / 4:g} labels but its scan has {num_points} points; "
            "the label file does not belong to this scan or is truncated"
        )
    return np.fromfile(path, dtype=np.uint32)


def moving_mask(labels: np.ndarray) -> np.ndarray:
    """True for points of moving classes (252..259)."""
    return np.isin(labels & 0xFFFF, MOVING_CLASSES)


def read_text_lines(path: Path, what: str) -> list[str]:
    """The lines of a text file; a file that is not UTF-8 text is a ``DatasetError`` naming it."""
    try:
        return path.read_bytes().decode("utf-8").splitlines()
    except UnicodeDecodeError:
        raise DatasetError(f"{path}: not a text file (not UTF-8); {what}") from None


def read_calib(path: str | os.PathLike) -> Calibration:
    path = Path(path)
    if not path.is_file():
        raise DatasetError(
            f"{path}: calibration file not found (every sequence needs calib.txt with P2 and Tr)"
        )
    entries: dict[str, np.ndarray] = {}
    for number, line in enumerate(
        read_text_lines(path, "calib.txt is KITTI's text calibration"), start=1
    ):
        if not line.strip():
            continue
        key, sep, values = line.partition(":")
        if not sep:
            raise DatasetError(f"{path}:{number}: expected 'KEY: 12 numbers', got {line[:60]!r}")
        try:
            entries[key.strip()] = np.array(values.split(), dtype=np.float64)
        except ValueError:
            raise DatasetError(
                f"{path}:{number}: {key.strip()} holds a value that is not a number"
            ) from None
    for key in ("P2", "Tr"):
        if key not in entries:
            raise DatasetError(
                f"{path}: no '{key}:' line. KITTI odometry calib.txt holds P0..P3 and Tr "
                "(velodyne -> camera); copy it from the KITTI odometry calibration download"
            )
        if entries[key].size != 12 or not np.isfinite(entries[key]).all():
            raise DatasetError(
                f"{path}: '{key}' must hold 12 finite numbers, got {entries[key].size}"
            )
    tr = np.eye(4)
    tr[:3] = entries["Tr"].reshape(3, 4)
    p2 = entries["P2"].reshape(3, 4)
    check_calibration(path, p2, tr)
    return Calibration(P2=p2, Tr=tr)


def check_calibration(path: Path, p2: np.ndarray, tr: np.ndarray) -> None:
    """``Tr`` must be rigid (an orthonormal rotation of determinant +1, so invertible) and ``P2`` a
    camera projection (its 3x3 part of rank 3); else a ``DatasetError`` naming the file and the
    key."""
    rotation = tr[:3, :3]
    if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-4) or np.linalg.det(rotation) < 0:
        raise DatasetError(
            f"{path}: 'Tr' is not a rigid transform (its 3x3 part must be a rotation: orthonormal "
            "rows, "
            f"determinant +1; got determinant {np.linalg.det(rotation):.4g}); the file is corrupt "
            "or not "
            "KITTI's velodyne -> camera calibration"
        )
    if np.linalg.matrix_rank(p2[:, :3]) < 3:
        raise DatasetError(
            f"{path}: 'P2' is not a camera projection (its 3x3 part has rank "
            f"{np.linalg.matrix_rank(p2[:, :3])}, not 3); nothing could be projected into the "
            "image. "
            "Copy P2 from the KITTI odometry calibration download"
        )


def check_scan_files(paths: list[Path]) -> list[int]:
    """The sizes of the scan files, each checked to be a regular file by ``os.stat`` before anything
    opens it (a named pipe or a device would block a reader): else a ``DatasetError`` naming it."""
    sizes = []
    for path in paths:
        try:
            info = os.stat(path)
        except OSError as error:
            raise DatasetError(f"{path}: cannot read the scan ({error.strerror})") from None
        if not stat.S_ISREG(info.st_mode):
            raise DatasetError(
                f"{path}: not a regular file (a pipe, device or folder); a scan is a file"
            )
        sizes.append(info.st_size)
    return sizes


def scans_digest(paths: list[Path], sizes: list[int]) -> str:
    """SHA-256 of the scans' names and sizes, in order: cheap (no file read), and different for a
    different recording of the same length in all but contrived cases. Builds record it."""
    text = "".join(f"{path.name} {size}\n" for path, size in zip(paths, sizes))
    return hashlib.sha256(text.encode()).hexdigest()


def read_camera_poses(path: str | os.PathLike) -> np.ndarray:
    """(N, 4, 4) camera poses from a KITTI ``poses.txt`` (12 floats a line, 3x4 row-major)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(
            f"{path}: poses file not found (pass --poses FILE or add poses.txt to the sequence)"
        )
    rows = []
    for number, line in enumerate(
        read_text_lines(path, "a poses file holds 12 numbers a line"), start=1
    ):
        if not line.strip():
            continue
        try:
            values = np.array(line.split(), dtype=np.float64)
        except ValueError:
            raise DatasetError(f"{path}:{number}: a value is not a number") from None
        if values.size != 12:
            raise DatasetError(
                f"{path}:{number}: expected 12 numbers (a 3x4 pose), got {values.size}"
            )
        if not np.isfinite(values).all():
            raise DatasetError(
                f"{path}:{number}: holds NaN or infinite values; a pose is 12 finite numbers"
            )
        rotation = values.reshape(3, 4)[:, :3]
        if (
            not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-3)
            or np.linalg.det(rotation) < 0
        ):
            raise DatasetError(
                f"{path}:{number}: the 3x3 part is not a rotation (rows must be orthonormal, "
                "determinant +1); the file is corrupt or not a poses file"
            )
        rows.append(values)
    if not rows:
        raise DatasetError(f"{path}: holds no poses")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :] = np.stack(rows).reshape(-1, 3, 4)
    return poses


def write_camera_poses(path: str | os.PathLike, poses: np.ndarray) -> None:
    """Writes (N, 4, 4) camera poses in KITTI format, atomically."""
    text = "".join(" ".join(f"{v:.9e}" for v in pose[:3].reshape(-1)) + "\n" for pose in poses)
    atomic_write_text(path, text)


def camera_to_lidar_poses(camera_poses: np.ndarray, tr: np.ndarray) -> np.ndarray:
    """G_j = inv(Tr) @ P_j @ Tr: LiDAR poses in the LiDAR frame of scan 0."""
    return np.linalg.inv(tr) @ camera_poses @ tr


def lidar_to_camera_poses(lidar_poses: np.ndarray, tr: np.ndarray) -> np.ndarray:
    """P_j = Tr @ G_j @ inv(Tr), the inverse of :func:`camera_to_lidar_poses`."""
    return tr @ lidar_poses @ np.linalg.inv(tr)


class Sequence:
    """One SemanticKITTI sequence: ``len(seq)`` scans, their LiDAR poses, labels where present.

    With ``require_poses=False`` a sequence without ``poses.txt`` (a user's own recording) is
    accepted with ``poses`` and ``camera_poses`` None; a poses file that exists is still checked.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        seq: str | int,
        poses_file: str | os.PathLike | None = None,
        require_poses: bool = True,
    ):
        self.root = Path(root)
        self.name = normalize_sequence(seq)
        self.path = self.root / "sequences" / self.name
        velodyne = self.path / "velodyne"
        if not velodyne.is_dir():
            raise DatasetError(
                f"{velodyne}: sequence folder not found. Expected "
                f"ROOT/sequences/{self.name}/velodyne/*.bin; "
                "check --root (or $SEMANTICKITTI_ROOT) and --seq"
            )
        names = sorted(p.name for p in velodyne.iterdir() if p.suffix == ".bin")
        if not names:
            raise DatasetError(f"{velodyne}: holds no .bin scans")
        for index, name in enumerate(names):
            if not SCAN_NAME.match(name) or int(name[:6]) != index:
                raise DatasetError(
                    f"{velodyne / name}: scans must be named 000000.bin, 000001.bin, ... without "
                    "gaps; "
                    f"expected {index:06d}.bin here"
                )
        self.scan_paths = [velodyne / name for name in names]
        self.scans_digest = scans_digest(self.scan_paths, check_scan_files(self.scan_paths))
        self.calib = read_calib(self.path / "calib.txt")
        self.poses_file = Path(poses_file) if poses_file is not None else self.path / "poses.txt"
        self.camera_poses: np.ndarray | None = None
        self.poses: np.ndarray | None = None
        if require_poses or poses_file is not None or self.poses_file.is_file():
            camera_poses = read_camera_poses(self.poses_file)
            if len(camera_poses) != len(self.scan_paths):
                raise DatasetError(
                    f"{self.poses_file}: {len(camera_poses)} poses but {velodyne} holds "
                    f"{len(self.scan_paths)} scans; "
                    "poses and scans must correspond one to one"
                )
            self.camera_poses = camera_poses
            self.poses = camera_to_lidar_poses(camera_poses, self.calib.Tr)
        self.labels_dir = self.path / "labels"
        self.has_labels = self.labels_dir.is_dir() and any(self.labels_dir.glob("*.label"))

    def __len__(self) -> int:
        return len(self.scan_paths)

    def scan(self, index: int) -> np.ndarray:
        """(N, 4) float32 x, y, z, remission of scan ``index``."""
        return read_scan(self.scan_paths[index])

    def labels(self, index: int, num_points: int) -> np.ndarray | None:
        """(N,) uint32 labels of scan ``index``, or None where the sequence has none."""
        if not self.has_labels:
            return None
        path = self.labels_dir / f"{index:06d}.label"
        if not path.is_file():
            raise DatasetError(
                f"{path}: missing although {self.labels_dir} holds labels for other scans"
            )
        return read_labels(path, num_points)

    @property
    def image_size(self) -> tuple[int, int]:
        return image_size(self.name)

    @property
    def lidar_to_image(self) -> np.ndarray:
        return self.calib.lidar_to_image

    def read_poses(self, path: str | os.PathLike) -> np.ndarray:
        """LiDAR poses from a KITTI camera-frame poses file (``poses.txt`` and the refined ones
        alike)."""
        return camera_to_lidar_poses(read_camera_poses(path), self.calib.Tr)

    def write_poses(self, path: str | os.PathLike, lidar_poses: np.ndarray) -> None:
        write_camera_poses(path, lidar_to_camera_poses(lidar_poses, self.calib.Tr))
