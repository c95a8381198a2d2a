"""Trajectory errors (gtrefine.core.trajectory) against hand computations and evo's own numbers."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gtrefine.core.trajectory import ate, kitti_error, path_distances, rpe


def _poses(positions: np.ndarray, yaws: np.ndarray | None = None) -> np.ndarray:
    poses = np.tile(np.eye(4), (len(positions), 1, 1))
    poses[:, :3, 3] = positions
    if yaws is not None:
        poses[:, :3, :3] = Rotation.from_euler("z", np.asarray(yaws)[:, None]).as_matrix()
    return poses


def _straight(count: int, step: float = 1.0) -> np.ndarray:
    return _poses(np.stack([np.arange(count) * step, np.zeros(count), np.zeros(count)], axis=1))


def test_ate_removes_a_rigid_motion_and_measures_the_rest():
    t = np.repeat(np.arange(200) * 1.0, 2)  # every place twice (the car standing for a frame)
    truth = _poses(np.stack([t, 5 * np.sin(t / 30), np.zeros_like(t)], axis=1))
    noisy = truth.copy()
    noisy[:, 2, 3] += np.tile([0.05, -0.05], 200)  # zero mean, uncorrelated with the track
    motion = np.eye(4)
    motion[:3, :3] = Rotation.from_euler("zyx", [30, 5, -3], degrees=True).as_matrix()
    motion[:3, 3] = [12.0, -4.0, 2.5]
    stats, per_pose, aligned = ate(truth, motion @ noisy)
    # by hand: the best rigid alignment undoes the motion, leaving the 5 cm offsets
    assert aligned
    assert stats.rmse == pytest.approx(0.05, abs=1e-9)
    assert stats.max == pytest.approx(0.05, abs=1e-9)
    assert np.allclose(per_pose, 0.05, atol=1e-9)


def test_ate_on_a_straight_line_aligns_the_first_poses():
    truth = _straight(100)  # no rigid alignment is defined: rotation about the line is free
    estimate = truth.copy()
    estimate[:, 1, 3] += 0.01 * np.arange(100)  # drifting sideways 1 cm a frame
    stats, per_pose, aligned = ate(truth, estimate)
    assert not aligned
    assert np.allclose(per_pose, 0.01 * np.arange(100), atol=1e-12)


def test_rpe_over_frames_by_hand():
    truth = _straight(50)
    yaws = np.radians(0.1) * np.arange(50)  # each frame turns 0.1 degrees more than the truth
    estimate = _poses(truth[:, :3, 3] * 1.02, yaws)  # and travels 2 % too far
    translation, rotation = rpe(truth, estimate, 5)
    # pair (i, i + 5): the estimate's relative motion is 5.1 m turned by 0.1 i degrees in its own
    # frame, then ... its translation error is the distance between inv(Q_rel) P_rel's origin and 0:
    # inv(R_i)(5.1 x) against 5 x, i.e. |5.1 (cos a, -sin a) - (5, 0)| with a = 0.1 i degrees
    angles = np.radians(0.1) * np.arange(0, 45, 5)
    expected = np.hypot(5.1 * np.cos(angles) - 5.0, 5.1 * np.sin(angles))
    assert translation.count == len(angles)
    assert translation.mean == pytest.approx(expected.mean(), rel=1e-9)
    assert translation.max == pytest.approx(expected.max(), rel=1e-9)
    assert rotation.mean == pytest.approx(0.5, rel=1e-9)


def test_rpe_rotation_agrees_with_evos_own_per_pair_angles():
    from evo.core import metrics
    from evo.core.trajectory import PosePath3D
    from evo.core.units import Unit

    rng = np.random.default_rng(1)
    truth = _poses(np.cumsum(rng.normal(0, 1, (80, 3)), axis=0), rng.normal(0, 0.3, 80))
    estimate = _poses(truth[:, :3, 3], rng.normal(0, 0.3, 80))
    _, rotation = rpe(truth, estimate, 3)
    metric = metrics.RPE(metrics.PoseRelation.rotation_angle_deg, 3, Unit.frames)
    metric.process_data((PosePath3D(poses_se3=list(truth)), PosePath3D(poses_se3=list(estimate))))
    assert rotation.count == len(metric.error)
    assert rotation.rmse == pytest.approx(np.sqrt(np.mean(metric.error**2)), rel=1e-9)
    assert rotation.max == pytest.approx(metric.error.max(), rel=1e-9)


def test_kitti_error_by_hand_on_a_scaled_straight_track():
    truth = _straight(1000)  # 999 m at 1 m a frame
    estimate = _poses(truth[:, :3, 3] * 1.01)
    result = kitti_error(truth, estimate)
    # a segment of nominal length L starts every 10th frame and ends at the first frame more than
    # L metres on: L + 1 m of truth, 1.01 (L + 1) of estimate; error 0.01 (L + 1) / L
    expected = []
    for first in range(0, 1000, 10):
        for length in range(100, 900, 100):
            if first + length + 1 < 1000:
                expected.append(0.01 * (length + 1) / length)
    assert result.segments == len(expected)
    assert result.translation_pct == pytest.approx(100 * np.mean(expected), rel=1e-9)
    assert result.rotation_deg_per_100m == pytest.approx(0.0, abs=1e-9)


def test_kitti_rotation_error_by_hand():
    truth = _straight(300)
    estimate = _poses(truth[:, :3, 3], np.radians(0.01) * np.arange(300))
    result = kitti_error(truth, estimate)
    # segments of 100 m (101 frames) and 200 m (201 frames); the heading error over a segment is
    # 0.01 degrees a frame times its frames minus one: 101 and 201 frames apart
    expected = []
    for first in range(0, 300, 10):
        for length in (100, 200):
            if first + length + 1 < 300:
                expected.append(0.01 * (length + 1) / length * 100)
    assert result.lengths_m == (100.0, 200.0)
    assert result.rotation_deg_per_100m == pytest.approx(np.mean(expected), rel=1e-6)


def test_kitti_error_agrees_with_evo_on_a_winding_drifting_track():
    from evo.core import metrics
    from evo.core.trajectory import PosePath3D
    from evo.core.units import Unit

    rng = np.random.default_rng(0)
    count = 700
    yaws = np.cumsum(rng.normal(0, 0.01, count))
    steps = np.stack([np.cos(yaws), np.sin(yaws), rng.normal(0, 0.01, count)], axis=1) * 1.3
    truth = _poses(np.cumsum(steps, axis=0), yaws)
    drift = np.cumsum(rng.normal(0, 0.002, (count, 3)), axis=0)
    estimate = _poses(truth[:, :3, 3] + drift, yaws + np.cumsum(rng.normal(0, 1e-4, count)))
    result = kitti_error(truth, estimate, lengths=(100.0,))
    # evo's RPE over the same (start, end) pairs: its translation error over the nominal length
    distances = path_distances(truth)
    pairs = [
        (first, int(np.argmax(distances > distances[first] + 100.0)))
        for first in range(0, count, 10)
        if distances[-1] > distances[first] + 100.0
    ]
    ref, est = PosePath3D(poses_se3=list(truth)), PosePath3D(poses_se3=list(estimate))
    errors = []
    for first, last in pairs:
        metric = metrics.RPE(metrics.PoseRelation.translation_part, last - first, Unit.frames)
        sub = (
            PosePath3D(poses_se3=ref.poses_se3[first : last + 1]),
            PosePath3D(poses_se3=est.poses_se3[first : last + 1]),
        )
        metric.process_data(sub)
        errors.append(metric.error[0] / 100.0)
    assert result.segments == len(pairs)
    assert result.translation_pct == pytest.approx(100 * np.mean(errors), rel=1e-9)


def test_short_tracks_have_no_kitti_error_and_no_long_rpe():
    truth = _straight(50)
    assert kitti_error(truth, truth) is None
    translation, _ = rpe(truth, truth, 60)
    assert translation.count == 0


def test_mismatched_poses_are_refused():
    with pytest.raises(ValueError, match="shapes"):
        ate(_straight(10), _straight(11))


def _kabsch_ate(reference: np.ndarray, estimate: np.ndarray) -> float:
    """RMSE of the positions after the least-squares rigid fit, by SVD (Kabsch), in numpy."""
    a, b = estimate[:, :3, 3], reference[:, :3, 3]
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    u, _, vt = np.linalg.svd((b - cb).T @ (a - ca))
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    rotation = u @ d @ vt
    aligned = (a - ca) @ rotation.T + cb
    return float(np.sqrt(np.mean(np.sum((aligned - b) ** 2, axis=1))))


def test_a_refinement_writes_its_figures_against_the_truth(tmp_path, drifting_root):
    import json

    from gtrefine.config import GtConfig
    from gtrefine.datasets.semantickitti import Sequence
    from gtrefine.pipeline.poses import refine_poses

    result = refine_poses(drifting_root, "00", tmp_path, GtConfig(variant="v3"), progress=False)
    report = json.loads((result.folder / "trajectory_errors.json").read_text())
    assert (result.folder / "trajectory.png").stat().st_size > 10_000
    assert report["reference"] == "truth" and result.trajectory["rows"] == report["rows"]
    folder = drifting_root / "sequences" / "00"
    truth = Sequence(drifting_root, "00", folder / "poses_true.txt").poses
    rows = {row["poses"]: row for row in report["rows"]}
    for name, poses in (
        ("dataset", Sequence(drifting_root, "00").poses),
        ("refined", Sequence(drifting_root, "00", result.poses_path).poses),
    ):
        assert rows[name]["ate_m"]["rmse"] == pytest.approx(_kabsch_ate(truth, poses), rel=1e-6)
    assert rows["refined"]["ate_m"]["rmse"] < 0.2 * rows["dataset"]["ate_m"]["rmse"]
    assert rows["refined"]["kitti"] is None  # 15 m: no 100 m segment


def test_trajectory_cli_names_bad_poses_files(tmp_path, drifting_root):
    from click.testing import CliRunner

    from gtrefine.cli import main

    short = tmp_path / "short.txt"
    lines = (drifting_root / "sequences/00/poses.txt").read_text().splitlines()
    short.write_text("\n".join(lines[:5]) + "\n")
    base = ["trajectory", "--root", str(drifting_root), "--seq", "00", "--out", str(tmp_path)]
    result = CliRunner().invoke(main, [*base, "--poses", f"mine={short}"])
    assert result.exit_code == 2 and "5 poses but sequence 00 has 16 scans" in result.output
    result = CliRunner().invoke(main, [*base, "--poses", "dataset=x.txt"])
    assert result.exit_code == 2 and "is taken" in result.output
    truth = drifting_root / "sequences/00/poses_true.txt"
    result = CliRunner().invoke(main, [*base, "--poses", f"truth_copy={truth}"])
    assert result.exit_code == 0, result.output
    assert "truth_copy" in result.output and (tmp_path / "trajectory.png").is_file()


def test_without_truth_the_figures_are_against_the_dataset_poses(tmp_path, mini_root):
    from gtrefine.config import GtConfig
    from gtrefine.datasets.semantickitti import Sequence
    from gtrefine.pipeline.poses import refine_poses

    result = refine_poses(mini_root, "00", tmp_path, GtConfig(variant="v3"), progress=False)
    report = result.trajectory
    assert report["reference"] == "dataset"
    assert [row["poses"] for row in report["rows"]] == ["refined"]
    dataset = Sequence(mini_root, "00").poses
    refined = Sequence(mini_root, "00", result.poses_path).poses
    ate_m = report["rows"][0]["ate_m"]["rmse"]
    assert ate_m == pytest.approx(_kabsch_ate(dataset, refined), rel=1e-6)
