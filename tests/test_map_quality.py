"""Map quality region by region (gtrefine.report.map_quality) against brute force and the oracle."""

from __future__ import annotations

import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest

from gtrefine.core.sharpness import sharpness
from gtrefine.errors import BuildError, QualityError
from gtrefine.io.static_map_files import read_static_map
from gtrefine.pipeline.options import RunOptions
from gtrefine.pipeline.static_map import StaticMapBuild
from gtrefine.report.map_quality import (
    REGIONS_NAME,
    REVISIT_NAME,
    open_map,
    region_bounds,
    region_points,
    revisits,
    run_map_quality,
)
from gtrefine.report.quality import QualityConfig


def _poses(xy: np.ndarray) -> np.ndarray:
    poses = np.tile(np.eye(4), (len(xy), 1, 1))
    poses[:, :2, 3] = xy
    return poses


def test_regions_cut_the_path_every_length_metres():
    poses = _poses(np.stack([np.arange(25) * 2.0, np.zeros(25)], axis=1))  # 48 m at 2 m a scan
    # by hand: path 0, 2, ..., 48; regions of 10 m: [0, 10) holds scans 0-4, ..., [40, 50) 20-24
    assert region_bounds(poses, 10.0) == [range(i, i + 5) for i in range(0, 25, 5)]


def test_revisits_are_the_nearest_earlier_scans_far_enough_back_by_brute_force():
    out = np.stack([np.arange(60.0), np.zeros(60)], axis=1)
    back = np.stack([np.arange(59.0, -1, -1), np.full(60, 2.5)], axis=1)  # the other lane
    poses = _poses(np.concatenate([out, back]))
    pairs = revisits(poses, gap=30.0, distance=3.0)
    xy = poses[:, :2, 3]
    path = np.concatenate([np.arange(60.0), 59 + 2.5 + np.arange(60.0)])  # lane change: 2.5 m
    expected = []
    for later in range(len(xy)):
        best = None
        for earlier in range(later):
            near = np.linalg.norm(xy[later] - xy[earlier])
            if near <= 3.0 and path[later] - path[earlier] >= 30.0:
                if best is None or near < best[0]:
                    best = (near, earlier)
        if best is not None:
            expected.append((later, best[1]))
    assert pairs == expected
    assert len(pairs) > 20 and all(later >= 60 for later, _ in pairs)


def _map(variant: str, root, out) -> None:
    StaticMapBuild(variant, RunOptions(root=root, seq="00", out=out, progress=False)).run()


@pytest.fixture(scope="module")
def maps(tmp_path_factory, drifting_root):
    out = tmp_path_factory.mktemp("maps")
    for variant in ("v1", "oracle"):
        _map(variant, drifting_root, out)
    return out


def test_the_oracle_map_is_the_map_of_the_true_poses(maps, drifting_root, tmp_path):
    copy = tmp_path / "truth"
    shutil.copytree(drifting_root, copy)
    folder = copy / "sequences" / "00"
    shutil.copyfile(folder / "poses_true.txt", folder / "poses.txt")
    _map("v1", copy, tmp_path / "out")
    expected = read_static_map(tmp_path / "out" / "map" / "v1" / "sequences" / "00")
    assert np.array_equal(read_static_map(maps / "map" / "oracle" / "sequences" / "00"), expected)


def test_the_oracle_map_needs_true_poses(mini_copy, tmp_path):
    with pytest.raises(BuildError, match="poses_true.txt"):
        _map("oracle", mini_copy, tmp_path)


def test_region_points_are_those_near_the_scans_by_brute_force(maps):
    folder = maps / "map" / "v1" / "sequences" / "00"
    map_input = open_map("v1", folder)
    scans = range(4, 9)
    inner, around = region_points(map_input, scans, 6.0, 0.3)
    points = np.asarray(read_static_map(folder))
    xy = map_input.positions[scans.start : scans.stop, :2]
    distance = np.min(np.linalg.norm(points[:, None, :2] - xy[None], axis=2), axis=1)
    for chosen, limit in ((inner, 6.0), (around, 6.3)):
        expected = points[distance <= limit]
        assert len(chosen) == len(expected)
        assert np.array_equal(chosen[np.lexsort(chosen.T)], expected[np.lexsort(expected.T)])


def test_drift_shows_in_every_region_and_the_report_is_written(maps, tmp_path):
    config = QualityConfig(map_region_length=5.0, map_region_radius=8.0, map_stride=8)
    summary = run_map_quality(maps, "00", ["v1", "oracle"], config, tmp_path, progress=False)
    rows = pq.read_table(tmp_path / REGIONS_NAME).to_pylist()
    regions = region_bounds(open_map("v1", maps / "map/v1/sequences/00").poses, 5.0)
    assert len(rows) == 2 * len(regions)
    # one region measured again by hand: the brute-force selection, every 8th point
    first = next(r for r in rows if r["map"] == "oracle" and r["region"] == 1)
    oracle = open_map("oracle", maps / "map/oracle/sequences/00")
    inner, around = region_points(oracle, regions[1], 8.0, config.radius)
    direct = sharpness(around, config.params(), queries=inner[::8])
    assert first["mme"] == pytest.approx(direct.mme, rel=1e-12)
    by_map = {s["map"]: s for s in summary["summaries"]}
    assert by_map["v1"]["mpv_over_oracle"] > 2  # the written poses drift ~0.1 m over a window
    assert by_map["oracle"]["mpv_over_oracle"] == 1
    assert (tmp_path / REVISIT_NAME).stat().st_size > 10_000


def test_maps_of_unknown_names_are_refused(maps, tmp_path):
    with pytest.raises(QualityError, match="not a finished map"):
        run_map_quality(maps, "00", ["v3"], QualityConfig(), tmp_path, progress=False)


def test_the_cli_refuses_build_options_with_maps(maps):
    from click.testing import CliRunner

    from gtrefine.cli import main

    args = ["quality", str(maps), "--seq", "00", "--map", "v1", "--name", "v3"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 2 and "--map measures whole-sequence maps" in result.output
    result = CliRunner().invoke(main, ["quality", str(maps), "--seq", "00", "--map", "v1=/nowhere"])
    assert result.exit_code == 2 and "not a finished map" in result.output
