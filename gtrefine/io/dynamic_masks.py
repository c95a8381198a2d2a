"""Files of the dynamics step: per block of scans, which raw points were judged dynamic, and counts.

``dynamics/block_SSSSSS-EEEEEE.npz`` (scans SSSSSS .. EEEEEE - 1), written atomically, no pickle:

- ``key``: what the masks depend on (settings, poses, inputs); a file of another key is stale;
- ``points`` (K,) int64: each scan's raw point count (-1: the scan did not read; the block is
  made again by the next run);
- ``bits`` (uint8) and ``offsets`` (K + 1,): each scan's mask over its raw points, ``np.packbits``
  of it at ``bits[offsets[k]:offsets[k + 1]]`` (empty where the method does not use free space);
- ``stats`` (K, 4) int64, over each scan's prepared points before any removal: points judged
  dynamic by free space, of them labelled moving, of them labelled static, points removed by
  label (-1 where it does not apply: no free space, or no labels).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from gtrefine.io.atomic import atomic_write_bytes, npz_bytes

BLOCK_NAME = re.compile(r"^block_(\d{6})-(\d{6})\.npz$")
STAT_COLUMNS = ("free_space", "free_space_labelled_moving", "free_space_labelled_static", "labels")


def block_name(scans: range) -> str:
    return f"block_{scans.start:06d}-{scans.stop:06d}.npz"


def write_block(
    path: Path, key: str, masks: list[np.ndarray | None], points: list[int], stats: np.ndarray
) -> None:
    packed = [np.packbits(m) if m is not None else np.zeros(0, np.uint8) for m in masks]
    offsets = np.concatenate([[0], np.cumsum([len(p) for p in packed])]).astype(np.int64)
    bits = np.concatenate(packed) if packed else np.zeros(0, np.uint8)
    atomic_write_bytes(
        path,
        npz_bytes(
            key=np.array(key),
            points=np.asarray(points, np.int64),
            bits=bits,
            offsets=offsets,
            stats=np.asarray(stats, np.int64).reshape(-1, 4),
        ),
    )


class BlockFile:
    """One block file read in full (raises on a file that is not one)."""

    def __init__(self, path: Path):
        match = BLOCK_NAME.match(path.name)
        if match is None:
            raise ValueError(f"{path.name}: not a block file name")
        self.scans = range(int(match.group(1)), int(match.group(2)))
        with np.load(path, allow_pickle=False) as data:
            self.key = str(data["key"])
            self.points = data["points"]
            self.bits = data["bits"]
            self.offsets = data["offsets"]
            self.stats = data["stats"]
        count = len(self.scans)
        if (
            self.points.shape != (count,)
            or self.offsets.shape != (count + 1,)
            or self.stats.shape != (count, 4)
        ):
            raise ValueError(f"{path.name}: arrays of the wrong shape for {count} scans")

    def mask(self, index: int) -> np.ndarray | None:
        k = index - self.scans.start
        start, stop = int(self.offsets[k]), int(self.offsets[k + 1])
        if self.points[k] < 0 or (
            start == stop and self.points[k] > 0
        ):  # unreadable, or not judged
            return None
        return np.unpackbits(self.bits[start:stop], count=int(self.points[k])).astype(bool)


def read_block(path: Path, key: str) -> BlockFile | None:
    """The block at ``path`` if it reads and was made with ``key``, else None."""
    try:
        block = BlockFile(path)
    except Exception:  # missing, truncated, foreign: made again
        return None
    return block if block.key == key else None


class DynamicMasks:
    """The free-space masks of a sequence's scans, read block by block from ``folder``."""

    def __init__(self, folder: str | Path, key: str, block_scans: int, scans: int):
        self.folder = Path(folder)
        self.key = key
        self.block_scans = block_scans
        self.scans = scans
        self._block: BlockFile | None = None

    def mask(self, index: int, points: int) -> np.ndarray | None:
        """(points,) bool, True for the points of scan ``index`` judged dynamic."""
        if self._block is None or index not in self._block.scans:
            start = index - index % self.block_scans
            path = self.folder / block_name(range(start, min(self.scans, start + self.block_scans)))
            block = read_block(path, self.key)
            if block is None or index not in block.scans:
                raise FileNotFoundError(
                    f"{path}: the free-space masks of scan {index} are missing or stale; "
                    "rerun the same command to make them again"
                )
            self._block = block
        mask = self._block.mask(index)
        if mask is not None and len(mask) != points:
            raise ValueError(
                f"scan {index}: {points} points, but its free-space mask has {len(mask)}; "
                "the scan changed since the masks were made: delete the dynamics folder"
            )
        return mask
