"""The folder dataset reader (gtrefine/datasets/folder.py) against hand-made scans in tmp_path."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from gtrefine.config import GtConfig, ScanConfig, WindowConfig
from gtrefine.datasets.folder import FolderSequence
from gtrefine.errors import DatasetError
from gtrefine.io.shards import FrameStore
from gtrefine.pipeline.build import build_sequence
from gtrefine.pipeline.preprocess import prepare_scan


def _points(value: float, count: int = 5, columns: int = 4) -> np.ndarray:
    """A scan whose x coordinates all equal ``value``: tells which file was read."""
    points = np.zeros((count, columns), np.float32)
    points[:, 0] = value
    points[:, 1] = np.arange(count)
    if columns == 4:
        points[:, 3] = 0.25
    return points


def _pose_line(x: float) -> str:
    return f"1 0 0 {x} 0 1 0 0 0 0 1 0\n"


def test_scans_are_taken_in_numeric_order_not_name_order(tmp_path):
    folder = tmp_path / "drive"
    folder.mkdir()
    for number in (10, 2, 0, 1, 11):  # name order would be 0, 1, 10, 11, 2
        _points(number).tofile(folder / f"{number}.bin")
    (folder / "notes.txt").write_text("not a scan")
    sequence = FolderSequence(tmp_path, "drive", require_poses=False)
    assert len(sequence) == 5 and sequence.poses is None and not sequence.has_labels
    assert [float(sequence.scan(i)[0, 0]) for i in range(5)] == [0, 1, 2, 10, 11]
    assert sequence.labels(0, 5) is None and sequence.lidar_to_image is None


def test_zero_padded_and_prefixed_names_order_by_their_number(tmp_path):
    folder = tmp_path / "drive"
    folder.mkdir()
    for number in (3, 1, 12, 0):
        _points(number).tofile(folder / f"scan_{number:04d}.bin")
    sequence = FolderSequence(tmp_path, "drive", require_poses=False)
    assert [float(sequence.scan(i)[0, 0]) for i in range(4)] == [0, 1, 3, 12]


def test_npy_scans_with_three_and_four_columns(tmp_path):
    folder = tmp_path / "drive"
    folder.mkdir()
    three = np.array([[1.5, 2.0, -0.5], [4.0, -1.0, 0.25]], dtype=np.float64)
    four = np.array([[7.0, 8.0, 9.0, 0.75]], dtype=np.float32)
    np.save(folder / "0.npy", three)
    np.save(folder / "1.npy", four)
    _points(2.0).tofile(folder / "2.bin")  # .bin and .npy may be mixed
    sequence = FolderSequence(tmp_path, "drive", require_poses=False)
    first = sequence.scan(0)
    assert first.dtype == np.float32 and first.shape == (2, 4)
    np.testing.assert_array_equal(
        first, [[1.5, 2.0, -0.5, 0.0], [4.0, -1.0, 0.25, 0.0]]
    )  # intensity 0
    np.testing.assert_array_equal(sequence.scan(1), four)
    np.testing.assert_array_equal(sequence.scan(2), _points(2.0))


@pytest.mark.parametrize(
    "array, message",
    [
        (np.zeros((4, 5), np.float32), r"\(N, 3\) or \(N, 4\) float array"),
        (np.zeros((4, 3), np.int32), r"\(N, 3\) or \(N, 4\) float array"),
        (np.array([[1.0, np.nan, 0.0]]), "NaN or infinite"),
    ],
)
def test_malformed_npy_scans_are_refused_by_name(tmp_path, array, message):
    folder = tmp_path / "drive"
    folder.mkdir()
    np.save(folder / "0.npy", array)
    sequence = FolderSequence(tmp_path, "drive", require_poses=False)
    with pytest.raises(DatasetError, match=message) as error:
        sequence.scan(0)
    assert "0.npy" in str(error.value)


def test_poses_are_read_in_the_lidar_frame_one_a_scan(tmp_path):
    folder = tmp_path / "drive"
    folder.mkdir()
    for number in range(3):
        _points(number).tofile(folder / f"{number}.bin")
    (folder / "poses.txt").write_text("".join(_pose_line(0.5 * i) for i in range(3)))
    sequence = FolderSequence(tmp_path, "drive")
    assert sequence.poses.shape == (3, 4, 4)
    np.testing.assert_array_equal(
        sequence.poses[:, :3, 3], [[0, 0, 0], [0.5, 0, 0], [1.0, 0, 0]]
    )  # no Tr applied
    np.testing.assert_array_equal(sequence.poses[:, 3], np.tile([0, 0, 0, 1.0], (3, 1)))


def test_a_poses_count_mismatch_is_refused_naming_both(tmp_path):
    folder = tmp_path / "drive"
    folder.mkdir()
    for number in range(3):
        _points(number).tofile(folder / f"{number}.bin")
    (folder / "poses.txt").write_text("".join(_pose_line(i) for i in range(2)))
    with pytest.raises(DatasetError, match="2 poses but .* holds 3 scans") as error:
        FolderSequence(tmp_path, "drive")
    assert str(folder / "poses.txt") in str(error.value)
    # without require_poses a poses file that exists is still checked
    with pytest.raises(DatasetError, match="2 poses but"):
        FolderSequence(tmp_path, "drive", require_poses=False)
    # and one given explicitly
    other = tmp_path / "other.txt"
    other.write_text("".join(_pose_line(i) for i in range(4)))
    with pytest.raises(DatasetError, match=f"{other}: 4 poses but"):
        FolderSequence(tmp_path, "drive", poses_file=other)


def test_missing_folder_empty_folder_and_missing_poses_are_refused(tmp_path):
    with pytest.raises(DatasetError, match="no such folder of scans"):
        FolderSequence(tmp_path, "absent")
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "readme.txt").write_text("")
    with pytest.raises(DatasetError, match="holds no .bin or .npy scans"):
        FolderSequence(tmp_path, "empty")
    (tmp_path / "drive").mkdir()
    _points(0).tofile(tmp_path / "drive" / "0.bin")
    with pytest.raises(DatasetError, match="poses.txt: poses file not found"):
        FolderSequence(tmp_path, "drive")  # poses required by default


@pytest.mark.parametrize("name", ["..", ".", "", "a/b", "../drive"])
def test_sequence_names_that_leave_the_root_are_refused(tmp_path, name):
    (tmp_path / "drive").mkdir()
    _points(0).tofile(tmp_path / "drive" / "0.bin")
    with pytest.raises(DatasetError, match="plain folder name"):
        FolderSequence(tmp_path / "drive", name, require_poses=False)


def test_use_frustum_without_calib_is_refused_with_the_fix_named(tmp_path, mini_root):
    folder = tmp_path / "drive"
    folder.mkdir()
    scan = np.fromfile(mini_root / "sequences/00/velodyne/000000.bin", np.float32).reshape(-1, 4)
    scan.tofile(folder / "0.bin")
    sequence = FolderSequence(tmp_path, "drive", require_poses=False)
    with pytest.raises(
        DatasetError, match=r"no camera calibration.*use_frustum = false.*calib.txt"
    ):
        prepare_scan(sequence, 0, GtConfig())
    distance = np.linalg.norm(scan[:, :3], axis=1)
    kept = prepare_scan(sequence, 0, GtConfig(scan=ScanConfig(use_frustum=False))).points
    assert len(kept) == int(((distance >= 3.5) & (distance <= 15.0)).sum())
    # with KITTI's calib.txt beside the scans, the frustum crop works and keeps only what is ahead
    shutil.copy(mini_root / "sequences/00/calib.txt", folder / "calib.txt")
    in_frustum = prepare_scan(
        FolderSequence(tmp_path, "drive", require_poses=False), 0, GtConfig()
    ).points
    assert (
        0 < len(in_frustum) < 0.5 * len(kept) and (in_frustum[:, 0] > 0).all()
    )  # LiDAR x is forward


@pytest.fixture(scope="module")
def folder_copy_of_the_sample(tmp_path_factory, mini_root):
    """The mini sample as a folder dataset: scans renamed 0.bin .. 5.bin, poses in the LiDAR
    frame."""
    source = mini_root / "sequences" / "00"
    root = tmp_path_factory.mktemp("folder")
    (root / "drive").mkdir()
    for index, path in enumerate(sorted((source / "velodyne").glob("*.bin"))):
        shutil.copy(path, root / "drive" / f"{index}.bin")
    calib = {
        line.split(":")[0]: np.array(line.split(":")[1].split(), float)
        for line in (source / "calib.txt").read_text().splitlines()
        if line.strip()
    }
    tr = np.r_[calib["Tr"].reshape(3, 4), [[0, 0, 0, 1]]]
    camera = np.loadtxt(source / "poses.txt").reshape(-1, 3, 4)
    camera = np.concatenate([camera, np.tile([[[0, 0, 0, 1.0]]], (len(camera), 1, 1))], axis=1)
    lidar = np.linalg.inv(tr) @ camera @ tr  # G = inv(Tr) P Tr
    np.savetxt(root / "drive" / "poses.txt", lidar[:, :3].reshape(-1, 12), fmt="%.17g")
    return root


def test_v1_build_on_a_folder_copy_gives_the_frames_of_the_semantickitti_build(
    tmp_path, mini_root, folder_copy_of_the_sample
):
    config = GtConfig(
        variant="v1",
        window=WindowConfig(half_window=1, crop_radius=10.0),
        scan=ScanConfig(use_frustum=False, crop_radius=10.0),
    )
    kitti = build_sequence(
        mini_root, "00", tmp_path / "kitti", config, frames="2:5", progress=False
    )
    folder = build_sequence(
        folder_copy_of_the_sample,
        "drive",
        tmp_path / "folder",
        config,
        frames="2:5",
        progress=False,
        dataset="folder",
    )
    assert kitti.built == folder.built == 3 and not folder.failed
    kitti_frames, folder_frames = dict(FrameStore(kitti.folder)), dict(FrameStore(folder.folder))
    assert sorted(folder_frames) == sorted(kitti_frames) == [2, 3, 4]
    for frame, points in kitti_frames.items():
        assert len(points) > 10000  # full 360-degree scans within 10 m
        np.testing.assert_array_equal(folder_frames[frame], points)
