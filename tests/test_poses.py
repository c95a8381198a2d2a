from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from gtrefine.pipeline.build import build_sequence
from gtrefine.cli import main
from gtrefine.config import GtConfig, WindowConfig
from gtrefine.core.geometry import make_transform, rotation_angle_deg, rotation_from_rotvec, translation_norm
from gtrefine.datasets.semantickitti import Sequence, camera_to_lidar_poses, lidar_to_camera_poses, read_camera_poses, write_camera_poses
from gtrefine.errors import PoseError
from gtrefine.pipeline.poses import refine_poses
from gtrefine.core.icp import REASONS
from gtrefine.io.registration_log import REGISTRATION_LOG_SCHEMA

V3 = GtConfig(variant="v3", window=WindowConfig(half_window=4))


def _errors(poses: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per scan: translation (m) and rotation (deg) between its pose and the truth, both relative to scan 0."""
    errors = [np.linalg.inv(np.linalg.inv(truth[0]) @ t) @ np.linalg.inv(poses[0]) @ p for p, t in zip(poses, truth)]
    return np.array([translation_norm(e) for e in errors]), np.array([rotation_angle_deg(e) for e in errors])


OFFSETS = {
    4: make_transform(translation=[0.07, -0.07, 0.0]),  # 0.10 m
    7: make_transform(rotation_from_rotvec([0.0, 0.0, np.radians(0.4)])),
    9: make_transform(rotation_from_rotvec([np.radians(0.3), 0.0, 0.0]), [0.0, 0.03, 0.04]),
}


@pytest.fixture(scope="module")
def perturbed(tmp_path_factory):
    """A street with exact poses except scans 4, 7 and 9 (off by 0.10 m, 0.4 deg, 0.3 deg + 5 cm)."""
    from gtrefine.synth import SynthConfig, synthesize

    root = tmp_path_factory.mktemp("perturbed")
    path = synthesize(root, "00", frames=12, seed=3, config=SynthConfig(drift=0.0, azimuth_steps=1000))
    sequence = Sequence(root, "00")
    written = sequence.poses.copy()
    for index, offset in OFFSETS.items():
        written[index] = sequence.poses[index] @ offset
    write_camera_poses(path / "poses.txt", lidar_to_camera_poses(written, sequence.calib.Tr))
    return root, sequence.poses


@pytest.mark.parametrize("method", ["graph", "sequential"])
def test_refinement_recovers_known_pose_offsets(tmp_path, perturbed, method):
    root, truth = perturbed
    result = refine_poses(root, "00", tmp_path, V3, method=method, progress=False)
    before_t, before_r = _errors(Sequence(root, "00").poses, truth)
    assert before_t[4] > 0.09 and before_r[7] > 0.35 and before_r[9] > 0.25
    after_t, after_r = _errors(Sequence(root, "00", result.poses_path).poses, truth)
    assert after_t.max() < 0.01 and after_r.max() < 0.03, (after_t, after_r)
    log = pq.read_table(result.log_path).to_pydict()
    assert all(log["accepted"][i] or log["reason"][i] == "no_reference" for i in range(len(log["reason"])))


def test_graph_with_wide_gates_recovers_decimetres_and_a_degree(tmp_path, perturbed):
    """Offsets beyond the default Δ gate (0.25 m, 1 degree): the optimisation itself brings them back."""
    root, truth = perturbed
    sequence = Sequence(root, "00")
    written = truth.copy()
    written[5] = truth[5] @ make_transform(translation=[0.2, 0.15, 0.0])
    written[8] = truth[8] @ make_transform(rotation_from_rotvec([0.0, 0.0, np.radians(1.0)]))
    poses_file = tmp_path / "offset.txt"
    write_camera_poses(poses_file, lidar_to_camera_poses(written, sequence.calib.Tr))
    config = V3.replace(gates={'max_displacement': 0.6})
    result = refine_poses(root, "00", tmp_path, config, method="graph", poses_file=poses_file, progress=False)
    after_t, after_r = _errors(Sequence(root, "00", result.poses_path).poses, truth)
    assert after_t.max() < 0.01 and after_r.max() < 0.03, (after_t, after_r)


def test_refined_poses_round_trip_through_the_reader(tmp_path, drifting_root):
    result = refine_poses(drifting_root, "00", tmp_path, V3, progress=False)
    sequence = Sequence(drifting_root, "00", result.poses_path)
    assert len(sequence.poses) == len(sequence) == 16
    np.testing.assert_allclose(sequence.poses[0], Sequence(drifting_root, "00").poses[0], atol=1e-9)  # anchored at scan 0
    write_camera_poses(tmp_path / "again.txt", sequence.camera_poses)
    assert (tmp_path / "again.txt").read_bytes() == result.poses_path.read_bytes()
    np.testing.assert_allclose(
        camera_to_lidar_poses(read_camera_poses(tmp_path / "again.txt"), sequence.calib.Tr), sequence.poses, atol=1e-12
    )


def test_registration_log_has_the_documented_columns(tmp_path, drifting_root):
    result = refine_poses(drifting_root, "00", tmp_path, V3.replace(poses={'graph_neighbors': 3}), progress=False)
    log = pq.read_table(result.log_path)
    assert log.schema.equals(REGISTRATION_LOG_SCHEMA)
    assert log.column_names == [
        "sequence", "method", "source", "target", "target_scans", "source_points", "target_points", "fitness",
        "inlier_rmse", "translation", "rotation_deg", "displacement", "accepted", "reason",
        "residual_translation", "residual_rotation_deg", "transform", "correction",
    ]
    rows = log.to_pydict()
    pairs = list(zip(rows["source"], rows["target"]))
    assert pairs == [(i, j) for i in range(16) for j in range(i + 1, min(16, i + 4))]
    assert set(rows["reason"]) <= set(REASONS) and set(rows["method"]) == {"graph"}
    for correction, transform, row in zip(rows["correction"], rows["transform"], range(len(pairs))):
        source, target = pairs[row]
        poses = Sequence(drifting_root, "00").poses
        initial = np.linalg.inv(poses[target]) @ poses[source]
        np.testing.assert_allclose(np.reshape(correction, (4, 4)), np.linalg.inv(initial) @ np.reshape(transform, (4, 4)), atol=1e-9)
        assert rows["translation"][row] == pytest.approx(translation_norm(np.reshape(correction, (4, 4))))
    manifest = json.loads((result.folder / "poses_manifest.json").read_text())
    assert manifest["status"] == "complete" and manifest["method"] == "graph"
    assert manifest["registrations"]["total"] == len(pairs) and manifest["config"]["poses"]["graph_neighbors"] == 3


def test_workers_do_not_change_the_refined_poses(tmp_path, drifting_root):
    one = refine_poses(drifting_root, "00", tmp_path / "one", V3, workers=1, progress=False)
    two = refine_poses(drifting_root, "00", tmp_path / "two", V3, workers=2, progress=False)
    assert one.poses_path.read_bytes() == two.poses_path.read_bytes()


def test_v3_is_built_on_refined_poses_that_match_the_truth(tmp_path, drifting_root):
    v3 = build_sequence(drifting_root, "00", tmp_path, V3, progress=False)
    refined = tmp_path / "poses" / "00" / "poses_refined.txt"
    assert not (v3.folder / "icp_log.parquet").exists() and not (v3.folder / ".parts").exists()  # pose-only: no window ICP
    inputs = json.loads((v3.folder / "manifest.json").read_text())["inputs"]
    assert Path(inputs["poses_file"]) == refined.resolve() and inputs["pose_method"] == "graph"
    assert inputs["registration_log"] == str((tmp_path / "poses" / "00" / "registration_log.parquet").resolve())
    # The poses it was built on, read by hand (G = inv(Tr) P Tr), are the true ones to 1 cm and
    # 0.03 degrees: the drifting poses of the dataset are not.
    tr = Sequence(drifting_root, "00").calib.Tr

    def lidar_poses(path):
        rows = np.loadtxt(path).reshape(-1, 3, 4)
        return np.linalg.inv(tr) @ np.concatenate([rows, np.tile([[[0, 0, 0, 1.0]]], (len(rows), 1, 1))], axis=1) @ tr

    truth = lidar_poses(drifting_root / "sequences" / "00" / "poses_true.txt")
    used_t, used_r = _errors(lidar_poses(inputs["poses_file"]), truth)
    dataset_t, _ = _errors(lidar_poses(drifting_root / "sequences" / "00" / "poses.txt"), truth)
    assert used_t.max() < 0.01 and used_r.max() < 0.03 and dataset_t.max() > 0.05, (used_t, used_r, dataset_t)
    from gtrefine.report.score import score_builds

    rows = {row["name"]: row for row in score_builds(tmp_path, drifting_root, "00")}
    assert list(rows) == ["v3"] and rows["v3"]["frames"] == 16
    assert rows["v3"]["placement_error_before_m"] < 0.01  # the dataset's poses: over 0.02 m (test_score)
    # the GT lies on the true surfaces as closely as the oracle's does: within the 2 cm range noise
    assert rows["v3"]["accuracy_m2"] < 0.02**2 and rows["v3"]["ghost_share"] == 0.0
    # a second build reuses the refinement; other pose settings are refused, naming the key
    assert refine_poses(drifting_root, "00", tmp_path, V3, progress=False).reused
    with pytest.raises(PoseError, match="poses.voxel: 0.3 -> 0.4"):
        build_sequence(drifting_root, "00", tmp_path, V3.replace(poses={'voxel': 0.4}), name="other", progress=False)

    runner = CliRunner()
    result = runner.invoke(main, ["inspect", str(tmp_path), "--seq", "00", "--variant", "v3"])
    assert result.exit_code == 0, result.output
    assert "registration_log.parquet" in result.output and "accepted" in result.output
    result = runner.invoke(main, ["inspect", str(tmp_path), "--seq", "00", "--variant", "v3", "--frame", "3", "--json"])
    rows = json.loads(result.output)
    assert rows and all(3 in (row["source"], row["target"]) for row in rows)


def test_real_sample_poses_stay_put_and_every_registration_is_explained(tmp_path, mini_root):
    """The sample's poses agree with its scans to about 1 cm a frame; GICP's corrections (up to
    3.7 cm and 0.12 deg at scan 5, 1 cm a frame) stay within a few centimetres."""
    config = GtConfig(variant="v3")
    result = refine_poses(mini_root, "00", tmp_path, config, progress=False)
    assert result.max_change_m < 0.05 and result.max_change_deg < 0.2
    log = pq.read_table(result.log_path).to_pylist()
    assert len(log) == 15  # 6 scans, each with its next 5
    for row in log:
        if row["accepted"]:
            assert row["reason"] == "ok" and row["fitness"] > 0.5 and row["residual_translation"] < 0.02
        elif row["reason"] == "motion":
            assert row["translation"] > config.gates.max_translation or row["rotation_deg"] > config.gates.max_rotation_deg
        else:
            assert row["reason"] == "displacement" and row["displacement"] >= config.gates.max_displacement


def _without_poses(tmp_path, drifting_root):
    root = tmp_path / "recording"
    shutil.copytree(drifting_root / "sequences" / "00", root / "sequences" / "00", ignore=shutil.ignore_patterns("poses*.txt"))
    return root


def test_a_recording_without_poses_builds_with_kiss_icp(tmp_path, drifting_root):
    root = _without_poses(tmp_path, drifting_root)
    out = tmp_path / "out"
    runner = CliRunner()
    result = runner.invoke(main, ["poses", "--root", str(root), "--seq", "00", "--out", str(out), "--method", "graph", "--quiet"])
    assert result.exit_code == 2 and "poses.txt: not found" in result.output and "kiss-icp" in result.output
    result = runner.invoke(main, ["poses", "--root", str(root), "--seq", "00", "--out", str(out), "--method", "kiss-icp", "--quiet"])
    assert result.exit_code == 0, result.output
    config = tmp_path / "v3.toml"
    config.write_text('variant = "v3"\n[window]\nhalf_window = 4\n')
    result = runner.invoke(main, ["build", "--root", str(root), "--seq", "00", "--out", str(out), "--config", str(config), "--quiet"])
    assert result.exit_code == 0, result.output
    assert "16 frames built" in result.output
    manifest = json.loads((out / "v3" / "00" / "manifest.json").read_text())
    assert manifest["inputs"]["pose_method"] == "kiss-icp" and manifest["status"] == "complete"
    truth = Sequence(drifting_root, "00")
    true_poses = camera_to_lidar_poses(read_camera_poses(drifting_root / "sequences/00/poses_true.txt"), truth.calib.Tr)
    estimated = Sequence(root, "00", out / "poses" / "00" / "poses_refined.txt").poses
    error_t, error_r = _errors(estimated, true_poses)
    assert error_t.max() < 0.2 and error_r.max() < 1.0, (error_t, error_r)  # 15 m driven, from scratch
