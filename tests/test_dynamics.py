"""The dynamics step: free space judged by DUFOMap on a hand-made scene, and in the build."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from gtrefine.config import ConfigError, DynamicsConfig, GtConfig, WindowConfig
from gtrefine.core.dynamics import block_ranges, free_space_dynamic
from gtrefine.errors import BuildError
from gtrefine.pipeline.build import build_sequence
from gtrefine.synth import SynthConfig
from gtrefine.synth.lidar import Scanner
from gtrefine.synth.mesh import box, concatenate, label_value

WALL, BOX = label_value(50), label_value(252, 1)
SCANNER = SynthConfig(
    beams=32,
    upper_beams=16,
    azimuth_steps=720,
    fov_up_deg=15.0,
    upper_block_bottom_deg=0.0,
    lower_block_top_deg=-1.0,
    fov_down_deg=-30.0,
    dropout=0.0,
)


def corridor_scans(frames: int = 21) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray]:
    """A sensor driving along a 40 m corridor (walls at y = +-3 m, no floor or ceiling) while a
    1 m box floating 0.5-1.5 m up drives the other way 1.5 m to its left: per frame the points
    (sensor frame), their labels, and the sensor poses."""
    walls = concatenate(
        [
            box(np.array([-25.0, y0, -2.0]), np.array([25.0, y1, 4.0]), WALL, 0.5)
            for y0, y1 in ((3.0, 3.2), (-3.2, -3.0))
        ]
    )
    scanner = Scanner(walls, SCANNER, threads=1)
    points, labels, poses = [], [], []
    for frame in range(frames):
        pose = np.eye(4)
        pose[:3, 3] = [-10.0 + frame, 0.0, 1.0]
        x = 10.0 - 1.0 * frame
        moving = box(np.array([x - 0.5, 1.0, 0.5]), np.array([x + 0.5, 2.0, 1.5]), BOX, 0.5)
        scan, label = scanner.scan(pose, moving, np.random.default_rng(frame))
        points.append(scan[:, :3].astype(np.float64))
        labels.append(label)
        poses.append(pose)
    return points, labels, np.array(poses)


def test_a_box_moving_through_a_corridor_is_removed_and_no_wall_point(tmp_path):
    points, labels, poses = corridor_scans()
    masks = free_space_dynamic(points, points, poses, DynamicsConfig())
    dynamic = np.concatenate(masks)
    label = np.concatenate(labels)
    on_box, on_wall = label == BOX, label == WALL
    assert on_box.sum() > 1000 and on_wall.sum() > 100_000  # the scene is what the test says
    kept = (~dynamic[on_box]).sum()
    assert not kept, f"{kept} of {on_box.sum()} box points kept"
    assert not dynamic[on_wall].any(), f"{dynamic[on_wall].sum()} wall points removed"


def test_the_map_frame_does_not_change_the_verdict():
    """The map is built in the first pose's frame: moving the whole scene changes nothing."""
    points, _, poses = corridor_scans(9)
    shift = np.eye(4)
    shift[:3, 3] = [3000.0, -1200.0, 40.0]
    here = free_space_dynamic(points, points, poses, DynamicsConfig())
    there = free_space_dynamic(points, points, shift @ poses, DynamicsConfig())
    assert all(np.array_equal(a, b) for a, b in zip(here, there))


def test_blocks_cover_every_scan_once_with_their_context():
    blocks = block_ranges(150, 64, 17)
    assert [list(j) for j, _ in blocks] == [
        list(range(0, 64)),
        list(range(64, 128)),
        list(range(128, 150)),
    ]
    assert [(m.start, m.stop) for _, m in blocks] == [(0, 81), (47, 145), (111, 150)]


def test_dynamics_config_is_checked_and_auto_resolves_by_labels():
    with pytest.raises(ConfigError, match="method"):
        DynamicsConfig(method="free_space")
    with pytest.raises(ConfigError, match="resolution"):
        DynamicsConfig(resolution=0.0)
    assert GtConfig().for_sequence(True).dynamics.method == "labels"
    folder = GtConfig().for_sequence(False)
    assert folder.dynamics.method == "free-space" and not folder.scan.drop_moving
    assert (
        GtConfig(dynamics=DynamicsConfig(method="none")).for_sequence(True).scan.drop_moving
        is False
    )


FAST = GtConfig(
    variant="v1",
    window=WindowConfig(half_window=2),
    dynamics=DynamicsConfig(method="both", block_scans=3, context_scans=2),
)


def _bytes(folder: Path) -> dict[str, bytes]:
    return {
        p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*.parquet"))
    }


def test_free_space_removes_moving_points_labels_do_not_see(tmp_path, drifting_root):
    """Against the labels of a synthetic street: what free space removes is nearly all moving."""
    true_poses = drifting_root / "sequences" / "00" / "poses_true.txt"
    config = FAST.replace(dynamics={"method": "free-space"})
    summary = build_sequence(
        drifting_root, "00", tmp_path, config, frames="4:7", poses_file=true_poses, progress=False
    )
    manifest = json.loads((summary.folder / "manifest.json").read_text())
    record = manifest["dynamics"]
    assert (
        manifest["config"]["dynamics"]["method"] == "free-space"
        and record["method"] == "free-space"
    )
    log = pq.read_table(summary.folder / "dynamics_log.parquet").to_pydict()
    assert log["frame"] == [4, 5, 6] == record["per_frame"]["frame"]
    moving, static = (
        np.array(log["free_space_labelled_moving"]),
        np.array(log["free_space_labelled_static"]),
    )
    assert (np.array(log["free_space"]) == moving + static).all() and moving.sum() > 0
    assert static.sum() < 0.05 * moving.sum()
    assert log["labels"] == [-1, -1, -1]  # labels were not used to remove anything


def test_free_space_runs_on_the_calling_thread_alone_even_after_a_build(tmp_path, drifting_root):
    """DUFOMap's verdicts vary from run to run on more than one thread, and a thread count above
    one, once given, holds for every later map of the process. A build used to give it the cores
    a worker had; after one, the corridor's map must still use no CPU outside this thread."""
    import time

    build_sequence(drifting_root, "00", tmp_path / "out", FAST, frames="0:4", progress=False)
    points, _, poses = corridor_scans(9)
    process, thread = time.process_time(), time.thread_time()
    free_space_dynamic(points, points, poses, DynamicsConfig())
    process, thread = time.process_time() - process, time.thread_time() - thread
    assert process - thread < 0.05 + 0.1 * thread, f"{process - thread:.2f} s on other threads"


@pytest.mark.slow
def test_a_build_with_dynamics_resumes_to_identical_bytes_and_refuses_changed_settings(
    tmp_path, drifting_root
):
    reference = build_sequence(
        drifting_root, "00", tmp_path / "reference", FAST, frames="0:9", progress=False
    )
    out = tmp_path / "resumed"
    first = build_sequence(drifting_root, "00", out, FAST, frames="0:4", progress=False)
    block = sorted((first.folder / "dynamics").glob("block_*.npz"))[-1]
    block.write_bytes(block.read_bytes()[:100])  # a block cut short by the interruption
    second = build_sequence(drifting_root, "00", out, FAST, frames="0:9", workers=2, progress=False)
    assert (second.skipped, second.built) == (4, 5)
    resumed, built_once = _bytes(second.folder), _bytes(reference.folder)
    differing = sorted(name for name in resumed.keys() | built_once.keys()
                       if resumed.get(name) != built_once.get(name))  # fmt: skip
    assert not differing, f"files that differ from a build in one go: {differing[:10]}"
    for path in sorted((reference.folder / "dynamics").glob("block_*.npz")):
        assert (second.folder / "dynamics" / path.name).read_bytes() == path.read_bytes()
    with pytest.raises(BuildError, match="other settings .*dynamics.inflate_hits: 0.2 -> 0.3"):
        build_sequence(
            drifting_root, "00", out, FAST.replace(dynamics={"inflate_hits": 0.3}), progress=False
        )
    with pytest.raises(BuildError, match="other settings .*dynamics.method: 'both' -> 'labels'"):
        build_sequence(
            drifting_root, "00", out, FAST.replace(dynamics={"method": "labels"}), progress=False
        )


def test_a_sigterm_after_free_space_still_reaches_the_python_handler():
    """DUFOMap's logging installs its own SIGTERM handler (a stack dump, then death); the build's
    handler, which records an interrupted run, must still be the one called."""
    import subprocess
    import sys

    script = (
        "import os, signal, time, numpy as np\n"
        "from gtrefine.config import DynamicsConfig\n"
        "from gtrefine.core.dynamics import free_space_dynamic\n"
        "signal.signal(signal.SIGTERM, lambda *a: (print('handled', flush=True), os._exit(3)))\n"
        "points = [np.random.default_rng(0).normal(size=(200, 3)) * 5]\n"
        "free_space_dynamic(points, points, np.eye(4)[None], DynamicsConfig())\n"
        "os.kill(os.getpid(), signal.SIGTERM)\n"
        "time.sleep(5)\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 3 and "handled" in result.stdout, result.stderr[-500:]


@pytest.mark.slow
def test_pose_refinement_registers_static_points_and_refuses_other_dynamics(
    tmp_path, drifting_root
):
    from gtrefine.errors import PoseError
    from gtrefine.pipeline.poses import refine_poses

    config = GtConfig(dynamics=DynamicsConfig(method="free-space", block_scans=8, context_scans=4))
    refined = refine_poses(drifting_root, "00", tmp_path, config, progress=False)
    manifest = json.loads((refined.folder / "poses_manifest.json").read_text())
    assert manifest["config"]["dynamics"]["method"] == "free-space"
    assert manifest["config"]["scan"]["drop_moving"] is False  # no label removes anything
    assert manifest["dynamics"]["points_judged_dynamic"] > 0
    assert sorted(p.name for p in (refined.folder / "dynamics").glob("block_*.npz")) == [
        "block_000000-000008.npz",
        "block_000008-000016.npz",
    ]
    with pytest.raises(PoseError, match="dynamics.context_scans: 4 -> 5"):
        refine_poses(
            drifting_root,
            "00",
            tmp_path,
            config.replace(dynamics={"context_scans": 5}),
            progress=False,
        )
