"""Writes a synthetic sequence in the SemanticKITTI layout, with its true poses and true surfaces.

``ROOT/sequences/SS/``: ``velodyne/NNNNNN.bin``, ``labels/NNNNNN.label``, ``poses.txt`` (drifting),
``poses_true.txt``, ``calib.txt``, ``times.txt``, ``surface.npz`` and ``synth.toml`` (how it was
made). The sequence is written to a hidden folder beside the target and renamed into place when
complete, so a half-written sequence never looks like a finished one.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from gtrefine import __version__
from gtrefine.config import to_toml
from gtrefine.datasets.semantickitti import (
    camera_to_lidar_poses,
    lidar_to_camera_poses,
    normalize_sequence,
    read_calib,
    read_camera_poses,
    write_camera_poses,
)
from gtrefine.errors import SynthError
from gtrefine.io.atomic import atomic_write_text, write_new_file
from gtrefine.io.safe import real_dir, refuse_link, write_error
from gtrefine.synth.calibration import calibration_text
from gtrefine.synth.config import SynthConfig
from gtrefine.synth.drift import drift_summary, drifted_poses
from gtrefine.synth.lidar import Scanner
from gtrefine.synth.movers import motion_truth, movers_along
from gtrefine.synth.revisits import REVISITS_NAME, revisit_pairs, write_revisits
from gtrefine.synth.road import CrossSection, Road
from gtrefine.synth.street import (
    STREAM_DRIFT,
    STREAM_DRIVE,
    STREAM_MOVERS,
    STREAM_ROAD,
    STREAM_SCAN,
    STREAM_SURFACE,
    build_street,
    rng_for,
)
from gtrefine.synth.surface import sample_surface, write_surface
from gtrefine.synth.trajectory import (
    Drive,
    block_path,
    out_and_back_path,
    poses_along,
    straight_path,
)

# per scan, uint8 per point: 0 static, 1 moving now, 2 at rest now but moving at another frame
MOVED_DIR = "moved"


def synthesize(
    root: str | os.PathLike,
    seq: str | int = "00",
    frames: int = 60,
    seed: int = 0,
    config: SynthConfig = SynthConfig(),
    *,
    overwrite: bool = False,
    progress: bool = False,
    threads: int = 0,
) -> Path:
    """Synthesizes ``frames`` scans of a street into ``root/sequences/SS`` and returns that folder.

    Deterministic for (seq's image size, frames, seed, config): the same files byte for byte,
    whatever ``threads`` (Open3D's ray-casting threads, 0: all cores).
    """
    seq = normalize_sequence(seq)
    if frames < 1:
        raise SynthError(f"frames = {frames}: a sequence needs at least one frame")
    if seed < 0:
        raise SynthError(f"seed = {seed}: must be >= 0")
    target = real_dir(root, "sequences") / seq  # never through a link inside ROOT
    if target.is_symlink():
        refuse_link(target)
    if target.exists() and not target.is_dir():
        raise SynthError(
            f"{target}: exists and is not a folder; remove it or choose another OUT or --seq"
        )
    if target.is_dir() and any(target.iterdir()) and not overwrite:
        raise SynthError(
            f"{target}: already holds a sequence; pass --overwrite to replace it, or choose "
            "another OUT or --seq"
        )
    staging = target.with_name(f".{seq}.synth-tmp{os.getpid()}")
    shutil.rmtree(staging, ignore_errors=True)
    try:
        write_sequence(staging, seq, frames, seed, config, progress, threads)
        replace_folder(staging, target)
    except OSError as error:  # a full disk: one line naming the file, and nothing half-written left
        shutil.rmtree(staging, ignore_errors=True)
        user_error = write_error(error.filename or staging, error)
        if user_error is None:
            raise
        raise user_error from None
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return target


@dataclass(frozen=True)
class Route:
    """The road and the drive along it: everything about a sequence but the scene and the scans."""

    road: Road
    drive: Drive
    s_min: float
    s_max: float
    ego_s: np.ndarray  # (N,) street coordinate of the ego car at each frame
    map_to_world: np.ndarray  # (4, 4): the world frame is the true LiDAR frame of scan 0
    world_poses: np.ndarray  # (N, 4, 4) true LiDAR poses in the world frame, the first one identity


def plan_route(config: SynthConfig, frames: int, seed: int) -> Route:
    """The drive along ``config.route``: a straight street, out and back along one, or round a
    block (a closed street of ``block_length`` metres)."""
    drive = Drive.generate(config, rng_for(seed, STREAM_DRIVE))
    if config.route == "block":
        road = Road.generate_block(config, rng_for(seed, STREAM_ROAD))
        path = block_path(drive, frames, road.period)
        s_min, s_max = 0.0, road.period
    else:
        path = (out_and_back_path if config.route == "out_and_back" else straight_path)(
            drive, frames
        )
        s_min, s_max = -config.margin, float(path.s.max()) + config.margin
        road = Road.generate(config, s_min, s_max, rng_for(seed, STREAM_ROAD))
    ego_s = path.s
    map_poses = poses_along(road, CrossSection.of(config), path, drive, config.sensor_height)
    map_to_world = np.linalg.inv(map_poses[0])
    world_poses = map_to_world @ map_poses
    world_poses[0] = np.eye(4)
    return Route(road, drive, s_min, s_max, ego_s, map_to_world, world_poses)


def written_poses(true_poses: np.ndarray, config: SynthConfig, seed: int) -> np.ndarray:
    """(N, 4, 4) the LiDAR poses poses.txt holds: ``true_poses`` with the sequence's drift."""
    return drifted_poses(true_poses, config, rng_for(seed, STREAM_DRIFT))


def true_and_written_poses(
    config: SynthConfig, frames: int, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4, 4) true and written LiDAR poses of the sequence ``synthesize`` would write, without
    the scans."""
    true_poses = plan_route(config, frames, seed).world_poses
    return true_poses, written_poses(true_poses, config, seed)


def replace_folder(source: Path, target: Path) -> None:
    old = target.with_name(f".{target.name}.synth-old{os.getpid()}")
    if target.exists():
        os.replace(target, old)
    os.replace(source, target)
    shutil.rmtree(old, ignore_errors=True)


def write_sequence(
    folder: Path,
    seq: str,
    frames: int,
    seed: int,
    config: SynthConfig,
    progress: bool,
    threads: int,
) -> None:
    (folder / "velodyne").mkdir(parents=True)
    (folder / "labels").mkdir()
    (folder / MOVED_DIR).mkdir()
    route = plan_route(config, frames, seed)
    street = build_street(
        config, route.road, route.s_min, route.s_max, route.drive.lane, 0.0, frames, seed
    )
    movers = movers_along(config, route.ego_s, route.drive.lane, rng_for(seed, STREAM_MOVERS))
    street = dataclasses.replace(street, movers=tuple(movers))
    true_poses, to_world = route.world_poses, route.map_to_world
    static = street.static.transformed(to_world)
    ego_s = route.ego_s
    scanner = Scanner(static, config, threads)
    reach = config.max_range + 10.0
    for frame in tqdm(range(frames), desc=f"synth {seq}", unit="scan", disable=not progress):
        moving = street.moving_mesh(frame, float(ego_s[frame]), reach).transformed(to_world)
        points, labels = scanner.scan(true_poses[frame], moving, rng_for(seed, STREAM_SCAN, frame))
        write_new_file(
            folder / "velodyne" / f"{frame:06d}.bin", points.astype("<f4", copy=False).tobytes()
        )
        write_new_file(
            folder / "labels" / f"{frame:06d}.label", labels.astype("<u4", copy=False).tobytes()
        )
        truth = motion_truth(labels, movers, frame, frames)
        write_new_file(folder / MOVED_DIR / f"{frame:06d}.bin", truth.tobytes())

    write_poses(folder, seq, true_poses, config, seed)
    atomic_write_text(
        folder / "times.txt",
        "".join(f"{frame * config.frame_period:.6e}\n" for frame in range(frames)),
    )

    sampled = config.surface_range(frames)
    samples, sample_labels = sample_surface(
        static,
        true_poses[sampled.start : sampled.stop, :3, 3],
        config.surface_radius,
        config.surface_spacing,
        rng_for(seed, STREAM_SURFACE),
    )
    write_surface(folder / "surface.npz", static, samples, sample_labels)
    title = (
        f"synthetic sequence {seq}: {frames} frames, seed {seed}, gtrefine {__version__} "
        "(reproduce with gtrefine synth OUT --seq SS --frames N --seed S --config this-file)"
    )
    atomic_write_text(folder / "synth.toml", to_toml(config, title))


def write_poses(
    folder: Path, seq: str, true_poses: np.ndarray, config: SynthConfig, seed: int
) -> None:
    """calib.txt, poses.txt (drifting), poses_true.txt, and on routes that revisit the truth of
    which scans see the same place (revisits.parquet)."""
    atomic_write_text(folder / "calib.txt", calibration_text(seq))
    tr = read_calib(folder / "calib.txt").Tr
    write_camera_poses(
        folder / "poses.txt", lidar_to_camera_poses(written_poses(true_poses, config, seed), tr)
    )
    write_camera_poses(folder / "poses_true.txt", lidar_to_camera_poses(true_poses, tr))
    if config.route != "straight":
        write_revisits(folder / REVISITS_NAME, revisit_pairs(true_poses))


def sequence_drift(folder: str | os.PathLike, half_window: int = 17) -> dict[str, dict[str, float]]:
    """:func:`drift_summary` of a synthetic sequence folder's poses.txt against its
    poses_true.txt."""
    folder = Path(folder)
    tr = read_calib(folder / "calib.txt").Tr
    written = camera_to_lidar_poses(read_camera_poses(folder / "poses.txt"), tr)
    true = camera_to_lidar_poses(read_camera_poses(folder / "poses_true.txt"), tr)
    return drift_summary(true, written, half_window)
