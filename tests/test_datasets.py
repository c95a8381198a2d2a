"""The dataset registry (gtrefine/datasets/__init__.py): open_sequence, SequenceSource,
sequence_name."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from gtrefine.datasets import SequenceSource, open_sequence, sequence_name
from gtrefine.errors import DatasetError


@pytest.mark.parametrize("name", ["..", ".", "", "  ", "a/b", "../x", "x/..", "a\\b", "/abs"])
def test_sequence_name_refuses_what_is_not_a_plain_folder_name(name):
    with pytest.raises(DatasetError, match="plain folder name"):
        sequence_name(name, "folder")


def test_sequence_name_of_each_dataset():
    assert sequence_name("8", "semantickitti") == sequence_name(8) == sequence_name(" 08 ") == "08"
    assert (
        sequence_name("drive_2024-05", "folder")
        == "drive_2024-05"
        == sequence_name("drive_2024-05")
    )
    assert sequence_name("7", "folder") == "7"  # a folder recording's name is taken as it is
    with pytest.raises(DatasetError, match="not a number"):
        sequence_name("../00", "semantickitti")  # semantickitti: numbers only
    with pytest.raises(DatasetError, match="not a number"):
        sequence_name("drive", "semantickitti")
    with pytest.raises(DatasetError, match="plain folder name"):
        sequence_name("../00")  # an output folder name is never a path either


def test_open_sequence_picks_the_reader_by_name(tmp_path, mini_root):
    kitti = open_sequence(mini_root, "0")
    assert kitti.name == "00" and len(kitti) == 6 and kitti.path == mini_root / "sequences" / "00"
    (tmp_path / "drive").mkdir()
    scan = np.arange(8, dtype=np.float32).reshape(2, 4)
    scan.tofile(tmp_path / "drive" / "0.bin")
    folder = open_sequence(tmp_path, "drive", dataset="folder", require_poses=False)
    assert folder.path == tmp_path / "drive" and len(folder) == 1 and folder.poses is None
    np.testing.assert_array_equal(folder.scan(0), scan)
    with pytest.raises(
        DatasetError, match="--dataset 'nuscenes': choose one of semantickitti, folder"
    ):
        open_sequence(tmp_path, "drive", dataset="nuscenes")


def test_a_given_poses_file_replaces_the_sequences_own(tmp_path, mini_root):
    poses = tmp_path / "shifted.txt"
    rows = np.loadtxt(mini_root / "sequences/00/poses.txt")
    rows[:, 3] += 1.0  # camera x + 1 m
    np.savetxt(poses, rows)
    own = open_sequence(mini_root, "00")
    other = open_sequence(mini_root, "00", poses)
    assert other.poses_file == poses
    # a camera translation t is the LiDAR translation inv(R_Tr) t: the same 1 m, in another
    # direction
    moved = other.poses[:, :3, 3] - own.poses[:, :3, 3]
    np.testing.assert_allclose(np.linalg.norm(moved, axis=1), 1.0, atol=1e-9)


def test_sequence_source_is_plain_values_a_worker_reopens(tmp_path, mini_root):
    source = SequenceSource(str(mini_root), "00")
    again = pickle.loads(pickle.dumps(source))
    assert again == source
    np.testing.assert_array_equal(again.open().poses, open_sequence(mini_root, "00").poses)
    (tmp_path / "drive").mkdir()
    np.zeros((3, 4), np.float32).tofile(tmp_path / "drive" / "0.bin")
    folder = SequenceSource(str(tmp_path), "drive", dataset="folder", require_poses=False).open()
    assert len(folder) == 1 and folder.poses is None
    with pytest.raises(DatasetError, match="poses file not found"):
        SequenceSource(str(tmp_path), "drive", dataset="folder").open()
