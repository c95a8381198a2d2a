"""The teacher's frame cache: cached items equal uncached ones, draw for draw; stale ones redone."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from cdmodels.data import FrameIndex
from cdmodels.teacher.data import ScanTargetPairs
from cdmodels.teacher.train import load_teacher_config


@pytest.fixture(scope="module")
def config(teacher_data):
    return load_teacher_config(teacher_data / "tiny.toml")


def items(dataset, epoch):
    dataset.set_epoch(epoch)
    return [dataset[i] for i in range(len(dataset))]


def assert_same(a, b):
    for key in ("scan", "target"):
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)
    for kind in a["views"]:
        for key in ("scaffold", "x0", "noise"):
            torch.testing.assert_close(a["views"][kind][key], b["views"][kind][key], rtol=0, atol=0)
        assert a["views"][kind]["t"] == b["views"][kind]["t"]


@pytest.mark.parametrize("mix", [0.0, 1.0])
def test_cached_items_equal_uncached_ones_in_every_epoch(teacher_data, config, tmp_path, mix):
    index = FrameIndex(teacher_data / "gt", "v2", ("00",))
    plain = ScanTargetPairs(index, teacher_data / "kitti", config, seed=0, scaffold_mix=mix)
    cached = ScanTargetPairs(
        index, teacher_data / "kitti", config, seed=0, scaffold_mix=mix, cache_dir=tmp_path
    )
    for epoch in (0, 1):  # epoch 0 writes the cache, epoch 1 reads it
        for a, b in zip(items(plain, epoch), items(cached, epoch)):
            assert_same(a, b)
    assert len(list(tmp_path.rglob("stamp.json"))) == len(index)


def test_a_changed_source_is_computed_again(teacher_data, config, tmp_path):
    index = FrameIndex(teacher_data / "gt", "v2", ("00",))
    cached = ScanTargetPairs(index, teacher_data / "kitti", config, seed=0, cache_dir=tmp_path)
    cached[0]
    encoder_scan = next(tmp_path.rglob("000000/encoder_scan.npy"))
    np.save(encoder_scan, np.zeros((3, 3), dtype=np.float32))  # a wrong array under a valid stamp
    scan = cached.sequences["00"].scan_paths[0]
    os.utime(scan, ns=(scan.stat().st_atime_ns, scan.stat().st_mtime_ns + 1000))  # the scan changed
    plain = ScanTargetPairs(index, teacher_data / "kitti", config, seed=0)
    assert_same(cached[0], plain[0])
