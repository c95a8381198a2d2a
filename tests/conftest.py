"""Shared fixtures: the real KITTI sample in ../shared and small copies of it to corrupt, a drifting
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
from gtrefine.shards import shard_name, write_shard

REPO = Path(__file__).resolve().parents[1]


def _find_mini() -> Path:
    """``shared/`` lies beside the checkout (CI, the main checkout) or beside a parent folder (worktrees)."""
    if "CLOUDDIFFUSION_MINI" in os.environ:
        return Path(os.environ["CLOUDDIFFUSION_MINI"])
    for folder in REPO.parents:
        candidate = folder / "shared" / "data" / "semantickitti-mini"
        if candidate.is_dir():
            return candidate
    return REPO.parent / "shared" / "data" / "semantickitti-mini"


MINI = _find_mini()


@pytest.fixture(scope="session")
def mini_root() -> Path:
    """The six real KITTI scans of sequence 00 (read-only)."""
    if not (MINI / "sequences" / "00" / "velodyne").is_dir():
        pytest.fail(f"{MINI}: the KITTI sample is missing (set CLOUDDIFFUSION_MINI to its folder)")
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


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Torch on one thread: on a busy 2-core machine its spinning threads make small models 10x slower."""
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
    """A folder with synthetic shards (gt/v2/00, gt/v2/08), tiny.toml and run/, a 2-epoch train-vae run of it."""
    tmp_path = tmp_path_factory.mktemp("vae")
    for seq, count in (("00", 4), ("08", 2)):
        rng = np.random.default_rng(int(seq))
        write_shard(tmp_path / "gt" / "v2" / seq / shard_name(0, count),
                    [(f, (rng.normal(size=(400, 3)) * [15, 8, 2]).astype(np.float32)) for f in range(count)])
    (tmp_path / "tiny.toml").write_text(TINY)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    result = CliRunner().invoke(main, ["train-vae", "--config", str(tmp_path / "tiny.toml"), "--data",
                                       str(tmp_path / "gt"), "--device", "cpu", "--out", str(tmp_path / "run")])
    torch.set_num_threads(threads)
    assert result.exit_code == 0, result.output
    return tmp_path
