from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner
from conftest import child_pids, without_poses
from scipy.spatial import cKDTree

from gtrefine.cli import main
from gtrefine.config import GtConfig, OutputConfig, WindowConfig
from gtrefine.datasets.semantickitti import Sequence
from gtrefine.errors import BuildError, OptionError
from gtrefine.io.shards import FrameStore
from gtrefine.pipeline.build import build_sequence, chunk_anchors, frame_ranges
from gtrefine.pipeline.preprocess import prepare_scan

SMALL = GtConfig(
    window=WindowConfig(half_window=1)
)  # windows of 3 scans: enough to exercise everything, fast


def _bytes(folder):
    return {
        p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*.parquet"))
    }


def test_frame_ranges_are_half_open_runs():
    assert frame_ranges([0, 1, 2, 5, 7, 8]) == [[0, 3], [5, 6], [7, 9]]


def test_frames_past_the_sequence_are_refused_before_anything_is_written(tmp_path, mini_root):
    with pytest.raises(OptionError, match="frames 0..5"):
        build_sequence(mini_root, "00", tmp_path, SMALL, frames="2:20", progress=False)
    assert not (tmp_path / "v2").exists()


def test_chunks_are_contiguous_and_stay_inside_shards():
    chunks = chunk_anchors(list(range(0, 10)) + list(range(60, 70)), workers=2, frames_per_shard=64)
    assert all(chunk == list(range(chunk[0], chunk[-1] + 1)) for chunk in chunks)
    assert all(chunk[0] // 64 == chunk[-1] // 64 for chunk in chunks)
    assert sorted(a for chunk in chunks for a in chunk) == list(range(0, 10)) + list(range(60, 70))


def test_parallel_and_resumed_builds_give_the_same_bytes(tmp_path, mini_root):
    one = build_sequence(mini_root, "00", tmp_path / "one", SMALL, workers=1, progress=False)
    two = build_sequence(mini_root, "00", tmp_path / "two", SMALL, workers=2, progress=False)
    assert one.built == two.built == 6 and not one.failed
    assert _bytes(one.folder) == _bytes(two.folder)
    first = build_sequence(
        mini_root, "00", tmp_path / "resumed", SMALL, frames="0:2", progress=False
    )
    assert first.built == 2
    second = build_sequence(mini_root, "00", tmp_path / "resumed", SMALL, workers=2, progress=False)
    assert (second.skipped, second.built) == (2, 4)
    assert _bytes(second.folder) == _bytes(one.folder)
    manifest = json.loads((second.folder / "manifest.json").read_text())
    assert manifest["status"] == "complete" and manifest["frames"]["done"] == [[0, 6]]
    assert manifest["config"]["window"]["half_window"] == 1 and len(manifest["runs"]) == 2
    assert (second.folder / "config.toml").read_text().count("half_window = 1") == 1
    assert not (second.folder / ".parts").exists()


def test_output_is_the_anchor_frame_gt_with_a_full_log(tmp_path, mini_root):
    summary = build_sequence(mini_root, "00", tmp_path, SMALL, progress=False)
    store = FrameStore(summary.folder)
    assert store.frames == list(range(6))
    log = pq.read_table(summary.folder / "icp_log.parquet")
    assert log.num_rows == 2 + 4 * 3 + 2  # windows of 2, 3, 3, 3, 3, 2 scans
    assert set(log.column("reason").to_pylist()) <= {
        "ok",
        "motion",
        "displacement",
        "no_reference",
        "too_few_points",
    }
    assert log.column("offset").to_pylist()[:2] == [0, 1]
    sequence = Sequence(mini_root, "00")
    moved = 0
    for frame, points in store:
        assert len(points) > 1000 and np.linalg.norm(points, axis=1).max() <= 20.0
        # In the anchor's frame its own scan (in its own LiDAR coordinates) lies on the GT: within
        # 0.2 m, the voxel plus ICP's correction of the anchor. Taken to the world by the anchor's
        # pose, as a world-frame output would hold it, it no longer does once the car has moved.
        own = prepare_scan(sequence, frame, SMALL).points
        tree = cKDTree(points)
        near, _ = tree.query(own)
        assert (near < 0.2).mean() > 0.97, frame
        if (
            np.linalg.norm(sequence.poses[frame][:3, 3]) > 1.0
        ):  # frames 2..5: 1.4 .. 3.6 m from scan 0
            world, _ = tree.query(
                own @ sequence.poses[frame][:3, :3].T + sequence.poses[frame][:3, 3]
            )
            assert (world < 0.2).mean() < 0.7, frame
            moved += 1
    assert moved == 4


def test_npz_format_holds_the_same_points(tmp_path, mini_root):
    parquet = build_sequence(mini_root, "00", tmp_path / "p", SMALL, progress=False)
    npz = build_sequence(mini_root, "00", tmp_path / "n", SMALL, fmt="npz", progress=False)
    assert sorted(p.name for p in (npz.folder / "frames").glob("*.npz")) == [
        f"{i:06d}.npz" for i in range(6)
    ]
    for (frame, a), (_, b) in zip(FrameStore(parquet.folder), FrameStore(npz.folder)):
        np.testing.assert_array_equal(a, b)


def test_failed_frames_are_reported_and_rebuilt_once_fixed(tmp_path, mini_copy):
    scan = mini_copy / "sequences/00/velodyne/000005.bin"
    good = scan.read_bytes()
    scan.write_bytes(good[:-3])
    summary = build_sequence(mini_copy, "00", tmp_path, SMALL, progress=False)
    assert sorted(summary.failed) == [4, 5]  # the windows that contain scan 5
    assert all("000005.bin" in message for message in summary.failed.values())
    manifest = json.loads((summary.folder / "manifest.json").read_text())
    assert manifest["status"] == "incomplete" and set(manifest["frames"]["failed"]) == {"4", "5"}
    assert FrameStore(summary.folder, allow_partial=True).frames == [0, 1, 2, 3]
    scan.write_bytes(good)
    again = build_sequence(mini_copy, "00", tmp_path, SMALL, progress=False)
    assert (again.skipped, again.built, again.failed) == (4, 2, {})
    assert FrameStore(again.folder).frames == list(range(6))


def test_resuming_with_other_settings_is_refused(tmp_path, mini_root):
    build_sequence(mini_root, "00", tmp_path, SMALL, frames="0:1", progress=False)
    with pytest.raises(BuildError, match="other settings .*window.half_window: 1 -> 2"):
        build_sequence(
            mini_root, "00", tmp_path, SMALL.replace(window={"half_window": 2}), progress=False
        )


def test_a_build_saved_before_the_speed_section_resumes_as_exact_and_other_modes_are_refused(
    tmp_path, mini_root
):
    exact = SMALL.replace(speed={"mode": "exact"})
    first = build_sequence(mini_root, "00", tmp_path, exact, frames="0:2", progress=False)
    assert 'mode = "exact"' in (first.folder / "config.toml").read_text()
    manifest_path = first.folder / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    del manifest["config"]["speed"]  # what a build made before [speed] existed saved
    manifest_path.write_text(json.dumps(manifest))
    for mode in ("fast", "compiled"):  # "compiled" is the default now: a plain resume is refused
        with pytest.raises(BuildError, match=f"other settings .*speed.mode: 'exact' -> '{mode}'"):
            build_sequence(
                mini_root, "00", tmp_path, SMALL.replace(speed={"mode": mode}), progress=False
            )
    with pytest.raises(BuildError, match="speed.mode: 'exact' -> 'compiled'"):
        build_sequence(mini_root, "00", tmp_path, SMALL, progress=False)
    second = build_sequence(mini_root, "00", tmp_path, exact, progress=False)
    assert (second.skipped, second.built) == (2, 4)


def test_a_build_in_an_older_mode_resumes_in_it_and_the_default_is_refused(tmp_path, mini_root):
    fast = SMALL.replace(speed={"mode": "fast"})
    build_sequence(mini_root, "00", tmp_path, fast, frames="0:2", progress=False)
    with pytest.raises(BuildError, match="speed.mode: 'fast' -> 'compiled'"):
        build_sequence(mini_root, "00", tmp_path, SMALL, progress=False)
    resumed = build_sequence(mini_root, "00", tmp_path, fast, progress=False)
    assert (resumed.skipped, resumed.built) == (2, 4)


def test_cli_build_inspect_and_exit_codes(tmp_path, mini_root, mini_copy):
    runner = CliRunner()
    config = tmp_path / "small.toml"
    config.write_text("[window]\nhalf_window = 1\n")
    out = tmp_path / "out"
    result = runner.invoke(
        main,
        [
            "build",
            "--root",
            str(mini_root),
            "--seq",
            "0",
            "--out",
            str(out),
            "--config",
            str(config),
            "--quiet",
        ],
    )
    assert result.exit_code == 0, result.output
    assert "6 frames built" in result.output
    result = runner.invoke(main, ["inspect", str(out), "--seq", "00", "--json"])
    summary = json.loads(result.output)
    assert (
        summary["frames"] == 6
        and summary["decisions"] == 16
        and summary["by_reason"]["no_reference"] == 6
    )
    result = runner.invoke(main, ["inspect", str(out), "--seq", "00", "--frame", "2"])
    assert result.exit_code == 0 and "no_reference" in result.output
    result = runner.invoke(
        main, ["build", "--seq", "00", "--out", str(out)], env={"SEMANTICKITTI_ROOT": ""}
    )
    assert result.exit_code == 2 and "--root" in result.output
    (mini_copy / "sequences/00/velodyne/000001.bin").write_bytes(b"\0" * 17)
    result = runner.invoke(
        main,
        [
            "build",
            "--root",
            str(mini_copy),
            "--seq",
            "00",
            "--out",
            str(tmp_path / "bad"),
            "--config",
            str(config),
            "--quiet",
        ],
    )
    assert result.exit_code == 1 and "000001.bin" in result.output


def _start_build(root, out, config):
    import os
    import subprocess
    import sys

    command = [
        sys.executable,
        "-m",
        "gtrefine.cli",
        "build",
        "--root",
        str(root),
        "--seq",
        "00",
        "--out",
        str(out),
        "--config",
        str(config),
        "--workers",
        "2",
        "--quiet",
    ]
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    return subprocess.Popen(
        command,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )


def _wait_for_parts(out, process, count=2, timeout=120):
    import time

    parts = out / "v2" / "00" / ".parts"
    deadline = time.time() + timeout
    while time.time() < deadline and process.poll() is None:
        if parts.is_dir() and len(list(parts.glob("*.npz"))) >= count:
            return True
        time.sleep(0.02)
    return False


@pytest.mark.slow
@pytest.mark.parametrize("victim", ["worker", "whole run"])
def test_a_killed_build_resumes_to_identical_bytes(tmp_path, drifting_root, victim):
    import os
    import signal

    config = tmp_path / "config.toml"
    config.write_text("[window]\nhalf_window = 4\n[output]\nframes_per_shard = 8\n")
    reference = build_sequence(
        drifting_root,
        "00",
        tmp_path / "reference",
        GtConfig(window=WindowConfig(half_window=4), output=OutputConfig(frames_per_shard=8)),
        progress=False,
    )
    out = tmp_path / "interrupted"
    process = _start_build(drifting_root, out, config)
    assert _wait_for_parts(out, process), process.communicate()[0]
    if victim == "worker":
        workers = child_pids(process.pid)
        assert workers
        for pid in workers:
            os.kill(pid, signal.SIGKILL)
    else:  # the whole process group at once, as a crash or a cluster's job killer would
        os.killpg(process.pid, signal.SIGKILL)
    output = process.communicate(timeout=120)[0]
    assert process.returncode != 0
    if victim == "worker":
        assert "rerun the same command to resume" in output
    built_before = len(list((out / "v2" / "00" / ".parts").glob("*.npz"))) + len(
        list((out / "v2" / "00" / "frames").glob("frames_*"))
    )
    assert built_before >= 1
    resumed = _start_build(drifting_root, out, config)
    output = resumed.communicate(timeout=300)[0]
    assert resumed.returncode == 0, output
    assert "already there" in output and " 0 already there" not in output
    assert _bytes(out / "v2" / "00") == _bytes(reference.folder)


@pytest.mark.slow
def test_dask_local_cluster_writes_the_same_output(tmp_path, mini_root):
    local = build_sequence(mini_root, "00", tmp_path / "local", SMALL, workers=2, progress=False)
    dask = build_sequence(
        mini_root, "00", tmp_path / "dask", SMALL, workers=2, progress=False, backend="dask"
    )
    assert dask.built == 6 and not dask.failed
    assert _bytes(dask.folder) == _bytes(local.folder)
    manifest = json.loads((dask.folder / "manifest.json").read_text())
    assert manifest["runs"][-1]["backend"] == "dask"
    from distributed import LocalCluster

    config = tmp_path / "small.toml"
    config.write_text("[window]\nhalf_window = 1\n")
    with LocalCluster(
        n_workers=2, threads_per_worker=1, host="127.0.0.1", dashboard_address=None
    ) as cluster:
        result = CliRunner().invoke(
            main,
            [
                "build",
                "--root",
                str(mini_root),
                "--seq",
                "00",
                "--out",
                str(tmp_path / "remote"),
                "--config",
                str(config),
                "--backend",
                "dask",
                "--scheduler",
                cluster.scheduler_address,
                "--quiet",
            ],
        )
    assert result.exit_code == 0, result.output
    assert _bytes(tmp_path / "remote" / "v2" / "00") == _bytes(local.folder)


def test_scheduler_without_dask_backend_is_refused(tmp_path, mini_root):
    with pytest.raises(OptionError, match="--scheduler needs --backend dask"):
        build_sequence(
            mini_root, "00", tmp_path, SMALL, scheduler="tcp://127.0.0.1:8786", progress=False
        )


def test_v3_refuses_stalled_estimated_poses_before_writing_a_frame(
    tmp_path, drifting_root, stalled_odometry
):
    """A recording without poses whose odometry stalls (2 % of the true motion): v3 stops with one
    line naming the check, its figure, the threshold and what to try, and writes no build."""
    root, out = without_poses(tmp_path, drifting_root), tmp_path / "out"
    result = CliRunner().invoke(
        main,
        [
            "build",
            "--root",
            str(root),
            "--seq",
            "00",
            "--out",
            str(out),
            "--variant",
            "v3",
            "--frames",
            "6:10",
            "--quiet",
        ],
    )
    check = json.loads((out / "poses" / "00" / "smear_check.json").read_text())
    assert result.exit_code == 1, result.output
    (line,) = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert (
        f"smear check failed: median mpv_ratio {check['median']:.3g} above the threshold 1 " in line
    )
    assert "poses.txt" in line and "--accept-smeared-poses" in line
    assert check["smeared"] and check["median"] > 1.0
    assert not (out / "v3").exists()
    manifest = json.loads((out / "poses" / "00" / "poses_manifest.json").read_text())
    assert manifest["smear_check"] == check


def test_accept_smeared_poses_builds_and_the_manifest_says_so(
    tmp_path, drifting_root, stalled_odometry
):
    root, out = without_poses(tmp_path, drifting_root), tmp_path / "out"
    options = [
        "build",
        "--root",
        str(root),
        "--seq",
        "00",
        "--out",
        str(out),
        "--variant",
        "v3",
        "--frames",
        "6:8",
        "--quiet",
    ]
    result = CliRunner().invoke(main, [*options, "--accept-smeared-poses"])
    assert result.exit_code == 0, result.output
    assert "2 frames built" in result.output and "SMEARED" in result.stderr
    manifest = json.loads((out / "v3" / "00" / "manifest.json").read_text())
    assert manifest["pose_check"]["smeared"] and manifest["pose_check"]["accepted"]
    again = CliRunner().invoke(main, options)  # the resume without the option is refused as well
    assert again.exit_code == 1 and "smear check failed" in again.stderr
