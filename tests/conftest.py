"""Shared fixtures: the real KITTI sample in tests/data and small copies of it to corrupt, a
drifting
synthetic sequence, and a tiny VAE trained for two epochs on synthetic shards through the CLI."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from cdmodels.cli import main
from gtrefine.io.shards import shard_name, write_shard

# The six real KITTI scans ship with the repository (tests/data/semantickitti-mini/README.md says
# where they come from); CLOUDDIFFUSION_MINI may point the tests at another copy of the same layout.
MINI_IN_REPO = Path(__file__).resolve().parent / "data" / "semantickitti-mini"
MINI = (
    Path(os.environ["CLOUDDIFFUSION_MINI"])
    if os.environ.get("CLOUDDIFFUSION_MINI")
    else MINI_IN_REPO
)


@pytest.fixture(scope="session")
def mini_root() -> Path:
    """The six real KITTI scans of sequence 00 (read-only)."""
    if not (MINI / "sequences" / "00" / "velodyne").is_dir():
        hint = (
            "it ships with the repository: restore tests/data"
            if MINI == MINI_IN_REPO
            else "CLOUDDIFFUSION_MINI points here: unset it to use the copy in tests/data"
        )
        pytest.fail(f"{MINI}: the KITTI sample is missing ({hint})")
    return MINI


@pytest.fixture
def mini_copy(tmp_path: Path, mini_root: Path) -> Path:
    """A writable copy of the sample, for tests that corrupt it."""
    root = tmp_path / "kitti"
    shutil.copytree(mini_root / "sequences", root / "sequences")
    for path in root.rglob("*"):
        path.chmod(0o755 if path.is_dir() else 0o644)
    return root


@pytest.fixture(scope="session")
def drifting_root(tmp_path_factory) -> Path:
    """A short drifting synthetic sequence 00 (16 frames, 64 x 1000 rays) with its truth."""
    from gtrefine.synth import SynthConfig, synthesize

    root = tmp_path_factory.mktemp("synthetic")
    synthesize(root, "00", frames=16, seed=0, config=SynthConfig(azimuth_steps=1000))
    return root


def without_poses(tmp_path: Path, drifting_root: Path) -> Path:
    """The drifting street as a recording without poses: scans and calib.txt only."""
    root = tmp_path / "recording"
    shutil.copytree(
        drifting_root / "sequences" / "00",
        root / "sequences" / "00",
        ignore=shutil.ignore_patterns("poses*.txt"),
    )
    return root


@pytest.fixture
def stalled_odometry(monkeypatch, drifting_root):
    """KISS-ICP (the kiss-icp method) and both estimators of a recording without poses replaced by
    an odometry that stalls on the drifting street as KISS-ICP did on issue 25's: 2 % of the true
    motion between scans."""
    import gtrefine.pipeline.estimate as estimate_module
    import gtrefine.pipeline.poses as poses_module
    from gtrefine.datasets.semantickitti import camera_to_lidar_poses, read_camera_poses

    def stalled(sequence, config, progress=True):
        true = camera_to_lidar_poses(
            read_camera_poses(drifting_root / "sequences/00/poses_true.txt"), sequence.calib.Tr
        )
        poses = np.linalg.inv(true[0]) @ true
        poses[:, :3, 3] *= 0.02
        return poses, []

    monkeypatch.setattr(poses_module, "kiss_icp_poses", stalled)
    for name in estimate_module.ESTIMATORS:
        monkeypatch.setitem(estimate_module.ESTIMATORS, name, stalled)
    return stalled


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Torch on one thread: on a busy 2-core machine its spinning threads make small models 10x
    slower."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


TINY = """
[model]
encoder_widths = [16, 32]
num_tokens = 4
latent_dim = 4
ffn_hidden = 64
decoder_points = 128
decoder_blocks = 1
[data]
train_sequences = ["00"]
val_sequences = ["08"]
num_points = 256
num_workers = 0
[train]
epochs = 2
batch_size = 2
lr = 1e-3
warmup_epochs = 1
"""


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """A folder with synthetic shards (gt/v2/00, gt/v2/08), tiny.toml and run/, a 2-epoch train-vae
    run of it."""
    tmp_path = tmp_path_factory.mktemp("vae")
    for seq, count in (("00", 4), ("08", 2)):
        rng = np.random.default_rng(int(seq))
        write_shard(
            tmp_path / "gt" / "v2" / seq / shard_name(0, count),
            [
                (f, (rng.normal(size=(400, 3)) * [15, 8, 2]).astype(np.float32))
                for f in range(count)
            ],
        )
    (tmp_path / "tiny.toml").write_text(TINY)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    result = CliRunner().invoke(
        main,
        [
            "train-vae",
            "--config",
            str(tmp_path / "tiny.toml"),
            "--data",
            str(tmp_path / "gt"),
            "--device",
            "cpu",
            "--out",
            str(tmp_path / "run"),
        ],
    )
    torch.set_num_threads(threads)
    assert result.exit_code == 0, result.output
    return tmp_path


# ----------------------------------------------------------------------------- the teacher's data

CALIB = "".join(f"{name}: 700 0 600 0 0 700 180 0 0 0 1 0\n" for name in ("P0", "P1", "P2", "P3"))
CALIB += "Tr: 0 -1 0 0 0 0 -1 0 1 0 0 0\n"  # velodyne -> camera: camera z forward = LiDAR x


def street_frame(frame: int, rng: np.random.Generator, count: int) -> np.ndarray:
    """Points of a small street in the sensor's frame: ground and two walls (each frame its own
    draw)."""
    ground = np.c_[rng.uniform(-24, 24, (count, 2)) * [1, 0.35], np.full(count, -1.7)]
    walls = np.c_[
        rng.uniform(-24, 24, count // 2),
        rng.choice([-8.0, 8.0], count // 2),
        rng.uniform(-1.7, 1.0, count // 2),
    ]
    return np.r_[ground, walls].astype(np.float32)


def write_teacher_sequence(
    root: Path, gt: Path, seq: str, frames: int, variants=("v1", "v2"), labels: bool = True
) -> None:
    """A tiny SemanticKITTI sequence (scans with labels, calib) and its ground truth for each
    variant.

    Each scan holds a street, returns of the ego car (< 3.5 m), a moving object (class 252) and
    far points (beyond 20 m in 3D); each target is a denser street (different per variant) within 20
    m."""
    folder = root / "sequences" / seq
    (folder / "velodyne").mkdir(parents=True, exist_ok=True)
    (folder / "calib.txt").write_text(CALIB)
    targets: dict[str, list] = {variant: [] for variant in variants}
    for frame in range(frames):
        rng = np.random.default_rng([int(seq), frame])
        street = street_frame(frame, rng, 700)
        ego = np.c_[rng.uniform(-1.5, 1.5, (30, 2)), rng.uniform(-1.5, 0.0, 30)]
        moving = np.c_[
            rng.uniform(5, 7, (40, 1)), rng.uniform(-2, 2, (40, 1)), rng.uniform(-1.5, 0, (40, 1))
        ]
        far = np.c_[
            rng.uniform(15, 18, (20, 1)), rng.uniform(-2, 2, (20, 1)), np.full((20, 1), 14.0)
        ]
        points = np.r_[street, ego, moving, far].astype(np.float32)
        semantic = np.r_[
            np.full(len(street) + len(ego), 40), np.full(len(moving), 252), np.full(len(far), 50)
        ]
        scan = np.c_[points, np.full(len(points), 0.5, np.float32)].astype(np.float32)
        scan.tofile(folder / "velodyne" / f"{frame:06d}.bin")
        if labels:
            (folder / "labels").mkdir(exist_ok=True)
            semantic.astype(np.uint32).tofile(folder / "labels" / f"{frame:06d}.label")
        for k, variant in enumerate(variants):
            target = street_frame(frame, np.random.default_rng([int(seq), frame, k + 1]), 1200)
            target = target[np.linalg.norm(target, axis=1) <= 20.0]
            targets[variant].append((frame, target + [0, 0, 0.02 * k]))
    for variant, items in targets.items():
        write_shard(gt / variant / seq / shard_name(0, frames), items)


TEACHER_TINY = """
[model]
output_points = 600
[encoder]
feature_dim = 16
max_points = 500
channels = [8, 16]
strides = [4]
depths = [1, 1]
heads = [2, 2]
decoder_depths = [1]
patch_size = 32
neighbours = 8
[denoiser]
channels = [8, 16]
bottleneck = 32
depths = [1, 1]
decoder_depths = [1, 1]
heads = [2, 2]
bottleneck_heads = 2
neighbours = 8
time_dim = 16
mlp_ratio = 2
[scaffold]
max_points = 600
[data]
train_sequences = ["00"]
val_sequences = ["08"]
num_workers = 0
[train]
epochs = 2
batch_size = 2
lr = 1e-3
warmup_epochs = 0
min_lr = 1e-4
precision = "fp16"
"""


@pytest.fixture(scope="session")
def teacher_data(tmp_path_factory) -> Path:
    """kitti/ (sequences 00: 4 scans, 08: 2 scans, with labels), gt/v1|v2/00|08 and tiny.toml."""
    folder = tmp_path_factory.mktemp("teacher")
    write_teacher_sequence(folder / "kitti", folder / "gt", "00", 4)
    write_teacher_sequence(folder / "kitti", folder / "gt", "08", 2)
    (folder / "tiny.toml").write_text(TEACHER_TINY)
    return folder


@pytest.fixture(scope="session")
def teacher_runs(teacher_data) -> Path:
    """teacher_data with runs/v1 and runs/v2: two tiny teachers trained 2 epochs through the CLI."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    for variant in ("v1", "v2"):
        result = CliRunner().invoke(
            main,
            [
                "train-teacher",
                "--config",
                str(teacher_data / "tiny.toml"),
                "--name",
                variant,
                "--data",
                str(teacher_data / "gt"),
                "--root",
                str(teacher_data / "kitti"),
                "--device",
                "cpu",
                "--out",
                str(teacher_data / "runs" / variant),
            ],
        )
        assert result.exit_code == 0, result.output
    torch.set_num_threads(threads)
    return teacher_data


def ground_wall_box(count: int, seed: int = 0) -> np.ndarray:
    """A synthetic frame: ground plane, a wall, a box (metres, sensor at the origin)."""
    rng = np.random.default_rng(seed)
    ground = np.c_[rng.uniform(-15, 15, (count, 2)), np.full(count, -1.7)]
    wall = np.c_[
        rng.uniform(-15, 15, count // 4),
        np.full(count // 4, 8.0),
        rng.uniform(-1.7, 2.0, count // 4),
    ]
    box = np.c_[
        rng.uniform(3, 5, count // 8),
        rng.uniform(-1, 1, count // 8),
        rng.uniform(-1.7, 0, count // 8),
    ]
    return np.r_[ground, wall, box].astype(np.float32)


def child_pids(pid: int) -> list[int]:
    """The pids of the processes whose parent is ``pid`` (from /proc)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            found.append(int(stat.parent.name))
    return found
