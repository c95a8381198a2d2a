from __future__ import annotations

import numpy as np
import pytest

from gtrefine.core.geometry import make_transform, rotation_from_rotvec
from gtrefine.datasets.semantickitti import (
    DatasetError,
    Sequence,
    camera_to_lidar_poses,
    image_size,
    lidar_to_camera_poses,
    read_camera_poses,
    write_camera_poses,
)

SEQ = "sequences/00"


def test_lidar_pose_is_inv_tr_p_tr_of_a_known_pose(tmp_path):
    tr = make_transform(rotation_from_rotvec([0.02, -1.2, 0.3]), [0.1, -0.2, 0.3])
    lidar_pose = make_transform(rotation_from_rotvec([0.0, 0.0, 0.4]), [5.0, 1.0, 0.2])
    camera_pose = tr @ lidar_pose @ np.linalg.inv(tr)
    np.testing.assert_allclose(
        camera_to_lidar_poses(camera_pose[None], tr)[0], lidar_pose, atol=1e-12
    )
    np.testing.assert_allclose(
        lidar_to_camera_poses(lidar_pose[None], tr)[0], camera_pose, atol=1e-12
    )


def test_real_poses_move_the_lidar_forward_along_x(mini_root):
    sequence = Sequence(mini_root, "00")
    assert len(sequence) == 6 and not sequence.has_labels
    np.testing.assert_allclose(sequence.poses[0], np.eye(4), atol=1e-6)
    step = np.linalg.inv(sequence.poses[0]) @ sequence.poses[1]
    # KITTI: LiDAR x points forward; the car starts moving at about 0.7 m a frame.
    assert 0.6 < step[0, 3] < 0.8 and abs(step[1, 3]) < 0.05 and abs(step[2, 3]) < 0.05
    assert sequence.image_size == (1241, 376) and image_size("05") == (1226, 370)


def test_poses_round_trip_through_file(tmp_path, mini_root):
    poses = read_camera_poses(mini_root / SEQ / "poses.txt")
    write_camera_poses(tmp_path / "poses.txt", poses)
    np.testing.assert_allclose(
        read_camera_poses(tmp_path / "poses.txt"), poses, rtol=1e-9, atol=1e-12
    )


def test_truncated_scan_names_the_file(mini_copy):
    path = mini_copy / SEQ / "velodyne" / "000002.bin"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - 7])
    sequence = Sequence(mini_copy, "00")
    with pytest.raises(DatasetError, match=r"000002\.bin.*not a multiple of 16"):
        sequence.scan(2)


def test_nan_points_name_the_file(mini_copy):
    path = mini_copy / SEQ / "velodyne" / "000001.bin"
    points = np.fromfile(path, dtype=np.float32)
    points[5] = np.nan
    points.tofile(path)
    with pytest.raises(DatasetError, match=r"000001\.bin.*NaN"):
        Sequence(mini_copy, "00").scan(1)


def test_missing_tr_is_an_error_naming_calib(mini_copy):
    calib = mini_copy / SEQ / "calib.txt"
    calib.write_text(
        "".join(line + "\n" for line in calib.read_text().splitlines() if not line.startswith("Tr"))
    )
    with pytest.raises(DatasetError, match=r"calib\.txt.*'Tr:'"):
        Sequence(mini_copy, "00")


def test_pose_count_must_match_scan_count(mini_copy):
    poses = mini_copy / SEQ / "poses.txt"
    poses.write_text("".join(poses.read_text().splitlines(keepends=True)[:5]))
    with pytest.raises(DatasetError, match=r"poses\.txt: 5 poses but .* 6 scans"):
        Sequence(mini_copy, "00")


def test_missing_sequence_folder_names_it(mini_copy):
    with pytest.raises(DatasetError, match=r"sequences/08/velodyne: sequence folder not found"):
        Sequence(mini_copy, "8")


def test_gap_in_scan_names_is_an_error(mini_copy):
    (mini_copy / SEQ / "velodyne" / "000003.bin").rename(
        mini_copy / SEQ / "velodyne" / "000009.bin"
    )
    with pytest.raises(DatasetError, match=r"expected 000003\.bin"):
        Sequence(mini_copy, "00")


def test_malformed_pose_line_names_file_and_line(mini_copy):
    poses = mini_copy / SEQ / "poses.txt"
    lines = poses.read_text().splitlines()
    lines[2] = " ".join(lines[2].split()[:11])
    poses.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=r"poses\.txt:3: expected 12"):
        Sequence(mini_copy, "00")


def test_label_file_must_match_its_scan(mini_copy):
    labels = mini_copy / SEQ / "labels"
    labels.mkdir()
    for index in range(6):
        count = (mini_copy / SEQ / "velodyne" / f"{index:06d}.bin").stat().st_size // 16
        np.full(count, 40, dtype=np.uint32).tofile(labels / f"{index:06d}.label")
    np.zeros(10, dtype=np.uint32).tofile(labels / "000004.label")
    sequence = Sequence(mini_copy, "00")
    assert sequence.has_labels
    assert (sequence.labels(0, len(sequence.scan(0))) == 40).all()
    with pytest.raises(DatasetError, match=r"000004\.label.*does not belong"):
        sequence.labels(4, len(sequence.scan(4)))


def test_a_sequence_without_poses_is_refused_unless_poses_are_optional(mini_copy):
    (mini_copy / SEQ / "poses.txt").unlink()
    with pytest.raises(DatasetError, match=r"poses\.txt: poses file not found"):
        Sequence(mini_copy, "00")
    sequence = Sequence(mini_copy, "00", require_poses=False)
    assert sequence.poses is None and sequence.camera_poses is None and len(sequence) == 6
    assert sequence.scan(0).shape[1] == 4
    with pytest.raises(DatasetError, match=r"elsewhere\.txt: poses file not found"):
        Sequence(mini_copy, "00", poses_file=mini_copy / "elsewhere.txt", require_poses=False)
