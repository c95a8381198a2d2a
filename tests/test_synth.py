"""The synthetic sequence generator: layout, sensor, truth files, drift, determinism, CLI."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from click.testing import CliRunner
from scipy.spatial import cKDTree

from gtrefine.cli import main
from gtrefine.config import ConfigError, to_toml
from gtrefine.core.geometry import rotation_angle_deg, transform_points
from gtrefine.datasets.semantickitti import (
    Sequence,
    camera_to_lidar_poses,
    moving_mask,
    read_camera_poses,
)
from gtrefine.synth import SynthConfig, load_synth_config, synthesize
from gtrefine.synth.drift import drifted_poses, relative_errors
from gtrefine.synth.lidar import Scanner
from gtrefine.synth.revisits import (
    REVISIT_MIN_GAP,
    REVISIT_RADIUS,
    REVISITS_NAME,
    read_revisits,
    revisit_pairs,
)
from gtrefine.synth.sequence import plan_route

FRAMES = 8
# Fewer azimuth steps, a shorter street and a thinner surface than the defaults: same scene kinds,
# 4x faster.
SMALL = SynthConfig(
    azimuth_steps=500, margin=40.0, ground_half_width=40.0, surface_radius=12.0, surface_spacing=0.1
)


def digests(folder: Path) -> dict[str, str]:
    return {
        str(path.relative_to(folder)): hashlib.sha256(path.read_bytes()).hexdigest()
        for path in sorted(folder.rglob("*"))
        if path.is_file()
    }


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synth")
    synthesize(root, "00", FRAMES, seed=0, config=SMALL)
    return root


@pytest.fixture(scope="module")
def sequence(root) -> Sequence:
    return Sequence(root, "00", poses_file=root / "sequences" / "00" / "poses_true.txt")


def surface_scene(folder: Path) -> o3d.t.geometry.RaycastingScene:
    with np.load(folder / "surface.npz", allow_pickle=False) as surface:
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(
            o3d.core.Tensor(surface["vertices"].astype(np.float32)),
            o3d.core.Tensor(surface["triangles"].astype(np.uint32)),
        )
    return scene


def distance_to(scene: o3d.t.geometry.RaycastingScene, points: np.ndarray) -> np.ndarray:
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def test_layout_is_readable_by_the_kitti_reader(root, sequence):
    folder = root / "sequences" / "00"
    assert len(sequence) == FRAMES and sequence.has_labels
    for index in (0, FRAMES - 1):
        scan = sequence.scan(index)
        assert scan.dtype == np.float32 and scan.shape[1] == 4
        assert sequence.labels(index, len(scan)).dtype == np.uint32
    times = np.loadtxt(folder / "times.txt")
    np.testing.assert_allclose(times, 0.1 * np.arange(FRAMES), atol=1e-9)
    assert len(Sequence(root, "00").poses) == FRAMES  # poses.txt too
    assert load_synth_config(folder / "synth.toml") == SMALL


def test_scans_hold_nearly_one_point_per_ray(sequence):
    for index in range(FRAMES):
        count = len(sequence.scan(index))
        assert 0.8 * SMALL.rays_per_scan < count <= SMALL.rays_per_scan


def test_calibration_is_kitti_like(sequence):
    tr = sequence.calib.Tr
    assert not np.allclose(tr, np.eye(4))
    nominal = np.array(
        [[0, -1, 0], [0, 0, -1], [1, 0, 0]]
    )  # camera x = -lidar y, y = -lidar z, z = lidar x
    assert np.abs(tr[:3, :3] - nominal).max() < 0.02
    assert 0 < np.abs(tr[:3, 3]).max() < 0.5
    width, height = sequence.image_size
    principal = sequence.calib.P2[:2, 2]
    assert (
        abs(principal[0] - width / 2) < 0.05 * width
        and abs(principal[1] - height / 2) < 0.05 * height
    )


def test_camera_and_lidar_poses_agree(root, sequence):
    camera = read_camera_poses(root / "sequences" / "00" / "poses_true.txt")
    lidar = sequence.poses
    np.testing.assert_allclose(lidar[0], np.eye(4), atol=1e-9)
    np.testing.assert_allclose(camera_to_lidar_poses(camera, sequence.calib.Tr), lidar)
    # The car drives forward: along LiDAR x, which is camera z.
    forward_lidar, forward_camera = lidar[-1, :3, 3], camera[-1, :3, 3]
    assert forward_lidar[0] > 0.9 * np.linalg.norm(forward_lidar)
    assert forward_camera[2] > 0.9 * np.linalg.norm(forward_camera)


def test_true_poses_put_static_points_on_the_true_surface(root, sequence):
    scene = surface_scene(root / "sequences" / "00")
    for index in (0, FRAMES // 2, FRAMES - 1):
        scan = sequence.scan(index)
        labels = sequence.labels(index, len(scan))
        static = ~moving_mask(labels)
        near = np.linalg.norm(scan[:, :3], axis=1) < 40
        distance = distance_to(
            scene, transform_points(scan[static & near, :3], sequence.poses[index])
        )
        assert np.median(distance) < 1.5 * SMALL.range_noise
        assert np.quantile(distance, 0.9) < 4 * SMALL.range_noise
        # Moving cars are not part of the static surface.
        moving = distance_to(scene, transform_points(scan[~static, :3], sequence.poses[index]))
        if len(moving):
            assert np.median(moving) > 0.25


def test_surface_samples_lie_on_the_mesh_near_the_trajectory(root, sequence):
    folder = root / "sequences" / "00"
    with np.load(folder / "surface.npz", allow_pickle=False) as surface:
        points, labels = surface["points"], surface["labels"]
        assert surface["vertices"].dtype == np.float64 and surface["triangles"].dtype == np.int32
    assert points.dtype == np.float32 and len(points) == len(labels) > 10_000
    assert not moving_mask(labels).any()
    assert {40, 48, 50} <= set(np.unique(labels & 0xFFFF).tolist())
    assert (
        distance_to(surface_scene(folder), points).max() < 2e-4
    )  # compact triangles: exact distances
    track = sequence.poses[:, :2, 3]
    horizontal = np.linalg.norm(points[:, None, :2] - track[None], axis=2).min(axis=1)
    assert (
        horizontal.max() < SMALL.surface_radius + 1.0
    )  # the track between poses is within a metre of them


def test_moving_cars_carry_moving_labels_and_move(sequence):
    seen: dict[int, list[np.ndarray]] = {}
    parked = set()
    for index in range(FRAMES):
        scan = sequence.scan(index)
        labels = sequence.labels(index, len(scan))
        semantic, instance = labels & 0xFFFF, labels >> 16
        parked |= set(instance[semantic == 10].tolist())
        moving = semantic == 252
        assert (instance[moving] > 0).all()
        world = transform_points(scan[moving, :3], sequence.poses[index])
        for car in np.unique(instance[moving]):
            seen.setdefault(int(car), []).append(world[instance[moving] == car].mean(axis=0))
    assert seen, "no moving-car points in the sequence"
    assert not parked & set(seen)
    tracked = [positions for positions in seen.values() if len(positions) >= 3]
    assert tracked
    for positions in tracked:
        # Centroids of partial views wander a little; the cars themselves move 0.6..1.7 m a frame.
        assert np.linalg.norm(positions[-1] - positions[0]) > 0.3 * (len(positions) - 1)


def test_frustum_of_p2_sees_the_road_ahead(sequence):
    scan = sequence.scan(0)
    labels = sequence.labels(0, len(scan)) & 0xFFFF
    width, height = sequence.image_size
    homogeneous = np.c_[scan[:, :3], np.ones(len(scan))]
    projected = homogeneous @ sequence.calib.lidar_to_image.T
    depth = projected[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = projected[:, 0] / depth, projected[:, 1] / depth
    inside = (depth > 0) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    ahead = (labels == 40) & (scan[:, 0] > 8) & (scan[:, 0] < 40) & (np.abs(scan[:, 1]) < 2)
    behind = scan[:, 0] < -1
    assert ahead.sum() > 100 and inside[ahead].mean() > 0.98
    assert not inside[behind].any()


def test_written_poses_drift_from_the_truth(root, sequence):
    written = Sequence(root, "00").poses
    true = sequence.poses
    np.testing.assert_allclose(written[0], true[0], atol=1e-9)
    error = np.linalg.norm(np.linalg.inv(written) @ true - np.eye(4), axis=(1, 2))
    assert error[-1] > error[1] > 0
    translation, rotation = relative_errors(true, written, 1)
    assert translation.max() < 0.1 and rotation.max() < 0.5  # far inside the ICP gates
    # Placed by the written poses, the last scan leaves the surface by more than the noise.
    scan = sequence.scan(FRAMES - 1)
    static = scan[~moving_mask(sequence.labels(FRAMES - 1, len(scan))), :3]
    scene = surface_scene(root / "sequences" / "00")
    assert (
        np.median(distance_to(scene, transform_points(static, written[-1]))) > 2 * SMALL.range_noise
    )


def test_drift_scale_multiplies_the_error_and_zero_is_exact(sequence):
    true = sequence.poses

    def frame_errors(scale: float) -> np.ndarray:
        poses = drifted_poses(true, SMALL.replace(drift=scale), np.random.default_rng(7))
        return relative_errors(true, poses, 1)[0]

    np.testing.assert_allclose(frame_errors(2.0), 2 * frame_errors(1.0), rtol=0.02)
    exact = drifted_poses(true, SMALL.replace(drift=0.0), np.random.default_rng(7))
    assert np.array_equal(exact, true)


def test_same_seed_same_bytes_whatever_the_threads_other_seed_other_scene(root, tmp_path):
    reference = digests(root / "sequences" / "00")
    again = synthesize(tmp_path / "a", "00", FRAMES, seed=0, config=SMALL, threads=1)
    assert digests(again) == reference
    other = digests(synthesize(tmp_path / "b", "00", FRAMES, seed=1, config=SMALL))
    assert other["velodyne/000000.bin"] != reference["velodyne/000000.bin"]
    assert other["poses.txt"] != reference["poses.txt"]


def test_failed_run_leaves_nothing_behind(tmp_path, monkeypatch):
    calls = []

    def failing_scan(self, pose, moving, rng):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("disk full")
        return original(self, pose, moving, rng)

    original = Scanner.scan
    monkeypatch.setattr(Scanner, "scan", failing_scan)
    with pytest.raises(RuntimeError):
        synthesize(tmp_path, "00", 3, seed=0, config=SMALL)
    assert list((tmp_path / "sequences").iterdir()) == []


def test_cli_writes_refuses_to_overwrite_and_replaces(tmp_path):
    config_file = tmp_path / "small.toml"
    config_file.write_text(to_toml(SMALL))
    out = tmp_path / "out"
    command = [
        "synth",
        str(out),
        "--seq",
        "05",
        "--scans",
        "3",
        "--seed",
        "2",
        "--config",
        str(config_file),
    ]
    result = CliRunner().invoke(main, command + ["--drift", "0", "--speed", "0.8"])
    assert result.exit_code == 0, result.output
    folder = out / "sequences" / "05"
    assert (folder / "poses.txt").read_bytes() == (folder / "poses_true.txt").read_bytes()
    assert Sequence(out, "05").image_size == (1226, 370)
    assert abs(np.linalg.norm(Sequence(out, "05").poses[1, :3, 3]) - 0.8) < 0.15
    assert "frame to frame" in result.output
    refused = CliRunner().invoke(main, command)
    assert (
        refused.exit_code != 0 and "--overwrite" in refused.output and str(folder) in refused.output
    )
    replaced = CliRunner().invoke(main, command + ["--overwrite"])
    assert replaced.exit_code == 0, replaced.output
    assert (folder / "poses.txt").read_bytes() != (folder / "poses_true.txt").read_bytes()


def test_config_is_validated_with_named_keys(tmp_path):
    with pytest.raises(ConfigError, match="azimuth_steps"):
        SynthConfig(azimuth_steps=0)
    with pytest.raises(ConfigError, match="dropout"):
        SynthConfig(dropout=1.5)
    with pytest.raises(ConfigError, match="upper_beams"):
        SynthConfig(beams=16, upper_beams=16)
    bad = tmp_path / "bad.toml"
    bad.write_text("range_nosie = 0.01\n")
    with pytest.raises(ConfigError, match=r"bad\.toml.*range_noise"):
        load_synth_config(bad)


def _straight(count: int) -> np.ndarray:
    poses = np.tile(np.eye(4), (count, 1, 1))
    poses[:, 0, 3] = np.arange(count, dtype=np.float64)
    return poses


def test_odometry_drift_is_the_same_error_on_every_increment():
    """Without noise, every written increment is the true one times the same bias: the error of a
    window end is the same at frame 20 as at frame 1,900, where the walking bias has grown."""
    truth = _straight(2000)
    quiet = dict(noise_translation=0.0, noise_rotation_deg=0.0)
    odometry = drifted_poses(
        truth, SynthConfig(drift_mode="odometry", **quiet), np.random.default_rng(0)
    )
    walk = drifted_poses(truth, SynthConfig(**quiet), np.random.default_rng(0))
    steps = [np.linalg.inv(odometry[j - 1]) @ odometry[j] for j in (1, 999, 1999)]
    np.testing.assert_allclose(steps[1], steps[0], atol=1e-12)
    np.testing.assert_allclose(steps[2], steps[0], atol=1e-12)
    error = relative_errors(truth, odometry, 17)[0]
    assert error[1900] == pytest.approx(error[20], rel=1e-6)
    assert abs(relative_errors(truth, walk, 17)[0][1900] - error[1900]) > 0.01


def test_surface_frames_must_be_a_range():
    assert SynthConfig(surface_frames="10:20").surface_range(100) == range(10, 20)
    assert SynthConfig().surface_range(7) == range(7)
    for text in ("10", "20:10", "a:b"):
        with pytest.raises(ConfigError, match="surface_frames"):
            SynthConfig(surface_frames=text)
    with pytest.raises(ConfigError, match="drift_mode"):
        SynthConfig(drift_mode="random")


def test_synth_corpus_writes_separate_streets_and_names_the_splits(tmp_path):
    from gtrefine.synth.corpus import STREET_RANGES

    config_file = tmp_path / "small.toml"
    config_file.write_text(to_toml(SMALL))
    out = tmp_path / "corpus"
    command = [
        "synth-corpus",
        str(out),
        "--train",
        "2",
        "--val",
        "1",
        "--scans",
        "2",
        "--seed",
        "5",
        "--config",
        str(config_file),
    ]
    result = CliRunner().invoke(main, command)
    assert result.exit_code == 0, result.output
    corpus = json.loads((out / "corpus.json").read_text())
    assert corpus["train_sequences"] == ["00", "01"] and corpus["val_sequences"] == ["02"]
    folders = [out / "sequences" / seq for seq in ("00", "01", "02")]
    settings = [load_synth_config(folder / "synth.toml") for folder in folders]
    for k, (street, config) in enumerate(zip(corpus["streets"], settings)):
        assert street["seed"] == 5 + k
        assert (
            (out / "sequences" / street["sequence"] / "synth.toml")
            .read_text()
            .startswith(f"# synthetic sequence {street['sequence']}: 2 frames, seed {5 + k}")
        )
        for name, (low, high) in STREET_RANGES.items():
            assert getattr(config, name) == street[name]
            assert low <= street[name] <= high or k == 0
        assert config.azimuth_steps == SMALL.azimuth_steps  # every street starts from the config
    assert settings[0] == SMALL  # street 00 is the config itself
    assert len({config.drift for config in settings}) == 3  # each street drifts its own way
    scans = [(folder / "velodyne" / "000000.bin").read_bytes() for folder in folders]
    assert len(set(scans)) == 3
    refused = CliRunner().invoke(main, command)
    assert refused.exit_code != 0 and "--overwrite" in refused.output


# Routes that revisit: out and back along the street, round a block.
LOOP_SMALL = SynthConfig(
    beams=16,
    upper_beams=8,
    azimuth_steps=300,
    margin=30.0,
    ground_half_width=40.0,
    surface_radius=12.0,
    surface_spacing=0.1,
    route="out_and_back",
    drift_mode="odometry",
)


def _brute_force_revisits(poses: np.ndarray, radius: float, gap: int) -> set[tuple[int, int]]:
    positions = poses[:, :3, 3]
    distance = np.linalg.norm(positions[:, None] - positions[None], axis=2)
    later, earlier = np.nonzero(
        (distance <= radius)
        & (np.subtract.outer(np.arange(len(poses)), np.arange(len(poses))) >= gap)
    )
    return set(zip(later.tolist(), earlier.tolist()))


def test_out_and_back_drives_back_in_the_other_lane_and_lists_every_revisit():
    config = SynthConfig(route="out_and_back")
    poses = plan_route(config, 300, seed=1).world_poses
    pairs = revisit_pairs(poses)
    found = set(zip(pairs["later"].tolist(), pairs["earlier"].tolist()))
    assert found == _brute_force_revisits(poses, REVISIT_RADIUS, REVISIT_MIN_GAP)
    # Back the other way, one lane over (3.3 m, each lane's wander 0.25 m at most).
    assert np.all(pairs["yaw_deg"] > 160)
    closest = {}
    for later, distance in zip(pairs["later"], pairs["distance_m"]):
        closest[later] = min(distance, closest.get(later, np.inf))
    closest = np.array(list(closest.values()))
    assert closest.min() > 2.7 and 3.1 < np.median(closest) < 3.5
    # The last scan is back beside the first, facing the other way.
    assert np.linalg.norm(poses[-1, :2, 3]) < 12
    assert poses[-1, 0, 0] < -0.95
    # The U-turn is driven slowly: no frame turns by more than 10 degrees or moves 1.2 m.
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert steps.max() < 1.2
    turns = [rotation_angle_deg(np.linalg.inv(a) @ b) for a, b in zip(poses[:-1], poses[1:])]
    assert max(turns) < 10


def test_block_centre_line_closes_and_the_drive_comes_round_again():
    config = SynthConfig(route="block")
    route = plan_route(config, 1000, seed=2)
    road = route.road
    length = config.block_length
    seam = road.to_world(np.array([length - 0.01, 0.01]), 0.0, 0.0)
    assert np.linalg.norm(seam[1] - seam[0]) < 0.05  # the two ends meet
    assert road.to_world(length + 5.0, 2.0, 0.0) == pytest.approx(road.to_world(5.0, 2.0, 0.0))
    # The road encloses the block once: its area by the shoelace formula is that of a loop of
    # this length, between a square's (L^2/16) and a circle's (L^2/4 pi).
    area = 0.5 * abs(np.dot(road.x, np.roll(road.y, -1)) - np.dot(road.y, np.roll(road.x, -1)))
    assert length**2 / 16 < area < length**2 / (4 * np.pi)
    poses = route.world_poses
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert steps.max() < 1.2 and steps.min() > 0.8  # no jump at the seam
    pairs = revisit_pairs(poses)
    assert np.all(pairs["yaw_deg"] < 10)  # the same way round
    lap = int(pairs["later"].min())  # the first scan back at the start, a lap of 800 m later
    assert 650 < lap < 850 and pairs["earlier"][pairs["later"] == lap].min() == 0


def test_loop_street_scans_see_the_same_true_surface_on_the_way_back(tmp_path):
    folder = synthesize(tmp_path, "00", 70, seed=0, config=LOOP_SMALL)
    sequence = Sequence(tmp_path, "00", poses_file=folder / "poses_true.txt")
    pairs = read_revisits(folder / REVISITS_NAME)
    assert len(pairs["later"]) > 0
    scene = surface_scene(folder)
    later, earlier = int(pairs["later"][-1]), int(pairs["earlier"][-1])
    placed = []
    for index in (earlier, later):
        scan = sequence.scan(index)
        static = ~moving_mask(sequence.labels(index, len(scan)))
        near = np.linalg.norm(scan[:, :3], axis=1) < 10
        placed.append(transform_points(scan[static & near, :3], sequence.poses[index]))
        assert np.median(distance_to(scene, placed[-1])) < 1.5 * LOOP_SMALL.range_noise
    # Both scans see the same ground and kerbs near them: each one's points lie near the other's.
    nearest = cKDTree(placed[0]).query(placed[1])[0]
    assert np.median(nearest) < 0.3


def test_route_settings_are_validated():
    with pytest.raises(ConfigError, match="route"):
        SynthConfig(route="circle")
    with pytest.raises(ConfigError, match="block_length"):
        SynthConfig(route="block", block_length=300.0)
    with pytest.raises(ConfigError, match="pedestrians"):
        SynthConfig(route="out_and_back", pedestrians=2)


def test_straight_route_writes_no_revisits(root):
    assert not (root / "sequences" / "00" / REVISITS_NAME).exists()
