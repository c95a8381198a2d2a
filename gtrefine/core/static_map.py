"""LiDiff's whole-sequence static map, one scan at a time: the arithmetic of ``map_from_scans.py``.

LiDiff (PRBonn/LiDiff, ``lidiff/map_from_scans.py``) builds ``map_clean.npy`` per sequence thus:

- keep the points whose semantic label ``l & 0xFFFF`` is in (1, 252): drops unlabeled (0),
  outlier (1) and the moving classes (252..259);
- drop the points with ``sqrt(x^2 + y^2 + z^2 + r^2) <= 3.5`` where r is the remission: its norm
  runs over all four columns of the scan, so we do the same;
- place them by the LiDAR pose ``inv(Tr) @ P @ Tr`` in float32 (``points @ pose.T``), in the
  LiDAR frame of scan 0;
- after each scan, keep one point per 0.1 m voxel ``floor(p / 0.1)`` of the whole map so far,
  MinkowskiEngine's ``sparse_quantize`` on the CPU: the first point that fell in the voxel, the
  map ordered by first occurrence.

Keeping the first point means that a scan only ever adds the points of voxels no earlier scan
filled, in its own point order. :class:`FirstVoxelTiles` does exactly that with one sorted key set
per square tile of the map, so the result equals LiDiff's map point for point, in the same order,
while only the tiles near the sensor are held in memory. The float32 steps run in torch, as
LiDiff's do, so that every rounding (and so every voxel a point falls in) is the same.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager

import numpy as np
import torch

LIDIFF_VOXEL = 0.1  # m
LIDIFF_NEAR = 3.5  # m, over the norm of (x, y, z, remission)
STATIC_LABELS = (1, 252)  # kept: first < l & 0xFFFF < last
KEY_BITS = 21  # per axis: +-2^20 voxels, +-104 km at 0.1 m
KEY_OFFSET = 1 << (KEY_BITS - 1)


@contextmanager
def one_torch_thread() -> Iterator[None]:
    """Torch on one thread for the block: a scan's small float32 steps run 10x slower when its
    threads compete with other work for the cores (the result is the same)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def lidiff_pose(camera_pose: np.ndarray, tr: np.ndarray | None) -> np.ndarray:
    """(4, 4) float64 LiDAR pose as LiDiff computes it: ``inv(Tr) @ (P @ Tr)``; P without Tr."""
    if tr is None:
        return np.asarray(camera_pose, dtype=np.float64)
    return np.matmul(np.linalg.inv(tr), np.matmul(camera_pose, tr))


def static_points(
    scan: np.ndarray, labels: np.ndarray | None, pose: np.ndarray, near: float = LIDIFF_NEAR
) -> np.ndarray:
    """(M, 3) float32 map-frame points of one (N, 4) float32 scan, filtered and placed as LiDiff.

    ``labels`` None (a sequence without labels) keeps every point: moving objects then stay in.
    """
    points = torch.from_numpy(np.ascontiguousarray(scan, dtype=np.float32))
    if labels is not None:
        semantic = np.asarray(labels, dtype=np.uint32) & 0xFFFF
        static = (semantic < STATIC_LABELS[1]) & (semantic > STATIC_LABELS[0])
        points = points[torch.from_numpy(static)]
    distance = torch.sqrt(torch.pow(points, 2).sum(-1))
    points = points[distance > near]
    points[:, -1] = 1.0
    placed = points @ torch.from_numpy(np.asarray(pose)).float().T
    return placed[:, :3].numpy()


def voxel_indices(points: np.ndarray, voxel: float = LIDIFF_VOXEL) -> np.ndarray:
    """(M, 3) int64 voxel of each float32 point: ``floor(p / voxel)`` in float32, as LiDiff/ME."""
    divided = torch.from_numpy(np.ascontiguousarray(points, dtype=np.float32)) / voxel
    return torch.floor(divided).int().numpy().astype(np.int64)


def pack_keys(indices: np.ndarray) -> np.ndarray:
    """One int64 key per (M, 3) voxel index (21 bits an axis); ValueError beyond +-2^20 voxels."""
    shifted = indices + KEY_OFFSET
    if len(shifted) and (shifted.min() < 0 or shifted.max() >= 1 << KEY_BITS):
        raise ValueError(f"a point lies more than {KEY_OFFSET} voxels from the origin of the map")
    return (shifted[:, 0] << (2 * KEY_BITS)) | (shifted[:, 1] << KEY_BITS) | shifted[:, 2]


def tile_of(indices: np.ndarray, tile_voxels: int) -> np.ndarray:
    """(M, 2) int64 (x, y) tile of each voxel index: tiles are tile_voxels voxels a side."""
    return np.floor_divide(indices[:, :2], tile_voxels)


def group_by_tile(tiles: np.ndarray) -> list[tuple[tuple[int, int], np.ndarray]]:
    """((ix, iy), indices of the rows in that tile) for each distinct row of (M, 2) tiles."""
    packed = (tiles[:, 0] << 32) + (tiles[:, 1] & 0xFFFFFFFF)
    order = np.argsort(packed, kind="stable")
    starts = np.flatnonzero(np.diff(packed[order], prepend=packed[order[:1]] - 1))
    groups = np.split(order, starts[1:])
    return [((int(tiles[g[0], 0]), int(tiles[g[0], 1])), g) for g in groups if len(g)]


def first_occurrences(keys: np.ndarray) -> np.ndarray:
    """Indices of the first occurrence of each distinct key, in increasing order."""
    _, first = np.unique(keys, return_index=True)
    return np.sort(first)


def _members(sorted_keys: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """True where a key is in the sorted array."""
    if len(sorted_keys) == 0:
        return np.zeros(len(keys), dtype=bool)
    position = np.minimum(np.searchsorted(sorted_keys, keys), len(sorted_keys) - 1)
    return sorted_keys[position] == keys


class FirstVoxelTiles:
    """Which voxels the map holds: one sorted key set per tile, in memory only near the sensor.

    ``add(points)`` returns the indices of the points that open a voxel no earlier point filled
    (the first of each new voxel, in point order): LiDiff's map gains exactly those points. A tile
    untouched for ``idle_scans`` calls is dropped from memory; when a later point falls in it again,
    ``load_points(tile)`` returns the map points it holds (from disk), and its keys are rebuilt.
    """

    def __init__(
        self,
        voxel: float,
        tile_voxels: int,
        idle_scans: int,
        load_points: Callable[[tuple[int, int]], np.ndarray],
    ):
        self.voxel = voxel
        self.tile_voxels = tile_voxels
        self.idle_scans = idle_scans
        self.load_points = load_points
        self.keys: dict[tuple[int, int], np.ndarray] = {}
        self.last_used: dict[tuple[int, int], int] = {}
        self.calls = 0
        self.reloads = 0

    def _tile_keys(self, tile: tuple[int, int]) -> np.ndarray:
        if tile not in self.keys:
            stored = self.load_points(tile)
            if len(stored):
                self.reloads += 1
            self.keys[tile] = np.sort(pack_keys(voxel_indices(stored, self.voxel)))
        return self.keys[tile]

    def add(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(indices of the points that open new voxels, in order; (K, 2) tile of each of them)."""
        self.calls += 1
        indices = voxel_indices(points, self.voxel)
        keys = pack_keys(indices)
        first = first_occurrences(keys)
        tiles = tile_of(indices[first], self.tile_voxels)
        is_new = np.zeros(len(first), dtype=bool)
        for tile, members in group_by_tile(tiles):
            known = self._tile_keys(tile)
            candidate = keys[first[members]]
            seen = _members(known, candidate)
            is_new[members] = ~seen
            self.keys[tile] = np.sort(np.concatenate([known, candidate[~seen]]), kind="stable")
            self.last_used[tile] = self.calls
        self._forget_idle()
        return first[is_new], tiles[is_new]

    def _forget_idle(self) -> None:
        for tile in [
            t for t, used in self.last_used.items() if self.calls - used >= self.idle_scans
        ]:
            del self.keys[tile], self.last_used[tile]

    def resident_keys(self) -> int:
        return sum(len(keys) for keys in self.keys.values())
