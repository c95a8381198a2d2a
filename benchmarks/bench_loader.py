"""Frames a second the teacher's training DataLoader delivers, against a GPU's appetite.

    PYTHONPATH=. python benchmarks/bench_loader.py [--frames 48] [--workers 0,2,4] [--batches 12]

Data: a gtrefine-style folder ``v2/00`` of Parquet shards (one row group a frame, as ``gtrefine
build`` writes them) whose targets are the six real KITTI scans of ``tests/data/semantickitti-mini``
placed by their poses in each anchor's frame, cropped to 20 m and voxelized at 0.05 m (the size of
a v2 frame), repeated to ``--frames`` frames; the partial scans are the real scans (about 124k
points). The dataset is the training one (``ScanTargetPairs`` with the paper configuration:
20,000 scan points after the 0.05 m cut, a 20,000-point target scaffold, its noise and t), the
loader the one ``cdmodels train-teacher`` builds (batch 2, ``collate_pairs``, shuffled), read as
it is and through ``[data] cache_dir`` (cdmodels/teacher/frame_cache.py) once its first epoch has
filled it, alternating in the same run.

Appetite: the paper's batch of 2 frames a step at the step time benchmarks/bench_teacher.py
estimates from the paper's RTX 4090 latency (encoder 129 + denoiser 70 ms a frame forward;
densification is not trained): forward only, 2 x 199 ms, is the fastest a step can be; forward +
backward about three times that. The loader keeps the GPU fed when its frames a second exceed
2 / step time.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from cdmodels.data import FrameIndex
from cdmodels.teacher.data import ScanTargetPairs, collate_pairs
from cdmodels.teacher.train import load_teacher_config
from gtrefine.core.filters import voxel_downsample
from gtrefine.datasets.semantickitti import Sequence
from gtrefine.io.shards import shard_name, write_shard

MINI = (
    Path(__file__).resolve().parents[1]
    / "tests"
    / "data"
    / "semantickitti-mini"
    / "sequences"
    / "00"
)
PAPER_FORWARD_S = 0.129 + 0.070  # a frame, RTX 4090 (the paper), encoder + denoiser
BATCH = 2
SHARD_FRAMES = 16


def v2_like_targets() -> list[np.ndarray]:
    """Each of the six real scans as anchor: all six in its frame, 20 m crop, 0.05 m voxels."""
    sequence = Sequence(MINI.parents[1], "00")
    scans = [sequence.scan(i)[:, :3].astype(np.float64) for i in range(len(sequence))]
    targets = []
    for anchor in range(len(sequence)):
        to_anchor = np.linalg.inv(sequence.poses[anchor])
        placed = [
            s @ (to_anchor @ pose)[:3, :3].T + (to_anchor @ pose)[:3, 3]
            for s, pose in zip(scans, sequence.poses)
        ]
        cloud = np.concatenate(placed)
        cloud = cloud[np.linalg.norm(cloud, axis=1) < 20.0]
        targets.append(voxel_downsample(cloud, 0.05).astype(np.float32))
    return targets


def build_data(root: Path, frames: int) -> None:
    """``root/gt/v2/00`` (Parquet shards) and ``root/kitti/sequences/00`` (scans repeated)."""
    targets = v2_like_targets()
    out = root / "gt" / "v2" / "00"
    out.mkdir(parents=True)
    for start in range(0, frames, SHARD_FRAMES):
        stop = min(start + SHARD_FRAMES, frames)
        write_shard(
            out / shard_name(start, stop),
            [(f, targets[f % len(targets)]) for f in range(start, stop)],
        )
    velodyne = root / "kitti" / "sequences" / "00" / "velodyne"
    velodyne.mkdir(parents=True)
    (velodyne.parent / "calib.txt").write_bytes((MINI / "calib.txt").read_bytes())
    for frame in range(frames):
        (velodyne / f"{frame:06d}.bin").write_bytes(
            (MINI / "velodyne" / f"{frame % 6:06d}.bin").read_bytes()
        )
    print(
        f"data: {frames} frames, targets of {min(map(len, targets)):,} .. "
        f"{max(map(len, targets)):,} points, "
        f"scans of about {os.path.getsize(MINI / 'velodyne' / '000000.bin') // 16:,} points"
    )


def frames_per_second(dataset: ScanTargetPairs, workers: int, batches: int) -> float:
    """Frames a second over ``batches`` batches after the first (workers started, caches warm)."""
    loader = DataLoader(
        dataset,
        batch_size=BATCH,
        shuffle=True,
        num_workers=workers,
        collate_fn=collate_pairs,
        generator=torch.Generator().manual_seed(0),
        persistent_workers=workers > 0,
    )
    iterator = iter(loader)
    next(iterator)
    started = time.perf_counter()
    for _ in range(batches):
        next(iterator)
    return batches * BATCH / (time.perf_counter() - started)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=48)
    parser.add_argument("--workers", default="0,2,4")
    parser.add_argument("--batches", type=int, default=12)
    args = parser.parse_args()
    torch.set_num_threads(1)
    config = load_teacher_config("paper")
    forward_step = BATCH * PAPER_FORWARD_S
    appetite = {
        "forward only": BATCH / forward_step,
        "forward + backward (3x)": BATCH / (3 * forward_step),
    }
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        build_data(root, args.frames)
        index = FrameIndex(root / "gt", "v2", ("00",))
        plain = ScanTargetPairs(index, root / "kitti", config, seed=0)
        cached = ScanTargetPairs(index, root / "kitti", config, seed=0, cache_dir=root / "cache")
        started = time.perf_counter()
        for i in range(len(cached)):  # the first epoch fills the cache
            cached[i]
        print(
            f"first epoch with the cache (workers 0): "
            f"{len(cached) / (time.perf_counter() - started):.2f} frames/s"
        )
        print(f"cores: {os.cpu_count()} (shared with other work: figures are lower bounds)")
        names = [f"vs {k}" for k in appetite]
        print(
            f"{'workers':>7} {'loader':<22} {'frames/s':>9} " + " ".join(f"{n:>26}" for n in names)
        )
        for workers in (int(w) for w in args.workers.split(",")):
            for name, dataset in (("Parquet, as is", plain), ("frame cache (mmap)", cached)):
                rate = frames_per_second(dataset, workers, args.batches)
                ratios = " ".join(f"{rate / need:>25.2f}x" for need in appetite.values())
                print(f"{workers:>7} {name:<22} {rate:>9.2f} {ratios}", flush=True)
    print("appetite (frames/s): " + ", ".join(f"{k} {v:.2f}" for k, v in appetite.items()))


if __name__ == "__main__":
    main()
