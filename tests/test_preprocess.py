"""Per-scan preparation (gtrefine/pipeline/preprocess.py) against hand-made scans with known
answers."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gtrefine.config import GtConfig, ScanConfig
from gtrefine.datasets.semantickitti import Sequence
from gtrefine.pipeline.preprocess import ScanCache, full_scan_points, prepare_points, prepare_scan

NO_FRUSTUM = ScanConfig(use_frustum=False)


def _scan(xyz) -> np.ndarray:
    xyz = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
    return np.c_[xyz, np.full(len(xyz), 0.5, np.float32)]


class HandSequence:
    """A LidarSequence of hand-made scans, counting how often each scan is read."""

    def __init__(self, scans, labels=None, lidar_to_image=None, image_size=(100, 50)):
        self._scans, self._labels = scans, labels
        self._projection, self._size = lidar_to_image, image_size
        self.path = Path("/hand/made")
        self.reads: list[int] = []

    def __len__(self):
        return len(self._scans)

    def scan(self, index):
        self.reads.append(index)
        return self._scans[index]

    def labels(self, index, num_points):
        return None if self._labels is None else self._labels[index]

    @property
    def lidar_to_image(self):
        return self._projection

    @property
    def image_size(self):
        return self._size


def test_ego_car_returns_and_far_points_are_dropped_at_the_documented_radii():
    # distances 0.5, 3.4, 3.5 (kept: inclusive), 10, 15 (kept: inclusive), 15.1 -> the 3rd, 4th, 5th
    # survive
    xyz = [[0.5, 0, 0], [0, 3.4, 0], [0, 0, 3.5], [6, 8, 0], [9, 12, 0], [0, 15.1, 0]]
    kept, moving = prepare_points(_scan(xyz), None, None, (0, 0), NO_FRUSTUM)
    np.testing.assert_array_equal(kept, np.array(xyz, dtype=np.float64)[[2, 3, 4]])
    assert kept.dtype == np.float64 and moving == 0
    # a larger ego radius drops the 3.5 m point too
    kept, _ = prepare_points(_scan(xyz), None, None, (0, 0), NO_FRUSTUM.replace(min_range=5.0))
    np.testing.assert_array_equal(kept, np.array(xyz, dtype=np.float64)[[3, 4]])


def test_moving_classes_252_to_259_are_removed_whatever_their_instance_bits():
    rng = np.random.default_rng(0)
    count = 400
    xyz = np.c_[rng.uniform(4, 10, count), rng.uniform(-3, 3, count), rng.uniform(-1, 1, count)]
    semantic = rng.choice([10, 40, 50, 251, 252, 255, 259, 260], count)
    instance = rng.integers(0, 50, count).astype(np.uint32)
    labels = (instance << 16) | semantic.astype(np.uint32)
    xyz[:5] = [
        [1, 0, 0]
    ] * 5  # ego-car returns of a moving class: dropped by range, not counted as moving
    semantic[:5] = 252
    labels[:5] = 252
    kept, moving = prepare_points(_scan(xyz), labels, None, (0, 0), NO_FRUSTUM)
    is_moving = (semantic >= 252) & (semantic <= 259)
    expected = xyz[~is_moving & (np.arange(count) >= 5)]
    np.testing.assert_allclose(kept, expected.astype(np.float32), atol=0)
    assert moving == int(is_moving[5:].sum()) > 0
    # drop_moving = false keeps them; no labels (a folder recording) keeps them too
    kept, moving = prepare_points(
        _scan(xyz), labels, None, (0, 0), NO_FRUSTUM.replace(drop_moving=False)
    )
    assert len(kept) == count - 5 and moving == 0
    kept, moving = prepare_points(_scan(xyz), None, None, (0, 0), NO_FRUSTUM)
    assert len(kept) == count - 5 and moving == 0


# A camera looking along LiDAR +x: u = 100 * (-y / x) + 50, v = 100 * (-z / x) + 25 (pixels).
CAMERA = np.array([[50.0, -100.0, 0.0, 0.0], [25.0, 0.0, -100.0, 0.0], [1.0, 0.0, 0.0, 0.0]])


def _pixels(xyz):
    xyz = np.asarray(xyz, dtype=np.float64)
    return 100 * (-xyz[:, 1] / xyz[:, 0]) + 50, 100 * (-xyz[:, 2] / xyz[:, 0]) + 25


def test_image_size_override_reaches_the_frustum_crop():
    rng = np.random.default_rng(1)
    xyz = np.c_[rng.uniform(4, 12, 3000), rng.uniform(-6, 6, 3000), rng.uniform(-3, 3, 3000)]
    xyz = np.r_[xyz, [[-8.0, 0.0, 0.0]]]  # behind the camera: never kept
    u, v = _pixels(xyz)
    sequence = HandSequence([_scan(xyz)], lidar_to_image=CAMERA, image_size=(100, 50))
    for width, height in ((0, 0), (60, 40), (180, 90)):
        config = GtConfig(scan=ScanConfig(image_width=width, image_height=height))
        size = (width, height) if width else (100, 50)
        inside = (xyz[:, 0] > 0) & (u >= 0) & (u < size[0]) & (v >= 0) & (v < size[1])
        points = prepare_scan(sequence, 0, config).points
        np.testing.assert_allclose(
            points, xyz[inside].astype(np.float32).astype(np.float64), atol=0
        )
        assert 100 < len(points) < len(xyz) - 1


def test_image_size_override_on_the_real_sample_matches_a_hand_projection(mini_root):
    sequence = Sequence(mini_root, "00")
    scan = sequence.scan(2).astype(np.float64)
    calib = {
        line.split(":")[0]: np.array(line.split(":")[1].split(), float)
        for line in (mini_root / "sequences/00/calib.txt").read_text().splitlines()
        if line.strip()
    }
    tr = np.r_[calib["Tr"].reshape(3, 4), [[0, 0, 0, 1]]]
    projected = (calib["P2"].reshape(3, 4) @ tr @ np.c_[scan[:, :3], np.ones(len(scan))].T).T
    depth = projected[:, 2]
    u, v = (
        projected[:, 0] / np.where(depth > 0, depth, 1),
        projected[:, 1] / np.where(depth > 0, depth, 1),
    )
    distance = np.linalg.norm(scan[:, :3], axis=1)
    in_range = (distance >= 3.5) & (distance <= 15.0)
    counts = {}
    for width, height in ((1241, 376), (620, 376), (1241, 188)):
        config = GtConfig(scan=ScanConfig(image_width=width, image_height=height))
        expected = in_range & (depth > 0) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
        points = prepare_scan(sequence, 2, config).points
        assert len(points) == expected.sum()
        np.testing.assert_allclose(points, scan[expected, :3], atol=1e-6)
        counts[(width, height)] = len(points)
    assert (
        counts[(620, 376)] < 0.8 * counts[(1241, 376)]
        and counts[(1241, 188)] < 0.9 * counts[(1241, 376)]
    )
    # the default is the dataset's own size for the sequence
    assert len(prepare_scan(sequence, 2, GtConfig()).points) == counts[(1241, 376)]


def test_full_scan_points_ignore_the_frustum_but_not_moving_classes():
    xyz = np.array(
        [[5.0, 0, 0], [-5.0, 0, 0], [0, 5.0, 0], [1.0, 0, 0], [25.0, 0, 0], [0, -20.0, 0]]
    )
    labels = np.array([40, 40, 253, 40, 40, 40], np.uint32)
    sequence = HandSequence([_scan(xyz)], labels=[labels], lidar_to_image=CAMERA)
    points = full_scan_points(sequence, 0, ScanConfig(), crop_radius=22.0)
    np.testing.assert_array_equal(
        points, xyz[[0, 1, 5]]
    )  # behind the camera kept; moving, ego, far dropped


def test_scan_cache_evicts_scans_below_the_window_and_prepares_each_scan_once():
    rng = np.random.default_rng(2)
    scans = [
        _scan(np.c_[rng.uniform(4, 10, (50, 1)), rng.uniform(-2, 2, (50, 2))]) for _ in range(8)
    ]
    sequence = HandSequence(scans)
    cache = ScanCache(sequence, GtConfig(scan=NO_FRUSTUM))
    first = cache.window(range(0, 3))
    assert sorted(first) == [0, 1, 2] and sequence.reads == [0, 1, 2]
    second = cache.window(range(1, 4))
    assert sorted(second) == [1, 2, 3] and sequence.reads == [
        0,
        1,
        2,
        3,
    ]  # 1 and 2 reused, not read again
    assert second[1] is first[1]
    cache.window(range(4, 7))
    assert sequence.reads == [0, 1, 2, 3, 4, 5, 6] and cache.prepared == 7
    # everything below 4 was dropped: asking for scan 2 again reads and prepares it anew
    again = cache.window(range(2, 5))
    assert sequence.reads == [0, 1, 2, 3, 4, 5, 6, 2, 3] and cache.prepared == 9
    np.testing.assert_array_equal(again[2].points, first[2].points)
    assert again[2] is not first[2]
    # scans above the window stay (5 and 6 were read before); only 7 is new, and 2..4 are gone
    cache.window(range(5, 8))
    assert sequence.reads[9:] == [7] and cache.prepared == 10
    cache.get(4)
    assert sequence.reads[10:] == [4] and cache.prepared == 11
