"""--protocol lidiff against LiDiff's eval_path.py (transcribed, with open3d) on real scans."""

from __future__ import annotations

import json

import numpy as np
import open3d as o3d
import pyarrow as pa
import pytest
from click.testing import CliRunner

from cdmodels.cli import main as cdmodels_main
from cdmodels.evaluation.clouds import write_ply
from cdmodels.evaluation.lidiff_protocol import (
    SequenceMap,
    frame_scores,
    reference_cloud,
    summarize_lidiff,
    viewpoint_mask,
    within_range,
)
from gtrefine.pipeline.options import RunOptions
from gtrefine.pipeline.static_map import StaticMapBuild


# --- LiDiff's lidiff/utils/eval_path.py, transcribed
def lidiff_scan(pcd_file, max_range=50.0):
    points = np.fromfile(pcd_file, dtype=np.float32).reshape(-1, 4)
    dist = np.sqrt(np.sum(points[:, :3] ** 2, axis=-1))
    return points[dist < max_range, :3]


def lidiff_get_ground_truth(pose, cur_scan, seq_map, max_range=50.0):
    trans = pose[:-1, -1]
    dist_gt = np.sum((seq_map - trans) ** 2, axis=-1) ** 0.5
    scan_gt = seq_map[dist_gt < max_range]
    scan_gt = np.concatenate((scan_gt, np.ones((len(scan_gt), 1))), axis=-1)
    scan_gt = (scan_gt @ np.linalg.inv(pose).T)[:, :3]
    scan_gt = scan_gt[(scan_gt[:, 2] > -4.0) & (scan_gt[:, 2] < 4.4)]
    pcd_gt = o3d.geometry.PointCloud()
    pcd_gt.points = o3d.utility.Vector3dVector(scan_gt)
    cur_pcd = o3d.geometry.PointCloud()
    cur_pcd.points = o3d.utility.Vector3dVector(cur_scan)
    viewpoint_grid = o3d.geometry.VoxelGrid.create_from_point_cloud(cur_pcd, voxel_size=10.0)
    in_viewpoint = viewpoint_grid.check_if_included(pcd_gt.points)
    points_gt = np.array(pcd_gt.points)
    return points_gt[in_viewpoint]


# --- end of the transcription


@pytest.fixture(scope="module")
def sequence_map(mini_root, tmp_path_factory) -> SequenceMap:
    out = tmp_path_factory.mktemp("map")
    summary = StaticMapBuild(
        "v1", RunOptions(root=mini_root, seq="00", out=out, progress=False)
    ).run()
    return SequenceMap.open(summary.folder, mini_root / "sequences" / "00" / "velodyne")


@pytest.mark.parametrize("frame", [0, 3, 5])
def test_reference_equals_lidiffs_on_a_real_scan(sequence_map, frame):
    scan_file = sequence_map.scans / f"{frame:06d}.bin"
    scan_points, ours = sequence_map.frame(frame)
    theirs = lidiff_get_ground_truth(
        sequence_map.poses[frame], lidiff_scan(scan_file), np.asarray(sequence_map.points)
    )
    assert np.array_equal(scan_points, lidiff_scan(scan_file))
    assert ours.shape == theirs.shape and np.array_equal(ours, theirs)
    # the crops and the mask each remove something here, so each is exercised
    local = reference_cloud(sequence_map.points, sequence_map.poses[frame], np.zeros((0, 3)))
    assert len(local) == 0 and 1000 < len(ours) < len(sequence_map.points)


def test_viewpoint_mask_equals_open3ds_voxel_grid(sequence_map):
    scan = within_range(
        np.fromfile(sequence_map.scans / "000002.bin", dtype=np.float32).reshape(-1, 4)
    )
    rng = np.random.default_rng(0)
    origin = scan.min(axis=0) - 5.0
    edges = origin + 10.0 * rng.integers(-2, 12, size=(2000, 3))  # exactly on voxel faces
    query = np.concatenate([rng.uniform(-70, 70, size=(20000, 3)), edges])
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scan.astype(np.float64)))
    grid = o3d.geometry.VoxelGrid.create_from_point_cloud(cloud, voxel_size=10.0)
    expected = np.array(grid.check_if_included(o3d.utility.Vector3dVector(query)))
    mask = viewpoint_mask(query, scan)
    assert 0 < mask.sum() < len(mask)
    assert np.array_equal(mask, expected)


def test_linear_chamfer_by_hand():
    pred = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    ref = np.array([[0.0, 0.0, 0.0], [0.0, 4.0, 0.0]])
    scores = frame_scores(pred, ref)
    # ref -> pred: 0 and 4 (to the origin; 5 to (3, 0, 0)); pred -> ref: 0 and 3
    assert scores["linear_cd_ref_to_pred"] == pytest.approx(2.0)
    assert scores["linear_cd_pred_to_ref"] == pytest.approx(1.5)
    assert scores["linear_cd"] == pytest.approx(1.75)
    # one point of each lies at 0 m (< 0.05 m): precision = recall = 1/2 at every threshold
    assert scores["fscore"] == pytest.approx(0.5)


def test_iou_sums_lidiffs_counts_over_frames():
    # frame 1: pred and ref share a 0.5 m voxel, ref has one more; frame 2: pred has three, ref one
    frame_1 = frame_scores(
        np.array([[0.1, 0.1, 0.1]]), np.array([[0.2, 0.2, 0.2], [5.1, 0.1, 0.1]])
    )
    frame_2 = frame_scores(
        np.array([[0.1, 0.1, 0.1], [2.1, 0.1, 0.1], [4.1, 0.1, 0.1]]), np.array([[0.3, 0.3, 0.3]])
    )
    table = pa.Table.from_pylist([frame_1, frame_2])
    iou = summarize_lidiff(table)["iou"]
    assert iou["0.5"] == pytest.approx(
        2 / 5
    )  # tp 1 + 1, fn 1 + 0, fp 0 + 2; per-frame mean would be 0.42
    assert (frame_1["iou_0.5_tp"], frame_1["iou_0.5_fn"], frame_1["iou_0.5_fp"]) == (1, 1, 0)


def test_cli_scores_predictions_against_the_map(sequence_map, tmp_path):
    preds = tmp_path / "preds"
    for frame in (1, 4):
        scan_points, _ = sequence_map.frame(frame)
        write_ply(preds / f"{frame:06d}.ply", scan_points)
    result = CliRunner().invoke(
        cdmodels_main,
        [
            "evaluate",
            "--protocol",
            "lidiff",
            "--pred",
            str(preds),
            "--map",
            str(sequence_map.folder),
            "--scans",
            str(sequence_map.scans),
            "--json",
            "-",
        ],
    )
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["protocol"] == "lidiff" and summary["frames"] == 2
    assert 0 < summary["linear_cd"]["mean"] < 1.0
    table = CliRunner().invoke(
        cdmodels_main,
        [
            "evaluate",
            "--protocol",
            "lidiff",
            "--pred",
            str(preds),
            "--map",
            str(sequence_map.folder),
            "--scans",
            str(sequence_map.scans),
            "--train-split",
            "none (the input scan)",
        ],
    )
    assert "quoted, seq 08" in table.output and "LiDiff | 0.434" in table.output
    assert "Trained on: none (the input scan)" in table.output


def test_cli_refuses_lidiff_without_a_map(tmp_path):
    write_ply(tmp_path / "000000.ply", np.zeros((3, 3)))
    result = CliRunner().invoke(
        cdmodels_main, ["evaluate", "--protocol", "lidiff", "--pred", str(tmp_path)]
    )
    assert result.exit_code == 2 and "--map" in result.output


def test_eval_teacher_scores_its_clouds_on_the_protocol(teacher_runs, tmp_path):
    kitti = teacher_runs / "kitti" / "sequences" / "08"
    scans = [
        np.fromfile(p, dtype=np.float32).reshape(-1, 4)[:, :3]
        for p in sorted((kitti / "velodyne").iterdir())
    ]
    folder = (
        tmp_path / "map"
    )  # LiDiff's layout: the sequence stands still, its map is its two scans
    folder.mkdir()
    np.save(folder / "map_clean.npy", np.concatenate(scans))
    (folder / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" * len(scans))
    (folder / "calib.txt").write_bytes((kitti / "calib.txt").read_bytes())
    json_path = tmp_path / "result.json"
    result = CliRunner().invoke(
        cdmodels_main,
        [
            "eval-teacher",
            "--ckpt",
            str(teacher_runs / "runs" / "v2" / "checkpoints" / "last.pt"),
            "--data",
            str(teacher_runs / "gt"),
            "--root",
            str(teacher_runs / "kitti"),
            "--gt",
            "v1",
            "--seq",
            "08",
            "--scaffold",
            "scan",
            "--frames",
            "2",
            "--device",
            "cpu",
            "--protocol",
            "lidiff",
            "--map",
            str(folder),
            "--json",
            str(json_path),
        ],
    )
    assert result.exit_code == 0, result.output
    assert "Protocol: LiDiff" in result.output and "quoted, seq 08" in result.output
    assert "Trained on: v2 of sequences" in result.output
    saved = json.loads(json_path.read_text())
    assert saved["protocol"] == "lidiff" and saved["frames"] == [0, 1]
    for name in ("completion", "noised_scaffold", "scaffold"):
        assert 0 < saved["metrics"][name]["linear_cd"]["mean"] < 5.0
