"""Shared fixtures: the real KITTI sample in ../shared and small copies of it to corrupt."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
import torch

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
