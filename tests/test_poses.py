from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner
from conftest import without_poses

from gtrefine.cli import main
from gtrefine.config import GtConfig, WindowConfig
from gtrefine.core.geometry import (
    make_transform,
    rotation_angle_deg,
    rotation_from_rotvec,
    translation_norm,
)
from gtrefine.core.icp import REASONS
from gtrefine.datasets.semantickitti import (
    Sequence,
    camera_to_lidar_poses,
    lidar_to_camera_poses,
    read_camera_poses,
    write_camera_poses,
)
from gtrefine.errors import OptionError, PoseError, SmearedPosesError
from gtrefine.io.registration_log import REGISTRATION_LOG_SCHEMA
from gtrefine.pipeline.build import build_sequence
from gtrefine.pipeline.poses import refine_poses

V3 = GtConfig(variant="v3", window=WindowConfig(half_window=4))


def _errors(poses: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per scan: translation (m) and rotation (deg) between its pose and the truth, both relative to
    scan 0."""
    errors = [
        np.linalg.inv(np.linalg.inv(truth[0]) @ t) @ np.linalg.inv(poses[0]) @ p
        for p, t in zip(poses, truth)
    ]
    return np.array([translation_norm(e) for e in errors]), np.array(
        [rotation_angle_deg(e) for e in errors]
    )


OFFSETS = {
    4: make_transform(translation=[0.07, -0.07, 0.0]),  # 0.10 m
    7: make_transform(rotation_from_rotvec([0.0, 0.0, np.radians(0.4)])),
    9: make_transform(rotation_from_rotvec([np.radians(0.3), 0.0, 0.0]), [0.0, 0.03, 0.04]),
}


@pytest.fixture(scope="module")
def perturbed(tmp_path_factory):
    """A street with exact poses except scans 4, 7 and 9 (off by 0.10 m, 0.4 deg, 0.3 deg + 5
    cm)."""
    from gtrefine.synth import SynthConfig, synthesize

    root = tmp_path_factory.mktemp("perturbed")
    path = synthesize(
        root, "00", frames=12, seed=3, config=SynthConfig(drift=0.0, azimuth_steps=1000)
    )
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
    assert all(
        log["accepted"][i] or log["reason"][i] == "no_reference" for i in range(len(log["reason"]))
    )


def test_graph_with_wide_gates_recovers_decimetres_and_a_degree(tmp_path, perturbed):
    """Offsets beyond the default Δ gate (0.25 m, 1 degree): the optimisation itself brings them
    back."""
    root, truth = perturbed
    sequence = Sequence(root, "00")
    written = truth.copy()
    written[5] = truth[5] @ make_transform(translation=[0.2, 0.15, 0.0])
    written[8] = truth[8] @ make_transform(rotation_from_rotvec([0.0, 0.0, np.radians(1.0)]))
    poses_file = tmp_path / "offset.txt"
    write_camera_poses(poses_file, lidar_to_camera_poses(written, sequence.calib.Tr))
    config = V3.replace(gates={"max_displacement": 0.6})
    result = refine_poses(
        root, "00", tmp_path, config, method="graph", poses_file=poses_file, progress=False
    )
    after_t, after_r = _errors(Sequence(root, "00", result.poses_path).poses, truth)
    assert after_t.max() < 0.01 and after_r.max() < 0.03, (after_t, after_r)


def test_refined_poses_round_trip_through_the_reader(tmp_path, drifting_root):
    result = refine_poses(drifting_root, "00", tmp_path, V3, progress=False)
    sequence = Sequence(drifting_root, "00", result.poses_path)
    assert len(sequence.poses) == len(sequence) == 16
    np.testing.assert_allclose(
        sequence.poses[0], Sequence(drifting_root, "00").poses[0], atol=1e-9
    )  # anchored at scan 0
    write_camera_poses(tmp_path / "again.txt", sequence.camera_poses)
    assert (tmp_path / "again.txt").read_bytes() == result.poses_path.read_bytes()
    np.testing.assert_allclose(
        camera_to_lidar_poses(read_camera_poses(tmp_path / "again.txt"), sequence.calib.Tr),
        sequence.poses,
        atol=1e-12,
    )


def test_registration_log_has_the_documented_columns(tmp_path, drifting_root):
    result = refine_poses(
        drifting_root, "00", tmp_path, V3.replace(poses={"graph_neighbors": 3}), progress=False
    )
    log = pq.read_table(result.log_path)
    assert log.schema.equals(REGISTRATION_LOG_SCHEMA)
    assert log.column_names == [
        "sequence",
        "method",
        "source",
        "target",
        "target_scans",
        "source_points",
        "target_points",
        "fitness",
        "inlier_rmse",
        "translation",
        "rotation_deg",
        "displacement",
        "accepted",
        "reason",
        "error",
        "residual_translation",
        "residual_rotation_deg",
        "transform",
        "correction",
    ]
    rows = log.to_pydict()
    pairs = list(zip(rows["source"], rows["target"]))
    assert pairs == [(i, j) for i in range(16) for j in range(i + 1, min(16, i + 4))]
    assert (
        set(rows["reason"]) <= set(REASONS)
        and set(rows["method"]) == {"graph"}
        and set(rows["error"]) == {""}
    )
    for correction, transform, row in zip(rows["correction"], rows["transform"], range(len(pairs))):
        source, target = pairs[row]
        poses = Sequence(drifting_root, "00").poses
        initial = np.linalg.inv(poses[target]) @ poses[source]
        np.testing.assert_allclose(
            np.reshape(correction, (4, 4)),
            np.linalg.inv(initial) @ np.reshape(transform, (4, 4)),
            atol=1e-9,
        )
        assert rows["translation"][row] == pytest.approx(
            translation_norm(np.reshape(correction, (4, 4)))
        )
    manifest = json.loads((result.folder / "poses_manifest.json").read_text())
    assert manifest["status"] == "complete" and manifest["method"] == "graph"
    assert (
        manifest["registrations"]["total"] == len(pairs)
        and manifest["config"]["poses"]["graph_neighbors"] == 3
    )


def test_workers_do_not_change_the_refined_poses(tmp_path, drifting_root):
    one = refine_poses(drifting_root, "00", tmp_path / "one", V3, workers=1, progress=False)
    two = refine_poses(drifting_root, "00", tmp_path / "two", V3, workers=2, progress=False)
    assert one.poses_path.read_bytes() == two.poses_path.read_bytes()


def test_v3_is_built_on_refined_poses_that_match_the_truth(tmp_path, drifting_root):
    v3 = build_sequence(drifting_root, "00", tmp_path, V3, progress=False)
    refined = tmp_path / "poses" / "00" / "poses_refined.txt"
    assert (
        not (v3.folder / "icp_log.parquet").exists() and not (v3.folder / ".parts").exists()
    )  # pose-only: no window ICP
    inputs = json.loads((v3.folder / "manifest.json").read_text())["inputs"]
    # paths inside the output root are recorded relative to it (a moved root reads its own files)
    assert tmp_path / inputs["poses_file"] == refined and inputs["pose_method"] == "graph"
    assert inputs["registration_log"] == "poses/00/registration_log.parquet"
    # The poses it was built on, read by hand (G = inv(Tr) P Tr), are the true ones to 1 cm and
    # 0.03 degrees: the drifting poses of the dataset are not.
    tr = Sequence(drifting_root, "00").calib.Tr

    def lidar_poses(path):
        rows = np.loadtxt(path).reshape(-1, 3, 4)
        return (
            np.linalg.inv(tr)
            @ np.concatenate([rows, np.tile([[[0, 0, 0, 1.0]]], (len(rows), 1, 1))], axis=1)
            @ tr
        )

    truth = lidar_poses(drifting_root / "sequences" / "00" / "poses_true.txt")
    used_t, used_r = _errors(lidar_poses(tmp_path / inputs["poses_file"]), truth)
    dataset_t, _ = _errors(lidar_poses(drifting_root / "sequences" / "00" / "poses.txt"), truth)
    assert used_t.max() < 0.01 and used_r.max() < 0.03 and dataset_t.max() > 0.05, (
        used_t,
        used_r,
        dataset_t,
    )
    from gtrefine.report.score import score_builds

    rows = {row["name"]: row for row in score_builds(tmp_path, drifting_root, "00")}
    assert list(rows) == ["v3"] and rows["v3"]["frames"] == 16
    assert (
        rows["v3"]["placement_error_before_m"] < 0.01
    )  # the dataset's poses: over 0.02 m (test_score)
    # the GT lies on the true surfaces as closely as the oracle's does: within the 2 cm range noise
    assert rows["v3"]["accuracy_m2"] < 0.02**2 and rows["v3"]["ghost_share"] == 0.0
    # a second build reuses the refinement; other pose settings are refused, naming the key
    assert refine_poses(drifting_root, "00", tmp_path, V3, progress=False).reused
    with pytest.raises(PoseError, match="poses.voxel: 0.3 -> 0.4"):
        build_sequence(
            drifting_root,
            "00",
            tmp_path,
            V3.replace(poses={"voxel": 0.4}),
            name="other",
            progress=False,
        )

    runner = CliRunner()
    result = runner.invoke(main, ["inspect", str(tmp_path), "--seq", "00", "--name", "v3"])
    assert result.exit_code == 0, result.output
    assert "registration_log.parquet" in result.output and "accepted" in result.output
    result = runner.invoke(
        main, ["inspect", str(tmp_path), "--seq", "00", "--name", "v3", "--frame", "3", "--json"]
    )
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
            assert (
                row["reason"] == "ok"
                and row["fitness"] > 0.5
                and row["residual_translation"] < 0.02
            )
        elif row["reason"] == "motion":
            assert (
                row["translation"] > config.gates.max_translation
                or row["rotation_deg"] > config.gates.max_rotation_deg
            )
        else:
            assert (
                row["reason"] == "displacement"
                and row["displacement"] >= config.gates.max_displacement
            )


def _poses_command(root, out, *extra):
    return CliRunner().invoke(
        main, ["poses", "--root", str(root), "--seq", "00", "--out", str(out), *extra, "--quiet"]
    )


def _true_lidar_poses(drifting_root):
    truth = Sequence(drifting_root, "00")
    path = drifting_root / "sequences/00/poses_true.txt"
    return camera_to_lidar_poses(read_camera_poses(path), truth.calib.Tr)


def test_a_recording_without_poses_builds_on_gicp_odometry_refined_by_the_graph(
    tmp_path, drifting_root
):
    """No poses.txt: the default estimate (gicp odometry) refined by the graph, smear-checked, and
    the v3 build on it records the method and the check; the poses match the generator's truth."""
    root, out = without_poses(tmp_path, drifting_root), tmp_path / "out"
    result = _poses_command(root, out)
    assert result.exit_code == 0, result.output
    folder = out / "poses" / "00"
    manifest = json.loads((folder / "poses_manifest.json").read_text())
    check = json.loads((folder / "smear_check.json").read_text())
    assert manifest["method"] == "graph" and manifest["estimate"]["estimator"] == "gicp"
    assert manifest["config"]["poses"]["estimator"] == "gicp" and manifest["smear_check"] == check
    figure = f"median mpv_ratio {check['median']:.3g} (threshold 1): not smeared"
    assert not check["smeared"] and figure in result.output
    assert check["poses_file"] == str(folder / "poses_refined.txt")
    config = tmp_path / "v3.toml"
    config.write_text('variant = "v3"\n[window]\nhalf_window = 4\n')
    runner = CliRunner()
    args = ["build", "--root", str(root), "--seq", "00", "--out", str(out), "--config", str(config)]
    result = runner.invoke(main, [*args, "--quiet"])
    assert result.exit_code == 0, result.output
    assert "16 frames built" in result.output and figure in result.output
    built = json.loads((out / "v3" / "00" / "manifest.json").read_text())
    assert built["inputs"]["pose_method"] == "graph" and built["status"] == "complete"
    assert built["pose_check"] == {**check, "accepted": False}
    quality = runner.invoke(
        main,
        ["quality", str(out), "--seq", "00", "--root", str(root), "--frames", "6:8", "--quiet"],
    )
    assert quality.exit_code == 0 and figure in quality.output, quality.output
    true_poses = _true_lidar_poses(drifting_root)
    for name, limit in (("poses_estimated.txt", 0.05), ("poses_refined.txt", 0.05)):
        estimated = Sequence(root, "00", folder / name).poses
        error_t, error_r = _errors(estimated, true_poses)
        assert error_t.max() < limit and error_r.max() < 0.2, (name, error_t, error_r)


def test_the_estimator_is_a_setting_and_kiss_icp_stays_a_method(tmp_path, drifting_root):
    """``[poses] estimator = "kiss-icp"`` estimates with KISS-ICP before the graph (recorded, and a
    changed estimator refuses the reuse); ``--method kiss-icp`` gives KISS-ICP's poses unrefined."""
    root, out = without_poses(tmp_path, drifting_root), tmp_path / "out"
    toml = tmp_path / "kiss.toml"
    toml.write_text('[poses]\nestimator = "kiss-icp"\n')
    result = _poses_command(root, out, "--config", str(toml))
    assert result.exit_code == 0, result.output
    manifest = json.loads((out / "poses" / "00" / "poses_manifest.json").read_text())
    assert manifest["estimate"]["estimator"] == "kiss-icp" and manifest["method"] == "graph"
    refused = _poses_command(root, out)  # default estimator gicp: other settings
    assert refused.exit_code == 2 and "estimator" in refused.output, refused.output
    raw = _poses_command(root, tmp_path / "raw", "--method", "kiss-icp")
    assert raw.exit_code == 0, raw.output
    manifest = json.loads((tmp_path / "raw" / "poses" / "00" / "poses_manifest.json").read_text())
    assert manifest["method"] == "kiss-icp" and "estimate" not in manifest
    estimated = Sequence(root, "00", tmp_path / "raw" / "poses" / "00" / "poses_refined.txt").poses
    error_t, error_r = _errors(estimated, _true_lidar_poses(drifting_root))
    assert error_t.max() < 0.2 and error_r.max() < 1.0, (error_t, error_r)  # 15 m, from scratch
    bad = tmp_path / "bad.toml"
    bad.write_text('[poses]\nestimator = "orb-slam"\n')
    result = _poses_command(root, tmp_path / "bad", "--config", str(bad))
    assert result.exit_code == 2 and "estimator" in result.output and "kiss-icp" in result.output


def _chunks(folder):
    return sorted((folder / "registrations").glob("chunk_*.parquet"))


def test_an_interrupted_refinement_resumes_to_the_same_bytes(tmp_path, drifting_root):
    config = V3.replace(poses={"graph_neighbors": 2})  # 16 scans, chunks of 8: two chunks
    whole = refine_poses(drifting_root, "00", tmp_path / "whole", config, workers=1, progress=False)
    chunks = _chunks(whole.folder)
    assert [c.name for c in chunks] == [
        "chunk_000000-000007.parquet",
        "chunk_000008-000015.parquet",
    ]
    # Interrupted after the first chunk: the running manifest and one chunk are left, nothing else.
    resumed = tmp_path / "resumed" / "poses" / "00"
    resumed.mkdir(parents=True)
    shutil.copytree(whole.folder / "registrations", resumed / "registrations")
    (resumed / "registrations" / chunks[1].name).unlink()
    manifest = json.loads((whole.folder / "poses_manifest.json").read_text())
    manifest["status"] = "running"
    (resumed / "poses_manifest.json").write_text(json.dumps(manifest))
    first = (resumed / "registrations" / chunks[0].name).stat().st_mtime_ns
    again = refine_poses(
        drifting_root, "00", tmp_path / "resumed", config, workers=2, progress=False
    )
    assert (resumed / "registrations" / chunks[0].name).stat().st_mtime_ns == first  # not redone
    assert again.poses_path.read_bytes() == whole.poses_path.read_bytes()
    assert json.loads((resumed / "poses_manifest.json").read_text())["graph"]["chunks_redone"] == 1
    # Other settings are refused while the interrupted chunks are there.
    manifest["status"] = "running"
    (resumed / "poses_manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(
        PoseError, match="unfinished refinement made with other settings.*graph_neighbors"
    ):
        refine_poses(drifting_root, "00", tmp_path / "resumed", V3, progress=False)


def test_a_corrupt_scan_is_reported_by_name_and_the_refinement_completes(tmp_path, drifting_root):
    root = tmp_path / "root"
    shutil.copytree(drifting_root, root)
    scan = root / "sequences" / "00" / "velodyne" / "000007.bin"
    good = scan.read_bytes()
    scan.write_bytes(good[:-6])  # not a whole number of points
    config = V3.replace(poses={"graph_neighbors": 2})
    result = refine_poses(root, "00", tmp_path / "out", config, workers=2, progress=False)
    assert list(result.failed_scans) == [7] and "000007.bin" in result.failed_scans[7]
    log = pq.read_table(result.log_path).to_pydict()
    failed = [
        (s, t) for s, t, r in zip(log["source"], log["target"], log["reason"]) if r == "scan_error"
    ]
    assert failed == [(5, 7), (6, 7), (7, 8), (7, 9)]
    assert all("000007.bin" in e for e, r in zip(log["error"], log["reason"]) if r == "scan_error")
    manifest = json.loads((result.folder / "poses_manifest.json").read_text())
    assert manifest["status"] == "incomplete" and list(manifest["failed_scans"]) == ["7"]
    assert manifest["graph"]["bridged_scans"] == [7]
    # Scan 7 follows the dataset's motion from scan 6: its pose relative to 6 is the dataset's.
    sequence = Sequence(root, "00")
    refined = sequence.read_poses(result.poses_path)
    np.testing.assert_allclose(
        np.linalg.inv(refined[6]) @ refined[7],
        np.linalg.inv(sequence.poses[6]) @ sequence.poses[7],
        atol=1e-6,
    )
    # The CLI names the file and exits non-zero.
    cli = CliRunner().invoke(
        main,
        [
            "poses",
            "--root",
            str(root),
            "--seq",
            "00",
            "--out",
            str(tmp_path / "cli"),
            "--quiet",
            "--config",
            str(_toml(tmp_path, config)),
        ],
    )
    assert cli.exit_code == 1 and "000007.bin" in cli.output
    # Fixed, a rerun redoes the chunks that touched it and equals a clean refinement.
    scan.write_bytes(good)
    fixed = refine_poses(root, "00", tmp_path / "out", config, workers=1, progress=False)
    clean = refine_poses(drifting_root, "00", tmp_path / "clean", config, workers=1, progress=False)
    assert (
        fixed.failed_scans == {} and fixed.poses_path.read_bytes() == clean.poses_path.read_bytes()
    )


def _toml(tmp_path, config):
    from gtrefine.config import to_toml

    path = tmp_path / "config.toml"
    path.write_text(to_toml(config, "test"))
    return path


def test_dask_backend_refines_the_same_poses(tmp_path, drifting_root):
    pytest.importorskip("distributed")
    config = V3.replace(poses={"graph_neighbors": 2})
    local = refine_poses(drifting_root, "00", tmp_path / "local", config, workers=1, progress=False)
    dask = refine_poses(
        drifting_root, "00", tmp_path / "dask", config, workers=2, backend="dask", progress=False
    )
    assert dask.poses_path.read_bytes() == local.poses_path.read_bytes()
    with pytest.raises(OptionError, match="--scheduler needs --backend dask"):
        refine_poses(
            drifting_root,
            "00",
            tmp_path / "x",
            config,
            scheduler="tcp://127.0.0.1:1",
            progress=False,
        )


def test_poses_cli_refuses_a_scheduler_without_dask(tmp_path, drifting_root):
    result = CliRunner().invoke(
        main,
        [
            "poses",
            "--root",
            str(drifting_root),
            "--seq",
            "00",
            "--out",
            str(tmp_path),
            "--scheduler",
            "tcp://127.0.0.1:8786",
            "--quiet",
        ],
    )
    assert result.exit_code == 2 and "--scheduler needs --backend dask" in result.output


def test_a_second_refinement_of_the_same_sequence_refuses_at_once(tmp_path, drifting_root):
    from gtrefine.io.lock import BuildLock

    folder = tmp_path / "poses" / "00"
    folder.mkdir(parents=True)
    with BuildLock(folder):  # another process refining these poses holds the lock
        with pytest.raises(PoseError, match=f"{folder}: another build is running into this folder"):
            refine_poses(drifting_root, "00", tmp_path, V3, progress=False)
    assert not (folder / "poses_refined.txt").exists()


@pytest.fixture(scope="module")
def traffic_recording(tmp_path_factory):
    """A recording as users have them: no poses.txt, no labels, moving cars in the scans (16
    frames at 0.5 m a frame, 64 x 1000 rays); its true poses kept aside."""
    from gtrefine.synth import SynthConfig, synthesize

    root = tmp_path_factory.mktemp("traffic")
    folder = synthesize(root, "00", 16, 0, SynthConfig(speed=0.5, azimuth_steps=1000))
    shutil.rmtree(folder / "labels")
    (folder / "poses.txt").unlink()
    return root


@pytest.mark.slow
def test_moving_cars_do_not_fail_the_check_of_good_poses_but_stalled_ones_fail(
    tmp_path, traffic_recording, monkeypatch
):
    """Without labels the moving cars stay in the scans: the smear check of the true poses, made
    without the free-space masks, flags them (the cars' trails); with the masks of the refinement
    the estimate passes and builds, and a stalled estimate is still refused."""
    import gtrefine.pipeline.estimate as estimate_module
    from gtrefine.datasets import open_sequence
    from gtrefine.pipeline.pose_check import smear_check

    config = GtConfig(variant="v3", window=WindowConfig(half_window=4))
    path = traffic_recording / "sequences" / "00" / "poses_true.txt"
    truth = open_sequence(traffic_recording, "00", path)
    assert smear_check(truth, config.for_sequence(False))["smeared"]  # the false alarm
    out = tmp_path / "out"
    summary = build_sequence(traffic_recording, "00", out, config, frames="4:6", progress=False)
    assert summary.built == 2 and not summary.pose_check["smeared"]
    refined = open_sequence(traffic_recording, "00", out / "poses" / "00" / "poses_refined.txt")
    error_t, error_r = _errors(refined.poses, truth.poses)
    assert error_t.max() < 0.03 and error_r.max() < 0.2, (error_t, error_r)

    def stalled(sequence, config, progress=True):
        poses = np.linalg.inv(truth.poses[0]) @ truth.poses
        poses[:, :3, 3] *= 0.02
        return poses, []

    monkeypatch.setitem(estimate_module.ESTIMATORS, "gicp", stalled)
    with pytest.raises(SmearedPosesError, match="gicp odometry, refined by graph"):
        build_sequence(traffic_recording, "00", tmp_path / "stalled", config, progress=False)
    assert not (tmp_path / "stalled" / "v3").exists()


@pytest.mark.parametrize(
    "moved, key, words",
    [
        (slice(8, None), "bridged_gaps", "between scans 7-8 (1 bridged gap)"),
        (slice(5, 6), "bridged_scans", "scan 5 without any accepted registration"),
    ],
)
def test_an_estimate_that_slips_once_is_refused_where_the_graph_bridged_it(
    tmp_path, drifting_root, monkeypatch, moved, key, words
):
    """An estimate exact but for one slip of 0.8 m (every scan from 8 on, or scan 5 alone): every
    registration across it is rejected by the gates, the graph bridges it with the estimate, and
    the build refuses the poses naming the scans, whatever the smear median says."""
    import gtrefine.pipeline.estimate as estimate_module

    truth = _true_lidar_poses(drifting_root)

    def slipping(sequence, config, progress=True):
        poses = np.linalg.inv(truth[0]) @ truth
        poses[moved] = poses[moved] @ make_transform(translation=[0.8, 0.0, 0.0])
        return poses, []

    monkeypatch.setitem(estimate_module.ESTIMATORS, "gicp", slipping)
    root, out = without_poses(tmp_path, drifting_root), tmp_path / "out"
    with pytest.raises(SmearedPosesError) as error:
        build_sequence(root, "00", out, V3, frames="6:10", progress=False)
    check = json.loads((out / "poses" / "00" / "smear_check.json").read_text())
    assert check[key] == [7 if key == "bridged_gaps" else 5] and check["smeared"]
    assert words in str(error.value)
    assert not (out / "v3").exists()
