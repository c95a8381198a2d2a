from __future__ import annotations

import numpy as np
import open3d
import pytest

from cdmodels.evaluation.clouds import CloudFile, CloudFolder, match_frames, open_clouds, read_cloud
from gtrefine.datasets.semantickitti import DatasetError
from gtrefine.io.shards import shard_name, write_npz_frame, write_shard


def cloud(seed: int, count: int = 50) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-20, 20, size=(count, 3)).astype(np.float32)


def write_ply(path, points: np.ndarray) -> None:
    pcd = open3d.geometry.PointCloud()
    pcd.points = open3d.utility.Vector3dVector(points.astype(np.float64))
    assert open3d.io.write_point_cloud(str(path), pcd)


def test_reads_npz_ply_and_kitti_bin(tmp_path):
    points = cloud(0)
    np.savez(tmp_path / "a.npz", points=points)
    write_ply(tmp_path / "a.ply", points)
    scan = np.hstack([points, np.full((len(points), 1), 0.5, np.float32)])
    scan.tofile(tmp_path / "a.bin")
    for name in ("a.npz", "a.ply", "a.bin"):
        read = read_cloud(tmp_path / name)
        assert read.dtype == np.float32 and read.shape == (50, 3), name
        np.testing.assert_array_equal(read, points, err_msg=name)


def test_bad_files_raise_errors_naming_them(tmp_path):
    np.savez(tmp_path / "nokey.npz", xyz=cloud(0))
    with pytest.raises(ValueError, match=r"nokey.npz: no 'points' array \(it holds \['xyz'\]\)"):
        read_cloud(tmp_path / "nokey.npz")
    np.savez(tmp_path / "flat.npz", points=np.zeros(6, np.float32))
    with pytest.raises(ValueError, match=r"flat.npz: expected \(N, 3\)"):
        read_cloud(tmp_path / "flat.npz")
    (tmp_path / "cut.bin").write_bytes(b"\0" * 20)
    with pytest.raises(DatasetError, match="not a multiple of 16"):
        read_cloud(tmp_path / "cut.bin")
    (tmp_path / "broken.ply").write_text("not a ply\n")
    with pytest.raises(ValueError, match="broken.ply: open3d read no points"):
        read_cloud(tmp_path / "broken.ply")
    (tmp_path / "a.xyz").write_text("")
    with pytest.raises(ValueError, match="unknown cloud format '.xyz'"):
        open_clouds(tmp_path / "a.xyz")
    with pytest.raises(FileNotFoundError, match="missing.npz: no such cloud file"):
        open_clouds(tmp_path / "missing.npz")


def test_gtrefine_folders_read_through_frame_store(tmp_path):
    shards, npz = tmp_path / "v1" / "08", tmp_path / "v2" / "08"
    shards.mkdir(parents=True)
    write_shard(shards / shard_name(0, 2), [(0, cloud(0)), (1, cloud(1))])
    write_shard(shards / shard_name(2, 3), [(2, cloud(2))])
    for frame in range(3):
        write_npz_frame(npz, frame, cloud(frame))
    for folder in (shards, npz):
        source = open_clouds(folder)
        assert isinstance(source, CloudFolder) and source.frames == [0, 1, 2]
        np.testing.assert_array_equal(source.read(2), cloud(2))


def test_folders_of_numbered_files(tmp_path):
    for frame in (3, 10):
        write_ply(tmp_path / f"{frame:06d}.ply", cloud(frame))
    source = open_clouds(tmp_path)
    assert source.frames == [3, 10]
    np.testing.assert_allclose(source.read(10), cloud(10))
    cloud(1).tofile(tmp_path / "000001.bin")
    with pytest.raises(ValueError, match="both numbered .ply and .bin"):
        open_clouds(tmp_path)


def test_empty_folder_names_its_subfolders(tmp_path):
    (tmp_path / "08").mkdir()
    with pytest.raises(
        ValueError, match=r"no frames found.*holds the folders 08: pass one of them"
    ):
        open_clouds(tmp_path)


def test_folders_match_frame_by_frame(tmp_path):
    for frame in (0, 1, 2):
        write_npz_frame(tmp_path / "pred", frame, cloud(frame))
        write_npz_frame(tmp_path / "ref", frame, cloud(frame + 10))
    pairs = match_frames(open_clouds(tmp_path / "pred"), open_clouds(tmp_path / "ref"))
    assert [pair.frame for pair in pairs] == [0, 1, 2]
    pred, ref = pairs[1].read()
    np.testing.assert_array_equal(pred, cloud(1))
    np.testing.assert_array_equal(ref, cloud(11))


def test_unmatched_frames_are_an_error(tmp_path):
    for frame in (0, 1, 2):
        write_npz_frame(tmp_path / "pred", frame, cloud(frame))
    for frame in (1, 2, 3, 4):
        write_npz_frame(tmp_path / "ref", frame, cloud(frame))
    with pytest.raises(
        ValueError, match=r"pred frames 0 have no ref in .*ref; ref frames 3, 4 have no pred"
    ):
        match_frames(open_clouds(tmp_path / "pred"), open_clouds(tmp_path / "ref"))


def test_files_pair_with_files_and_by_number_with_folders(tmp_path):
    for frame in (4, 5):
        write_npz_frame(tmp_path / "ref", frame, cloud(frame))
    np.savez(tmp_path / "000005.npz", points=cloud(50))
    np.savez(tmp_path / "scene.npz", points=cloud(60))
    numbered, unnumbered = CloudFile(tmp_path / "000005.npz"), CloudFile(tmp_path / "scene.npz")
    [pair] = match_frames(numbered, open_clouds(tmp_path / "ref"))
    assert pair.frame == 5
    pred, ref = pair.read()
    np.testing.assert_array_equal(pred, cloud(50))
    np.testing.assert_array_equal(ref, cloud(5))
    [pair] = match_frames(open_clouds(tmp_path / "ref"), numbered)
    np.testing.assert_array_equal(pair.read()[0], cloud(5))
    [pair] = match_frames(unnumbered, numbered)
    assert pair.frame == 5
    np.testing.assert_array_equal(pair.read()[0], cloud(60))
    with pytest.raises(ValueError, match="scene.npz: cannot match this file to a frame"):
        match_frames(unnumbered, open_clouds(tmp_path / "ref"))
    np.savez(tmp_path / "000009.npz", points=cloud(9))
    with pytest.raises(ValueError, match="holds no frame 9"):
        match_frames(CloudFile(tmp_path / "000009.npz"), open_clouds(tmp_path / "ref"))
