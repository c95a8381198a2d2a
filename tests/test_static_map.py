"""gtrefine map against a transcription of LiDiff's map_from_scans.py on the real KITTI sample."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from conftest import without_poses

from gtrefine.cli import main
from gtrefine.errors import PoseError
from gtrefine.io.provenance import file_sha256
from gtrefine.io.static_map_files import read_map_region, read_static_map
from gtrefine.pipeline.options import RunOptions
from gtrefine.pipeline.static_map import MapConfig, StaticMapBuild


# --- LiDiff's lidiff/map_from_scans.py, transcribed (its MinkowskiEngine call on the CPU keeps the
# first point of each voxel, in order of first occurrence: coordinate_map_cpu.hpp insert_and_map).
def lidiff_parse_calibration(filename):
    calib = {}
    for line in open(filename):
        key, content = line.strip().split(":")
        values = [float(v) for v in content.strip().split()]
        pose = np.zeros((4, 4))
        pose[0, 0:4] = values[0:4]
        pose[1, 0:4] = values[4:8]
        pose[2, 0:4] = values[8:12]
        pose[3, 3] = 1.0
        calib[key] = pose
    return calib


def lidiff_load_poses(calib_fname, poses_fname):
    tr = lidiff_parse_calibration(calib_fname)["Tr"]
    tr_inv = np.linalg.inv(tr)
    poses = []
    for line in open(poses_fname):
        values = [float(v) for v in line.strip().split()]
        pose = np.zeros((4, 4))
        pose[0, 0:4] = values[0:4]
        pose[1, 0:4] = values[4:8]
        pose[2, 0:4] = values[8:12]
        pose[3, 3] = 1.0
        poses.append(np.matmul(tr_inv, np.matmul(pose, tr)))
    return poses


def me_cpu_sparse_quantize_index(coordinates: torch.Tensor) -> torch.Tensor:
    discrete = torch.floor(coordinates).int().numpy()
    _, first = np.unique(discrete, axis=0, return_index=True)
    return torch.from_numpy(np.sort(first))


def lidiff_map(seq_dir: Path, poses_file: Path, voxel_size: float = 0.1) -> np.ndarray:
    map_points = torch.empty((0, 3))
    poses = lidiff_load_poses(seq_dir / "calib.txt", poses_file)
    names = sorted(os.listdir(seq_dir / "velodyne"))
    for pose, pcd_path in zip(poses, names):
        pose = torch.from_numpy(pose).float()
        pcd_file = os.path.join(seq_dir, "velodyne", pcd_path)
        points = torch.from_numpy(np.fromfile(pcd_file, dtype=np.float32)).reshape(-1, 4)
        label_file = pcd_file.replace("velodyne", "labels").replace(".bin", ".label")
        l_set = np.fromfile(label_file, dtype=np.uint32).reshape((-1)) & 0xFFFF
        points = points[torch.from_numpy((l_set < 252) & (l_set > 1))]
        dist = torch.sqrt(torch.pow(points, 2).sum(-1))
        points = points[dist > 3.5]
        points[:, -1] = 1.0
        points = points @ pose.T
        map_points = torch.cat((map_points, points[:, :3]), axis=0)
        map_points = map_points[me_cpu_sparse_quantize_index(map_points / voxel_size)]
    return map_points.numpy()


# --- end of the transcription


def map_build(
    variant: str, root: Path, out: Path, config: MapConfig = MapConfig()
) -> StaticMapBuild:
    return StaticMapBuild(variant, RunOptions(root=root, seq="00", out=out, progress=False), config)


def write_labels(root: Path, seed: int = 0) -> None:
    """Synthetic labels, instance ids in the upper 16 bits: unlabeled, outlier, static, moving."""
    rng = np.random.default_rng(seed)
    classes = np.array([0, 1, 10, 40, 44, 48, 50, 70, 80, 252, 253, 254, 255, 256, 257, 258, 259])
    velodyne = root / "sequences" / "00" / "velodyne"
    (velodyne.parent / "labels").mkdir()
    for scan in sorted(velodyne.iterdir()):
        count = scan.stat().st_size // 16
        semantic = rng.choice(classes, size=count).astype(np.uint32)
        instance = rng.integers(0, 50, size=count).astype(np.uint32) << 16
        (semantic | instance).tofile(velodyne.parent / "labels" / f"{scan.stem}.label")


@pytest.fixture
def labelled(mini_copy: Path) -> Path:
    write_labels(mini_copy)
    return mini_copy


def test_v1_map_equals_lidiffs_point_for_point(labelled, tmp_path):
    # Small tiles forgotten after one idle scan: the map is assembled across evictions and reloads.
    config = MapConfig(tile_size=5.0, idle_scans=1)
    build = map_build("v1", labelled, tmp_path / "out", config)
    summary = build.run()
    ours = read_static_map(summary.folder)
    seq_dir = labelled / "sequences" / "00"
    theirs = lidiff_map(seq_dir, seq_dir / "poses.txt")
    assert build.reloads > 0
    assert ours.dtype == np.float32 and ours.shape == theirs.shape
    assert np.array_equal(ours, theirs)
    assert (summary.folder / "poses.txt").read_bytes() == (seq_dir / "poses.txt").read_bytes()
    assert (summary.folder / "calib.txt").read_bytes() == (seq_dir / "calib.txt").read_bytes()


def test_tiles_hold_the_map_and_a_region_reads_alone(labelled, tmp_path):
    summary = map_build("v1", labelled, tmp_path / "out", MapConfig(tile_size=10.0)).run()
    whole = np.asarray(read_static_map(summary.folder))
    region = read_map_region(summary.folder, (-12.0, 7.5), (-3.0, 20.0))
    inside = (
        (whole[:, 0] >= -12.0) & (whole[:, 0] < 7.5) & (whole[:, 1] >= -3.0) & (whole[:, 1] < 20.0)
    )
    assert 0 < len(region) < len(whole)
    assert np.array_equal(np.unique(region, axis=0), np.unique(whole[inside], axis=0))
    everything = read_map_region(summary.folder, (-1e4, 1e4), (-1e4, 1e4))
    assert np.array_equal(np.unique(everything, axis=0), np.unique(whole, axis=0))


def fake_refinement(out: Path, seq_dir: Path) -> Path:
    """A finished ``gtrefine poses`` folder whose poses move every scan by a known 0.37 m in x."""
    folder = out / "poses" / "00"
    folder.mkdir(parents=True)
    lines = []
    for line in (seq_dir / "poses.txt").read_text().splitlines():
        values = [float(v) for v in line.split()]
        values[3] += 0.37
        lines.append(" ".join(f"{v:.9e}" for v in values))
    path = folder / "poses_refined.txt"
    path.write_text("\n".join(lines) + "\n")
    manifest = {
        "status": "complete",
        "method": "graph",
        "outputs": {"poses_sha256": file_sha256(path)},
    }
    (folder / "poses_manifest.json").write_text(json.dumps(manifest))
    return path


def test_v3_map_is_placed_by_the_refined_poses(labelled, tmp_path):
    out = tmp_path / "out"
    seq_dir = labelled / "sequences" / "00"
    refined = fake_refinement(out, seq_dir)
    summary = map_build("v3", labelled, out).run()
    assert np.array_equal(read_static_map(summary.folder), lidiff_map(seq_dir, refined))
    assert (summary.folder / "poses.txt").read_bytes() == refined.read_bytes()


def test_v3_without_a_finished_refinement_is_refused(labelled, tmp_path):
    with pytest.raises(PoseError, match="gtrefine poses"):
        map_build("v3", labelled, tmp_path / "out").run()
    refined = fake_refinement(tmp_path / "out", labelled / "sequences" / "00")
    refined.write_text(refined.read_text().replace("e+00", "e+01", 1))
    with pytest.raises(PoseError, match="changed"):
        map_build("v3", labelled, tmp_path / "out").run()


def test_without_labels_every_point_stays_and_the_manifest_says_so(mini_copy, tmp_path):
    summary = map_build("v1", mini_copy, tmp_path / "out").run()
    manifest = json.loads((summary.folder / "map_manifest.json").read_text())
    assert not summary.labels and manifest["moving_objects"].startswith("kept")
    seq_dir = mini_copy / "sequences" / "00"
    (seq_dir / "labels").mkdir()
    for scan in sorted(
        (seq_dir / "velodyne").iterdir()
    ):  # LiDiff needs labels: give it all-static ones
        np.full(scan.stat().st_size // 16, 40, dtype=np.uint32).tofile(
            seq_dir / "labels" / f"{scan.stem}.label"
        )
    assert np.array_equal(
        read_static_map(summary.folder), lidiff_map(seq_dir, seq_dir / "poses.txt")
    )


def test_a_finished_map_is_reused_and_a_damaged_one_rebuilt(labelled, tmp_path):
    first = map_build("v1", labelled, tmp_path / "out").run()
    again = map_build("v1", labelled, tmp_path / "out").run()
    assert again.reused and again.points == first.points
    path = first.folder / "map_clean.npy"
    data = path.read_bytes()
    path.write_bytes(data[:-12])
    rebuilt = map_build("v1", labelled, tmp_path / "out").run()
    assert not rebuilt.reused and path.read_bytes() == data
    shutil.rmtree(tmp_path / "out")


@pytest.mark.slow
def test_cli_v3_map_after_gtrefine_poses_equals_lidiffs_on_the_refined_poses(labelled, tmp_path):
    from click.testing import CliRunner

    from gtrefine.cli import main

    out = tmp_path / "out"
    common = ["--root", str(labelled), "--seq", "0", "--out", str(out), "--quiet"]
    refined = CliRunner().invoke(main, ["poses", *common])
    assert refined.exit_code == 0, refined.output
    mapped = CliRunner().invoke(main, ["map", "--variant", "v3", *common])
    assert mapped.exit_code == 0, mapped.output
    folder = out / "map" / "v3" / "sequences" / "00"
    poses = out / "poses" / "00" / "poses_refined.txt"
    seq_dir = labelled / "sequences" / "00"
    assert np.array_equal(read_static_map(folder), lidiff_map(seq_dir, poses))
    assert (folder / "poses.txt").read_bytes() == poses.read_bytes()
    assert (folder / "poses.txt").read_bytes() != (seq_dir / "poses.txt").read_bytes()


def test_v3_map_refuses_poses_the_smear_check_flagged(drifting_root, tmp_path, stalled_odometry):
    """Stalled estimated poses: gtrefine map --variant v3 stops as the build does, unless
    accepted."""
    root, out = without_poses(tmp_path, drifting_root), tmp_path / "out"
    runner = CliRunner()
    assert (
        runner.invoke(
            main, ["poses", "--root", str(root), "--seq", "00", "--out", str(out), "--quiet"]
        ).exit_code
        == 0
    )
    command = [
        "map",
        "--root",
        str(root),
        "--seq",
        "00",
        "--variant",
        "v3",
        "--out",
        str(out),
        "--quiet",
    ]
    refused = runner.invoke(main, command)
    assert refused.exit_code == 1 and "smear check failed" in refused.stderr
    assert not (out / "map").exists()
    assert runner.invoke(main, [*command, "--accept-smeared-poses"]).exit_code == 0
