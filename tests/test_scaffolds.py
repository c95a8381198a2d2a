from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from conftest import ground_wall_box

from cdmodels.errors import ScaffoldError
from cdmodels.teacher.scaffolds import (
    ScaffoldConfig,
    build_scaffold,
    densify,
    scan_scaffold,
    target_scaffold,
)


def test_target_scaffold_is_the_voxel_deduplicated_target_cut_to_size() -> None:
    target = ground_wall_box(40000)
    config = ScaffoldConfig()
    scaffold = target_scaffold(target, config)
    assert scaffold.shape == (20000, 3) and scaffold.dtype == np.float32
    cells = np.floor(scaffold.astype(np.float64) / 0.05).astype(np.int64)
    assert len(np.unique(cells, axis=0)) == len(
        scaffold
    )  # at most one point (a centroid) a 0.05 m voxel
    target_cells = {
        tuple(cell) for cell in np.floor(target.astype(np.float64) / 0.05).astype(np.int64)
    }
    assert {
        tuple(cell) for cell in cells
    } <= target_cells  # each in a voxel that the target occupies
    shuffled = target[np.random.default_rng(1).permutation(len(target))]
    np.testing.assert_allclose(scaffold, target_scaffold(shuffled, config), rtol=0, atol=1e-6)
    np.testing.assert_array_equal(scaffold, target_scaffold(target, config))
    small = target_scaffold(target[:3000], config)
    assert len(small) == len(np.unique(np.floor(target[:3000].astype(np.float64) / 0.05), axis=0))


def test_scan_scaffold_sizes_crop_and_seed() -> None:
    scan = ground_wall_box(6000, seed=2)
    scan = np.r_[scan, [[30.0, 0.0, 0.0]]]  # beyond the 20 m crop
    config = ScaffoldConfig(max_points=20000)
    scaffold = scan_scaffold(scan, config)
    assert scaffold.shape == (20000, 3)
    assert np.hypot(scaffold[:, 0], scaffold[:, 1]).max() <= 20.0
    distance = np.linalg.norm(scaffold[:500, None] - scan[None], axis=-1).min(axis=1)
    assert distance.max() < 6 * 0.05 * np.sqrt(3)  # every point is a jittered copy of a scan point
    assert 0.03 < np.median(distance) < 0.12
    np.testing.assert_array_equal(scaffold, scan_scaffold(scan, config))
    assert not np.array_equal(scaffold, scan_scaffold(scan, dataclasses.replace(config, seed=1)))
    near = scan_scaffold(
        scan, dataclasses.replace(config, crop_radius=5.0)
    )  # the configured sphere, 3D
    assert np.linalg.norm(near, axis=1).max() <= 5.0
    few = scan_scaffold(scan[:100], config)
    assert len(few) <= 100 * config.scan_repeats  # fewer copies than max_points: all kept


def test_build_scaffold_says_target_needs_the_answer() -> None:
    scan = ground_wall_box(1000)
    with pytest.raises(ScaffoldError, match="needs the completion target"):
        build_scaffold("target", scan)
    with pytest.raises(ScaffoldError, match="choose one of target, scan"):
        build_scaffold("mixed", scan)
    assert build_scaffold("scan", scan).shape[1] == 3


@pytest.mark.parametrize("count", [500, 2000, 5000, 30000])
def test_densify_gives_the_requested_count_on_neighbour_edges(count: int) -> None:
    points = torch.from_numpy(ground_wall_box(1600, seed=3))
    dense = densify(points, count, neighbours=8, seed=0)
    assert dense.shape == (count, 3)
    torch.testing.assert_close(dense, densify(points, count, neighbours=8, seed=0))
    if count <= len(points):
        assert {tuple(p) for p in dense.tolist()} <= {tuple(p) for p in points.tolist()}
    else:
        torch.testing.assert_close(dense[: len(points)], points)  # the prediction is kept as it is
        low, high = points.min(dim=0).values, points.max(dim=0).values
        assert ((dense >= low - 1e-5) & (dense <= high + 1e-5)).all()  # between points, not beyond
        nearest = torch.cdist(dense[len(points) :], points).min(dim=1).values
        assert nearest.median() < 0.5
